"""Mocap sources: where the BVH files are, their units and axes, and the train/val split.

Owns: the registry of mocap sets under ``<shared>/data/mocap`` (folder, rig, unit, up
axis, frame rate), the conversion of a file's FK into the toolkit's **canonical world**
(metres, right-handed, +Z up), and the split of files into training and validation.

Units and up axes were checked by forward kinematics on every file (see
``tests/test_bvh.py``): Bandai offsets are cm, the CMU 31-joint files use the CMU ASF
unit (inch / 0.45), the Character Creator retargets are cm; all are +Y up.

Validation split (by file; validation motions are never trained on):

- bandai-1: styles ``old`` and ``proud`` (every motion in those styles);
- bandai-2-subset: style ``elderly``;
- cmu-131: trial ``131_03``;
- cmu-iclone: subject ``003`` (``003_01``, ``003_02``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from . import bvh, paths, skeleton

#: Rotation taking a +Y-up right-handed frame to the canonical +Z-up one: (x, y, z) -> (x, -z, y).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CANONICAL_UP = np.array([0.0, 0.0, 1.0])
UP_AXIS_ROTATIONS = {1: Y_UP_TO_Z_UP, 2: np.eye(3)}

TRAIN, VALIDATION = "train", "val"
#: Height of the top of the neck (skull base) as a fraction of stature (adult average).
UPPER_NECK_STATURE_FRACTION = 0.87


def _bandai_style(path: Path) -> str:
    """``dataset-N_{motion}_{style}_{id}.bvh`` -> style."""
    return path.stem.split("_")[2]


@dataclass(frozen=True)
class MocapSource:
    """One mocap set: folder (relative to the mocap dir), rig, unit, up axis, split rule."""

    name: str
    folder: str
    pattern: str
    skeleton: skeleton.SourceSkeleton
    unit: str  # key of bvh.UNIT_SCALES_M
    up_axis: int  # 0, 1 or 2 in file coordinates
    is_validation: Callable[[Path], bool]

    @property
    def metres_per_unit(self) -> float:
        return bvh.UNIT_SCALES_M[self.unit]

    def directory(self, root: Path | None = None) -> Path:
        return (root or paths.mocap_dir()) / self.folder

    def files(self, root: Path | None = None) -> list[Path]:
        return sorted(self.directory(root).glob(self.pattern))

    def split_of(self, path: Path) -> str:
        return VALIDATION if self.is_validation(Path(path)) else TRAIN


SOURCES: dict[str, MocapSource] = {
    s.name: s
    for s in (
        MocapSource("bandai-1", "bandai-1", "*.bvh", skeleton.BANDAI, "cm", 1,
                    lambda p: _bandai_style(p) in {"old", "proud"}),
        MocapSource("bandai-2-subset", "bandai-2-subset", "*.bvh", skeleton.BANDAI, "cm", 1,
                    lambda p: _bandai_style(p) == "elderly"),
        MocapSource("cmu-131", "cmu-131", "*.bvh", skeleton.CMU, "cmu_asf", 1,
                    lambda p: p.stem == "131_03"),
        MocapSource("cmu-iclone", "cmu-iclone", "*/*.bvh", skeleton.CC_ICLONE, "cm", 1,
                    lambda p: p.parent.name == "003"),
    )
}  # fmt: skip


@dataclass(frozen=True)
class MocapClip:
    """A file's FK in the canonical world (metres, +Z up), ready for marker extraction."""

    source: MocapSource
    path: Path
    rig_names: list[str]
    positions: np.ndarray  # (F, J_rig, 3) metres, canonical world
    rotations: np.ndarray  # (F, J_rig, 3, 3) canonical world
    fps: float

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    def canonical(self, frames=slice(None), offsets=None, names=skeleton.CANONICAL_JOINTS) -> np.ndarray:
        """Canonical joints (F', J, 3) for a frame selection, with given marker offsets."""
        return skeleton.canonical_positions(
            self.source.skeleton, self.rig_names, self.positions[frames], self.rotations[frames], offsets, names
        )


def to_canonical_world(fk: bvh.FkResult, source: MocapSource) -> tuple[np.ndarray, np.ndarray]:
    """Scale an FK result to metres and rotate its up axis onto +Z."""
    if source.up_axis not in UP_AXIS_ROTATIONS:
        raise ValueError(f"{source.name}: unsupported up axis {source.up_axis}")
    world = UP_AXIS_ROTATIONS[source.up_axis]
    positions = fk.positions @ world.T * source.metres_per_unit
    rotations = np.einsum("ab,fjbc->fjac", world, fk.rotations)
    return positions, rotations


def load_clip(path: str | Path, source: MocapSource, cache_root: Path | None = None, all_joints: bool = False) -> MocapClip:
    """FK (cached) of one file of a source, in the canonical world.

    Only the rig joints the skeleton map uses are kept unless ``all_joints``.
    """
    path = Path(path)
    fk = bvh.load_fk_cached(path, cache_root)
    if not all_joints:
        wanted = source.skeleton.rig_joints()
        keep = [i for i, n in enumerate(fk.names) if n in wanted]
        fk = dataclasses.replace(
            fk, names=[fk.names[i] for i in keep], positions=fk.positions[:, keep], rotations=fk.rotations[:, keep]
        )
    positions, rotations = to_canonical_world(fk, source)
    return MocapClip(source, path, fk.names, positions, rotations, 1.0 / fk.frame_time)


def source_of(path: str | Path, root: Path | None = None) -> MocapSource:
    """The registered source a file belongs to (by its folder under the mocap dir)."""
    path = Path(path).resolve()
    for source in SOURCES.values():
        if path.is_relative_to(source.directory(root).resolve()):
            return source
    raise KeyError(f"{path} is in no registered mocap source")


def split_files(root: Path | None = None) -> dict[str, list[tuple[MocapSource, Path]]]:
    """All available files by split: ``{"train": [...], "val": [...]}``."""
    out: dict[str, list[tuple[MocapSource, Path]]] = {TRAIN: [], VALIDATION: []}
    for source in SOURCES.values():
        for path in source.files(root):
            out[source.split_of(path)].append((source, path))
    return out


def stature_m(clip: MocapClip) -> float:
    """Standing height from segment lengths (pose independent), median over frames.

    head_top->upper_neck->neck->pelvis->mid-hip, then per leg hip->knee->ankle->heel
    (mean of both legs), with mid-range virtual-marker offsets.
    """
    names = ("head_top", "upper_neck", "neck", "pelvis", "left_hip", "right_hip",
             "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel")  # fmt: skip
    j = dict(zip(names, np.moveaxis(clip.canonical(names=names), 1, 0)))

    def dist(a, b):
        return np.linalg.norm(a - b, axis=-1)

    trunk = dist(j["head_top"], j["upper_neck"]) + dist(j["upper_neck"], j["neck"]) + dist(j["neck"], j["pelvis"])
    trunk += dist(j["pelvis"], (j["left_hip"] + j["right_hip"]) / 2.0)
    legs = [dist(j[f"{s}_hip"], j[f"{s}_knee"]) + dist(j[f"{s}_knee"], j[f"{s}_ankle"]) + dist(j[f"{s}_ankle"], j[f"{s}_heel"])
            for s in skeleton.SIDES]  # fmt: skip
    return float(np.median(trunk + np.mean(legs, axis=0)))


def detect_unit(fk: bvh.FkResult, source: MocapSource, percentile: float = 95.0) -> str:
    """Unit of a raw FK result, judged from its upper-neck height above the lowest joint."""
    up = fk.positions[..., source.up_axis]
    neck_top = up[:, fk.index(source.skeleton.direct["upper_neck"])]
    height = np.percentile(neck_top - up.min(axis=1), percentile) / UPPER_NECK_STATURE_FRACTION
    return bvh.detect_unit(float(height))
