"""Synthetic multi-view training samples: random rigs, projection and 2D corruption.

Owns: random camera rigs around the subject (``random_rig``), subject augmentation
(left/right mirror with consistent relabelling, yaw about the vertical, body scale),
projection of canonical 3D joints into every view, and the corruption of those
projections into what a serving 2D estimator would report: Gaussian noise of varied
scale, occlusion blobs, left/right limb swaps, truncation at image borders, gross
outliers and whole bad views, each keypoint with an input sigma (a noisy estimate of
its true error scale, blind to part of the gross errors). Every keypoint carries a
bitmask of what was done to it (``Corruption``) for per-corruption evaluation.

The world is the canonical one of ``mocap.py``: metres, +Z up. ``SynthDataset`` draws
windows from the mocap files of one split (``mocap.split_files``).
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import camera as cam_mod
from . import mocap, skeleton
from .camera import Camera
from .pointcloud import PointClouds, build_point_clouds


class Corruption(enum.IntFlag):
    """Per-keypoint labels (bits); 0 = only the base Gaussian noise."""

    NONE = 0
    OCCLUDED_DROPPED = 1  # inside an occlusion blob, not reported
    OCCLUDED_GUESSED = 2  # inside an occlusion blob, reported with a large error
    SWAPPED = 4  # left/right label swapped with its mirror joint
    TRUNCATED = 8  # true position outside the image
    OUTLIER = 16  # gross outlier, replaced by a random location
    BAD_VIEW = 32  # the whole view is wrong (other person, bad calibration, garbage)
    BEHIND_CAMERA = 64  # true position at or behind the camera plane
    SIGMA_BLIND = 128  # a gross error whose reported sigma does not show it


@dataclass(frozen=True)
class RigConfig:
    """Ranges of the random camera rigs."""

    min_views: int = 2
    max_views: int = 8
    hard_max_views: int = 16
    image_long_side_px: tuple[int, int] = (640, 1920)
    aspect_ratios: tuple[float, ...] = (16 / 9, 4 / 3, 1.0, 9 / 16, 3 / 4)
    fx_per_width: tuple[float, float] = (0.6, 1.6)
    fy_over_fx: tuple[float, float] = (0.98, 1.02)
    principal_jitter_frac: float = 0.02  # of the image size (sd)
    skew_probability: float = 0.2
    skew_sd_frac: float = 0.002  # of fx
    subject_height_frac: tuple[float, float] = (0.3, 0.9)  # of the image height
    distance_m: tuple[float, float] = (1.5, 15.0)
    camera_height_m: tuple[float, float] = (0.3, 3.5)
    target_jitter_m: float = 0.3  # sd, look-at point around the body centre
    roll_sd_deg: float = 1.0
    yaw_jitter_frac: float = 0.35  # of the even angular spacing
    opencv_probability: float = 0.6
    fisheye_probability: float = 0.1
    opencv_k1: tuple[float, float] = (-0.3, 0.1)
    opencv_k2: tuple[float, float] = (-0.05, 0.1)
    opencv_p: float = 1e-3  # |p1|, |p2| at most
    opencv_k3: float = 0.02
    fisheye_k1: tuple[float, float] = (-0.05, 0.1)
    fisheye_k2: float = 0.02
    fisheye_k34: float = 0.005
    max_lens_tries: int = 10


@dataclass(frozen=True)
class CorruptionConfig:
    """Rates and scales of the 2D corruptions (per sample draws inside these ranges)."""

    noise_frac: tuple[float, float] = (0.002, 0.03)  # of the subject's box size, log-uniform
    view_noise_log_sd: float = 0.3
    anisotropy_log_sd: float = 0.15
    sigma_estimate_log_sd: float = 0.25  # how well the reported sigma tracks the true one
    view_sigma_bias_log_sd: float = 0.2
    min_sigma_px: float = 0.3
    occlusion_blobs_per_view: float = 0.6  # Poisson mean
    occlusion_radius_frac: tuple[float, float] = (0.08, 0.35)  # of box size
    occlusion_drop_probability: float = 0.6
    occlusion_guess_error_frac: float = 0.5  # of blob radius (sd)
    occlusion_guess_sigma_gain: tuple[float, float] = (1.0, 4.0)
    swap_probability: float = 0.1  # per view
    truncation_probability: float = 0.08  # per view
    truncation_frac: tuple[float, float] = (0.1, 0.5)  # of the box pushed out of the image
    outlier_rate: tuple[float, float] = (0.0, 0.05)  # per keypoint, per-sample uniform
    outlier_box_expand: float = 2.0
    outlier_flagged_probability: float = 0.5  # sigma shows the error
    outlier_anywhere_probability: float = 0.3  # else near the subject
    outlier_sigma_log_sd: float = 0.3  # flagged outliers: sigma ~ error size times this spread
    bad_view_probability: float = 0.12  # per sample (needs >= 3 views)
    bad_view_shift_m: tuple[float, float] = (0.7, 2.0)
    bad_view_rotation_deg: tuple[float, float] = (2.0, 6.0)
    # Per-part overrides of ``JOINT_NOISE_FACTOR`` as (part, factor) pairs; () = the constants.
    joint_noise_factor: tuple[tuple[str, float], ...] = ()
    # (group, weight) pairs over ``ALL_SWAP_GROUPS``; () = uniform over ``SWAP_GROUPS``.
    swap_group_weights: tuple[tuple[str, float], ...] = ()
    # Per-part multipliers of the outlier rate as (part, factor) pairs; () = 1 everywhere.
    outlier_joint_factor: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class SubjectConfig:
    """Subject augmentation."""

    mirror_probability: float = 0.5
    scale: tuple[float, float] = (0.92, 1.12)
    position_m: float = 2.0  # uniform +- on each horizontal axis


@dataclass(frozen=True)
class SynthConfig:
    window: int = 9
    target_fps: tuple[float, ...] = (24.0, 25.0, 30.0, 50.0, 60.0)
    joints: tuple[str, ...] = skeleton.CANONICAL_JOINTS
    rig: RigConfig = field(default_factory=RigConfig)
    corruption: CorruptionConfig = field(default_factory=CorruptionConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)


LABEL_DTYPE = np.uint16
#: Lens sanity check: grid points per image axis and allowed round-trip error (px).
LENS_CHECK_GRID = 9
LENS_ROUND_TRIP_PX = 1e-6
#: A camera's horizontal distance to the subject is at least this fraction of its distance.
MIN_HORIZONTAL_FRAC = 0.5
#: Occlusion blob centre: anchor joint plus Gaussian jitter of this fraction of the radius.
BLOB_CENTRE_JITTER = 1.0 / 3.0


def _bits(flags: Corruption) -> np.uint16:
    """Corruption flags as the label array's dtype (numpy refuses to mix int64 in place)."""
    return LABEL_DTYPE(int(flags))


#: Relative 2D difficulty of each joint (multiplies the per-sample noise scale).
JOINT_NOISE_FACTOR = {
    "face": 0.6, "shoulder": 1.0, "elbow": 1.0, "wrist": 1.1, "hand": 1.4, "hip": 1.4,
    "knee": 1.0, "ankle": 1.0, "foot": 1.3, "torso": 1.5, "neck": 1.1, "head": 1.1,
}  # fmt: skip
#: Noise factor of joints outside the canonical vocabulary.
DEFAULT_NOISE_FACTOR = 1.0
_FACE = {"nose", "eye_inner", "eye", "eye_outer", "ear"}


def joint_part(name: str) -> str:
    """The ``JOINT_NOISE_FACTOR`` body part of a joint name (its base name if none)."""
    base = name
    for side in skeleton.SIDES:
        base = base.removeprefix(side + "_").removesuffix("_" + side)
    if base in _FACE or base.startswith("mouth"):
        part = "face"
    elif base in ("pinky", "index", "thumb"):
        part = "hand"
    elif base in ("heel", "foot_index"):
        part = "foot"
    elif base in ("pelvis", "spine", "thorax"):
        part = "torso"
    elif base in ("neck", "upper_neck"):
        part = "neck"
    elif base in ("head", "head_top"):
        part = "head"
    else:
        part = base
    return part


def joint_noise_factor(name: str, overrides=()) -> float:
    """Relative noise level of a joint: ``overrides`` ((part, factor) pairs or a dict), else
    ``JOINT_NOISE_FACTOR`` by body part, else the default."""
    part = joint_part(name)
    factor = dict(overrides).get(part)
    return float(factor) if factor is not None else JOINT_NOISE_FACTOR.get(part, DEFAULT_NOISE_FACTOR)


def corruption_config(overrides: dict | None = None, joint_noise_factor: dict | None = None, base: CorruptionConfig | None = None) -> CorruptionConfig:
    """``base`` (default ``CorruptionConfig()``) with field ``overrides`` (JSON-style: lists
    become tuples) and per-part noise factor overrides; empty = ``base`` itself.

    Raises ``ValueError`` for an unknown field or body part.
    """
    base = CorruptionConfig() if base is None else base
    overrides = dict(overrides or {})
    fields = {f.name: f for f in dataclasses.fields(CorruptionConfig)}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(f"unknown corruption override(s) {unknown}; CorruptionConfig fields: {sorted(fields)}")
    parts = dict(overrides.pop("joint_noise_factor", None) or {})
    parts.update(joint_noise_factor or {})
    bad_parts = sorted(set(parts) - set(JOINT_NOISE_FACTOR))
    if bad_parts:
        raise ValueError(f"unknown joint_noise_factor part(s) {bad_parts}; parts: {sorted(JOINT_NOISE_FACTOR)}")
    for key, known in (("swap_group_weights", ALL_SWAP_GROUPS), ("outlier_joint_factor", JOINT_NOISE_FACTOR)):
        if key in overrides:
            pairs = dict(overrides[key])
            bad = sorted(set(pairs) - set(known))
            if bad:
                raise ValueError(f"unknown {key} name(s) {bad}; known: {sorted(known)}")
            overrides[key] = tuple((str(k), float(v)) for k, v in pairs.items())
    values = {}
    for key, value in overrides.items():
        default = getattr(base, key)
        if isinstance(default, tuple):
            value = tuple(value)
        elif isinstance(default, float) and isinstance(value, (int, float)) and not isinstance(value, bool):
            value = float(value)
        values[key] = value
    if parts:
        merged = dict(base.joint_noise_factor)
        merged.update({k: float(v) for k, v in parts.items()})
        values["joint_noise_factor"] = tuple(sorted(merged.items()))
    return dataclasses.replace(base, **values) if values else base


#: Limb groups for left/right swaps (base names; both sides are swapped together).
SWAP_GROUPS = {
    "arms": ("shoulder", "elbow", "wrist", "pinky", "index", "thumb"),
    "forearms": ("elbow", "wrist", "pinky", "index", "thumb"),
    "legs": ("hip", "knee", "ankle", "heel", "foot_index"),
    "lower_legs": ("knee", "ankle", "heel", "foot_index"),
    "body": None,  # every sided joint
}
#: Single-pair swap groups (drawn only when ``CorruptionConfig.swap_group_weights`` names them):
#: a real detector's commonest swap is one pair (ankles most of all on Human3.6M).
EXTRA_SWAP_GROUPS = {
    "wrists": ("wrist", "pinky", "index", "thumb"),
    "hips": ("hip",),
    "knees": ("knee",),
    "ankles": ("ankle", "heel", "foot_index"),
}
ALL_SWAP_GROUPS = {**SWAP_GROUPS, **EXTRA_SWAP_GROUPS}


# --------------------------------------------------------------------------- sampling helpers


def log_uniform(rng: np.random.Generator, low: float, high: float, size=None):
    return np.exp(rng.uniform(np.log(low), np.log(high), size))


def rotation_about_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(centre: np.ndarray, target: np.ndarray, up=mocap.CANONICAL_UP, roll_rad: float = 0.0) -> np.ndarray:
    """World->camera rotation of a camera at ``centre`` looking at ``target``, image up = world up."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight up/down: any horizontal x
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return rotation_about_z(roll_rad) @ R  # roll about the optical axis


# --------------------------------------------------------------------------- rigs


def random_intrinsics(rng: np.random.Generator, cfg: RigConfig) -> tuple[int, int, np.ndarray]:
    """Image size and K with realistic focal length, principal point and (rare) skew."""
    long_side = int(rng.integers(cfg.image_long_side_px[0], cfg.image_long_side_px[1] + 1))
    aspect = float(rng.choice(cfg.aspect_ratios))  # width / height
    if aspect >= 1.0:
        width, height = long_side, max(int(round(long_side / aspect)), 1)
    else:
        width, height = max(int(round(long_side * aspect)), 1), long_side
    fx = rng.uniform(*cfg.fx_per_width) * width
    fy = fx * rng.uniform(*cfg.fy_over_fx)
    cx = (width - 1) / 2.0 + rng.normal(0.0, cfg.principal_jitter_frac * width)
    cy = (height - 1) / 2.0 + rng.normal(0.0, cfg.principal_jitter_frac * height)
    skew = rng.normal(0.0, cfg.skew_sd_frac * fx) if rng.random() < cfg.skew_probability else 0.0
    return width, height, np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def random_distortion(rng: np.random.Generator, cfg: RigConfig) -> tuple[str, np.ndarray]:
    draw = rng.random()
    if draw < cfg.fisheye_probability:
        k1 = rng.uniform(*cfg.fisheye_k1)
        k2 = rng.uniform(-cfg.fisheye_k2, cfg.fisheye_k2)
        k3, k4 = rng.uniform(-cfg.fisheye_k34, cfg.fisheye_k34, 2)
        return "fisheye", np.array([k1, k2, k3, k4])
    if draw < cfg.fisheye_probability + cfg.opencv_probability:
        k1 = rng.uniform(*cfg.opencv_k1)
        k2 = rng.uniform(*cfg.opencv_k2)
        p1, p2 = rng.uniform(-cfg.opencv_p, cfg.opencv_p, 2)
        k3 = rng.uniform(-cfg.opencv_k3, cfg.opencv_k3)
        return "opencv", np.array([k1, k2, p1, p2, k3])
    return "none", np.zeros(0)


def lens_is_sane(cam: Camera) -> bool:
    """Undistortion converges and round-trips over the image border and a grid inside."""
    u = np.linspace(-0.5, cam.width - 0.5, LENS_CHECK_GRID)
    v = np.linspace(-0.5, cam.height - 0.5, LENS_CHECK_GRID)
    grid = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
    und, ok = cam_mod.undistort_pixels(cam, grid)
    if not ok.all():
        return False
    return bool(np.max(np.abs(cam_mod.distort_pixels(cam, und) - grid)) < LENS_ROUND_TRIP_PX)


def _view_yaws(rng: np.random.Generator, n_views: int, cfg: RigConfig) -> np.ndarray:
    spacing = 2.0 * np.pi / n_views
    yaws = rng.uniform(0, 2 * np.pi) + spacing * np.arange(n_views)
    return yaws + rng.uniform(-1, 1, n_views) * cfg.yaw_jitter_frac * spacing


def random_camera(
    rng: np.random.Generator, name: str, yaw: float, body_centre: np.ndarray, body_extent_m: float, floor_z: float, cfg: RigConfig
) -> Camera:
    """One camera on the cylinder around the subject, framing it at a random size."""
    width, height, K = random_intrinsics(rng, cfg)
    frac = rng.uniform(*cfg.subject_height_frac)
    distance = np.clip(K[1, 1] * body_extent_m / (frac * height), *cfg.distance_m)
    cam_z = floor_z + rng.uniform(*cfg.camera_height_m)
    horizontal = np.sqrt(max(distance**2 - (cam_z - body_centre[2]) ** 2, (MIN_HORIZONTAL_FRAC * distance) ** 2))
    centre = body_centre + np.array([horizontal * np.cos(yaw), horizontal * np.sin(yaw), 0.0])
    centre[2] = cam_z
    target = body_centre + rng.normal(0.0, cfg.target_jitter_m, 3)
    R = look_at(centre, target, roll_rad=np.deg2rad(rng.normal(0.0, cfg.roll_sd_deg)))
    for _ in range(cfg.max_lens_tries):
        model, coeffs = random_distortion(rng, cfg)
        cam = Camera(name, width, height, K, R, -R @ centre, model, coeffs, units="m")
        if lens_is_sane(cam):
            return cam
    return Camera(name, width, height, K, R, -R @ centre, "none", np.zeros(0), units="m")


def random_rig(rng: np.random.Generator, joints3d: np.ndarray, n_views: int, cfg: RigConfig) -> list[Camera]:
    """``n_views`` cameras around the subject of ``joints3d`` (T, J, 3)."""
    if not 1 <= n_views <= cfg.hard_max_views:
        raise ValueError(f"n_views must be in 1..{cfg.hard_max_views}")
    flat = joints3d.reshape(-1, 3)
    lo, hi = np.nanmin(flat, axis=0), np.nanmax(flat, axis=0)
    body_centre = (lo + hi) / 2.0
    extent = float(np.max(hi - lo))
    return [
        random_camera(rng, f"cam{v:02d}", yaw, body_centre, extent, float(lo[2]), cfg)
        for v, yaw in enumerate(_view_yaws(rng, n_views, cfg))
    ]


# --------------------------------------------------------------------------- subject


@dataclass(frozen=True)
class SubjectAugmentation:
    mirrored: bool
    yaw_rad: float
    scale: float
    offset_m: np.ndarray


def augment_subject(
    rng: np.random.Generator, joints3d: np.ndarray, names, cfg: SubjectConfig
) -> tuple[np.ndarray, SubjectAugmentation]:
    """Mirror (with relabelling), rotate about +Z, scale about the floor, move."""
    centre = np.nanmean(joints3d.reshape(-1, 3), axis=0)
    centre[2] = np.nanmin(joints3d[..., 2])
    x = joints3d - centre
    mirrored = bool(rng.random() < cfg.mirror_probability)
    if mirrored:
        x = x * np.array([-1.0, 1.0, 1.0])
        x = x[:, skeleton.mirror_permutation(names)]
    yaw = rng.uniform(0.0, 2.0 * np.pi)
    scale = rng.uniform(*cfg.scale)
    offset = np.array([*rng.uniform(-cfg.position_m, cfg.position_m, 2), 0.0])
    out = scale * x @ rotation_about_z(yaw).T + offset
    return out, SubjectAugmentation(mirrored, yaw, scale, offset)


# --------------------------------------------------------------------------- projection


def project_views(cameras: list[Camera], joints3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raw pixels (T, V, J, 2) (NaN behind) and in-front flags (T, V, J)."""
    uv, front = zip(*(cam_mod.project(c, joints3d) for c in cameras))
    return np.stack(uv, axis=1), np.stack(front, axis=1)


def view_box_size(uv: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(V,) largest side of each view's box of usable true keypoints over the window."""
    sizes = np.ones(uv.shape[1])
    for v in range(uv.shape[1]):
        pts = uv[:, v][ok[:, v]]
        if pts.shape[0] >= 2:
            sizes[v] = max(float(np.max(pts.max(axis=0) - pts.min(axis=0))), 1.0)
    return sizes


# --------------------------------------------------------------------------- corruption


@dataclass
class _Observed:
    """Mutable state of the corruption pipeline."""

    keypoints: np.ndarray  # (T, V, J, 2)
    sigma: np.ndarray  # (T, V, J, 2) reported
    present: np.ndarray  # (T, V, J) reported at all
    labels: np.ndarray  # (T, V, J) Corruption bits
    source_joint: np.ndarray  # (T, V, J) whose observation each slot holds (swaps)

    def content_truth(self, truth: np.ndarray) -> np.ndarray:
        """True pixels of what each slot holds: ``truth[t, v, source_joint[t, v, k]]``."""
        return np.take_along_axis(truth, self.source_joint[..., None].astype(np.int64), axis=2)


def _base_noise(rng, truth, front, box, names, cfg: CorruptionConfig) -> _Observed:
    n_frames, n_views, n_joints, _ = truth.shape
    level = log_uniform(rng, *cfg.noise_frac)
    view_gain = np.exp(rng.normal(0.0, cfg.view_noise_log_sd, n_views))
    joint_gain = np.array([joint_noise_factor(n, cfg.joint_noise_factor) for n in names])
    true_sigma = level * box[None, :, None, None] * view_gain[None, :, None, None] * joint_gain[None, None, :, None]
    true_sigma = true_sigma * np.exp(rng.normal(0.0, cfg.anisotropy_log_sd, (1, n_views, n_joints, 2)))
    true_sigma = np.broadcast_to(true_sigma, truth.shape)
    keypoints = truth + rng.normal(size=truth.shape) * true_sigma
    estimate = np.exp(rng.normal(0.0, cfg.sigma_estimate_log_sd, truth.shape[:-1] + (1,)))
    bias = np.exp(rng.normal(0.0, cfg.view_sigma_bias_log_sd, (1, n_views, 1, 1)))
    sigma = np.maximum(true_sigma * estimate * bias, cfg.min_sigma_px)
    labels = np.where(front, int(Corruption.NONE), int(Corruption.BEHIND_CAMERA)).astype(LABEL_DTYPE)
    source_joint = np.broadcast_to(np.arange(n_joints, dtype=np.int16), front.shape).copy()
    return _Observed(keypoints, sigma, front.copy(), labels, source_joint)


def _random_span(rng, n_frames: int) -> slice:
    length = int(rng.integers(1, n_frames + 1))
    start = int(rng.integers(0, n_frames - length + 1))
    return slice(start, start + length)


def _occlusions(rng, obs: _Observed, truth, box, cfg: CorruptionConfig) -> None:
    n_frames, n_views, n_joints, _ = truth.shape
    for v in range(n_views):
        for _ in range(rng.poisson(cfg.occlusion_blobs_per_view)):
            span = _random_span(rng, n_frames)
            anchor = int(rng.integers(n_joints))
            radius = rng.uniform(*cfg.occlusion_radius_frac) * box[v]
            centre = truth[span, v, anchor] + rng.normal(0.0, BLOB_CENTRE_JITTER * radius, 2)
            inside = np.linalg.norm(truth[span, v] - centre[:, None], axis=-1) <= radius
            inside &= obs.present[span, v]
            drop = inside & (rng.random(inside.shape) < cfg.occlusion_drop_probability)
            guess = inside & ~drop
            # Basic slices: views into obs, edited in place.
            kp, sg, pr, lb = obs.keypoints[span, v], obs.sigma[span, v], obs.present[span, v], obs.labels[span, v]
            pr[drop] = False
            lb[drop] |= _bits(Corruption.OCCLUDED_DROPPED)
            err = rng.normal(0.0, cfg.occlusion_guess_error_frac * radius, kp.shape)
            kp[guess] += err[guess]
            sg[guess] *= rng.uniform(*cfg.occlusion_guess_sigma_gain, (int(guess.sum()), 1))
            lb[guess] |= _bits(Corruption.OCCLUDED_GUESSED)


def swap_permutation(names, group: str) -> np.ndarray:
    """Joint permutation that swaps left and right for one ``SWAP_GROUPS`` group."""
    mirror = skeleton.mirror_permutation(names)
    bases = ALL_SWAP_GROUPS[group]
    perm = np.arange(len(names))
    for k, name in enumerate(names):
        if mirror[k] == k:
            continue
        base = name.split("_", 1)[1] if name.split("_", 1)[0] in skeleton.SIDES else name
        if bases is None or base in bases:
            perm[k] = mirror[k]
    return perm


def _swaps(rng, obs: _Observed, names, cfg: CorruptionConfig) -> None:
    n_frames, n_views = obs.present.shape[:2]
    groups = list(SWAP_GROUPS)
    for v in range(n_views):
        if rng.random() >= cfg.swap_probability:
            continue
        if cfg.swap_group_weights:
            options, weights = zip(*cfg.swap_group_weights)
            weights = np.asarray(weights, dtype=float)
            group = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        else:
            group = groups[int(rng.integers(len(groups)))]
        perm = swap_permutation(names, group)
        changed = perm != np.arange(len(names))
        span = _random_span(rng, n_frames)
        for arr in (obs.keypoints, obs.sigma, obs.present, obs.labels, obs.source_joint):
            arr[span, v] = arr[span, v][:, perm]
        obs.labels[span, v, changed] |= _bits(Corruption.SWAPPED | Corruption.SIGMA_BLIND)


def _outliers(rng, obs: _Observed, truth, box, cameras, cfg: CorruptionConfig, names=()) -> None:
    rate = rng.uniform(*cfg.outlier_rate)
    if cfg.outlier_joint_factor:
        factors = dict(cfg.outlier_joint_factor)
        rate = rate * np.array([factors.get(joint_part(n), 1.0) for n in names])
    hit = obs.present & (rng.random(obs.present.shape) < rate)
    if not hit.any():
        return
    centre = np.nanmean(truth, axis=2, keepdims=True)  # (T, V, 1, 2)
    half = (cfg.outlier_box_expand * box / 2.0)[None, :, None, None]
    random_pts = centre + rng.uniform(-1.0, 1.0, truth.shape) * half
    sizes = np.array([[c.width, c.height] for c in cameras], dtype=float)
    anywhere = rng.uniform(0.0, 1.0, truth.shape) * sizes[None, :, None, :] - 0.5
    use_image = rng.random(hit.shape) < cfg.outlier_anywhere_probability
    replacement = np.where(use_image[..., None], anywhere, random_pts)
    error = np.linalg.norm(replacement - truth, axis=-1, keepdims=True)
    flagged = rng.random(hit.shape) < cfg.outlier_flagged_probability
    obs.keypoints[hit] = replacement[hit]
    flag = hit & flagged
    obs.sigma[flag] = np.maximum(obs.sigma[flag], error[flag] * np.exp(rng.normal(0.0, cfg.outlier_sigma_log_sd, (int(flag.sum()), 1))))
    obs.labels[hit] |= _bits(Corruption.OUTLIER)
    obs.labels[hit & ~flagged] |= _bits(Corruption.SIGMA_BLIND)


def _bad_view(rng, obs: _Observed, joints3d, cameras, cfg: CorruptionConfig) -> int | None:
    """Replace one view by a wrong person / mis-calibration / garbage; returns its index."""
    n_views = len(cameras)
    if n_views < 3 or rng.random() >= cfg.bad_view_probability:
        return None
    v = int(rng.integers(n_views))
    cam = cameras[v]
    kind = int(rng.integers(3))
    if kind == 0:  # another person standing nearby
        angle = rng.uniform(0, 2 * np.pi)
        shift = rng.uniform(*cfg.bad_view_shift_m) * np.array([np.cos(angle), np.sin(angle), 0.0])
        wrong, front = cam_mod.project(cam, joints3d + shift)
    elif kind == 1:  # the calibration is wrong: project with a perturbed rotation
        axis = rng.normal(size=3)
        axis *= np.deg2rad(rng.uniform(*cfg.bad_view_rotation_deg)) / np.linalg.norm(axis)
        wrong_cam = cam.with_(R=cam_mod.rodrigues_to_matrix(axis) @ cam.R)
        wrong, front = cam_mod.project(wrong_cam, joints3d)
    else:  # garbage keypoints scattered over the image
        size = np.array([cam.width, cam.height], dtype=float)
        wrong = rng.uniform(0.0, 1.0, joints3d.shape[:-1] + (2,)) * size - 0.5
        front = np.ones(joints3d.shape[:-1], dtype=bool)
    noise = rng.normal(size=wrong.shape) * obs.sigma[:, v]
    obs.keypoints[:, v] = wrong + noise
    obs.present[:, v] = front & cam_mod.inside_image(cam, obs.keypoints[:, v])
    obs.labels[:, v] |= _bits(Corruption.BAD_VIEW | Corruption.SIGMA_BLIND)
    return v


def _truncation_shift(rng, cam: Camera, uv: np.ndarray, ok: np.ndarray, cfg: CorruptionConfig) -> Camera:
    """Move the principal point so part of the subject's box leaves the image."""
    pts = uv[ok]
    if pts.shape[0] < 2:
        return cam
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    frac = rng.uniform(*cfg.truncation_frac)
    axis = int(rng.integers(2))
    limit = (cam.width, cam.height)[axis] - 0.5
    if rng.random() < 0.5:
        shift = -0.5 - (lo[axis] + frac * (hi[axis] - lo[axis]))  # push towards negative
    else:
        shift = limit - (hi[axis] - frac * (hi[axis] - lo[axis]))  # push towards positive
    K = cam.K.copy()
    K[axis, 2] += shift
    shifted = cam.with_(K=K)
    return shifted if lens_is_sane(shifted) else cam


def _apply_truncation(rng, cameras, joints3d, cfg: CorruptionConfig) -> list[Camera]:
    out = []
    for cam in cameras:
        if rng.random() < cfg.truncation_probability:
            uv, front = cam_mod.project(cam, joints3d)
            cam = _truncation_shift(rng, cam, uv, front, cfg)
        out.append(cam)
    return out


# --------------------------------------------------------------------------- samples


@dataclass(frozen=True)
class SynthSample:
    """One synthetic multi-view window."""

    cameras: list[Camera]
    joint_names: tuple[str, ...]
    joints3d: np.ndarray  # (T, J, 3) world metres
    true_keypoints: np.ndarray  # (T, V, J, 2) raw pixels of the true projection (NaN behind)
    keypoints: np.ndarray  # (T, V, J, 2) reported raw pixels, NaN where not reported
    sigma: np.ndarray  # (T, V, J, 2) reported sigma, NaN where not reported
    corruption: np.ndarray  # (T, V, J) uint16 Corruption bits
    source_joint: np.ndarray  # (T, V, J) joint whose observation each slot holds
    bad_view: int | None
    subject: SubjectAugmentation
    source: str = ""
    file: str = ""
    start_frame: int = 0
    stride: int = 1

    @property
    def num_views(self) -> int:
        return len(self.cameras)

    def corruption_summary(self) -> dict[str, int]:
        """Number of keypoints carrying each corruption label."""
        return {c.name: int(np.count_nonzero(self.corruption & _bits(c))) for c in Corruption if c.value}

    def point_clouds(self) -> PointClouds:
        return build_point_clouds(self.cameras, self.keypoints, self.sigma)


def corrupt(
    rng: np.random.Generator, cameras: list[Camera], joints3d: np.ndarray, names, cfg: CorruptionConfig
) -> tuple[list[Camera], np.ndarray, _Observed, int | None]:
    """Shift for truncation, project, add noise, swap labels, drop what left the image,
    then occlusion, outliers and a bad view.

    Labels describe what a slot holds: after a swap, slot k holds the observation of
    its mirror joint (``source_joint``), and TRUNCATED means that observation's true
    position is outside the image.
    """
    cameras = _apply_truncation(rng, cameras, joints3d, cfg)
    truth, front = project_views(cameras, joints3d)
    inside = np.stack([cam_mod.inside_image(c, truth[:, v]) for v, c in enumerate(cameras)], axis=1)
    box = view_box_size(truth, front & inside)
    obs = _base_noise(rng, truth, front, box, names, cfg)
    _swaps(rng, obs, names, cfg)
    content = obs.content_truth(truth)
    outside = np.stack([~cam_mod.inside_image(c, content[:, v]) for v, c in enumerate(cameras)], axis=1)
    obs.labels[obs.present & outside] |= _bits(Corruption.TRUNCATED)
    obs.present &= ~outside
    _occlusions(rng, obs, content, box, cfg)
    _outliers(rng, obs, content, box, cameras, cfg, names)
    bad = _bad_view(rng, obs, joints3d, cameras, cfg)
    return cameras, truth, obs, bad


def make_sample(
    rng: np.random.Generator, joints3d: np.ndarray, cfg: SynthConfig, n_views: int | None = None, names=None
) -> SynthSample:
    """A sample from a window of canonical joints (T, J, 3) in metres, +Z up."""
    names = tuple(cfg.joints if names is None else names)
    if n_views is None:
        n_views = int(rng.integers(cfg.rig.min_views, cfg.rig.max_views + 1))
    subject, aug = augment_subject(rng, joints3d, names, cfg.subject)
    cameras = random_rig(rng, subject, n_views, cfg.rig)
    cameras, truth, obs, bad = corrupt(rng, cameras, subject, names, cfg.corruption)
    keypoints = np.where(obs.present[..., None], obs.keypoints, np.nan)
    sigma = np.where(obs.present[..., None], obs.sigma, np.nan)
    return SynthSample(cameras, names, subject, truth, keypoints, sigma, obs.labels, obs.source_joint, bad, aug)


# --------------------------------------------------------------------------- dataset


@dataclass
class SynthDataset:
    """Draws samples from the mocap files of one split (``"train"`` or ``"val"``)."""

    split: str = mocap.TRAIN
    config: SynthConfig = field(default_factory=SynthConfig)
    mocap_root: Path | None = None
    cache_root: Path | None = None
    _clips: list = field(default_factory=list, init=False, repr=False)

    def files(self) -> list[tuple[mocap.MocapSource, Path]]:
        return mocap.split_files(self.mocap_root)[self.split]

    def _load(self) -> list[mocap.MocapClip]:
        if not self._clips:
            self._clips = [mocap.load_clip(p, s, self.cache_root) for s, p in self.files()]
            if not self._clips:
                raise FileNotFoundError("no mocap files found for split " + self.split)
        return self._clips

    def sample(self, rng: np.random.Generator, n_views: int | None = None) -> SynthSample:
        clips = self._load()
        weights = np.array([c.num_frames for c in clips], dtype=float)
        clip = clips[int(rng.choice(len(clips), p=weights / weights.sum()))]
        return sample_from_clip(rng, clip, self.config, n_views)


def window_frames(rng: np.random.Generator, n_frames: int, fps: float, cfg: SynthConfig) -> tuple[int, int]:
    """(start, stride) of a window of ``cfg.window`` frames at a random target rate."""
    stride = max(1, int(round(fps / float(rng.choice(cfg.target_fps)))))
    while stride > 1 and (cfg.window - 1) * stride >= n_frames:
        stride -= 1
    span = (cfg.window - 1) * stride
    if span >= n_frames:
        raise ValueError(f"clip of {n_frames} frames is shorter than the window")
    return int(rng.integers(0, n_frames - span)), stride


def sample_from_clip(rng: np.random.Generator, clip: mocap.MocapClip, cfg: SynthConfig, n_views: int | None = None) -> SynthSample:
    start, stride = window_frames(rng, clip.num_frames, clip.fps, cfg)
    frames = slice(start, start + (cfg.window - 1) * stride + 1, stride)
    offsets = skeleton.sample_marker_offsets(rng)
    joints3d = clip.canonical(frames, offsets, cfg.joints)
    sample = make_sample(rng, joints3d, cfg, n_views)
    return dataclasses.replace(sample, source=clip.source.name, file=clip.path.name, start_frame=start, stride=stride)
