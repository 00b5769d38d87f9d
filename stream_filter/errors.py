"""One error hierarchy for the whole product.

Two families, kept apart on purpose (h11 splits local from remote errors the same way):

* :class:`ConfigError` / :class:`UsageError` — *our side* got something wrong: a bad config key, a bad
  ``--set`` value, a parameter out of range. These are raised to the operator with the key, the value and
  what is allowed, and they stop a command (or reject a live change whole).
* :class:`InputError` and its children — *a peer* sent something we cannot use: a malformed datagram, a
  truncated BVH file, a frame with NaN. Adapters catch exactly these, count them, log them at a limited
  rate naming the source, and carry on. Decoders raise nothing else (a fuzz test enforces it).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

__all__ = [
    "StreamFilterError",
    "ConfigError",
    "ConfigErrors",
    "UsageError",
    "InputError",
    "DecodeError",
    "BVHError",
    "FrameError",
]


class StreamFilterError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(StreamFilterError):
    """A configuration value is wrong. Names the key, the bad value and what is allowed."""

    def __init__(self, key: str, value: Any, allowed: str, *, source: str | None = None) -> None:
        self.key = key
        self.value = value
        self.allowed = allowed
        self.source = source
        super().__init__(key, value, allowed)

    def __str__(self) -> str:  # built on demand: the loader fills in ``source`` after the fact
        where = f"{self.source}: " if self.source else ""
        return f"{where}{self.key} = {self.value!r} is not valid: {self.allowed}"


class ConfigErrors(ConfigError):
    """Several configuration problems found in one pass, reported together."""

    def __init__(self, errors: Iterable[ConfigError]) -> None:
        self.errors = list(errors)
        first = self.errors[0]
        StreamFilterError.__init__(self, *(e.key for e in self.errors))
        self.key, self.value, self.allowed, self.source = first.key, first.value, first.allowed, first.source

    def __str__(self) -> str:
        return "\n".join(str(e) for e in self.errors)


class UsageError(StreamFilterError):
    """A command was used wrongly (missing file, incompatible options)."""


class InputError(StreamFilterError):
    """Data from outside (a peer, a file) that we cannot use. Counted and dropped by adapters."""


class DecodeError(InputError):
    """A wire message is malformed. Carries the byte offset and the reason."""

    def __init__(self, reason: str, offset: int = 0) -> None:
        self.reason = reason
        self.offset = offset
        super().__init__(f"{reason} (at byte {offset})")


class BVHError(InputError):
    """A BVH file is malformed. Carries the line number where known."""

    def __init__(self, reason: str, line: int | None = None) -> None:
        self.reason = reason
        self.line = line
        super().__init__(f"line {line}: {reason}" if line is not None else reason)


class FrameError(InputError):
    """A pose frame does not fit its skeleton or holds non-finite values."""
