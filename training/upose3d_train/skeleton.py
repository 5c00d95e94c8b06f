"""Canonical joint names, per-source joint maps, virtual markers and the mirror map.

Owns: the canonical joint vocabulary (COCO-17 ⊂ BlazePose-33, plus pelvis, spine,
thorax, neck, upper_neck, head, head_top; DESIGN.md "Conventions"), the map from each
mocap rig (Bandai 22-joint, CMU 31-joint, Character Creator ``CC_Base_*``) to those
names, the **virtual markers** that stand in for keypoints a rig lacks (face points,
hand points, heel and toe tip) and the left/right mirror map.

Virtual markers are offsets, in metres, in an anatomical frame of one body segment:

- head (origin ``upper_neck``): axes (forward, left, up) = the rig's Head joint
  orientation times per-rig local axes (found from the data, see ``HeadFrame``);
- hand (origin wrist): axes (distal, radial = thumb side, palmar), from the Hand joint
  orientation (Bandai) or from finger/thumb joints (CMU);
- foot (origin: the sole point under the rig's ball-of-foot joint): axes (along the
  sole, lateral, up from the sole), from ankle, ball-of-foot and knee positions, with the
  rig's measured ankle->ball pitch and ball-joint height above the sole (``FootFrame``).

Offsets are drawn per sample, uniformly within anthropometric ranges
(``MARKER_RANGES``); a left/right pair shares one draw (mirrored) plus a small
asymmetry. ``spine`` and ``thorax`` are the rig's mid-spine and chest joints and so
vary a few cm between rigs; ``head`` (head centre) and ``head_top`` are virtual.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

COCO_17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip
BLAZEPOSE_33 = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer",
    "right_eye_inner", "right_eye", "right_eye_outer", "left_ear", "right_ear",
    "mouth_left", "mouth_right", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)  # fmt: skip
EXTRA_JOINTS = ("pelvis", "spine", "thorax", "neck", "upper_neck", "head", "head_top")
CANONICAL_JOINTS = BLAZEPOSE_33 + EXTRA_JOINTS

SIDES = ("left", "right")
#: Per-sample asymmetry (metres, uniform +-) added independently to each side of a pair.
MARKER_ASYMMETRY_M = 0.003
#: Axis index of the lateral ("left") direction in the head and foot frames.
HEAD_LATERAL_AXIS = 1
#: Axis index of "up from the sole" in the foot frame.
FOOT_UP_AXIS = 2

# --------------------------------------------------------------------------- mirror


def mirror_name(name: str) -> str:
    """The name of the same point on the other side of the body (itself if central)."""
    for a, b in (("left", "right"), ("right", "left")):
        if name.startswith(a + "_"):
            return b + name[len(a) :]
        if name.endswith("_" + a):
            return name[: -len(a)] + b
    return name


def mirror_permutation(names) -> np.ndarray:
    """Index array ``p`` with ``names[p[k]] == mirror_name(names[k])``.

    Applied to a joint axis (``x[..., p, :]``) it relabels left as right and back.
    """
    names = list(names)
    index = {n: i for i, n in enumerate(names)}
    missing = [mirror_name(n) for n in names if mirror_name(n) not in index]
    if missing:
        raise ValueError(f"joint list lacks mirror partners: {missing}")
    return np.array([index[mirror_name(n)] for n in names], dtype=np.int64)


# --------------------------------------------------------------------------- virtual markers


@dataclass(frozen=True)
class MarkerRange:
    """A virtual marker: anchor point, segment frame, and offset range in that frame."""

    segment: str  # "head", "hand" or "foot"
    anchor: str  # canonical/anchor name the offset starts from ("{side}" is filled in)
    low: tuple[float, float, float]
    high: tuple[float, float, float]


#: Offsets (metres) of the left-side (or central) markers. Head frame (forward, left,
#: up) from upper_neck; hand frame (distal, radial, palmar) from the wrist; foot frame
#: (along, lateral, up) from the sole point under the ball of the foot. Right-side head markers mirror the
#: lateral axis; hand and foot frames are anatomical per side, so offsets are shared.
MARKER_RANGES: dict[str, MarkerRange] = {
    "nose": MarkerRange("head", "upper_neck", (0.100, 0.0, 0.020), (0.125, 0.0, 0.045)),
    "left_eye_inner": MarkerRange("head", "upper_neck", (0.080, 0.012, 0.065), (0.100, 0.018, 0.085)),
    "left_eye": MarkerRange("head", "upper_neck", (0.075, 0.029, 0.065), (0.095, 0.036, 0.085)),
    "left_eye_outer": MarkerRange("head", "upper_neck", (0.065, 0.043, 0.063), (0.085, 0.052, 0.083)),
    "left_ear": MarkerRange("head", "upper_neck", (-0.010, 0.065, 0.030), (0.015, 0.080, 0.055)),
    "mouth_left": MarkerRange("head", "upper_neck", (0.085, 0.020, -0.010), (0.105, 0.028, 0.012)),
    "head": MarkerRange("head", "upper_neck", (0.015, 0.0, 0.070), (0.040, 0.0, 0.095)),
    "head_top": MarkerRange("head", "upper_neck", (0.000, 0.0, 0.160), (0.030, 0.0, 0.195)),
    "left_index": MarkerRange("hand", "{side}_wrist", (0.080, 0.015, 0.000), (0.100, 0.028, 0.010)),
    "left_pinky": MarkerRange("hand", "{side}_wrist", (0.070, -0.035, 0.000), (0.088, -0.022, 0.010)),
    "left_thumb": MarkerRange("hand", "{side}_wrist", (0.045, 0.035, 0.010), (0.060, 0.050, 0.025)),
    "left_heel": MarkerRange("foot", "{side}_sole", (-0.180, 0.0, 0.015), (-0.150, 0.0, 0.030)),
    "left_foot_index": MarkerRange("foot", "{side}_sole", (0.040, 0.0, 0.010), (0.060, 0.0, 0.020)),
}


def _side_of(name: str) -> str | None:
    for side in SIDES:
        if name.startswith(side + "_") or name.endswith("_" + side):
            return side
    return None


def marker_spec(name: str) -> tuple[MarkerRange, str | None]:
    """Range and side of a virtual marker; right-side names resolve to their left twin."""
    side = _side_of(name)
    key = mirror_name(name) if side == "right" else name
    if key not in MARKER_RANGES:
        raise KeyError(f"no virtual marker for {name!r}")
    return MARKER_RANGES[key], side


def virtual_marker_names() -> list[str]:
    """Every canonical name that can be a virtual marker (both sides)."""
    return [n for n in CANONICAL_JOINTS if n in MARKER_RANGES or mirror_name(n) in MARKER_RANGES]


def sample_marker_offsets(rng: np.random.Generator, names=None) -> dict[str, np.ndarray]:
    """Offsets for every virtual marker: one uniform draw per pair, plus asymmetry."""
    names = virtual_marker_names() if names is None else list(names)
    base = {key: rng.uniform(r.low, r.high) for key, r in MARKER_RANGES.items()}
    offsets = {}
    for name in names:
        spec, side = marker_spec(name)
        key = mirror_name(name) if side == "right" else name
        offset = base[key].copy()
        if side is not None:
            offset += rng.uniform(-MARKER_ASYMMETRY_M, MARKER_ASYMMETRY_M, 3)
        if side == "right" and spec.segment == "head":
            offset[HEAD_LATERAL_AXIS] = -offset[HEAD_LATERAL_AXIS]
        offsets[name] = offset
    return offsets


def mean_marker_offsets(names=None) -> dict[str, np.ndarray]:
    """Mid-range offsets (deterministic), e.g. for tests and measurements."""
    names = virtual_marker_names() if names is None else list(names)
    out = {}
    for name in names:
        spec, side = marker_spec(name)
        offset = (np.asarray(spec.low) + np.asarray(spec.high)) / 2.0
        if side == "right" and spec.segment == "head":
            offset[HEAD_LATERAL_AXIS] = -offset[HEAD_LATERAL_AXIS]
        out[name] = offset
    return out


# --------------------------------------------------------------------------- source rigs


@dataclass(frozen=True)
class HeadFrame:
    """Head axes as local vectors of the rig's Head joint (forward and up; left = up x forward)."""

    joint: str
    forward: tuple[float, float, float]
    up: tuple[float, float, float]


@dataclass(frozen=True)
class HandFrame:
    """Hand axes of one side: from the Hand joint's orientation or from two finger points.

    ``kind="rotation"``: ``distal``/``radial`` are local vectors of ``joint``.
    ``kind="points"``: ``distal``/``radial`` are joint names; the axes point from the
    wrist to them (the radial one made orthogonal to the distal one).
    """

    kind: str
    joint: str = ""
    distal: tuple | str = ()
    radial: tuple | str = ()


@dataclass(frozen=True)
class FootFrame:
    """Rig foot geometry: ankle->ball pitch below the sole and ball-joint height above it.

    Measured on frames with the foot planted (ball joint low and still): Bandai 40 deg
    and 0.04 m (floor at 0), CMU 20 deg and ~0.04 m, Character Creator 13 deg (height
    not measurable there: uneven floors; 0.03 m assumed).
    """

    pitch_deg: float
    ball_height_m: float


@dataclass(frozen=True)
class SourceSkeleton:
    """How one mocap rig maps onto canonical joints."""

    name: str
    direct: dict[str, str]  # canonical name -> rig joint (both sides listed)
    anchors: dict[str, str]  # helper points (ball of foot) -> rig joint
    head: HeadFrame
    foot: FootFrame
    hands: dict[str, HandFrame] = field(default_factory=dict)  # side -> frame (if virtual)

    def rig_joints(self) -> set[str]:
        names = set(self.direct.values()) | set(self.anchors.values()) | {self.head.joint}
        for hand in self.hands.values():
            if hand.kind == "rotation":
                names.add(hand.joint)
            else:
                names.update({hand.distal, hand.radial})
        return names


def _sided(template: dict[str, tuple[str, str]]) -> dict[str, str]:
    """Expand ``{"{side}_knee": (left_rig_name, right_rig_name)}`` to both sides."""
    out = {}
    for key, (left, right) in template.items():
        out[key.format(side="left")] = left
        out[key.format(side="right")] = right
    return out


BANDAI = SourceSkeleton(
    name="bandai",
    direct={
        "pelvis": "Hips", "spine": "Spine", "thorax": "Chest", "neck": "Neck", "upper_neck": "Head",
        **_sided({
            "{side}_shoulder": ("UpperArm_L", "UpperArm_R"), "{side}_elbow": ("LowerArm_L", "LowerArm_R"),
            "{side}_wrist": ("Hand_L", "Hand_R"), "{side}_hip": ("UpperLeg_L", "UpperLeg_R"),
            "{side}_knee": ("LowerLeg_L", "LowerLeg_R"), "{side}_ankle": ("Foot_L", "Foot_R"),
        }),
    },
    anchors=_sided({"{side}_toe": ("Toes_L", "Toes_R")}),
    # Measured: mean torso-forward in Head-local is +Y, body-up is +X.
    head=HeadFrame("Head", forward=(0.0, 1.0, 0.0), up=(1.0, 0.0, 0.0)),
    foot=FootFrame(pitch_deg=40.0, ball_height_m=0.04),
    # Measured: bones run along local +X (left) / -X (right); with the arm hanging the
    # thumb side (torso-forward) is local +Z (left) / -Z (right).
    hands={
        "left": HandFrame("rotation", "Hand_L", distal=(1.0, 0.0, 0.0), radial=(0.0, 0.0, 1.0)),
        "right": HandFrame("rotation", "Hand_R", distal=(-1.0, 0.0, 0.0), radial=(0.0, 0.0, -1.0)),
    },
)  # fmt: skip

CMU = SourceSkeleton(
    name="cmu",
    direct={
        "pelvis": "Hips", "spine": "Chest", "thorax": "Chest2", "neck": "Neck", "upper_neck": "Head",
        **_sided({
            "{side}_shoulder": ("LeftShoulder", "RightShoulder"), "{side}_elbow": ("LeftElbow", "RightElbow"),
            "{side}_wrist": ("LeftWrist", "RightWrist"), "{side}_hip": ("LeftHip", "RightHip"),
            "{side}_knee": ("LeftKnee", "RightKnee"), "{side}_ankle": ("LeftAnkle", "RightAnkle"),
        }),
    },
    anchors=_sided({"{side}_toe": ("LeftToe", "RightToe")}),
    head=HeadFrame("Head", forward=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0)),
    foot=FootFrame(pitch_deg=20.0, ball_height_m=0.04),
    hands={
        "left": HandFrame("points", distal="LFingers", radial="LThumb_end"),
        "right": HandFrame("points", distal="RFingers", radial="RThumb_end"),
    },
)  # fmt: skip

CC_ICLONE = SourceSkeleton(
    name="cc-iclone",
    direct={
        "pelvis": "CC_Base_Hip", "spine": "CC_Base_Spine01", "thorax": "CC_Base_Spine02",
        "neck": "CC_Base_NeckTwist01", "upper_neck": "CC_Base_Head",
        **_sided({
            "{side}_shoulder": ("CC_Base_L_Upperarm", "CC_Base_R_Upperarm"),
            "{side}_elbow": ("CC_Base_L_Forearm", "CC_Base_R_Forearm"),
            "{side}_wrist": ("CC_Base_L_Hand", "CC_Base_R_Hand"),
            "{side}_hip": ("CC_Base_L_Thigh", "CC_Base_R_Thigh"),
            "{side}_knee": ("CC_Base_L_Calf", "CC_Base_R_Calf"),
            "{side}_ankle": ("CC_Base_L_Foot", "CC_Base_R_Foot"),
            "{side}_eye": ("CC_Base_L_Eye", "CC_Base_R_Eye"),
            "{side}_index": ("CC_Base_L_Index1", "CC_Base_R_Index1"),
            "{side}_pinky": ("CC_Base_L_Pinky1", "CC_Base_R_Pinky1"),
            "{side}_thumb": ("CC_Base_L_Thumb2", "CC_Base_R_Thumb2"),
        }),
    },
    anchors=_sided({"{side}_toe": ("CC_Base_L_ToeBase", "CC_Base_R_ToeBase")}),
    head=HeadFrame("CC_Base_Head", forward=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0)),
    foot=FootFrame(pitch_deg=13.0, ball_height_m=0.03),
)  # fmt: skip

SKELETONS = {s.name: s for s in (BANDAI, CMU, CC_ICLONE)}


# --------------------------------------------------------------------------- extraction


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _orthogonal_part(v: np.ndarray, unit: np.ndarray) -> np.ndarray:
    return v - np.sum(v * unit, axis=-1, keepdims=True) * unit


def head_axes(skel: SourceSkeleton, rot: np.ndarray) -> np.ndarray:
    """(F, 3, 3) head frames; columns (forward, left, up) in world coordinates."""
    forward = rot @ np.asarray(skel.head.forward)
    up = rot @ np.asarray(skel.head.up)
    left = np.cross(up, forward)
    return np.stack([forward, left, up], axis=-1)


def hand_axes(frame: HandFrame, side: str, point, rotation, wrist: np.ndarray) -> np.ndarray:
    """(F, 3, 3) hand frames; columns (distal, radial, palmar)."""
    if frame.kind == "rotation":
        rot = rotation(frame.joint)
        distal = rot @ np.asarray(frame.distal)
        radial = rot @ np.asarray(frame.radial)
    elif frame.kind == "points":
        distal = _normalize(point(frame.distal) - wrist)
        radial = _normalize(_orthogonal_part(point(frame.radial) - wrist, distal))
    else:
        raise ValueError(f"unknown hand frame kind {frame.kind!r}")
    side_sign = 1.0 if side == "left" else -1.0
    palmar = side_sign * np.cross(distal, radial)
    return np.stack([distal, radial, palmar], axis=-1)


def foot_axes(ankle: np.ndarray, toe: np.ndarray, knee: np.ndarray, pitch_deg: float) -> np.ndarray:
    """(F, 3, 3) foot frames; columns (along the sole, lateral, up from the sole).

    ankle->ball points ``pitch_deg`` below the sole plane; the shank fixes the sagittal
    plane; turning ankle->ball up by the pitch gives the sole direction.
    """
    down_along = _normalize(toe - ankle)
    up_perp = _normalize(_orthogonal_part(knee - ankle, down_along))
    pitch = np.deg2rad(pitch_deg)
    along = np.cos(pitch) * down_along + np.sin(pitch) * up_perp
    up = -np.sin(pitch) * down_along + np.cos(pitch) * up_perp
    lateral = np.cross(up, along)
    return np.stack([along, lateral, up], axis=-1)


class _RigView:
    """Lookup of rig joint positions/orientations by name for one FK window."""

    def __init__(self, names, positions: np.ndarray, rotations: np.ndarray):
        self._index = {n: i for i, n in enumerate(names)}
        self.positions, self.rotations = positions, rotations

    def point(self, rig_name: str) -> np.ndarray:
        return self.positions[:, self._index[rig_name]]

    def rotation(self, rig_name: str) -> np.ndarray:
        return self.rotations[:, self._index[rig_name]]


def canonical_positions(
    skel: SourceSkeleton,
    rig_names,
    positions_m: np.ndarray,
    rotations: np.ndarray,
    offsets: dict[str, np.ndarray] | None = None,
    names=CANONICAL_JOINTS,
) -> np.ndarray:
    """Canonical joints (F, len(names), 3) in metres from a rig's FK (metres).

    ``offsets`` are virtual-marker offsets (``sample_marker_offsets``; default the
    mid-range ones). Direct rig joints take precedence over virtual markers.
    """
    rig = _RigView(rig_names, positions_m, rotations)
    offsets = mean_marker_offsets() if offsets is None else offsets
    known = {n: rig.point(j) for n, j in {**skel.direct, **skel.anchors}.items()}

    def frame_of(segment: str, side: str | None) -> np.ndarray:
        if segment == "head":
            return head_axes(skel, rig.rotation(skel.head.joint))
        if segment == "hand":
            return hand_axes(skel.hands[side], side, rig.point, rig.rotation, known[f"{side}_wrist"])
        return foot_axes(known[f"{side}_ankle"], known[f"{side}_toe"], known[f"{side}_knee"], skel.foot.pitch_deg)

    out = np.empty(positions_m.shape[:1] + (len(names), 3))
    frames: dict[tuple, np.ndarray] = {}
    for k, name in enumerate(names):
        if name in skel.direct:
            out[:, k] = known[name]
            continue
        spec, side = marker_spec(name)
        key = (spec.segment, side if spec.segment != "head" else None)
        if key not in frames:
            frames[key] = frame_of(*key)
        axes = frames[key]
        if spec.anchor == "{side}_sole":
            anchor = known[f"{side}_toe"] - axes[..., FOOT_UP_AXIS] * skel.foot.ball_height_m
        else:
            anchor = known[spec.anchor.format(side=side)]
        out[:, k] = anchor + axes @ offsets[name]
    return out
