"""Humanoid role mapping (stream_filter.rig) and the body regions (stream_filter.filters.weights) on every naming
scheme: CMU, Unity HumanBodyBones, 3ds Max Biped and 3ds Max/Biovision, Blender/Rigify."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import clip
from helpers import chain_skeleton
from rigs import RIG_STYLES, rig_clip

from stream_filter.filters.weights import REGIONS, body_part, matches, resolve, split_side
from stream_filter.humanoid import HUMAN_BONES, humanoid_skeleton
from stream_filter.pose import Skeleton
from stream_filter.rig import FEATURES, OPTIONAL_ROLES, Rig, map_rig, rest_positions

WALK = "cmu_07_01_walk.bvh"

ROLE_ORDER = ("pelvis", "neck", "head", "head_end",
              *(f"{s}_{r}" for s in ("left", "right")
                for r in ("clavicle", "upper_arm", "forearm", "hand", "hand_end", "thigh", "shin", "foot", "toe",
                          "toe_end")))


def names_of(rig: Rig) -> dict[str, str]:
    return {r: rig.name(r) for r in ROLE_ORDER}


def expected(**kw: str) -> dict[str, str]:
    """A role table from left-side names; the right side by the scheme's own spelling."""
    left = {k: v for k, v in kw.items() if k.startswith("left_")}
    out = {k: v for k, v in kw.items() if not k.startswith(("left_", "right_"))}
    swap = kw.pop("swap", "")
    a, b = swap.split("/")
    for k, v in left.items():
        out[k] = v
        out["right_" + k[5:]] = v.replace(a, b)
    return {r: out[r] for r in ROLE_ORDER}


CMU = expected(
    pelvis="Hips", neck="Neck", head="Head", head_end="Head+extrapolated",
    left_clavicle="LeftShoulder", left_upper_arm="LeftArm", left_forearm="LeftForeArm", left_hand="LeftHand",
    left_hand_end="LeftHandIndex1", left_thigh="LeftUpLeg", left_shin="LeftLeg", left_foot="LeftFoot",
    left_toe="LeftToeBase", left_toe_end="LeftToeBase+extrapolated", swap="Left/Right")
UNITY = expected(
    pelvis="Hips", neck="Neck", head="Head", head_end="Head+extrapolated",
    left_clavicle="LeftShoulder", left_upper_arm="LeftUpperArm", left_forearm="LeftLowerArm",
    left_hand="LeftHand", left_hand_end="LeftMiddleProximal", left_thigh="LeftUpperLeg",
    left_shin="LeftLowerLeg", left_foot="LeftFoot", left_toe="LeftToes", left_toe_end="LeftToes+extrapolated",
    swap="Left/Right")
BLENDER = expected(
    pelvis="pelvis", neck="neck", head="head", head_end="head+extrapolated",
    left_clavicle="shoulder.L", left_upper_arm="upper_arm.L", left_forearm="forearm.L", left_hand="hand.L",
    left_hand_end="f_index.01.L", left_thigh="thigh.L", left_shin="shin.L", left_foot="foot.L",
    left_toe="toe.L", left_toe_end="toe.L+extrapolated", swap=".L/.R")
BIPED = expected(
    pelvis="Bip01 Pelvis", neck="Bip01 Neck", head="Bip01 Head", head_end="Bip01 Head+extrapolated",
    left_clavicle="Bip01 L Clavicle", left_upper_arm="Bip01 L UpperArm", left_forearm="Bip01 L Forearm",
    left_hand="Bip01 L Hand", left_hand_end="Bip01 L Finger11", left_thigh="Bip01 L Thigh",
    left_shin="Bip01 L Calf", left_foot="Bip01 L Foot", left_toe="Bip01 L Toe0",
    left_toe_end="Bip01 L Toe0+extrapolated", swap=" L / R ")
CLASSIC = expected(  # 3ds Max/Biovision: LeftShoulder is the upper arm here, under a LeftCollar
    pelvis="Hips", neck="Neck", head="Head", head_end="Head+extrapolated",
    left_clavicle="LeftCollar", left_upper_arm="LeftShoulder", left_forearm="LeftElbow", left_hand="LeftWrist",
    left_hand_end="LeftIndex1", left_thigh="LeftHip", left_shin="LeftKnee", left_foot="LeftAnkle",
    left_toe="LeftToe", left_toe_end="LeftToe+extrapolated", swap="Left/Right")


def test_cmu_roles() -> None:
    rig = map_rig(clip(WALK).skeleton)
    assert names_of(rig) == CMU
    assert [rig.skeleton.names[j] for j in rig.spine] == ["Hips", "LowerBack", "Spine", "Spine1", "Neck"]
    assert rig.missing == () and rig.complete and rig.sides_from == "names" and rig.notes == ()
    assert np.allclose(rig.left, [1, 0, 0]) and rig.forward[2] > 0.99  # right-handed, faces +Z (data README)
    assert rig.scale == pytest.approx(0.95, abs=0.01)


def test_unity_humanoid_roles() -> None:
    rig = map_rig(humanoid_skeleton())
    assert names_of(rig) == UNITY
    assert [rig.skeleton.names[j] for j in rig.spine] == ["Hips", "Spine", "Chest", "UpperChest", "Neck"]
    assert rig.complete and rig.notes == ()
    assert np.allclose(rig.left, [-1, 0, 0]) and np.allclose(rig.forward, [0, 0, 1])  # left-handed, faces +Z
    assert rig.scale == pytest.approx(0.84 / 0.85)


@pytest.mark.parametrize("style,table,spine", [
    ("blender", BLENDER, ["pelvis", "spine", "spine.001", "spine.002", "neck"]),
    ("biped", BIPED, ["Bip01 Pelvis", "Bip01 Spine", "Bip01 Spine1", "Bip01 Spine2", "Bip01 Neck"]),
    ("classic", CLASSIC, ["Hips", "Chest", "Chest2", "Chest3", "Neck"]),
])
def test_renamed_rerooted_arms_down_rigs(style: str, table: dict[str, str], spine: list[str]) -> None:
    rig = map_rig(rig_clip(clip(WALK), style).skeleton)
    assert names_of(rig) == table
    assert [rig.skeleton.names[j] for j in rig.spine] == spine
    assert rig.complete and rig.notes == ()
    assert rig.scale == pytest.approx(map_rig(clip(WALK).skeleton).scale)  # units differ, metres agree
    # the rest pose really is arms down: the wrist hangs below the shoulder
    p = rest_positions(rig.skeleton)
    assert p[rig["left_hand"], 1] < p[rig["left_upper_arm"], 1] - 0.3 / rig.skeleton.unit_m


def biped_skeleton() -> Skeleton:
    """A 3ds Max Biped hierarchy as Max exports it: thighs under ``Bip01 Spine``, nub end joints, five
    fingers (Finger0 is the thumb), centimetres."""
    bones: list[tuple[str, str | None, tuple[float, float, float]]] = [
        ("Bip01", None, (0, 0, 0)), ("Bip01 Pelvis", "Bip01", (0, 0, 0)),
        ("Bip01 Spine", "Bip01 Pelvis", (0, 8, 0)), ("Bip01 Spine1", "Bip01 Spine", (0, 15, 0)),
        ("Bip01 Neck", "Bip01 Spine1", (0, 25, 0)), ("Bip01 Head", "Bip01 Neck", (0, 8, 0)),
        ("Bip01 HeadNub", "Bip01 Head", (0, 20, 0)),
    ]
    for side, x in (("L", 1.0), ("R", -1.0)):
        bones += [
            (f"Bip01 {side} Thigh", "Bip01 Spine", (9 * x, -12, 0)),
            (f"Bip01 {side} Calf", f"Bip01 {side} Thigh", (0, -42, 0)),
            (f"Bip01 {side} Foot", f"Bip01 {side} Calf", (0, -42, 0)),
            (f"Bip01 {side} Toe0", f"Bip01 {side} Foot", (0, -6, 13)),
            (f"Bip01 {side} Toe0Nub", f"Bip01 {side} Toe0", (0, 0, 5)),
            (f"Bip01 {side} Clavicle", "Bip01 Neck", (3 * x, -2, 0)),
            (f"Bip01 {side} UpperArm", f"Bip01 {side} Clavicle", (14 * x, 0, 0)),
            (f"Bip01 {side} Forearm", f"Bip01 {side} UpperArm", (27 * x, 0, 0)),
            (f"Bip01 {side} Hand", f"Bip01 {side} Forearm", (25 * x, 0, 0)),
        ]
        for f, z in ((0, 3), (1, 2), (2, 0), (3, -1), (4, -2)):
            bones += [(f"Bip01 {side} Finger{f}", f"Bip01 {side} Hand", ((3 if f == 0 else 8) * x, 0, z)),
                      (f"Bip01 {side} Finger{f}1", f"Bip01 {side} Finger{f}", (3 * x, 0, 0))]
    index = {n: i for i, (n, _, _) in enumerate(bones)}
    return Skeleton(tuple(n for n, _, _ in bones), tuple(-1 if p is None else index[p] for _, p, _ in bones),
                    np.array([o for _, _, o in bones], dtype=np.float64), unit_m=0.01)


def test_biped_hierarchy_with_thighs_under_the_spine() -> None:
    rig = map_rig(biped_skeleton())
    n = names_of(rig)
    assert n["pelvis"] == "Bip01 Pelvis" and n["left_thigh"] == "Bip01 L Thigh" and n["right_shin"] == "Bip01 R Calf"
    assert n["head_end"] == "Bip01 HeadNub" and n["left_toe_end"] == "Bip01 L Toe0Nub"
    assert n["left_hand_end"] == "Bip01 L Finger2"  # the middle finger's knuckle, not the thumb
    assert [rig.skeleton.names[j] for j in rig.spine] == ["Bip01 Pelvis", "Bip01 Spine", "Bip01 Spine1", "Bip01 Neck"]
    assert rig.complete and rig.scale == pytest.approx(0.84 / 0.85)


def renamed(sk: Skeleton, names: list[str], convention: str | None = None) -> Skeleton:
    return Skeleton(tuple(names), sk.parents, sk.offsets, sk.curve_names, sk.has_positions, sk.unit_m,
                    sk.up_axis, convention or sk.convention)


def sideless(name: str) -> str:
    """``LeftUpLeg`` -> ``UpLeg_a``, ``RightHand`` -> ``Hand_b``, ``LThumb`` -> ``Thumb_a``: no side words."""
    side, _ = split_side(name)
    if side is None:
        return name
    for prefix in ("Left", "Right", "L", "R"):
        if name.startswith(prefix):
            return name[len(prefix):] + ("_a" if side == "left" else "_b")
    raise AssertionError(name)


@pytest.mark.parametrize("sk", [clip(WALK).skeleton, humanoid_skeleton()], ids=["cmu", "unity"])
def test_sides_from_the_rest_pose_when_names_have_none(sk: Skeleton) -> None:
    """Without side words the rest pose decides, with the skeleton's handedness (BVH right-handed,
    Unity left-handed): the same joints as by name."""
    by_name = map_rig(sk)
    bare = map_rig(renamed(sk, [sideless(n) for n in sk.names]))
    assert bare.sides_from == "geometry"
    assert dict(bare.roles) == dict(by_name.roles)
    assert np.allclose(bare.left, by_name.left)


def test_names_that_contradict_the_rest_pose_are_kept_and_said() -> None:
    sk = clip(WALK).skeleton
    swapped = [n.replace("Left", "@").replace("Right", "Left").replace("@", "Right") for n in sk.names]
    rig = map_rig(renamed(sk, swapped))
    assert rig.name("left_hand") == "LeftHand" and rig.skeleton.index["LeftHand"] == sk.index["RightHand"]
    assert any("is on the right in the rest pose" in n for n in rig.notes)


def test_a_rig_that_cannot_be_mapped_says_what_is_missing() -> None:
    rig = map_rig(chain_skeleton(4))
    assert not rig.complete
    assert set(rig.missing) == set(ROLE_ORDER)
    assert "no head by name" in rig.notes and "no left hand by name" in rig.notes
    for feature in FEATURES:
        assert rig.lacks_for(feature), feature
    assert rig.scale == 1.0  # no legs: thresholds stay at s = 1


def test_missing_fingers_extrapolate_the_hand_end_and_missing_toes_are_optional() -> None:
    full = humanoid_skeleton()
    keep = [i for i, n in enumerate(full.names)
            if body_part(n) != "finger" and "Toes" not in n]
    new_index = {old: k for k, old in enumerate(keep)}
    sk = Skeleton(tuple(full.names[i] for i in keep),
                  tuple(-1 if full.parents[i] < 0 else new_index[full.parents[i]] for i in keep),
                  full.offsets[keep])
    rig = map_rig(sk)
    end = rig.ends["left_hand_end"]
    assert end.how == "extrapolated" and end.joint == rig["left_hand"]
    assert np.allclose(end.offset, 0.4 * np.array([-0.25, 0.0, 0.0]))  # 0.4 forearm lengths on
    assert set(rig.missing) == {f"{s}_{r}" for s in ("left", "right") for r in ("toe", "toe_end")}
    assert set(rig.missing) <= OPTIONAL_ROLES and rig.complete
    assert rig.lacks_for("feet") == ()


def test_a_broken_limb_is_missing_not_guessed() -> None:
    """A 'hand' hung straight off the chest has no elbow or shoulder above it: the arm is reported."""
    sk = humanoid_skeleton()
    names = list(sk.names)
    parents = list(sk.parents)
    parents[names.index("LeftHand")] = names.index("UpperChest")
    rig = map_rig(Skeleton(tuple(names), tuple(parents), sk.offsets))
    assert {"left_forearm", "left_upper_arm", "left_hand"} <= set(rig.missing)
    assert any(n.startswith("left arm: no forearm") for n in rig.notes)
    assert rig.lacks_for("torso_contact") == ("left_forearm", "left_hand", "left_hand_end")
    assert rig.lacks_for("heading") == ()


# ---------------------------------------------------------------------------------------------------------
# names and regions
@pytest.mark.parametrize("name,side,part", [
    ("LeftUpLeg", "left", "thigh"), ("LHipJoint", "left", "hip_side"), ("LThumb", "left", "finger"),
    ("LowerBack", None, "spine"), ("Hips", None, "pelvis"), ("RightToeBase", "right", "toe"),
    ("LeftUpperLeg", "left", "thigh"), ("leftLowerArm", "left", "forearm"), ("UpperChest", None, "spine"),
    ("Bip01", None, "root"), ("Bip01 Pelvis", None, "pelvis"), ("Bip01 L Thigh", "left", "thigh"),
    ("Bip01 R Calf", "right", "shin"), ("Bip01 L Toe0Nub", "left", "toe_end"), ("Bip01 L Finger0", "left", "finger"),
    ("LeftHip", "left", "thigh"), ("LeftKnee", "left", "shin"), ("LeftAnkle", "left", "foot"),
    ("LeftCollar", "left", "clavicle"), ("LeftShoulder", "left", "shoulder"), ("RightWrist", "right", "hand"),
    ("thigh.L", "left", "thigh"), ("shin.R", "right", "shin"), ("upper_arm.L", "left", "upper_arm"),
    ("pelvis", None, "pelvis"), ("pelvis.L", "left", "hip_side"), ("spine.001", None, "spine"),
    ("foot.001", None, "foot"), ("f_index.01.L", "left", "finger"), ("DEF-forearm.R", "right", "forearm"),
    ("calf_l", "left", "shin"), ("ball_r", "right", "toe"), ("mixamorig:LeftToe_End", "left", "toe_end"),
    ("LeftForeArmRoll", "left", "forearm"), ("HeadTop_End", None, "head_end"), ("Jaw", None, "face"),
])
def test_names_read_across_schemes(name: str, side: str | None, part: str) -> None:
    assert split_side(name)[0] == side
    assert body_part(name) == part


CMU_LEGS = ["LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase"]


def region(names: tuple[str, ...], r: str) -> list[str]:
    return [n for n in names if REGIONS[r](n)]


def test_regions_keep_selecting_what_the_presets_selected_on_cmu_and_unity() -> None:
    """configs/*.toml use @legs and @fingers: on the CMU and humanoid skeletons they select exactly what
    they did (so no preset's output changes); @torso no longer holds the root."""
    cmu = clip(WALK).skeleton.names
    assert region(cmu, "legs") == CMU_LEGS
    assert region(cmu, "fingers") == ["LeftFingerBase", "LeftHandIndex1", "LThumb",
                                      "RightFingerBase", "RightHandIndex1", "RThumb"]
    assert region(cmu, "torso") == ["LHipJoint", "RHipJoint", "LowerBack", "Spine", "Spine1"]
    assert region(cmu, "head") == ["Neck", "Neck1", "Head"]
    assert region(cmu, "left") == [n for n in cmu if n.startswith(("Left", "L")) and n != "LowerBack"]
    unity = HUMAN_BONES
    sides = ("Left", "Right")
    assert region(unity, "legs") == [f"{s}{p}" for s in sides for p in ("UpperLeg", "LowerLeg", "Foot", "Toes")]
    digits = ("Thumb", "Index", "Middle", "Ring", "Little")
    assert region(unity, "fingers") == [n for n in unity if any(f in n for f in digits)]
    assert region(unity, "torso") == ["Spine", "Chest", "UpperChest"]
    assert region(unity, "head") == ["Neck", "Head", "LeftEye", "RightEye", "Jaw"]
    assert region(unity, "arms") == [f"{s}{p}" for s in sides for p in ("Shoulder", "UpperArm", "LowerArm", "Hand")]


@pytest.mark.parametrize("style", RIG_STYLES)
def test_regions_on_the_other_schemes(style: str) -> None:
    sk = rig_clip(clip(WALK), style).skeleton
    cmu = clip(WALK).skeleton
    rig, ref = map_rig(sk), map_rig(cmu)
    legs = set(region(sk.names, "legs"))
    assert legs == {rig.name(f"{s}_{r}") for s in ("left", "right") for r in ("thigh", "shin", "foot", "toe")}
    feet = set(region(sk.names, "feet"))
    assert feet == {rig.name(f"{s}_{r}") for s in ("left", "right") for r in ("foot", "toe")}
    arms = set(region(sk.names, "arms"))
    arm_roles = ("clavicle", "upper_arm", "forearm", "hand")
    assert arms == {rig.name(f"{s}_{r}") for s in ("left", "right") for r in arm_roles}
    assert len(region(sk.names, "fingers")) == len(region(cmu.names, "fingers"))
    torso = region(sk.names, "torso")
    assert rig.name("pelvis") not in torso and sk.names[0] not in torso
    assert all(sk.names[j] in torso for j in rig.spine[1:-1])
    assert region(sk.names, "head") == [n for n in sk.names if body_part(n) in ("neck", "head")]
    left = set(region(sk.names, "left"))
    assert {rig.name(f"left_{r}") for r in ("thigh", "hand", "clavicle")} <= left
    assert not left & set(region(sk.names, "right"))
    assert len(left) == len(region(cmu.names, "left")) - (style != "blender")  # the folded LHipJoint
    assert ref.complete


def test_root_region_is_the_first_joint_only() -> None:
    for names in (clip(WALK).skeleton.names, HUMAN_BONES, rig_clip(clip(WALK), "blender").skeleton.names,
                  rig_clip(clip(WALK), "biped").skeleton.names):
        w = resolve([*names, "Blink"], {"@root": 0.25})
        assert w[0] == 0.25 and np.all(w[1:] == 1.0)
    assert matches("@root", "anything", 0) and not matches("@root", "Hips", 3) and not matches("@root", "Hips")
    w = resolve(clip(WALK).skeleton.names, {"@torso": 0.0, "@root": 0.5})
    assert w[0] == 0.5 and w[clip(WALK).skeleton.index["Spine"]] == 0.0
