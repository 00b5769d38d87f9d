"""OSC control (stream_filter/app/bridges/osc_control.py): the coercion table of OSC argument types, and a
control port that survives whatever a datagram holds. Datagrams are built with python-osc where it can
express them (an independent encoder) and by hand where the point is bytes no encoder would write."""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from pythonosc.osc_message_builder import OscMessageBuilder

from protocols.osc import codec as osc
from stream_filter.app.bridges.osc_control import IGNORE, OscControl, command_from_osc
from stream_filter.config import load_config
from stream_filter.control import Command, CommandError, Controller
from stream_filter.errors import ConfigError
from stream_filter.hub import Hub


class Clock:
    t = 10.0

    def __call__(self) -> float:
        return self.t


def _control() -> tuple[OscControl, Controller]:
    cfg = load_config(preset="neutral")
    ctl = Controller(Hub(cfg, Clock()))
    return OscControl(ctl, cfg.section("control")), ctl


def _decoded(tag: str, value: Any) -> Any:
    """``value`` as our decoder hands it over when a console sends it with type tag ``tag``."""
    b = OscMessageBuilder("/x")
    b.add_arg(value, tag)
    m = osc.decode(b.build().dgram).root
    assert isinstance(m, osc.Message)
    return m.args[0]


def _by_hand(tags: str, body: bytes) -> Any:
    m = osc.decode(osc.encode_string("/x") + osc.encode_string("," + tags) + body).root
    assert isinstance(m, osc.Message)
    return m.args[0]


NAN, INF = math.nan, math.inf
TIMETAG_ONE = _by_hand("t", struct.pack(">Q", 1))  # "immediately": an int 1 on the wire
CHAR_ONE = _by_hand("c", struct.pack(">I", ord("1")))
BLOB = _decoded("b", b"\x01")
RGBA = _by_hand("r", b"\x00\x00\x00\x01")
MIDI = _by_hand("m", b"\x00\x90\x40\x7f")
INFINITUM = _by_hand("I", b"")
ARRAY = _by_hand("[i]", struct.pack(">i", 1))


def test_the_odd_types_really_are_what_the_decoder_gives() -> None:
    assert isinstance(TIMETAG_ONE, osc.TimeTag) and TIMETAG_ONE == 1  # why a plain int check is not enough
    assert isinstance(CHAR_ONE, osc.Char) and CHAR_ONE == "1"  # why a plain str check is not enough
    assert ARRAY == (1,) and INFINITUM is osc.Infinitum


REFUSED = [("nan", NAN), ("inf", INF), ("-inf", -INF), ("timetag", TIMETAG_ONE), ("char", CHAR_ONE),
           ("blob", BLOB), ("rgba", RGBA), ("midi", MIDI), ("infinitum", INFINITUM), ("nil", None),
           ("array", ARRAY)]
ADDRESSES = {
    "float": "/stream_filter/a/exaggerate/amount",
    "norm": "/stream_filter/a/exaggerate/amount/norm",
    "int": "/stream_filter/a/timing/steps",
    "bool": "/stream_filter/a/smooth/enabled",
    "choice": "/stream_filter/a/timing/mode",
    "bypass": "/stream_filter/a/bypass",
    "preset": "/stream_filter/a/preset",
    "trigger-preset": "/stream_filter/a/preset/subtle",
    "trigger-recalibrate": "/stream_filter/a/recalibrate",
}


@pytest.mark.parametrize("what", ADDRESSES)
@pytest.mark.parametrize(("kind", "value"), REFUSED, ids=[k for k, _ in REFUSED])
def test_argument_types_outside_the_table_are_refused_everywhere(what: str, kind: str, value: Any) -> None:
    """NaN is not "on", a timetag is not the integer 1, the char '1' is not the number 1, and so on."""
    with pytest.raises((CommandError, ConfigError)):
        command_from_osc(ADDRESSES[what], [value])


@pytest.mark.parametrize(("address", "tag", "value", "want"), [
    # floats: any finite number, of any numeric tag
    (ADDRESSES["float"], "f", 1.5, {"exaggerate": {"amount": 1.5}}),
    (ADDRESSES["float"], "d", 1.25, {"exaggerate": {"amount": 1.25}}),
    (ADDRESSES["float"], "i", 2, {"exaggerate": {"amount": 2}}),
    (ADDRESSES["float"], "h", 2, {"exaggerate": {"amount": 2}}),
    (ADDRESSES["norm"], "f", 0.5, {"exaggerate": {"amount": 2.5}}),
    # ints: ints, or whole floats
    (ADDRESSES["int"], "i", 3, {"timing": {"steps": 3}}),
    (ADDRESSES["int"], "h", 3, {"timing": {"steps": 3}}),
    (ADDRESSES["int"], "f", 3.0, {"timing": {"steps": 3}}),
    (ADDRESSES["int"], "d", 4.0, {"timing": {"steps": 4}}),
    # switches
    (ADDRESSES["bool"], "T", True, {"smooth": {"enabled": True}}),
    (ADDRESSES["bool"], "F", False, {"smooth": {"enabled": False}}),
    (ADDRESSES["bool"], "f", 0.0, {"smooth": {"enabled": False}}),
    (ADDRESSES["bool"], "i", 1, {"smooth": {"enabled": True}}),
    (ADDRESSES["bool"], "s", "ON", {"smooth": {"enabled": True}}),
    (ADDRESSES["bool"], "s", "0", {"smooth": {"enabled": False}}),
    # choices: a name or an index
    (ADDRESSES["choice"], "s", "steps", {"timing": {"mode": "steps"}}),
    (ADDRESSES["choice"], "i", 1, {"timing": {"mode": "steps"}}),
    (ADDRESSES["choice"], "f", 1.0, {"timing": {"mode": "steps"}}),
])
def test_the_table_accepts_what_consoles_send(address: str, tag: str, value: Any, want: dict[str, Any]) -> None:
    cmd = command_from_osc(address, [_decoded(tag, value)])
    assert cmd == Command("set", "a", want)


def test_switches_and_triggers() -> None:
    assert command_from_osc(ADDRESSES["bypass"], [_decoded("f", 1.0)]) == Command("bypass", "a", on=True)
    assert command_from_osc(ADDRESSES["bypass"], [_decoded("s", "off")]) == Command("bypass", "a", on=False)
    assert command_from_osc(ADDRESSES["bypass"], [_by_hand("S", osc.encode_string("on"))]) == Command(
        "bypass", "a", on=True)  # an OSC symbol is a string too
    assert command_from_osc(ADDRESSES["trigger-preset"], []) == Command("preset", "a", name="subtle")
    assert command_from_osc(ADDRESSES["trigger-preset"], [True]) == Command("preset", "a", name="subtle")
    assert command_from_osc(ADDRESSES["trigger-preset"], [0.0]) is IGNORE
    assert command_from_osc(ADDRESSES["trigger-recalibrate"], [1]) == Command("recalibrate", "a")
    assert command_from_osc(ADDRESSES["trigger-recalibrate"], [False]) is IGNORE
    assert command_from_osc(ADDRESSES["preset"], [_decoded("s", "subtle")]) == Command("preset", "a", name="subtle")


@pytest.mark.parametrize(("address", "value"), [
    (ADDRESSES["int"], 2.5),  # not whole
    (ADDRESSES["float"], "1.5"),  # strings are not numbers
    (ADDRESSES["choice"], 7),  # no such index
    (ADDRESSES["choice"], 1.5),
    (ADDRESSES["norm"], 1.5),
    (ADDRESSES["bool"], "maybe"),
    (ADDRESSES["trigger-preset"], "go"),  # a trigger's argument is a button's value or nothing
    (ADDRESSES["preset"], 3),
])
def test_in_table_types_with_unusable_values_are_refused(address: str, value: Any) -> None:
    with pytest.raises((CommandError, ConfigError)):
        command_from_osc(address, [value])


def test_a_nan_switch_does_not_turn_bypass_on_through_the_port() -> None:
    """End to end through OscControl.handle: the datagram python-osc builds for `/bypass NaN` leaves
    bypass off and is counted as a rejected command."""
    ctrl, ctl = _control()
    b = OscMessageBuilder("/stream_filter/*/bypass")
    b.add_arg(math.nan, "f")
    ctrl.handle(("127.0.0.1", 9000), b.build().dgram)
    assert ctl.hub.global_bypass is False
    assert ctl.stats.counts == {("osc", "rejected"): 1}
    b = OscMessageBuilder("/stream_filter/*/bypass")
    b.add_arg(1.0, "f")
    ctrl.handle(("127.0.0.1", 9000), b.build().dgram)
    assert ctl.hub.global_bypass is True


def test_one_datagram_of_deeply_nested_arrays_is_counted_not_fatal() -> None:
    """Issue 9: 2,000 nested arrays in a 4 KB datagram to the control port."""
    data = (osc.encode_string("/stream_filter/*/bypass") + osc.encode_string("," + "[" * 2000 + "T" + "]" * 2000))
    assert len(data) <= 4096
    ctrl, ctl = _control()
    ctrl.handle(("127.0.0.1", 9000), data)
    assert ctrl.malformed == 1 and ctl.hub.global_bypass is False


def test_a_bundle_of_thousands_of_messages_costs_a_handful() -> None:
    """Issue 9 #24: one bundle of 5,000 messages was 5,000 commands to parse and log; and (issue 16) a 60 KB
    bundle cost the decoder ~0.1 s on a busy host before the message cap applied: a datagram over
    MAX_PACKET_BYTES is dropped undecoded, one rejection; one within it runs at most 64 of its messages."""
    import time as _time

    from protocols.osc import codec as _osc
    from stream_filter.app.bridges.osc_control import MAX_MESSAGES_PER_PACKET, MAX_PACKET_BYTES, OscControl
    from stream_filter.config import load_config as _load
    from stream_filter.control import Controller as _Controller
    from stream_filter.hub import Hub as _Hub

    hub = _Hub(_load(preset="neutral"), _time.monotonic)
    ctl = OscControl(_Controller(hub), {"osc_prefix": "/stream_filter", "osc_allow": [], "osc_listen": None,
                                        "rate_limit": 0})
    msg = _osc.encode_message("/stream_filter/*/nope/x", [1.0])
    huge = _osc.encode_bundle([msg] * 5000)
    assert len(huge) > MAX_PACKET_BYTES
    ctl.handle(("127.0.0.1", 9), huge)
    assert ctl.oversized == 1 and ctl.dropped == 0
    assert ctl.controller.stats.counts[("osc", "rejected")] == 1
    many = _osc.encode_bundle([msg] * 150)
    assert len(many) <= MAX_PACKET_BYTES
    ctl.handle(("127.0.0.1", 9), many)
    assert ctl.dropped == 150 - MAX_MESSAGES_PER_PACKET
    assert ctl.controller.stats.counts[("osc", "rejected")] == 1 + MAX_MESSAGES_PER_PACKET + 1
    assert ctl.stats()["oversized"] == 1
