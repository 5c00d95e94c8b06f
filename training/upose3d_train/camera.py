"""Pinhole camera with lens distortion: the DESIGN.md camera model, in numpy.

Owns: the ``Camera`` type and its JSON form (DESIGN.md camera object), Rodrigues
conversions, projection of world points to raw (distorted) pixels, undistortion of
raw pixels to undistorted pixels, and the fundamental matrix between two cameras.

Conventions (DESIGN.md "Conventions"):

- ``x_cam = R @ X_world + t``; ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; pixel
  (0, 0) is the centre of the top-left pixel.
- Distortion acts on normalized camera coordinates ``(x, y) = (X/Z, Y/Z)``:
  ``none``; ``opencv`` = [k1, k2, p1, p2, k3 (, k4, k5, k6)] (OpenCV, rational model
  included); ``fisheye`` = [k1, k2, k3, k4] (cv2.fisheye: ``theta = atan(r)``,
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``).
- Undistortion inverts the distortion by Newton's method started at the distorted
  point (see ``undistort_normalized`` for the exact convergence rule, which
  docs/pointcloud.md makes part of keypoint validity).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

DISTORTION_MODELS = ("none", "opencv", "fisheye")
OPENCV_COEFF_COUNTS = (4, 5, 8)
OPENCV_FULL_COEFFS = 8
FISHEYE_COEFF_COUNT = 4

#: Convergence tolerance of undistortion: max-norm residual in normalized coordinates.
UNDISTORT_TOL = 1e-12
#: Newton iterations before undistortion gives up (flag ``converged = False``).
UNDISTORT_MAX_ITER = 100
#: Halvings of a Newton step tried when it does not reduce the residual.
UNDISTORT_MAX_BACKTRACK = 30
#: Rotation angle below which Rodrigues formulas use their series expansion.
SMALL_ANGLE = 1e-12
#: |det J| below which a Newton step falls back to a fixed-point step.
SINGULAR_DET = 1e-300
#: Largest ray angle (rad) the fisheye inversion iterates on (just below pi/2).
FISHEYE_MAX_THETA = np.nextafter(np.pi / 2, 0.0)


@dataclass(frozen=True)
class Camera:
    """A calibrated camera (DESIGN.md camera object)."""

    name: str
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) world -> camera
    t: np.ndarray  # (3,)
    distortion_model: str = "none"
    distortion_coefficients: np.ndarray = field(default_factory=lambda: np.zeros(0))
    units: str | None = None
    rotation_format: str = "R"  # how to_json writes the rotation: "R" or "rvec"

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", _as_matrix(self.K, "K"))
        object.__setattr__(self, "R", _as_matrix(self.R, "R"))
        object.__setattr__(self, "t", _as_vector(self.t, 3, "t"))
        coeffs = np.asarray(self.distortion_coefficients, dtype=np.float64).reshape(-1)
        object.__setattr__(self, "distortion_coefficients", coeffs)
        _check_distortion(self.distortion_model, coeffs)
        if self.rotation_format not in ("R", "rvec"):
            raise ValueError(f"rotation_format must be 'R' or 'rvec', got {self.rotation_format!r}")
        if not (self.width > 0 and self.height > 0):
            raise ValueError("width and height must be positive")
        if self.K[2, 0] != 0 or self.K[2, 1] != 0 or self.K[2, 2] != 1 or self.K[1, 0] != 0:
            raise ValueError("K must be upper triangular with K[2,2] = 1")
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-6) or np.linalg.det(self.R) <= 0:
            raise ValueError("R must be a rotation matrix")

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    def with_(self, **changes) -> "Camera":
        return replace(self, **changes)


# --------------------------------------------------------------------------- validation


def _as_matrix(value, name: str) -> np.ndarray:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"{name} must be a finite 3x3 matrix")
    return m


def _as_vector(value, size: int, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (size,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be {size} finite numbers")
    return v


def _check_distortion(model: str, coeffs: np.ndarray) -> None:
    if model not in DISTORTION_MODELS:
        raise ValueError(f"unknown distortion model {model!r}")
    if not np.all(np.isfinite(coeffs)):
        raise ValueError("distortion coefficients must be finite")
    if model == "none" and coeffs.size and np.any(coeffs != 0):
        raise ValueError("distortion model 'none' takes no coefficients")
    if model == "opencv" and coeffs.size not in OPENCV_COEFF_COUNTS:
        raise ValueError(f"opencv distortion takes {OPENCV_COEFF_COUNTS} coefficients, got {coeffs.size}")
    if model == "fisheye" and coeffs.size != FISHEYE_COEFF_COUNT:
        raise ValueError(f"fisheye distortion takes {FISHEYE_COEFF_COUNT} coefficients, got {coeffs.size}")


# --------------------------------------------------------------------------- Rodrigues


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]_x`` with ``[v]_x @ w = v x w``."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rodrigues_to_matrix(rvec) -> np.ndarray:
    """Rotation matrix of a Rodrigues (axis * angle) vector."""
    r = _as_vector(rvec, 3, "rvec")
    theta = np.linalg.norm(r)
    if theta < SMALL_ANGLE:
        return np.eye(3) + skew(r)
    k = skew(r / theta)
    return np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def matrix_to_rodrigues(R) -> np.ndarray:
    """Rodrigues vector of a rotation matrix (angle in [0, pi])."""
    R = _as_matrix(R, "R")
    cos_theta = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    axis_sin = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if theta < SMALL_ANGLE:
        return axis_sin
    if np.pi - theta > 1e-6:
        return axis_sin / np.sin(theta) * theta
    # Near pi: axis from the symmetric part, R = 2 a a^T - I.
    sym = (R + np.eye(3)) / 2.0
    col = int(np.argmax(np.diag(sym)))
    axis = sym[:, col] / np.sqrt(sym[col, col])
    if axis @ axis_sin < 0:
        axis = -axis
    return axis / np.linalg.norm(axis) * theta


# --------------------------------------------------------------------------- distortion


def _opencv_coeffs(coeffs: np.ndarray) -> np.ndarray:
    full = np.zeros(OPENCV_FULL_COEFFS)
    full[: coeffs.size] = coeffs
    # Layout [k1, k2, p1, p2, k3, k4, k5, k6].
    return full


def _opencv_distort(xy: np.ndarray, coeffs: np.ndarray, with_jacobian: bool = False):
    k1, k2, p1, p2, k3, k4, k5, k6 = _opencv_coeffs(coeffs)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = num / den
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    out = np.stack([xd, yd], axis=-1)
    if not with_jacobian:
        return out
    dnum = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    dden = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
    dradial = (dnum * den - num * dden) / (den * den)  # d radial / d r2
    jac = np.empty(xy.shape[:-1] + (2, 2))
    jac[..., 0, 0] = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
    jac[..., 0, 1] = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    jac[..., 1, 0] = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    jac[..., 1, 1] = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
    return out, jac


def _fisheye_theta_d(theta: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``theta_d(theta)`` and its derivative."""
    k1, k2, k3, k4 = coeffs
    t2 = theta * theta
    poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    dpoly = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    return theta * poly, dpoly


def _fisheye_distort(xy: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    r = np.hypot(xy[..., 0], xy[..., 1])
    theta = np.arctan(r)
    theta_d, _ = _fisheye_theta_d(theta, coeffs)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(r > 0, theta_d / np.where(r > 0, r, 1.0), 1.0)
    return xy * scale[..., None]


def distort_normalized(xy: np.ndarray, model: str, coeffs: np.ndarray) -> np.ndarray:
    """Apply lens distortion to normalized camera coordinates (..., 2)."""
    xy = np.asarray(xy, dtype=np.float64)
    if model == "none":
        return xy.copy()
    if model == "opencv":
        return _opencv_distort(xy, coeffs)
    if model == "fisheye":
        return _fisheye_distort(xy, coeffs)
    raise ValueError(f"unknown distortion model {model!r}")


def _undistort_opencv(target: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Damped Newton on ``distort(x) = target``; returns (x, converged)."""
    x = target.copy()
    residual = _opencv_distort(x, coeffs) - target
    res_norm = np.max(np.abs(residual), axis=-1)
    stuck = np.zeros(x.shape[0], dtype=bool)
    for _ in range(UNDISTORT_MAX_ITER):
        active = np.isfinite(res_norm) & (res_norm > UNDISTORT_TOL) & ~stuck
        if not active.any():
            break
        _, jac = _opencv_distort(x[active], coeffs, with_jacobian=True)
        with np.errstate(all="ignore"):
            step = -np.linalg.solve(_safe_jacobian(jac), residual[active][..., None])[..., 0]
        x_a, res_a, norm_a, improved = _backtrack(x[active], step, residual[active], res_norm[active], target[active], coeffs)
        x[active], residual[active], res_norm[active] = x_a, res_a, norm_a
        stuck[np.flatnonzero(active)[~improved]] = True
    converged = np.isfinite(res_norm) & (res_norm <= UNDISTORT_TOL) & _on_principal_branch(x, coeffs)
    return x, converged


def _on_principal_branch(x: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """Radial factor > 0 and Jacobian determinant > 0 (no fold-over, no point reflection)."""
    k1, k2, _, _, k3, k4, k5, k6 = _opencv_coeffs(coeffs)
    r2 = np.sum(x * x, axis=-1)
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    _, jac = _opencv_distort(x, coeffs, with_jacobian=True)
    return (radial > 0) & (np.linalg.det(jac) > 0)


def _safe_jacobian(jac: np.ndarray) -> np.ndarray:
    """Replace singular/non-finite Jacobians by the identity (a plain fixed-point step)."""
    det = np.linalg.det(jac)
    bad = ~np.isfinite(det) | (np.abs(det) < SINGULAR_DET)
    if bad.any():
        jac = jac.copy()
        jac[bad] = np.eye(2)
    return jac


def _backtrack(x, step, residual, res_norm, target, coeffs):
    """Halve each point's step until it lowers the max-norm residual.

    Returns the new (x, residual, res_norm) and which points improved; a point with no
    improving step keeps its x.
    """
    x, residual, res_norm = x.copy(), residual.copy(), res_norm.copy()
    improved = np.zeros(x.shape[0], dtype=bool)
    scale = 1.0
    for _ in range(UNDISTORT_MAX_BACKTRACK):
        pending = np.flatnonzero(~improved)
        if pending.size == 0:
            break
        trial = x[pending] + scale * step[pending]
        with np.errstate(all="ignore"):
            trial_res = _opencv_distort(trial, coeffs) - target[pending]
        trial_norm = np.max(np.abs(trial_res), axis=-1)
        better = np.isfinite(trial_norm) & (trial_norm < res_norm[pending])
        idx = pending[better]
        x[idx], residual[idx], res_norm[idx] = trial[better], trial_res[better], trial_norm[better]
        improved[idx] = True
        scale *= 0.5
    return x, residual, res_norm, improved


def _undistort_fisheye(target: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Newton on ``theta_d(theta) = |target|`` for theta in [0, pi/2)."""
    theta_d_target = np.hypot(target[..., 0], target[..., 1])
    theta = np.minimum(theta_d_target, FISHEYE_MAX_THETA)
    for _ in range(UNDISTORT_MAX_ITER):
        value, slope = _fisheye_theta_d(theta, coeffs)
        residual = value - theta_d_target
        active = np.abs(residual) > UNDISTORT_TOL
        if not active.any():
            break
        with np.errstate(all="ignore"):
            step = np.where(slope > 0, -residual / slope, 0.0)
        theta = np.where(active, np.clip(theta + step, 0.0, FISHEYE_MAX_THETA), theta)
    value, slope = _fisheye_theta_d(theta, coeffs)
    r = np.tan(theta)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(theta_d_target > 0, r / np.where(theta_d_target > 0, theta_d_target, 1.0), 1.0)
    xy = target * scale[..., None]
    # Residual in normalized distorted coordinates: the direction is kept exactly, so
    # |distort(xy) - target| = |theta_d(theta) - |target||.
    converged = (
        np.isfinite(value)
        & (np.abs(value - theta_d_target) <= UNDISTORT_TOL)
        & (theta >= 0)
        & (theta < np.pi / 2)
        & (slope > 0)
    )
    return xy, converged


def undistort_normalized(xy_d: np.ndarray, model: str, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert the distortion: normalized distorted (..., 2) -> normalized undistorted.

    Returns ``(xy, converged)``. Rule (also docs/pointcloud.md, step 2):

    - opencv: Newton's method from ``x = x_d``, each step halved (up to 30 times) until
      it lowers the max-norm residual ``|distort(x) - x_d|_inf``, at most 100 steps.
      Converged when the residual is <= 1e-12 and, at the solution, the radial factor
      ``(1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)`` and the
      determinant of the distortion's Jacobian are both > 0 (not a folded branch).
    - fisheye: Newton on ``theta_d(theta) = |x_d|`` from ``theta = |x_d|``, at most 100
      steps; converged when ``|theta_d(theta) - |x_d|| <= 1e-12``,
      ``0 <= theta < pi/2`` and ``theta_d'(theta) > 0``. Then ``x = x_d tan(theta) / |x_d|``.
    - none: identity, always converged.
    Non-finite input never converges.
    """
    xy_d = np.asarray(xy_d, dtype=np.float64)
    shape = xy_d.shape
    flat = xy_d.reshape(-1, 2)
    finite = np.all(np.isfinite(flat), axis=-1)
    out = np.full_like(flat, np.nan)
    converged = np.zeros(flat.shape[0], dtype=bool)
    if model == "none":
        out[finite], converged[finite] = flat[finite], True
    elif model == "opencv":
        out[finite], converged[finite] = _undistort_opencv(flat[finite], coeffs)
    elif model == "fisheye":
        out[finite], converged[finite] = _undistort_fisheye(flat[finite], coeffs)
    else:
        raise ValueError(f"unknown distortion model {model!r}")
    return out.reshape(shape), converged.reshape(shape[:-1])


# --------------------------------------------------------------------------- pixels


def normalized_to_pixels(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``K @ [x, y, 1]`` for normalized points (..., 2)."""
    x, y = xy[..., 0], xy[..., 1]
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    return np.stack([u, v], axis=-1)


def pixels_to_normalized(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``K^-1 @ [u, v, 1]`` for pixels (..., 2)."""
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y], axis=-1)


def world_to_camera(cam: Camera, points: np.ndarray) -> np.ndarray:
    """Camera coordinates (..., 3) of world points (..., 3)."""
    return np.asarray(points, dtype=np.float64) @ cam.R.T + cam.t


def project(cam: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (..., 3) -> raw (distorted) pixels (..., 2) and an in-front flag.

    Points at or behind the camera plane (Z <= 0) get NaN pixels and flag False.
    """
    pc = world_to_camera(cam, points)
    in_front = pc[..., 2] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pc[..., :2] / np.where(in_front, pc[..., 2], np.nan)[..., None]
    uv = normalized_to_pixels(cam.K, distort_normalized(xy, cam.distortion_model, cam.distortion_coefficients))
    return uv, in_front


def project_undistorted(cam: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points -> undistorted pixels (pinhole ``K [x, y, 1]``), with in-front flag."""
    pc = world_to_camera(cam, points)
    in_front = pc[..., 2] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pc[..., :2] / np.where(in_front, pc[..., 2], np.nan)[..., None]
    return normalized_to_pixels(cam.K, xy), in_front


def undistort_pixels(cam: Camera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raw pixels (..., 2) -> undistorted pixels ``K undistort(K^-1 uv)`` and converged flag."""
    xy_d = pixels_to_normalized(cam.K, np.asarray(uv, dtype=np.float64))
    xy, converged = undistort_normalized(xy_d, cam.distortion_model, cam.distortion_coefficients)
    return normalized_to_pixels(cam.K, xy), converged


def distort_pixels(cam: Camera, uv_und: np.ndarray) -> np.ndarray:
    """Undistorted pixels -> raw pixels (the inverse of ``undistort_pixels``)."""
    xy = pixels_to_normalized(cam.K, np.asarray(uv_und, dtype=np.float64))
    return normalized_to_pixels(cam.K, distort_normalized(xy, cam.distortion_model, cam.distortion_coefficients))


def inside_image(cam: Camera, uv: np.ndarray) -> np.ndarray:
    """``-0.5 <= u <= width - 0.5`` and ``-0.5 <= v <= height - 0.5`` (NaN is outside)."""
    u, v = uv[..., 0], uv[..., 1]
    return (u >= -0.5) & (u <= cam.width - 0.5) & (v >= -0.5) & (v <= cam.height - 0.5)


# --------------------------------------------------------------------------- epipolar


def fundamental_matrix(cam_i: Camera, cam_j: Camera) -> np.ndarray:
    """``F_ij = K_i^-T [t_ij]_x R_ij K_j^-1`` so that ``x_i^T F_ij x_j = 0``.

    ``R_ij = R_i R_j^T`` and ``t_ij = t_i - R_ij t_j`` map camera-j coordinates to
    camera-i coordinates; points are undistorted homogeneous pixels.
    """
    r_ij = cam_i.R @ cam_j.R.T
    t_ij = cam_i.t - r_ij @ cam_j.t
    essential = skew(t_ij) @ r_ij
    return np.linalg.inv(cam_i.K).T @ essential @ np.linalg.inv(cam_j.K)


# --------------------------------------------------------------------------- JSON


def camera_from_json(obj: dict) -> Camera:
    """Build a Camera from a DESIGN.md camera object (``R`` or ``rvec``)."""
    if ("R" in obj) == ("rvec" in obj):
        raise ValueError("camera needs exactly one of 'R' and 'rvec'")
    if "rvec" in obj:
        R, fmt = rodrigues_to_matrix(obj["rvec"]), "rvec"
    else:
        R, fmt = obj["R"], "R"
    distortion = obj.get("distortion") or {"model": "none", "coefficients": []}
    return Camera(
        name=str(obj["name"]),
        width=int(obj["width"]),
        height=int(obj["height"]),
        K=obj["K"],
        R=R,
        t=obj["t"],
        distortion_model=str(distortion.get("model", "none")),
        distortion_coefficients=np.asarray(distortion.get("coefficients", []), dtype=np.float64),
        units=obj.get("units"),
        rotation_format=fmt,
    )


def camera_to_json(cam: Camera) -> dict:
    """The DESIGN.md camera object of a Camera (full float64 precision)."""
    obj = {
        "name": cam.name,
        "width": int(cam.width),
        "height": int(cam.height),
        "K": cam.K.tolist(),
        "distortion": {"model": cam.distortion_model, "coefficients": cam.distortion_coefficients.tolist()},
    }
    if cam.rotation_format == "rvec":
        obj["rvec"] = matrix_to_rodrigues(cam.R).tolist()
    else:
        obj["R"] = cam.R.tolist()
    obj["t"] = cam.t.tolist()
    if cam.units is not None:
        obj["units"] = cam.units
    return obj
