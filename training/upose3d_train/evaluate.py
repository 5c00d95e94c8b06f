"""Evaluation geometry for the training log: weighted DLT and pose errors.

Owns: projection matrices of undistorted pixels, a vectorized confidence-weighted DLT
(rows weighted by ``f / sigma_px``, solved in normalized camera coordinates for
conditioning), and the 2D / 3D error summaries the trainer logs. This is a
training-time yardstick only; the server's estimator is the flow-based MLE in Rust.
"""

from __future__ import annotations

import numpy as np

from .camera import Camera

#: A homogeneous DLT solution with |w| below this is a point at infinity (rejected).
MIN_HOMOGENEOUS_W = 1e-12
#: Views needed to triangulate a point.
MIN_VIEWS = 2
METRES_TO_MM = 1000.0


def normalized_rays(cam: Camera, uv_und: np.ndarray) -> np.ndarray:
    """Undistorted pixels (..., 2) -> normalized camera coordinates (..., 2) (with skew)."""
    K = cam.K
    y = (uv_und[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv_und[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y], axis=-1)


def weighted_dlt(cameras: list[Camera], uv_und: np.ndarray, sigma_px: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate points seen in several views.

    ``uv_und`` (V, ..., 2) undistorted pixels, ``sigma_px`` (V, ..., 2), ``use`` (V, ...)
    bool. Returns ``X`` (..., 3) (NaN where not solvable) and ``ok`` (...) bool.
    """
    n_views = len(cameras)
    shape = uv_und.shape[1:-1]
    rows = []
    counts = np.zeros(shape, dtype=int)
    for v, cam in enumerate(cameras):
        xy = normalized_rays(cam, np.nan_to_num(uv_und[v]))
        focal = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            w = focal / np.mean(sigma_px[v], axis=-1)
        w = np.where(use[v] & np.isfinite(w), w, 0.0)
        counts += use[v]
        P = np.hstack([cam.R, cam.t[:, None]])  # normalized projection [R | t]
        for axis in range(2):
            rows.append(w[..., None] * (xy[..., axis, None] * P[2] - P[axis]))
    A = np.stack(rows, axis=-2).reshape(-1, 2 * n_views, 4)
    _, _, vh = np.linalg.svd(A)
    h = vh[:, -1, :]
    ok = (np.abs(h[:, 3]) > MIN_HOMOGENEOUS_W) & (counts.reshape(-1) >= MIN_VIEWS)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = np.where(ok[:, None], h[:, :3] / h[:, 3:4], np.nan)
    return X.reshape(shape + (3,)), ok.reshape(shape)


def error_summary(errors: list[np.ndarray]) -> dict[str, float]:
    """Mean and median of the finite values of several error arrays."""
    values = np.concatenate([np.asarray(e, dtype=float).reshape(-1) for e in errors]) if errors else np.zeros(0)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "count": 0}
    return {"mean": float(values.mean()), "median": float(np.median(values)), "count": int(values.size)}
