"""Cross-view 2D point clouds: the compiler input, exactly as docs/pointcloud.md defines it.

Owns: keypoint validity, undistortion of keypoints, the per-view normalization box,
epipolar projection of the other views' keypoints, and the feature/mask layout
``points[i]: [T, J, V, F]``, ``mask[i]: [T, J, V]`` (one batch item per reference
view i), plus ``centre[i]`` and ``scale[i]``. The Rust server
(``src/triangulate/pointcloud.rs``) builds the same thing; golden vectors written by
``training/scripts/export_pointcloud_golden.py`` keep the two in step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, fundamental_matrix, inside_image, undistort_pixels

POINT_FEATURES = ("x", "y", "sigma_x", "sigma_y", "is_reference")
NUM_FEATURES = len(POINT_FEATURES)
#: Floor of the normalization scale (half the box side), in undistorted pixels.
MIN_BOX_SCALE_PX = 1.0
#: A line (a, b, c) is degenerate when a^2 + b^2 < DEGENERATE_LINE_RATIO * (c^2 + TINY).
DEGENERATE_LINE_RATIO = 1e-12
DEGENERATE_LINE_TINY = 1e-300
#: At least this many valid keypoints make a normalization box.
MIN_BOX_POINTS = 2


@dataclass(frozen=True)
class PointClouds:
    """Compiler input for every reference view of one window."""

    points: np.ndarray  # (V, T, J, V, F) float64
    mask: np.ndarray  # (V, T, J, V) float64, 1 = valid
    centre: np.ndarray  # (V, 2) undistorted pixels
    scale: np.ndarray  # (V,) undistorted pixels
    undistorted: np.ndarray  # (T, V, J, 2) undistorted keypoints (NaN where invalid)
    valid: np.ndarray  # (T, V, J) bool

    def to_pixels(self, view: int, normalized: np.ndarray) -> np.ndarray:
        """Map normalized coordinates of ``view`` back to its undistorted pixels."""
        return normalized * self.scale[view] + self.centre[view]


def keypoint_validity(cameras: list[Camera], keypoints: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 1-2: ``(valid (T,V,J), undistorted (T,V,J,2))`` from raw keypoints and sigma.

    Null keypoints/sigmas are NaN. Valid = finite, sigma finite and > 0 on both axes,
    inside the image, undistortion converged. Invalid points get NaN coordinates.
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    valid = np.all(np.isfinite(keypoints), axis=-1)
    with np.errstate(invalid="ignore"):
        valid &= np.all(np.isfinite(sigma) & (sigma > 0), axis=-1)
    undistorted = np.full(keypoints.shape, np.nan)
    for v, cam in enumerate(cameras):
        uv = keypoints[:, v]
        und, converged = undistort_pixels(cam, uv)
        valid[:, v] &= inside_image(cam, uv) & converged
        undistorted[:, v] = np.where(valid[:, v, :, None], und, np.nan)
    return valid, undistorted


def _box_of(points: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = (lo + hi) / 2.0
    scale = max(float(np.max(hi - lo)) / 2.0, MIN_BOX_SCALE_PX)
    return centre, scale


def normalization_box(cam: Camera, undistorted: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, float]:
    """Step 3 for one view: ``(centre, scale)`` from its (T, J, 2) keypoints.

    Centre frame ``T // 2`` first, then the whole window, then the whole image.
    """
    centre_frame = undistorted.shape[0] // 2
    at_centre = undistorted[centre_frame][valid[centre_frame]]
    if at_centre.shape[0] >= MIN_BOX_POINTS:
        return _box_of(at_centre)
    in_window = undistorted[valid]
    if in_window.shape[0] >= MIN_BOX_POINTS:
        return _box_of(in_window)
    return np.array([cam.K[0, 2], cam.K[1, 2]]), max(cam.width, cam.height) / 2.0


def project_onto_lines(x_ref: np.ndarray, lines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 5: closest point on each line (a, b, c) to ``x_ref``; and a non-degenerate flag."""
    a, b, c = lines[..., 0], lines[..., 1], lines[..., 2]
    norm2 = a * a + b * b
    ok = norm2 >= DEGENERATE_LINE_RATIO * (c * c + DEGENERATE_LINE_TINY)
    with np.errstate(invalid="ignore", divide="ignore"):
        dist = (a * x_ref[..., 0] + b * x_ref[..., 1] + c) / np.where(ok, norm2, 1.0)
    projected = x_ref - dist[..., None] * np.stack([a, b], axis=-1)
    return projected, ok


def epipolar_lines(F: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``F @ [x, 1]`` for points (..., 2) -> lines (..., 3)."""
    return x @ F[:, :2].T + F[:, 2]


def cloud_sources(cameras: list[Camera], i: int, max_sources: int | None = None) -> list[int]:
    """Step 6's source views of reference view i, in camera order: every other view, or
    (capped) the ``max_sources`` whose optical axes make the largest angle with i's, by
    the sine (ties: camera order)."""
    others = [j for j in range(len(cameras)) if j != i]
    if max_sources is None or len(others) <= max_sources:
        return others
    axis_i = cameras[i].R[2]
    sine = {j: float(np.linalg.norm(np.cross(axis_i, cameras[j].R[2]))) for j in others}
    kept = sorted(others, key=lambda j: (-sine[j], j))[:max_sources]
    return sorted(kept)


def _cloud_for_reference(
    i: int,
    cameras: list[Camera],
    undistorted: np.ndarray,
    sigma: np.ndarray,
    valid: np.ndarray,
    centres: np.ndarray,
    scales: np.ndarray,
    max_sources: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Steps 4-7 for reference view i: points (T, J, P, F) and mask (T, J, P), P = 1 + sources."""
    n_frames, n_views, n_joints = valid.shape
    others = cloud_sources(cameras, i, max_sources)
    points = np.zeros((n_frames, n_joints, 1 + len(others), NUM_FEATURES))
    mask = np.zeros((n_frames, n_joints, 1 + len(others)))
    ref_valid = valid[:, i]
    x_i = undistorted[:, i]
    sources = [(0, i, x_i, ref_valid)]
    for n, j in enumerate(others, start=1):
        proj, ok = project_onto_lines(x_i, epipolar_lines(fundamental_matrix(cameras[i], cameras[j]), undistorted[:, j]))
        sources.append((n, j, proj, valid[:, j] & ok))
    for n, j, p, ok in sources:
        keep = ok & ref_valid
        features = np.concatenate(
            [
                (p - centres[i]) / scales[i],
                sigma[:, j] / scales[j],
                np.full(p.shape[:-1] + (1,), 1.0 if n == 0 else 0.0),
            ],
            axis=-1,
        )
        points[:, :, n] = np.where(keep[..., None], features, 0.0)
        mask[:, :, n] = keep
    return points, mask


def build_point_clouds(cameras: list[Camera], keypoints: np.ndarray, sigma: np.ndarray,
                       max_sources: int | None = None) -> PointClouds:
    """The compiler input of docs/pointcloud.md for one window.

    ``keypoints``, ``sigma``: (T, V, J, 2) raw pixels, NaN for null; ``max_sources``:
    the cap of step 6 (none: every other view is a source).
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    if keypoints.ndim != 4 or keypoints.shape[-1] != 2 or sigma.shape != keypoints.shape:
        raise ValueError("keypoints and sigma must both be (T, V, J, 2)")
    if keypoints.shape[1] != len(cameras):
        raise ValueError("one camera per view is needed")
    valid, undistorted = keypoint_validity(cameras, keypoints, sigma)
    n_views = len(cameras)
    centres, scales = np.zeros((n_views, 2)), np.zeros(n_views)
    for v, cam in enumerate(cameras):
        centres[v], scales[v] = normalization_box(cam, undistorted[:, v], valid[:, v])
    safe_sigma = np.where(valid[..., None], sigma, 0.0)
    per_view = [_cloud_for_reference(i, cameras, undistorted, safe_sigma, valid, centres, scales, max_sources)
                for i in range(n_views)]
    points = np.stack([p for p, _ in per_view])
    mask = np.stack([m for _, m in per_view])
    return PointClouds(points, mask, centres, scales, undistorted, valid)
