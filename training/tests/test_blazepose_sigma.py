"""The BlazePose landmark sigma of the reference decoder (docs/blazepose.md section 4).

Only numpy: the functions under test come from training/scripts/convert_blazepose.py,
whose heavy imports (tensorflow, onnxruntime, cv2) happen inside the functions that use them.
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import convert_blazepose as cb  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
COLD, HOT = -30.0, 30.0


def heatmap_with(cells: dict[tuple[int, int], float], channels: int = 1) -> np.ndarray:
    hm = np.full((64, 64, channels), COLD, dtype=np.float32)
    for (row, col), logit in cells.items():
        hm[row, col, 0] = logit
    return hm


def at_cell(col: float, row: float) -> np.ndarray:
    """Normalized crop coordinates inside heatmap cell (col, row)."""
    return np.array([[(col + 0.5) / 64.0, (row + 0.5) / 64.0]])


def test_one_hot_cell_gives_one_cell_variance():
    cov, refined = cb.heatmap_covariance(at_cell(20, 10), heatmap_with({(10, 20): HOT}))
    assert refined.tolist() == [True]
    np.testing.assert_allclose(cov[0], 16.0 / 12.0 * np.eye(2), atol=1e-9)


def test_two_cells_give_their_spread_and_correlation():
    # Equal weight at (col 20, row 10) and (col 22, row 12): var_c = var_r = cov_cr = 1 cell².
    cov, refined = cb.heatmap_covariance(at_cell(21, 11), heatmap_with({(10, 20): HOT, (12, 22): HOT}))
    assert refined[0]
    np.testing.assert_allclose(cov[0], 16.0 * (np.ones((2, 2)) + np.eye(2) / 12.0), atol=1e-9)


def test_window_is_the_refinement_window_of_the_unrefined_point():
    # A hot cell 4 columns away lies outside the 7x7 window around the point.
    cov, refined = cb.heatmap_covariance(at_cell(20, 10), heatmap_with({(10, 20): HOT, (10, 24): HOT}))
    assert refined[0]
    np.testing.assert_allclose(cov[0], 16.0 / 12.0 * np.eye(2), atol=1e-9)


@pytest.mark.parametrize(
    "xy, cells",
    [
        (at_cell(20, 10), {(10, 20): -1e-3}),  # max confidence just below 0.5
        (np.array([[-0.1, 0.5]]), {(32, 0): HOT}),  # left of the heatmap
        (np.array([[0.5, 1.0]]), {(63, 32): HOT}),  # row 64: below the heatmap
    ],
)
def test_unrefined_points_get_the_window_size(xy, cells):
    cov, refined = cb.heatmap_covariance(xy, heatmap_with(cells))
    assert not refined[0]
    np.testing.assert_array_equal(cov[0], 784.0 * np.eye(2))
    assert cb.unrefined_sigma_crop_px() == 28.0


def test_truncation_toward_zero_keeps_points_just_left_of_the_crop():
    cov, refined = cb.heatmap_covariance(np.array([[-0.5 / 64.0, 10.5 / 64.0]]), heatmap_with({(10, 0): HOT}))
    assert refined[0]
    np.testing.assert_allclose(cov[0], 16.0 / 12.0 * np.eye(2), atol=1e-9)


def test_refined_flag_matches_refine_from_heatmap():
    rng = np.random.default_rng(3)
    hm = rng.normal(-2.0, 2.5, (64, 64, 39)).astype(np.float32)
    xy = rng.uniform(-0.05, 1.05, (39, 2))
    _, refined = cb.heatmap_covariance(xy, hm)
    moved = np.any(cb.refine_from_heatmap(xy, hm) != xy, axis=1)
    assert refined.any() and not refined.all()
    np.testing.assert_array_equal(refined, moved)


def test_calibration_and_projection_to_the_image():
    cov_crop = np.array([[[4.0, 1.0], [1.0, 9.0]], [[4.0, 1.0], [1.0, 9.0]]])
    vis = np.array([1.0, 0.01])
    cal = {"scale": 0.5, "floor_crop_px": 2.0, "visibility_exponent": 0.25}
    got = cb.calibrated_covariance(cov_crop, vis, cal)
    base = 0.25 * cov_crop[0] + 4.0 * np.eye(2)
    np.testing.assert_allclose(got[0], base)
    np.testing.assert_allclose(got[1], base * 0.05**-0.5)  # visibility floored at 0.05
    # 90-degree ROI rotation swaps the axes; size 512 doubles sigma.
    img = cb.covariance_to_image(got, (100.0, 200.0, 512.0, 512.0, math.pi / 2))
    np.testing.assert_allclose(cb.axis_sigma(img)[0], 2.0 * np.sqrt([base[1, 1], base[0, 0]]))
    np.testing.assert_allclose(img[0, 0, 1], -4.0 * base[0, 1], atol=1e-12)


def test_sigma_file_matches_the_reference_constants():
    path = REPO / "models" / "blazepose-landmark-full.sigma.json"
    doc = json.loads(path.read_text())
    assert doc["format"] == "upose3d-sigma-calibration/1"
    assert doc["heatmap_kernel"] == cb.HEATMAP_REFINEMENT["kernel_size"]
    assert doc["unrefined_sigma_crop_px"] == cb.unrefined_sigma_crop_px()
    assert doc["visibility_floor"] == cb.SIGMA_VISIBILITY_FLOOR
    assert doc["scale"] > 0 and doc["floor_crop_px"] >= 0 and doc["visibility_exponent"] >= 0


def test_golden_sigma_is_consistent_with_the_calibration():
    """sigma² = (size/256)² max(vis, 0.05)^(−2e) (scale² diag(R Σ Rᵀ) + floor²) and
    sigma_heatmap² = (size/256)² diag(R Σ Rᵀ): with floor and exponent known, sigma follows
    from sigma_heatmap alone."""
    golden = json.loads((REPO / "tests" / "fixtures" / "blazepose" / "golden.json").read_text())
    cal = golden["calibration"]
    for entry in golden["images"] + [golden["tracking"]]:
        a2 = (entry["roi"]["size"] / 256.0) ** 2
        hs = np.array(entry["sigma_heatmap"])
        vis = np.maximum(np.array(entry["visibility"]), cal["visibility_floor"])
        f = vis ** (-2.0 * cal["visibility_exponent"])
        expect = np.sqrt(f[:, None] * (cal["scale"] ** 2 * hs**2 + a2 * cal["floor_crop_px"] ** 2))
        np.testing.assert_allclose(np.array(entry["sigma"]), expect, rtol=1e-12)
        unrefined = ~np.array(entry["refined"])
        np.testing.assert_allclose(hs[unrefined], 28.0 * entry["roi"]["size"] / 256.0, rtol=1e-12)
