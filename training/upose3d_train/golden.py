"""Golden point-cloud cases shared with the Rust tests (``tests/fixtures/pointcloud_golden.json``).

Owns: the small, deterministic set of cases that exercise every rule of
docs/pointcloud.md (distortion models, skewed K, null and out-of-image keypoints,
invalid sigma, a missing reference keypoint, the three normalization-box fallbacks,
an even window length, a degenerate epipolar line), their JSON encoding (full
float64 precision, ``null`` for missing) and decoding.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import camera as cam_mod
from . import synth
from .camera import Camera
from .pointcloud import POINT_FEATURES, build_point_clouds

GENERATED_BY = "training/scripts/export_pointcloud_golden.py"
TOLERANCE = 1e-5
GOLDEN_SEED = 20240917
GOLDEN_JOINTS = ("nose", "left_shoulder", "right_shoulder", "left_hip", "right_ankle")
#: Noise on the golden keypoints (pixels), so clouds are not trivially exact.
GOLDEN_NOISE_PX = 2.0
SIGMA_RANGE_PX = (1.0, 6.0)


@dataclass
class GoldenCase:
    name: str
    cameras: list[Camera]
    joints: tuple[str, ...]
    keypoints: np.ndarray  # (T, V, J, 2), NaN = null
    sigma: np.ndarray  # (T, V, J, 2), NaN = null


# --------------------------------------------------------------------------- geometry


def _toy_pose(rng: np.random.Generator, n_frames: int) -> np.ndarray:
    """(T, 5, 3) metres: a standing person (GOLDEN_JOINTS), drifting slowly."""
    base = np.array([[0.10, 0.0, 1.62], [0.02, 0.19, 1.42], [0.02, -0.19, 1.42], [0.0, 0.10, 0.95], [0.03, -0.11, 0.08]])
    drift = np.linspace(0.0, 0.05 * (n_frames - 1), n_frames)[:, None, None] * np.array([1.0, 0.5, 0.0])
    return base[None] + drift + rng.normal(0.0, 0.01, (n_frames,) + base.shape)


def _lens(model: str) -> np.ndarray:
    return {
        "none": np.zeros(0),
        "opencv5": np.array([-0.21, 0.065, 0.0008, -0.0006, -0.012]),
        "opencv8": np.array([0.12, -0.04, -0.0005, 0.0009, 0.01, 0.08, -0.02, 0.005]),
        "opencv4": np.array([-0.08, 0.01, 0.0002, 0.0003]),
        "fisheye": np.array([0.04, -0.008, 0.0015, -0.0002]),
    }[model]


def _camera(rng, name: str, yaw_deg: float, lens: str, skew: float, size=(1280, 720), units="m", rvec=False) -> Camera:
    width, height = size
    fx = rng.uniform(0.8, 1.3) * width
    K = np.array([[fx, skew, (width - 1) / 2 + rng.normal(0, 8)], [0.0, fx * rng.uniform(0.99, 1.01), (height - 1) / 2 + rng.normal(0, 5)], [0, 0, 1.0]])
    yaw = np.deg2rad(yaw_deg)
    centre = np.array([4.0 * np.cos(yaw), 4.0 * np.sin(yaw), rng.uniform(1.0, 2.2)])
    R = synth.look_at(centre, np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.05, 3), roll_rad=np.deg2rad(rng.normal(0, 1)))
    model = "opencv" if lens.startswith("opencv") else lens
    scale = 1000.0 if units == "mm" else 1.0
    return Camera(name, width, height, K, R, -R @ centre * scale, model, _lens(lens), units=units, rotation_format="rvec" if rvec else "R")


def _observe(rng, cameras: list[Camera], pose_m: np.ndarray, units_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    uv = np.stack([cam_mod.project(c, pose_m * units_scale)[0] for c in cameras], axis=1)
    keypoints = uv + rng.normal(0.0, GOLDEN_NOISE_PX, uv.shape)
    sigma = rng.uniform(*SIGMA_RANGE_PX, uv.shape)
    return keypoints, sigma


# --------------------------------------------------------------------------- cases


def _case_two_views(rng) -> GoldenCase:
    """V=2, T=1: opencv (5) with skew and fisheye; one null keypoint."""
    cams = [_camera(rng, "cam_a", 0.0, "opencv5", skew=3.5), _camera(rng, "cam_b", 75.0, "fisheye", skew=0.0)]
    kp, sg = _observe(rng, cams, _toy_pose(rng, 1))
    kp[0, 1, 2] = np.nan  # right_shoulder missing in cam_b
    return GoldenCase("two_views_T1_opencv_fisheye_skew", cams, GOLDEN_JOINTS, kp, sg)


def _case_three_views(rng) -> GoldenCase:
    """V=3, T=3: rational opencv, fisheye, none; nulls, outside image, missing reference."""
    cams = [
        _camera(rng, "c1", 10.0, "opencv8", skew=-2.0, size=(1920, 1080)),
        _camera(rng, "c2", 130.0, "fisheye", skew=1.2, size=(1088, 1920)),
        _camera(rng, "c3", 250.0, "none", skew=0.0, size=(640, 480)),
    ]
    kp, sg = _observe(rng, cams, _toy_pose(rng, 3))
    kp[:, 1, 0] = np.nan  # nose never seen by c2: every c2 cloud of the nose is masked
    kp[1, 0, 3] = [cams[0].width + 25.0, 300.0]  # left_hip of c1 right of the image
    kp[2, 2, 4] = [-0.75, 100.0]  # just left of the image
    kp[0, 2, 1] = [-0.5, cams[2].height - 0.5]  # exactly on the border corner: valid
    sg[1, 2, 2] = np.nan  # sigma null -> invalid keypoint
    return GoldenCase("three_views_T3_rational_fisheye_none", cams, GOLDEN_JOINTS, kp, sg)


def _case_four_views(rng) -> GoldenCase:
    """V=4, T=3, millimetres, rvec cameras: every box fallback, zero sigma."""
    cams = [
        _camera(rng, "north", 0.0, "opencv4", skew=0.0, units="mm", rvec=True),
        _camera(rng, "east", 90.0, "opencv5", skew=4.0, units="mm", rvec=True),
        _camera(rng, "south", 180.0, "fisheye", skew=0.0, units="mm", rvec=True),
        _camera(rng, "west", 270.0, "none", skew=-1.5, units="mm", rvec=True),
    ]
    kp, sg = _observe(rng, cams, _toy_pose(rng, 3), units_scale=1000.0)
    kp[1, 1, 1:] = np.nan  # east: one valid keypoint at the centre frame -> window box
    kp[:, 2] = np.nan  # south: nothing valid at all -> whole-image box
    kp[1, 2, 0] = [100.0, 200.0]
    sg[1, 2, 0] = [0.0, 2.0]  # ...the only keypoint there has a zero sigma: invalid
    kp[1, 3, 4] = np.nan  # west: reference missing for one joint at the centre frame
    return GoldenCase("four_views_T3_mm_rvec_box_fallbacks", cams, GOLDEN_JOINTS, kp, sg)


def _case_even_window(rng) -> GoldenCase:
    """V=2, T=4: the centre frame of an even window is T // 2 = 2."""
    cams = [_camera(rng, "left", -30.0, "opencv5", skew=0.8), _camera(rng, "right", 40.0, "none", skew=0.0)]
    kp, sg = _observe(rng, cams, _toy_pose(rng, 4))
    kp[2, 0, 0] = kp[2, 0, 0] + [60.0, -40.0]  # moves the box at the centre frame only
    return GoldenCase("two_views_T4_even_window", cams, GOLDEN_JOINTS, kp, sg)


def _case_degenerate_line() -> GoldenCase:
    """V=2, T=1: view b sees a point whose epipolar line in view a is at infinity.

    Camera b sits beside camera a, looking along -x_a; the ray of its keypoint lies in
    camera a's plane z_a = 0, so ``F_ab x_b = (0, 0, c)``: that projection is masked.
    """
    K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    cam_a = Camera("a", 640, 480, K, np.eye(3), np.zeros(3))
    R_b = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    cam_b = Camera("b", 640, 480, K, R_b, np.array([0.0, 0.0, 1.0]))
    joints = ("nose", "left_wrist")
    # View b's nose has the ray (0, 0.2, 1): world points (1 - s, 0.2 s, 0), all in z_a = 0.
    nose_b = [320.0, 240.0 + 800.0 * 0.2]
    kp = np.array([[[[300.0, 200.0], [350.0, 260.0]], [nose_b, [330.0, 250.0]]]])
    sg = np.full(kp.shape, 2.0)
    return GoldenCase("two_views_T1_degenerate_epipolar_line", [cam_a, cam_b], joints, kp, sg)


def golden_cases() -> list[GoldenCase]:
    rng = np.random.default_rng(GOLDEN_SEED)
    return [_case_two_views(rng), _case_three_views(rng), _case_four_views(rng), _case_even_window(rng), _case_degenerate_line()]


# --------------------------------------------------------------------------- JSON


def _nested_points(arr: np.ndarray):
    """(..., 2) array -> nested lists with ``null`` for non-finite pairs."""
    if arr.ndim == 1:
        return [float(x) for x in arr] if np.all(np.isfinite(arr)) else None
    return [_nested_points(a) for a in arr]


def _from_nested_points(nested, shape) -> np.ndarray:
    out = np.full(shape, np.nan)
    for t, frame in enumerate(nested):
        for v, view in enumerate(frame):
            for k, p in enumerate(view):
                if p is not None:
                    out[t, v, k] = p
    return out


def case_to_json(case: GoldenCase) -> dict:
    """Inputs and expected clouds; computed from the cameras as decoded from their JSON
    (an ``rvec`` camera's R is the one every reader rebuilds from the written vector)."""
    cameras_json = [cam_mod.camera_to_json(c) for c in case.cameras]
    cameras = [cam_mod.camera_from_json(c) for c in cameras_json]
    pc = build_point_clouds(cameras, case.keypoints, case.sigma)
    return {
        "name": case.name,
        "cameras": cameras_json,
        "joints": list(case.joints),
        "keypoints": _nested_points(case.keypoints),
        "sigma": _nested_points(case.sigma),
        "expected": {
            "points": pc.points.tolist(),
            "mask": pc.mask.tolist(),
            "centre": pc.centre.tolist(),
            "scale": pc.scale.tolist(),
        },
    }


def golden_document() -> dict:
    return {
        "generated_by": GENERATED_BY,
        "tolerance": TOLERANCE,
        "point_features": list(POINT_FEATURES),
        "cases": [case_to_json(c) for c in golden_cases()],
    }


def case_from_json(obj: dict) -> GoldenCase:
    """Decode one golden case (inputs only)."""
    cameras = [cam_mod.camera_from_json(c) for c in obj["cameras"]]
    shape = (len(obj["keypoints"]), len(cameras), len(obj["joints"]), 2)
    return GoldenCase(
        obj["name"], cameras, tuple(obj["joints"]),
        _from_nested_points(obj["keypoints"], shape), _from_nested_points(obj["sigma"], shape),
    )  # fmt: skip


def write_golden(path: Path) -> dict:
    doc = golden_document()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    return doc
