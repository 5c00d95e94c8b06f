"""Generic BVH (Biovision hierarchy) reader with forward kinematics.

Owns: parsing any BVH file (any channel count and order per joint, end sites, any
Euler rotation order), forward kinematics to per-frame global joint positions and
orientations, unit and up-axis detection from the resulting skeleton, and an npz cache
of the FK result keyed by file identity.

Conventions (the common reading of the format, checked on every mocap set we use):

- A joint's local transform is ``[R | T]`` with ``R = R_c1(a1) @ R_c2(a2) @ R_c3(a3)``
  for its rotation channels ``c1, c2, c3`` in the order listed (degrees), and
  ``T`` = its OFFSET, with every component that has a position channel replaced by that
  channel's value (``position_mode="replace"``, the usual meaning of root position
  channels; the Bandai files give every joint position channels equal to its offset).
  ``position_mode="add"`` adds the channel values to the offset instead.
- ``G_child = G_parent @ [R | T]``; a joint's position is the translation of ``G``.
- An end site becomes a joint named ``<parent>_end`` with the parent's orientation.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import paths

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
END_SITE_SUFFIX = "_end"
AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}

#: Bump when the FK output or its cache layout changes: old cache entries are ignored.
CACHE_VERSION = 1
CACHE_SUBDIR = "bvh_fk"

#: Length units a mocap file may use, as metres per file unit.
UNIT_SCALES_M = {
    "m": 1.0,
    "dm": 0.1,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    # CMU ASF/AMC files (and BVH conversions of them): inches scaled by 0.45.
    "cmu_asf": 0.0254 / 0.45,
}
#: Typical height, top of head to floor, of an adult, used to pick a unit.
TYPICAL_STATURE_M = 1.7


@dataclass(frozen=True)
class BvhJoint:
    """One node of the hierarchy (a joint or an end site)."""

    name: str
    parent: int  # index into the joint list, -1 for the root
    offset: np.ndarray  # (3,) in file units
    channels: tuple[str, ...]  # empty for end sites
    channel_start: int  # column of the first channel in the motion table
    is_end_site: bool


@dataclass(frozen=True)
class BvhMotion:
    """A parsed BVH file: hierarchy plus motion table (frames x channels)."""

    joints: tuple[BvhJoint, ...]
    frame_time: float
    motion: np.ndarray  # (F, C) float64

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])


@dataclass(frozen=True)
class FkResult:
    """Forward-kinematics output for every frame and every joint (end sites included)."""

    names: list[str]
    parents: np.ndarray  # (J,)
    positions: np.ndarray  # (F, J, 3) file units
    rotations: np.ndarray  # (F, J, 3, 3) global orientation of each joint frame
    frame_time: float

    def index(self, name: str) -> int:
        return self.names.index(name)


class BvhParseError(ValueError):
    """The text is not a BVH file this reader understands."""


class _Tokens:
    """Whitespace token stream with position-aware errors."""

    def __init__(self, text: str):
        self._tokens = text.split()
        self.pos = 0

    def next(self) -> str:
        if self.pos >= len(self._tokens):
            raise BvhParseError("unexpected end of file")
        tok = self._tokens[self.pos]
        self.pos += 1
        return tok

    def peek(self) -> str:
        return self._tokens[self.pos] if self.pos < len(self._tokens) else ""

    def expect(self, word: str) -> None:
        tok = self.next()
        if tok != word:
            raise BvhParseError(f"expected {word!r}, got {tok!r} at token {self.pos}")

    def floats(self, count: int) -> np.ndarray:
        try:
            return np.array([float(self.next()) for _ in range(count)], dtype=np.float64)
        except ValueError as exc:
            raise BvhParseError(f"bad number near token {self.pos}: {exc}") from exc

    def rest(self) -> list[str]:
        return self._tokens[self.pos :]


def _parse_node(tok: _Tokens, name: str, parent: int, joints: list[BvhJoint], n_channels: int) -> int:
    """Parse the ``{ ... }`` body of a ROOT/JOINT; append nodes; return the channel count."""
    tok.expect("{")
    tok.expect("OFFSET")
    offset = tok.floats(3)
    channels: tuple[str, ...] = ()
    if tok.peek() == "CHANNELS":
        tok.next()
        count = int(tok.next())
        channels = tuple(tok.next() for _ in range(count))
        unknown = [c for c in channels if c not in POSITION_CHANNELS + ROTATION_CHANNELS]
        if unknown:
            raise BvhParseError(f"joint {name!r}: unknown channels {unknown}")
    index = len(joints)
    joints.append(BvhJoint(name, parent, offset, channels, n_channels, False))
    n_channels += len(channels)
    while True:
        word = tok.next()
        if word == "}":
            return n_channels
        if word == "JOINT":
            n_channels = _parse_node(tok, tok.next(), index, joints, n_channels)
        elif word == "End":
            tok.expect("Site")
            tok.expect("{")
            tok.expect("OFFSET")
            end_offset = tok.floats(3)
            tok.expect("}")
            joints.append(BvhJoint(name + END_SITE_SUFFIX, index, end_offset, (), n_channels, True))
        else:
            raise BvhParseError(f"joint {name!r}: unexpected token {word!r}")


def _parse_motion_header(tok: _Tokens) -> tuple[int, float]:
    tok.expect("MOTION")
    tok.expect("Frames:")
    frames = int(tok.next())
    tok.expect("Frame")
    tok.expect("Time:")
    return frames, float(tok.next())


def parse_bvh(text: str) -> BvhMotion:
    """Parse BVH text into hierarchy and motion table."""
    tok = _Tokens(text)
    tok.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    n_channels = 0
    while tok.peek() == "ROOT":
        tok.next()
        n_channels = _parse_node(tok, tok.next(), -1, joints, n_channels)
    if not joints:
        raise BvhParseError("no ROOT joint")
    frames, frame_time = _parse_motion_header(tok)
    values = np.array(tok.rest(), dtype=np.float64)
    if n_channels == 0:
        motion = np.zeros((frames, 0))
    else:
        complete = values.size // n_channels
        if complete < frames:
            raise BvhParseError(f"header says {frames} frames, data has {complete}")
        motion = values[: frames * n_channels].reshape(frames, n_channels)
    return BvhMotion(tuple(joints), frame_time, motion)


def load_bvh(path: str | Path) -> BvhMotion:
    """Read and parse a BVH file."""
    return parse_bvh(Path(path).read_text(encoding="utf-8", errors="replace"))


def axis_rotation(axis: str, degrees: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about a principal axis ``X``/``Y``/``Z``."""
    a = np.deg2rad(np.asarray(degrees, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    if axis == "X":
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == "Y":
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    elif axis == "Z":
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    else:
        raise ValueError(f"unknown axis {axis!r}")
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _local_transform(joint: BvhJoint, motion: np.ndarray, position_mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local rotation (F,3,3) and translation (F,3) of one joint."""
    n_frames = motion.shape[0]
    rotation = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
    translation = np.broadcast_to(joint.offset, (n_frames, 3)).copy()
    for k, channel in enumerate(joint.channels):
        column = motion[:, joint.channel_start + k]
        axis = channel[0]
        if channel in ROTATION_CHANNELS:
            rotation = rotation @ axis_rotation(axis, column)
        elif position_mode == "replace":
            translation[:, AXIS_INDEX[axis]] = column
        elif position_mode == "add":
            translation[:, AXIS_INDEX[axis]] += column
        else:
            raise ValueError(f"unknown position_mode {position_mode!r}")
    return rotation, translation


def forward_kinematics(bvh: BvhMotion, position_mode: str = "replace") -> FkResult:
    """Global positions and orientations of every joint for every frame."""
    n_frames, n_joints = bvh.num_frames, len(bvh.joints)
    positions = np.zeros((n_frames, n_joints, 3))
    rotations = np.zeros((n_frames, n_joints, 3, 3))
    for j, joint in enumerate(bvh.joints):
        local_rot, local_trans = _local_transform(joint, bvh.motion, position_mode)
        if joint.parent < 0:
            rotations[:, j] = local_rot
            positions[:, j] = local_trans
            continue
        parent_rot = rotations[:, joint.parent]
        rotations[:, j] = parent_rot @ local_rot
        positions[:, j] = positions[:, joint.parent] + np.einsum("fab,fb->fa", parent_rot, local_trans)
    return FkResult(bvh.names, bvh.parents, positions, rotations, bvh.frame_time)


def bone_lengths(fk: FkResult) -> np.ndarray:
    """(F, J) distance of each joint to its parent (0 for roots)."""
    parents = fk.parents
    has_parent = parents >= 0
    lengths = np.zeros(fk.positions.shape[:2])
    child = fk.positions[:, has_parent]
    lengths[:, has_parent] = np.linalg.norm(child - fk.positions[:, parents[has_parent]], axis=-1)
    return lengths


def detect_up_axis(positions: np.ndarray) -> int:
    """Axis (0/1/2) along which the body is, on median over frames, most extended.

    Joints that never move (a static dummy root left at the origin) are ignored.
    """
    moving = np.ptp(positions, axis=0).max(axis=-1) > 0
    if moving.sum() >= 2:
        positions = positions[:, moving]
    extent = positions.max(axis=1) - positions.min(axis=1)  # (F, 3)
    return int(np.argmax(np.median(extent, axis=0)))


def detect_unit(height_in_file_units: float, typical_m: float = TYPICAL_STATURE_M) -> str:
    """Name of the unit in ``UNIT_SCALES_M`` that makes a body height closest to typical."""
    if not height_in_file_units > 0:
        raise ValueError("height must be positive")
    log_error = {u: abs(np.log(height_in_file_units * s / typical_m)) for u, s in UNIT_SCALES_M.items()}
    return min(log_error, key=log_error.get)


# --------------------------------------------------------------------------- cache


def _cache_key(path: Path, position_mode: str) -> str:
    stat = path.stat()
    ident = f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}|{position_mode}|v{CACHE_VERSION}"
    return hashlib.sha1(ident.encode()).hexdigest()[:20]


def _save_fk(target: Path, fk: FkResult) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f"{target.stem}.{os.getpid()}.tmp.npz")  # atomic publish below
    np.savez(
        tmp,
        names=np.array(fk.names),
        parents=fk.parents,
        positions=fk.positions.astype(np.float32),
        rotations=fk.rotations.astype(np.float32),
        frame_time=np.float64(fk.frame_time),
    )
    tmp.replace(target)


def _load_fk(source: Path) -> FkResult:
    with np.load(source) as data:
        return FkResult(
            names=[str(n) for n in data["names"]],
            parents=data["parents"].astype(np.int64),
            positions=data["positions"].astype(np.float64),
            rotations=data["rotations"].astype(np.float64),
            frame_time=float(data["frame_time"]),
        )


def load_fk_cached(path: str | Path, cache_root: Path | None = None, position_mode: str = "replace") -> FkResult:
    """FK of a BVH file, read from / written to an npz cache (float32 storage).

    The cache entry is keyed by the file's resolved path, size, mtime and
    ``CACHE_VERSION``; a changed file or a new version recomputes.
    """
    path = Path(path)
    root = (cache_root or paths.cache_dir()) / CACHE_SUBDIR
    entry = root / f"{path.stem}-{_cache_key(path, position_mode)}.npz"
    if entry.exists():
        return _load_fk(entry)
    fk = forward_kinematics(load_bvh(path), position_mode)
    _save_fk(entry, fk)
    return _load_fk(entry)  # the same float32-rounded values whether cached or not
