"""Synthetic multi-view training samples: random rigs, projection and 2D corruption.

Owns: random camera rigs around the subject (``random_rig``), subject augmentation
(left/right mirror with consistent relabelling, yaw about the vertical, body scale),
projection of canonical 3D joints into every view, and the corruption of those
projections into what a serving 2D estimator would report: Gaussian noise of varied
scale, occlusion blobs, left/right limb swaps, truncation at image borders, gross
outliers and whole bad views, each keypoint with an input sigma (a noisy estimate of
its true error scale, blind to part of the gross errors). Optional (off by default, see
``CorruptionConfig``): temporally correlated base noise, a shared 3D error per joint
before the projection, persistent near-miss gross errors spreading across views,
persistent swap runs and a constant reported sigma. Every keypoint carries a bitmask of
what was done to it (``Corruption``) for per-corruption evaluation.

The world is the canonical one of ``mocap.py``: metres, +Z up. ``SynthDataset`` draws
windows from the mocap files of one split (``mocap.split_files``).
"""

from __future__ import annotations

import dataclasses
import enum
import math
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
    NEAR_MISS = 256  # a near-miss gross error: on a neighbouring joint or displaced nearby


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


#: New-style ``CorruptionConfig`` fields that are probabilities, shares or AR coefficients.
_UNIT_INTERVAL_FIELDS = (
    "noise_window_share", "noise_ar_phi", "shared_drift_window_share", "shared_drift_phi",
    "near_miss_continuation", "near_miss_spread_probability", "near_miss_snap_probability",
    "swap_frame_rate", "swap_continuation", "constant_sigma_probability",
)  # fmt: skip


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

    # Every field below is off at its default (no random draws at all, so the samples are
    # exactly those of before they existed). "Per 0.1 s" persistences and AR coefficients
    # are converted to the window's frame rate: x_frame = x ** (10 / fps).

    # Temporally correlated base noise (per view, joint and axis): the unit normals become
    # sqrt(c) * (one draw per window) + sqrt(1 - c) * AR(1), still of unit variance, so the
    # lag-k correlation is c + (1 - c) * phi_frame ** k. c = ``noise_window_share``.
    noise_window_share: float = 0.0
    noise_ar_phi: float = 0.0  # per 0.1 s
    # A shared 3D error per joint, added before the projection into every view (the target
    # stays the true 3D joint): zero-mean, per-axis sd in metres in a body frame (lateral =
    # the horizontal right->left hip direction of the window, horizontal forward, world up;
    # world axes without both hips). ``shared_offset_sd_m``: one draw per sample and joint,
    # constant over the window; ``shared_drift_sd_m``: a time-varying part with window
    # share ``shared_drift_window_share`` and AR coefficient ``shared_drift_phi`` per 0.1 s.
    shared_offset_sd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # A fixed part of that shared error: the detector's own joint definition (where it puts
    # a hip or an ankle against the mocap joint centre), as (part, (medial, forward, up))
    # pairs in metres, mirrored between the left and right joints of a part; () = off.
    shared_offset_mean_m: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    shared_drift_sd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shared_drift_window_share: float = 0.0
    shared_drift_phi: float = 0.0  # per 0.1 s
    # Near-miss gross errors (always sigma-blind), as runs of frames per view and joint: a
    # two-state Markov chain whose stationary rate per keypoint-frame is the part's rate
    # ((part, rate) pairs; () = off) and whose continuation probability per 0.1 s is
    # ``near_miss_continuation``. A run either snaps onto the projection of one of the
    # ``near_miss_snap_candidates`` nearest other joints (not the mirror joint, at least
    # ``near_miss_snap_min_frac`` of the box away; the keypoint keeps its own noise and
    # follows that joint) with probability ``near_miss_snap_probability``, or is displaced by
    # a fixed vector of random direction and log-normal length (median
    # ``near_miss_median_frac`` of the box, log-sd ``near_miss_log_sd``). Each other view
    # gets the same run (same frames; the same joint to snap onto, or its own displacement)
    # with probability ``near_miss_spread_probability``; the per-view rate then grows by
    # about rate * spread * (views - 1). A near miss landing outside the image is dropped.
    near_miss_joint_rate: tuple[tuple[str, float], ...] = ()
    near_miss_continuation: float = 0.0  # per 0.1 s
    near_miss_spread_probability: float = 0.0
    near_miss_snap_probability: float = 0.5
    near_miss_snap_candidates: int = 3
    near_miss_snap_min_frac: float = 0.08  # of the box
    near_miss_median_frac: float = 0.185  # of the box
    near_miss_log_sd: float = 0.4
    # Persistent left/right swaps, in addition to the ``swap_probability`` ones (on views
    # without one): Markov runs per view with this stationary rate per view-frame and
    # continuation ``swap_continuation`` per 0.1 s, each run with its own swap group.
    swap_frame_rate: float = 0.0
    swap_continuation: float = 0.0  # per 0.1 s
    # With this probability per sample every reported sigma is one constant, drawn
    # uniformly in ``constant_sigma_px`` (a request without scores or sigma; the server
    # default is 5 px). Gross errors that sigma flagged become SIGMA_BLIND.
    constant_sigma_probability: float = 0.0
    constant_sigma_px: tuple[float, float] = (3.0, 10.0)

    def __post_init__(self) -> None:
        for name in _UNIT_INTERVAL_FIELDS:
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"CorruptionConfig.{name} must be in [0, 1], got {value}")
        if self.near_miss_snap_candidates < 1:
            raise ValueError("CorruptionConfig.near_miss_snap_candidates must be at least 1")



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
#: Frame rate assumed by ``corrupt`` / ``make_sample`` when the caller gives none (it only
#: matters for the per-0.1 s persistences, which are off by default).
DEFAULT_FPS = 30.0
#: The time unit of the persistence parameters (seconds).
PERSISTENCE_UNIT_S = 0.1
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
    pair_fields = (("swap_group_weights", ALL_SWAP_GROUPS), ("outlier_joint_factor", JOINT_NOISE_FACTOR),
                   ("near_miss_joint_rate", JOINT_NOISE_FACTOR))  # fmt: skip
    for key, known in pair_fields:
        if key in overrides:
            pairs = dict(overrides[key])
            bad = sorted(set(pairs) - set(known))
            if bad:
                raise ValueError(f"unknown {key} name(s) {bad}; known: {sorted(known)}")
            overrides[key] = tuple((str(k), float(v)) for k, v in pairs.items())
    if "shared_offset_mean_m" in overrides:
        overrides["shared_offset_mean_m"] = _offset_table(overrides["shared_offset_mean_m"])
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


def per_frame(per_unit: float, fps: float) -> float:
    """A persistence probability or AR coefficient per ``PERSISTENCE_UNIT_S`` (0.1 s) as
    the per-frame value at ``fps``: ``per_unit ** (1 / (PERSISTENCE_UNIT_S * fps))``."""
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return float(per_unit) ** (1.0 / (PERSISTENCE_UNIT_S * fps))


def correlated_normal(rng: np.random.Generator, shape, window_share: float = 0.0, phi: float = 0.0) -> np.ndarray:
    """Unit-variance normals of ``shape`` (time first) with lag-k correlation
    ``window_share + (1 - window_share) * phi ** k``: sqrt(c) * one draw per window plus
    sqrt(1 - c) * a stationary AR(1). With both 0 this is exactly ``rng.normal(size=shape)``."""
    out = rng.normal(size=shape)
    if phi > 0.0:
        innovation = np.sqrt(max(1.0 - phi * phi, 0.0))
        for t in range(1, out.shape[0]):
            out[t] = phi * out[t - 1] + innovation * out[t]
    if window_share > 0.0:
        constant = rng.normal(size=(1,) + tuple(shape[1:]))
        out = np.sqrt(window_share) * constant + np.sqrt(1.0 - window_share) * out
    return out


def markov_runs(rng: np.random.Generator, n_frames: int, rate, stay: float) -> np.ndarray:
    """(T, *rate.shape) bool states of independent two-state Markov chains started at their
    stationary distribution: P(on) = ``rate`` in every frame, P(on at t+1 | on at t) = ``stay``."""
    rate = np.clip(np.asarray(rate, dtype=float), 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        onset = np.where(rate < 1.0, rate * (1.0 - stay) / (1.0 - rate), 1.0)
    onset = np.clip(onset, 0.0, 1.0)
    draws = rng.random((n_frames,) + rate.shape)
    on = np.empty(draws.shape, dtype=bool)
    on[0] = draws[0] < rate
    for t in range(1, n_frames):
        on[t] = np.where(on[t - 1], draws[t] < stay, draws[t] < onset)
    return on


def run_spans(on: np.ndarray) -> list[tuple[tuple[int, ...], slice]]:
    """The runs of a (T, ...) bool array: (index of the chain, frame slice), in index order."""
    starts = on.copy()
    starts[1:] &= ~on[:-1]
    runs = []
    for idx in zip(*np.nonzero(starts)):
        t0, rest = int(idx[0]), tuple(int(i) for i in idx[1:])
        t1 = t0 + 1
        while t1 < on.shape[0] and on[(t1,) + rest]:
            t1 += 1
        runs.append((rest, slice(t0, t1)))
    return runs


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


def _base_noise(rng, truth, front, box, names, cfg: CorruptionConfig, fps: float = DEFAULT_FPS, detected=None) -> _Observed:
    """Gaussian noise around ``detected`` (the projection of the shared-3D-error joints;
    default ``truth``), its reported sigma, and the initial labels."""
    n_frames, n_views, n_joints, _ = truth.shape
    level = log_uniform(rng, *cfg.noise_frac)
    view_gain = np.exp(rng.normal(0.0, cfg.view_noise_log_sd, n_views))
    joint_gain = np.array([joint_noise_factor(n, cfg.joint_noise_factor) for n in names])
    true_sigma = level * box[None, :, None, None] * view_gain[None, :, None, None] * joint_gain[None, None, :, None]
    true_sigma = true_sigma * np.exp(rng.normal(0.0, cfg.anisotropy_log_sd, (1, n_views, n_joints, 2)))
    true_sigma = np.broadcast_to(true_sigma, truth.shape)
    phi = per_frame(cfg.noise_ar_phi, fps) if cfg.noise_ar_phi > 0.0 else 0.0
    normals = correlated_normal(rng, truth.shape, cfg.noise_window_share, phi)
    keypoints = (truth if detected is None else detected) + normals * true_sigma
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


def _swap_group(rng, cfg: CorruptionConfig) -> str:
    if cfg.swap_group_weights:
        options, weights = zip(*cfg.swap_group_weights)
        weights = np.asarray(weights, dtype=float)
        return options[int(rng.choice(len(options), p=weights / weights.sum()))]
    groups = list(SWAP_GROUPS)
    return groups[int(rng.integers(len(groups)))]


def _apply_swap(obs: _Observed, names, group: str, span: slice, v: int) -> None:
    perm = swap_permutation(names, group)
    changed = perm != np.arange(len(names))
    for arr in (obs.keypoints, obs.sigma, obs.present, obs.labels, obs.source_joint):
        arr[span, v] = arr[span, v][:, perm]
    obs.labels[span, v, changed] |= _bits(Corruption.SWAPPED | Corruption.SIGMA_BLIND)


def _swaps(rng, obs: _Observed, names, cfg: CorruptionConfig, fps: float = DEFAULT_FPS) -> None:
    n_frames, n_views = obs.present.shape[:2]
    swapped = np.zeros(n_views, dtype=bool)
    for v in range(n_views):
        if rng.random() >= cfg.swap_probability:
            continue
        group = _swap_group(rng, cfg)
        _apply_swap(obs, names, group, _random_span(rng, n_frames), v)
        swapped[v] = True
    if cfg.swap_frame_rate <= 0.0:
        return
    on = markov_runs(rng, n_frames, np.where(swapped, 0.0, cfg.swap_frame_rate), per_frame(cfg.swap_continuation, fps))
    for (v,), span in run_spans(on):
        _apply_swap(obs, names, _swap_group(rng, cfg), span, v)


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


def _snap_target(rng, content, v: int, k: int, t: int, box, mirror, cfg: CorruptionConfig) -> int | None:
    """A joint near slot k in view v at frame t for a near miss to snap onto (None if none)."""
    d = np.linalg.norm(content[t, v] - content[t, v, k], axis=-1)
    d[[k, mirror[k]]] = np.nan
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d >= cfg.near_miss_snap_min_frac * box[v])
    if not ok.any():
        return None
    candidates = np.flatnonzero(ok)[np.argsort(d[ok], kind="stable")][: cfg.near_miss_snap_candidates]
    return int(candidates[int(rng.integers(len(candidates)))])


def _near_misses(rng, obs: _Observed, content, box, cameras, cfg: CorruptionConfig, names, fps: float, skip_view=None) -> None:
    """Near-miss gross errors (``CorruptionConfig.near_miss_*``): runs per view and joint,
    spread to other views, sigma unchanged."""
    if not cfg.near_miss_joint_rate:
        return
    n_frames, n_views, n_joints = obs.present.shape
    rates = dict(cfg.near_miss_joint_rate)
    rate = np.array([rates.get(joint_part(n), 0.0) for n in names], dtype=float)
    if not rate.any():
        return
    rate = np.broadcast_to(rate, (n_views, n_joints)).copy()
    if skip_view is not None:
        rate[skip_view] = 0.0
    on = markov_runs(rng, n_frames, rate, per_frame(cfg.near_miss_continuation, fps))
    mirror = skeleton.mirror_permutation(names)
    labels = _bits(Corruption.NEAR_MISS | Corruption.SIGMA_BLIND)

    def displacement(v: int) -> np.ndarray:
        length = box[v] * cfg.near_miss_median_frac * np.exp(rng.normal(0.0, cfg.near_miss_log_sd))
        angle = rng.uniform(0.0, 2.0 * np.pi)
        return length * np.array([np.cos(angle), np.sin(angle)])

    def apply(v: int, k: int, span: slice, shift: np.ndarray) -> None:
        use = obs.present[span, v, k] & ((obs.labels[span, v, k] & _bits(Corruption.NEAR_MISS)) == 0)
        use &= np.all(np.isfinite(shift), axis=-1)
        if not use.any():
            return
        frames = np.arange(span.start, span.stop)[use]
        obs.keypoints[frames, v, k] += shift[use]
        obs.labels[frames, v, k] |= labels
        inside = cam_mod.inside_image(cameras[v], obs.keypoints[frames, v, k])
        obs.present[frames, v, k] &= inside

    for (v, k), span in run_spans(on):
        length = span.stop - span.start
        target = _snap_target(rng, content, v, k, span.start, box, mirror, cfg) if rng.random() < cfg.near_miss_snap_probability else None
        if target is not None:
            apply(v, k, span, content[span, v, target] - content[span, v, k])
        else:
            apply(v, k, span, np.broadcast_to(displacement(v), (length, 2)))
        if cfg.near_miss_spread_probability <= 0.0:
            continue
        for v2 in range(n_views):
            if v2 == v or v2 == skip_view or rng.random() >= cfg.near_miss_spread_probability:
                continue
            if target is not None:
                apply(v2, k, span, content[span, v2, target] - content[span, v2, k])
            else:
                apply(v2, k, span, np.broadcast_to(displacement(v2), (length, 2)))


def body_axes(joints3d: np.ndarray, names) -> np.ndarray:
    """(3, 3) rows = unit axes in world of a window's body frame: lateral (horizontal, right
    -> left hip, averaged over the window), horizontal forward-or-back, world up. World
    axes when the hips are missing or coincide."""
    names = list(names)
    up = np.asarray(mocap.CANONICAL_UP, dtype=float)
    if "left_hip" in names and "right_hip" in names:
        lateral = np.nanmean(joints3d[:, names.index("left_hip")] - joints3d[:, names.index("right_hip")], axis=0)
        lateral = lateral - (lateral @ up) * up
        norm = np.linalg.norm(lateral)
        if np.isfinite(norm) and norm > 1e-6:
            lateral = lateral / norm
            return np.stack([lateral, np.cross(up, lateral), up])
    return np.eye(3)


def _offset_table(table) -> tuple[tuple[str, tuple[float, float, float]], ...]:
    """``{part: [medial, forward, up]}`` (or pairs) as sorted pairs; unknown parts and
    anything but three finite numbers raise ``ValueError``."""
    pairs = dict(table)
    bad = sorted(set(pairs) - set(JOINT_NOISE_FACTOR))
    if bad:
        raise ValueError(f"unknown shared_offset_mean_m part(s) {bad}; parts: {sorted(JOINT_NOISE_FACTOR)}")
    out = []
    for part, value in sorted(pairs.items()):
        vector = tuple(float(v) for v in value)
        if len(vector) != 3 or not all(math.isfinite(v) for v in vector):
            raise ValueError(f"shared_offset_mean_m[{part}] must be 3 finite numbers (medial, forward, up in m), got {value!r}")
        out.append((str(part), vector))
    return tuple(out)


def joint_offset_means(names, table) -> np.ndarray | None:
    """(J, 3) fixed offsets in ``body_axes`` coordinates (lateral towards the left, the
    ``cross(up, lateral)`` axis, up) from ``(part, (medial, forward, up))`` pairs, or None
    for an empty table. Medial points to the body's midline: to the right for a left joint;
    forward is ``cross(lateral, up)``, the opposite of the second body axis. Joints of no
    listed part (the face) get none."""
    if not table:
        return None
    parts = dict(table)
    out = np.zeros((len(names), 3))
    for k, name in enumerate(names):
        part = joint_part(name)
        if part not in parts:
            continue
        medial, forward, up = parts[part]
        words = name.split("_")
        side = -1.0 if "left" in words else (1.0 if "right" in words else 0.0)
        out[k] = (side * medial, -forward, up)
    return out


def _shared_errors(rng, joints3d: np.ndarray, names, cfg: CorruptionConfig, fps: float) -> np.ndarray | None:
    """``joints3d`` plus the shared 3D error per joint (``CorruptionConfig.shared_*``), or None when off."""
    offset_sd = np.asarray(cfg.shared_offset_sd_m, dtype=float)
    drift_sd = np.asarray(cfg.shared_drift_sd_m, dtype=float)
    mean = joint_offset_means(names, cfg.shared_offset_mean_m)
    if not offset_sd.any() and not drift_sd.any() and mean is None:
        return None
    n_frames, n_joints, _ = joints3d.shape
    delta = np.zeros((n_frames, n_joints, 3))
    if mean is not None:
        delta += mean[None]
    if offset_sd.any():
        delta += rng.normal(size=(1, n_joints, 3)) * offset_sd
    if drift_sd.any():
        phi = per_frame(cfg.shared_drift_phi, fps) if cfg.shared_drift_phi > 0.0 else 0.0
        delta += correlated_normal(rng, (n_frames, n_joints, 3), cfg.shared_drift_window_share, phi) * drift_sd
    return joints3d + delta @ body_axes(joints3d, names)


def _constant_sigma(rng, obs: _Observed, cfg: CorruptionConfig) -> bool:
    """With ``constant_sigma_probability``: every sigma one constant; whether it happened."""
    if cfg.constant_sigma_probability <= 0.0 or rng.random() >= cfg.constant_sigma_probability:
        return False
    obs.sigma[...] = rng.uniform(*cfg.constant_sigma_px)
    flagged = (obs.labels & _bits(Corruption.OUTLIER | Corruption.OCCLUDED_GUESSED)) != 0
    obs.labels[flagged] |= _bits(Corruption.SIGMA_BLIND)
    return True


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
    rng: np.random.Generator, cameras: list[Camera], joints3d: np.ndarray, names, cfg: CorruptionConfig, fps: float | None = None
) -> tuple[list[Camera], np.ndarray, _Observed, int | None]:
    """Shift for truncation, project (the truth, and the joints with their shared 3D
    error), add noise, swap labels, drop what left the image, then occlusion, outliers, a
    bad view, near misses and a constant sigma. ``fps`` (default ``DEFAULT_FPS``) is the
    window's frame rate, for the per-0.1 s persistences.

    Labels describe what a slot holds: after a swap, slot k holds the observation of
    its mirror joint (``source_joint``), and TRUNCATED means that observation's true
    position is outside the image.
    """
    fps = DEFAULT_FPS if fps is None else float(fps)
    cameras = _apply_truncation(rng, cameras, joints3d, cfg)
    truth, front = project_views(cameras, joints3d)
    inside = np.stack([cam_mod.inside_image(c, truth[:, v]) for v, c in enumerate(cameras)], axis=1)
    box = view_box_size(truth, front & inside)
    shifted = _shared_errors(rng, joints3d, names, cfg, fps)
    detected = None
    if shifted is not None:
        detected, detected_front = project_views(cameras, shifted)
        detected = np.where((detected_front & np.all(np.isfinite(detected), axis=-1))[..., None], detected, truth)
    obs = _base_noise(rng, truth, front, box, names, cfg, fps, detected)
    _swaps(rng, obs, names, cfg, fps)
    content = obs.content_truth(truth)
    outside = np.stack([~cam_mod.inside_image(c, content[:, v]) for v, c in enumerate(cameras)], axis=1)
    obs.labels[obs.present & outside] |= _bits(Corruption.TRUNCATED)
    obs.present &= ~outside
    _occlusions(rng, obs, content, box, cfg)
    _outliers(rng, obs, content, box, cameras, cfg, names)
    bad = _bad_view(rng, obs, joints3d, cameras, cfg)
    _near_misses(rng, obs, content, box, cameras, cfg, names, fps, skip_view=bad)
    _constant_sigma(rng, obs, cfg)
    return cameras, truth, obs, bad


def make_sample(
    rng: np.random.Generator, joints3d: np.ndarray, cfg: SynthConfig, n_views: int | None = None, names=None, fps: float | None = None
) -> SynthSample:
    """A sample from a window of canonical joints (T, J, 3) in metres, +Z up, at ``fps``
    frames per second (default ``DEFAULT_FPS``)."""
    names = tuple(cfg.joints if names is None else names)
    if n_views is None:
        n_views = int(rng.integers(cfg.rig.min_views, cfg.rig.max_views + 1))
    subject, aug = augment_subject(rng, joints3d, names, cfg.subject)
    cameras = random_rig(rng, subject, n_views, cfg.rig)
    cameras, truth, obs, bad = corrupt(rng, cameras, subject, names, cfg.corruption, fps)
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

    def sample(self, rng: np.random.Generator, n_views: int | None = None, config: SynthConfig | None = None) -> SynthSample:
        """A sample of a random clip (weighted by length), with ``config`` (default: the
        dataset's)."""
        clips = self._load()
        weights = np.array([c.num_frames for c in clips], dtype=float)
        clip = clips[int(rng.choice(len(clips), p=weights / weights.sum()))]
        return sample_from_clip(rng, clip, self.config if config is None else config, n_views)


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
    sample = make_sample(rng, joints3d, cfg, n_views, fps=clip.fps / stride)
    return dataclasses.replace(sample, source=clip.source.name, file=clip.path.name, start_frame=start, stride=stride)
