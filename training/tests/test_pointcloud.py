"""Point clouds (docs/pointcloud.md): geometry, masks, normalization, golden file."""

import json

import numpy as np
import pytest

from upose3d_train import camera as C, golden, paths, pointcloud as P, synth
from upose3d_train.tolerance import F64_REORDER_ATOL, F64_REORDER_RTOL, assert_nested_close, compare_nested, perturbed

GOLDEN_PATH = paths.fixtures_dir() / "pointcloud_golden.json"
GOLDEN_MAX_BYTES = 300 * 1024
T, J = 3, 6


def rig(rng, n_views=4):
    lenses = [("opencv", [-0.2, 0.05, 0.001, -0.0005, -0.01]), ("fisheye", [0.04, -0.01, 0.001, 0.0]), ("none", []),
              ("opencv", [0.1, -0.03, 0.0, 0.0008, 0.0, 0.05, 0.0, 0.0])]  # fmt: skip
    cams = []
    for v in range(n_views):
        yaw = 2 * np.pi * v / n_views + 0.3
        centre = np.array([4 * np.cos(yaw), 4 * np.sin(yaw), 1.5 + 0.2 * v])
        R = synth.look_at(centre, np.array([0.0, 0.0, 1.0]))
        K = [[900.0 + 50 * v, 2.0 * v, 640.0 + 5 * v], [0.0, 905.0 + 50 * v, 360.0 - 3 * v], [0.0, 0.0, 1.0]]
        model, coeffs = lenses[v % len(lenses)]
        cams.append(C.Camera(f"c{v}", 1280, 720, K, R, -R @ centre, model, coeffs))
    return cams


def perfect_observations(rng, cams):
    points3d = rng.uniform([-0.4, -0.4, 0.1], [0.4, 0.4, 1.8], (T, J, 3))
    kp = np.stack([C.project(c, points3d)[0] for c in cams], axis=1)
    sigma = rng.uniform(1.0, 4.0, kp.shape)
    return points3d, kp, sigma


def test_perfect_point_projects_onto_itself(rng):
    cams = rig(rng)
    _, kp, sigma = perfect_observations(rng, cams)
    pc = P.build_point_clouds(cams, kp, sigma)
    assert pc.valid.all() and pc.mask.all()
    xy = pc.points[..., :2]
    assert np.max(np.abs(xy - xy[..., :1, :])) < 1e-8  # every point equals the reference
    # ...and point 0 is the undistorted keypoint in view i's normalized frame.
    for i in range(len(cams)):
        und, _ = C.undistort_pixels(cams[i], kp[:, i])
        assert np.allclose(pc.to_pixels(i, xy[i, :, :, 0]), und, atol=1e-9)


def test_capped_clouds_keep_the_steepest_views_unchanged(rng):
    cams = rig(rng, n_views=9)
    _, kp, sigma = perfect_observations(rng, cams)
    full = P.build_point_clouds(cams, kp, sigma)
    capped = P.build_point_clouds(cams, kp, sigma, max_sources=3)
    assert capped.points.shape == full.points.shape[:3] + (4, P.NUM_FEATURES)
    for i in range(len(cams)):
        kept = P.cloud_sources(cams, i, 3)
        others = [j for j in range(len(cams)) if j != i]
        sine = {j: np.linalg.norm(np.cross(cams[i].R[2], cams[j].R[2])) for j in others}
        assert len(kept) == 3 and kept == sorted(kept) and i not in kept
        assert min(sine[j] for j in kept) >= max(sine[j] for j in others if j not in kept) - 1e-12
        columns = [0] + [others.index(j) + 1 for j in kept]
        assert np.array_equal(capped.points[i], full.points[i][:, :, columns])
        assert np.array_equal(capped.mask[i], full.mask[i][:, :, columns])
    same = P.build_point_clouds(cams, kp, sigma, max_sources=8)
    assert np.array_equal(same.points, full.points)


def test_features_sigma_and_reference_flag(rng):
    cams = rig(rng)
    _, kp, sigma = perfect_observations(rng, cams)
    pc = P.build_point_clouds(cams, kp, sigma)
    for i in range(len(cams)):
        others = [j for j in range(len(cams)) if j != i]
        assert np.all(pc.points[i, ..., 0, 4] == 1) and np.all(pc.points[i, ..., 1:, 4] == 0)
        assert np.allclose(pc.points[i, ..., 0, 2:4], sigma[:, i] / pc.scale[i])
        for n, j in enumerate(others, start=1):
            assert np.allclose(pc.points[i, ..., n, 2:4], sigma[:, j] / pc.scale[j])


def test_masks(rng):
    cams = rig(rng)
    _, kp, sigma = perfect_observations(rng, cams)
    kp[1, 0, 2] = np.nan  # view 0, joint 2 missing at frame 1
    kp[0, 2, 3] = [cams[2].width + 10.0, 100.0]  # view 2, joint 3 outside the image
    sigma[2, 3, 4] = [0.0, 1.0]  # view 3, joint 4: zero sigma
    pc = P.build_point_clouds(cams, kp, sigma)
    assert not pc.valid[1, 0, 2] and not pc.valid[0, 2, 3] and not pc.valid[2, 3, 4]
    assert np.all(pc.mask[0, 1, 2] == 0)  # reference missing: whole cloud masked
    assert pc.mask[1, 1, 2, 1] == 0 and pc.mask[1, 1, 2].sum() == 3  # ref 1: slot of view 0
    assert pc.mask[0, 0, 3, 2] == 0 and pc.mask[1, 0, 3, 2] == 0 and pc.mask[3, 0, 3, 3] == 0
    assert np.all(pc.mask[2, 0, 3] == 0)
    assert pc.mask[0, 2, 4, 3] == 0 and np.all(pc.mask[3, 2, 4] == 0)
    assert np.all(pc.points[pc.mask == 0] == 0)
    assert pc.mask.sum() == pc.mask.size - 3 * 4 - 3 * 3


def test_normalization_box_rules():
    cam = C.Camera("c", 640, 480, [[500, 0, 300], [0, 500, 250], [0, 0, 1]], np.eye(3), [0, 0, 1])
    und = np.full((3, 4, 2), np.nan)
    valid = np.zeros((3, 4), dtype=bool)
    # Whole image when nothing is valid.
    centre, scale = P.normalization_box(cam, und, valid)
    assert np.allclose(centre, [300, 250]) and scale == 320
    # Whole window when the centre frame has fewer than two valid keypoints.
    und[0, 0], und[2, 1], und[1, 2] = [10, 20], [110, 60], [50, 50]
    valid[0, 0] = valid[2, 1] = valid[1, 2] = True
    centre, scale = P.normalization_box(cam, und, valid)
    assert np.allclose(centre, [60, 40]) and scale == 50
    # Centre frame (T // 2) when it has two; the floor applies to a point-like box.
    und[1, 3], valid[1, 3] = [50.5, 50.0], True
    centre, scale = P.normalization_box(cam, und, valid)
    assert np.allclose(centre, [50.25, 50]) and scale == P.MIN_BOX_SCALE_PX


def test_degenerate_line_is_masked():
    x_ref = np.array([[1.0, 2.0]])
    _, ok = P.project_onto_lines(x_ref, np.array([[1e-9, 0.0, 1.0]]))
    assert not ok[0]
    p, ok = P.project_onto_lines(x_ref, np.array([[0.0, 1.0, -5.0]]))  # the line y = 5
    assert ok[0] and np.allclose(p, [[1.0, 5.0]])


def _reference_clouds(cams, kp, sigma):
    """Per-point loop straight from the spec, as an independent check."""
    n_t, n_v, n_j, _ = kp.shape
    valid, und = P.keypoint_validity(cams, kp, sigma)
    boxes = [P.normalization_box(c, und[:, v], valid[:, v]) for v, c in enumerate(cams)]
    points = np.zeros((n_v, n_t, n_j, n_v, 5))
    mask = np.zeros((n_v, n_t, n_j, n_v))
    for i in range(n_v):
        ci, si = boxes[i]
        for t in range(n_t):
            for k in range(n_j):
                if not valid[t, i, k]:
                    continue
                xi = und[t, i, k]
                points[i, t, k, 0] = [*((xi - ci) / si), *(sigma[t, i, k] / si), 1.0]
                mask[i, t, k, 0] = 1
                for n, j in enumerate([j for j in range(n_v) if j != i], start=1):
                    if not valid[t, j, k]:
                        continue
                    a, b, c = C.fundamental_matrix(cams[i], cams[j]) @ np.array([*und[t, j, k], 1.0])
                    if a * a + b * b < 1e-12 * (c * c + 1e-300):
                        continue
                    p = xi - (a * xi[0] + b * xi[1] + c) / (a * a + b * b) * np.array([a, b])
                    points[i, t, k, n] = [*((p - ci) / si), *(sigma[t, j, k] / boxes[j][1]), 0.0]
                    mask[i, t, k, n] = 1
    return points, mask


def test_matches_reference_loop_on_synthetic_samples(rng):
    cfg = synth.SynthConfig(window=3)
    window = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 1.8], (3, 8, 3))
    for _ in range(5):
        s = synth.make_sample(rng, window, cfg, names=[f"j{k}" for k in range(8)])
        pc = s.point_clouds()
        points, mask = _reference_clouds(s.cameras, s.keypoints, s.sigma)
        assert np.array_equal(pc.mask, mask)
        assert np.allclose(pc.points, points, rtol=1e-12, atol=1e-12)


def test_input_validation(rng):
    cams = rig(rng, 2)
    with pytest.raises(ValueError):
        P.build_point_clouds(cams, np.zeros((1, 3, 2, 2)), np.ones((1, 3, 2, 2)))
    with pytest.raises(ValueError):
        P.build_point_clouds(cams, np.zeros((1, 2, 2, 2)), np.ones((1, 2, 2)))


# --------------------------------------------------------------------------- golden file


def test_golden_file_is_current_and_small():
    assert GOLDEN_PATH.exists(), "run training/scripts/export_pointcloud_golden.py"
    assert GOLDEN_PATH.stat().st_size < GOLDEN_MAX_BYTES
    on_disk = json.loads(GOLDEN_PATH.read_text())
    fresh = json.loads(json.dumps(golden.golden_document()))
    # "Current" = same structure, names, ints and masks exactly; float64 values within the
    # reordered-float64 tolerance (1e-12 relative + 1e-12 absolute, upose3d_train.tolerance):
    # another CPU's SIMD sin/cos/arctan and BLAS kernels change the last bits (measured
    # <= 4e-14 with NumPy's AVX2 loops and OpenBLAS's Haswell kernel disabled), while any
    # change to the rules or the cases moves values by far more.
    result = compare_nested(fresh, on_disk, rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL)
    assert result.ok, "golden file is stale: rerun training/scripts/export_pointcloud_golden.py\n" + result.message()


def _golden_leaf_paths(doc):
    """A few float leaves of the golden: an input pixel, a camera translation (mm), an expected
    point feature (normalised), a centre (pixels) and a scale."""
    case = doc["cases"][2]  # four views, mm, rvec: the largest magnitudes
    return [
        ("cases", 2, "keypoints", 0, 0, 0, 0),
        ("cases", 2, "cameras", 1, "t", 0),
        ("cases", 0, "expected", "points", 0, 0, 1, 1, 0),
        ("cases", 2, "expected", "centre", 0, 1),
        ("cases", 2, "expected", "scale", len(case["expected"]["scale"]) - 1),
    ]


@pytest.mark.parametrize("leaf", range(5))
def test_golden_comparison_catches_a_value_off_by_ten_tolerances(leaf):
    """The tolerance keeps the test's power: one value moved by 10x its tolerance is stale."""
    on_disk = json.loads(GOLDEN_PATH.read_text())
    path = _golden_leaf_paths(on_disk)[leaf]
    bad = perturbed(on_disk, path, 10.0, rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL)
    result = compare_nested(bad, on_disk, rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL)
    assert not result.ok and len(result.offences) == 1
    assert result.offences[0].ratio == pytest.approx(10.0, rel=1e-3)
    assert "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in path) in result.offences[0].path
    # ...and a flipped mask entry (an int-valued float 1.0 -> 0.0) or a renamed joint is too.
    flipped = json.loads(GOLDEN_PATH.read_text())
    mask = flipped["cases"][0]["expected"]["mask"][0][0][0]
    mask[1] = 1.0 - mask[1]
    assert not compare_nested(flipped, on_disk, rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL).ok
    renamed = json.loads(GOLDEN_PATH.read_text())
    renamed["cases"][0]["joints"][0] = "head"
    assert not compare_nested(renamed, on_disk, rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL).ok


def test_golden_cases_cover_the_rules():
    doc = json.loads(GOLDEN_PATH.read_text())
    assert doc["tolerance"] == golden.TOLERANCE and doc["point_features"] == list(P.POINT_FEATURES)
    cases = {c["name"]: c for c in doc["cases"]}
    models = {cam["distortion"]["model"] for c in doc["cases"] for cam in c["cameras"]}
    assert models == {"none", "opencv", "fisheye"}
    assert any(cam["K"][0][1] != 0 for c in doc["cases"] for cam in c["cameras"])
    assert any("rvec" in cam for c in doc["cases"] for cam in c["cameras"])
    assert {len(c["keypoints"]) for c in doc["cases"]} >= {1, 3, 4}
    assert {len(c["cameras"]) for c in doc["cases"]} >= {2, 3, 4}
    degenerate = cases["two_views_T1_degenerate_epipolar_line"]["expected"]["mask"]
    assert degenerate[0][0][0] == [1.0, 0.0]
    fallback = cases["four_views_T3_mm_rvec_box_fallbacks"]
    south = fallback["cameras"][2]
    assert fallback["expected"]["scale"][2] == max(south["width"], south["height"]) / 2
    for case in doc["cases"]:
        decoded = golden.case_from_json(case)
        pc = P.build_point_clouds(decoded.cameras, decoded.keypoints, decoded.sigma)
        # Same float64 pipeline on (possibly) another CPU: reordered-float64 tolerance; the mask
        # is a set of decisions on exactly representable inputs and must match exactly.
        assert_nested_close(pc.points, case["expected"]["points"], rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL, what=case["name"])
        assert np.array_equal(pc.mask, case["expected"]["mask"])
