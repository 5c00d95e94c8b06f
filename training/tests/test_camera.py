"""Camera model: distortion formulas, undistortion round trip, epipolar geometry, JSON."""

import json

import numpy as np
import pytest

from upose3d_train import camera as C

ROUND_TRIP_TOL_PX = 1e-6
LENSES = {
    "none": ("none", []),
    "opencv4": ("opencv", [-0.12, 0.03, 0.0007, -0.0004]),
    "opencv5": ("opencv", [-0.28, 0.09, 0.001, -0.0008, -0.015]),
    "opencv8_rational": ("opencv", [0.15, -0.06, -0.0009, 0.0011, 0.012, 0.09, -0.03, 0.008]),
    "fisheye": ("fisheye", [0.06, -0.012, 0.002, -0.0003]),
}


def make_camera(lens="opencv5", skew=2.5, rvec=(0.1, -0.2, 0.05), t=(0.1, 0.2, 3.0), size=(1280, 720)) -> C.Camera:
    model, coeffs = LENSES[lens]
    K = [[1000.0, skew, 640.5], [0.0, 990.0, 359.0], [0.0, 0.0, 1.0]]
    return C.Camera("cam", size[0], size[1], K, C.rodrigues_to_matrix(rvec), t, model, coeffs, units="m")


def image_grid(cam: C.Camera, n: int = 41) -> np.ndarray:
    u = np.linspace(-0.5, cam.width - 0.5, n)
    v = np.linspace(-0.5, cam.height - 0.5, n)
    return np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)


@pytest.mark.parametrize("lens", list(LENSES))
def test_undistort_then_distort_round_trip(lens):
    cam = make_camera(lens)
    raw = image_grid(cam)
    und, ok = C.undistort_pixels(cam, raw)
    assert ok.all()
    assert np.max(np.abs(C.distort_pixels(cam, und) - raw)) < ROUND_TRIP_TOL_PX


@pytest.mark.parametrize("lens", list(LENSES))
def test_project_then_undistort_matches_pinhole(lens, rng):
    cam = make_camera(lens)
    points = rng.uniform([-1.0, -0.6, 0.0], [1.0, 0.6, 1.0], (500, 3))
    raw, front = C.project(cam, points)
    pinhole, _ = C.project_undistorted(cam, points)
    und, ok = C.undistort_pixels(cam, raw)
    assert front.all() and ok.all()
    assert np.max(np.abs(und - pinhole)) < ROUND_TRIP_TOL_PX


def test_opencv_rational_formula_explicit():
    k1, k2, p1, p2, k3, k4, k5, k6 = LENSES["opencv8_rational"][1]
    x, y = 0.3, -0.2
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    expected = [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y]
    got = C.distort_normalized(np.array([x, y]), "opencv", np.array(LENSES["opencv8_rational"][1]))
    assert np.allclose(got, expected, rtol=0, atol=1e-15)


def test_fisheye_formula_explicit():
    k = np.array(LENSES["fisheye"][1])
    x, y = 0.5, 0.25
    r = np.hypot(x, y)
    theta = np.arctan(r)
    theta_d = theta * (1 + k[0] * theta**2 + k[1] * theta**4 + k[2] * theta**6 + k[3] * theta**8)
    got = C.distort_normalized(np.array([x, y]), "fisheye", k)
    assert np.allclose(got, [theta_d / r * x, theta_d / r * y], rtol=0, atol=1e-15)
    assert np.allclose(C.distort_normalized(np.zeros(2), "fisheye", k), 0.0)


def test_pixel_mapping_uses_skew():
    cam = make_camera("none", skew=5.0)
    xy = np.array([0.1, 0.2])
    uv = C.normalized_to_pixels(cam.K, xy)
    assert np.allclose(uv, [1000 * 0.1 + 5.0 * 0.2 + 640.5, 990 * 0.2 + 359.0])
    assert np.allclose(C.pixels_to_normalized(cam.K, uv), xy)


def test_undistortion_flags_non_convergence():
    # Barrel lens: r (1 + k1 r^2 + ...) peaks near r = 1.6 at about 0.99, so a distorted
    # radius of 1.2 (normalized) has no pre-image on the principal branch.
    cam = make_camera("opencv5", skew=0.0)
    beyond_fold = cam.K[0, 2] + 1.2 * cam.K[0, 0]
    bad = np.array([[beyond_fold, cam.K[1, 2]], [np.nan, 3.0], [np.inf, 0.0]])
    _, ok = C.undistort_pixels(cam, bad)
    assert not ok.any()


def test_fisheye_beyond_ninety_degrees_does_not_converge():
    cam = make_camera("fisheye", skew=0.0)
    # theta_d(pi/2) is about 1.72 for these coefficients: a larger radius has no ray.
    uv = np.array([[cam.K[0, 2] + 2.5 * cam.K[0, 0], cam.K[1, 2]]])
    _, ok = C.undistort_pixels(cam, uv)
    assert not ok.any()


def test_behind_camera_is_flagged():
    cam = make_camera("none", rvec=(0, 0, 0), t=(0, 0, 0))
    uv, front = C.project(cam, np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.1, 0.0, 2.0]]))
    assert front.tolist() == [False, False, True]
    assert np.isnan(uv[0]).all() and np.isfinite(uv[2]).all()


def test_inside_image_bounds():
    cam = make_camera("none", size=(100, 50))
    uv = np.array([[-0.5, -0.5], [99.5, 49.5], [-0.51, 10.0], [10.0, 49.51], [np.nan, 1.0]])
    assert C.inside_image(cam, uv).tolist() == [True, True, False, False, False]


@pytest.mark.parametrize("rvec", [(0.0, 0.0, 0.0), (1e-14, 0.0, 0.0), (0.3, -1.2, 0.7), (0.0, np.pi - 1e-9, 0.0), (np.pi / np.sqrt(2), np.pi / np.sqrt(2), 0.0)])
def test_rodrigues_round_trip(rvec):
    R = C.rodrigues_to_matrix(rvec)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.allclose(C.rodrigues_to_matrix(C.matrix_to_rodrigues(R)), R, atol=1e-9)


def _rig(rng, lens_i="opencv5", lens_j="fisheye"):
    cam_i = make_camera(lens_i, rvec=(0.05, 0.4, 0.0), t=(-0.8, 0.1, 3.5))
    cam_j = make_camera(lens_j, skew=-3.0, rvec=(-0.1, -0.5, 0.1), t=(1.0, -0.2, 3.2))
    points = rng.uniform([-0.7, -0.7, -0.5], [0.7, 0.7, 0.5], (200, 3))
    return cam_i, cam_j, points


def test_fundamental_matrix_epipolar_constraint(rng):
    cam_i, cam_j, points = _rig(rng)
    F = C.fundamental_matrix(cam_i, cam_j)
    xi, _ = C.undistort_pixels(cam_i, C.project(cam_i, points)[0])
    xj, _ = C.undistort_pixels(cam_j, C.project(cam_j, points)[0])
    hi, hj = np.c_[xi, np.ones(len(xi))], np.c_[xj, np.ones(len(xj))]
    lines = hj @ F.T  # F x_j
    # Distance (pixels) of x_i to the epipolar line of x_j.
    dist = np.abs(np.sum(hi * lines, axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
    assert dist.max() < 1e-6
    assert np.allclose(C.fundamental_matrix(cam_j, cam_i), F.T)
    assert abs(np.linalg.det(F)) < 1e-12 * np.linalg.norm(F) ** 3


@pytest.mark.parametrize("rotation_format", ["R", "rvec"])
def test_json_round_trip(rotation_format):
    cam = make_camera("opencv8_rational").with_(rotation_format=rotation_format, units="mm")
    obj = json.loads(json.dumps(C.camera_to_json(cam)))
    assert set(obj) == {"name", "width", "height", "K", "distortion", rotation_format, "t", "units"}
    back = C.camera_from_json(obj)
    assert np.allclose(back.R, cam.R, atol=1e-14) and np.array_equal(back.K, cam.K)
    assert np.array_equal(back.t, cam.t) and back.units == "mm"
    assert back.distortion_model == "opencv" and np.array_equal(back.distortion_coefficients, cam.distortion_coefficients)


def test_json_defaults_and_validation():
    base = {"name": "c", "width": 10, "height": 10, "K": [[5, 0, 5], [0, 5, 5], [0, 0, 1]], "t": [0, 0, 0]}
    cam = C.camera_from_json({**base, "R": np.eye(3).tolist()})
    assert cam.distortion_model == "none" and cam.units is None
    with pytest.raises(ValueError):
        C.camera_from_json({**base, "R": np.eye(3).tolist(), "rvec": [0, 0, 0]})
    with pytest.raises(ValueError):
        C.camera_from_json({**base, "rvec": [0, 0, 0], "distortion": {"model": "opencv", "coefficients": [0.1, 0.2, 0.3]}})
    with pytest.raises(ValueError):
        C.camera_from_json({**base, "rvec": [0, 0, 0], "distortion": {"model": "kannala", "coefficients": []}})
    with pytest.raises(ValueError):
        C.camera_from_json({**base, "R": (2 * np.eye(3)).tolist()})
