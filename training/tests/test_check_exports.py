"""training/scripts/check_exports.py: bvhio FK on a hand-written BVH, the C3D checks on a py-c3d file."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import check_exports as ce  # noqa: E402

c3d = pytest.importorskip("c3d")
pytest.importorskip("bvhio")

#: Hips (OFFSET 1 2 3, position channels ADD to it) -> Knee -> Ankle. Frames:
#: 0 rest; 1 root +10 X and Zrotation 90; 2 root Zrotation 90 then Xrotation 90 (intrinsic:
#: R = Rz Rx, so the leg points along -Z; Rx Rz would leave it along +X); 3 Knee Xrotation 90.
TINY_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Ankle
    {
      OFFSET 0 -8 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 0 3
      }
    }
  }
}
MOTION
Frames: 4
Frame Time: 0.040000
0 0 0 0 0 0 0 0 0 0 0 0
10 0 0 90 0 0 0 0 0 0 0 0
0 0 0 90 90 0 0 0 0 0 0 0
0 0 0 0 0 0 0 90 0 0 0 0
"""
#: World positions in the BVH frame, by hand.
TINY_FK = {
    "Hips": [(1, 2, 3), (11, 2, 3), (1, 2, 3), (1, 2, 3)],
    "Knee": [(1, -8, 3), (21, 2, 3), (1, 2, -7), (1, -8, 3)],
    "Ankle": [(1, -16, 3), (29, 2, 3), (1, 2, -15), (1, -8, -5)],
}
OPENSIM = [2, 0, 1]  # world (x, y, z) = BVH (Z, X, Y)


def test_bvhio_forward_kinematics(tmp_path):
    path = tmp_path / "tiny.bvh"
    path.write_text(TINY_BVH)
    names, parents, pos, frame_time, _ = ce.bvh_world_positions(path)
    assert names == ["Hips", "Knee", "Ankle"] and parents == [-1, 0, 1]
    assert frame_time == pytest.approx(0.04)
    for name, expected in TINY_FK.items():
        np.testing.assert_allclose(pos[:, names.index(name)], expected, atol=1e-5, err_msg=name)
    _, _, replaced, _, _ = ce.bvh_world_positions(path, root_position="replace")
    np.testing.assert_allclose(replaced[0, 0], (0, 0, 0), atol=1e-5)  # bvhio's own convention


def test_repo_tiny_bvh_fixture(tiny_bvh_path):
    """The repository's fixture with hand-worked FK (tests/test_bvh.py), root OFFSET 0: same in both conventions."""
    from test_bvh import TINY_EXPECTED

    names, _, pos, _, _ = ce.bvh_world_positions(tiny_bvh_path)
    for name, expected in TINY_EXPECTED.items():
        if name in names:
            np.testing.assert_allclose(pos[:, names.index(name)], expected, atol=1e-4, err_msg=name)


def write_skeleton(tmp_path, fitted: np.ndarray) -> Path:
    skel = {
        "units": "mm", "axes": "opensim", "frame_rate": 25.0, "joints": ["pelvis", "knee", "ankle", "toe"],
        "markers": {"Hips": "pelvis", "Knee": "knee", "Ankle": "ankle"},
        "keypoints3d": [[None if np.isnan(p[0]) else p.tolist() for p in f] for f in fitted],
        "bones": {"Knee": 10.0, "Ankle": 8.0},
    }
    path = tmp_path / "skeleton.json"
    path.write_text(json.dumps(skel))
    return path


def tiny_fitted() -> np.ndarray:
    world = np.full((4, 4, 3), np.nan)
    for k, name in enumerate(["Hips", "Knee", "Ankle"]):
        world[:, k] = np.asarray(TINY_FK[name], dtype=float)[:, OPENSIM]
    world[2, 1] = np.nan  # a null fitted keypoint is skipped
    return world


def test_bvh_checks_pass_and_fail(tmp_path, capsys):
    bvh = tmp_path / "tiny.bvh"
    bvh.write_text(TINY_BVH)
    fitted = tiny_fitted()
    report = tmp_path / "report.json"
    args = ["--bvh", str(bvh), "--skeleton", str(write_skeleton(tmp_path, fitted)), "--report", str(report)]
    assert ce.main(args) == 0, capsys.readouterr().out
    assert json.loads(report.read_text())["ok"]
    assert ce.main([*args, "--root-position", "replace"]) == 1

    fitted[3, 2, 0] += 10 * 1e-2  # default BVH tolerance in mm: 1e-2
    assert ce.main(["--bvh", str(bvh), "--skeleton", str(write_skeleton(tmp_path, fitted))]) == 1
    out = capsys.readouterr().out
    assert "FAIL  bvh FK markers == fitted keypoints3d" in out and "frame 3, Ankle" in out


def test_bvh_short_motion_fails_without_hanging(tmp_path):
    bvh = tmp_path / "short.bvh"
    bvh.write_text(TINY_BVH.replace("Frames: 4", "Frames: 5"))
    assert ce.main(["--bvh", str(bvh), "--skeleton", str(write_skeleton(tmp_path, tiny_fitted()))]) == 1


# ---------------------------------------------------------------------------------------------- C3D

JOINTS = ["pelvis", "knee", "ankle"]
RATE = 29.97
SCALE = 0.1  # residual step in px: cap 25.5 px


def tiny_result() -> dict:
    rng = np.random.default_rng(7)
    frames = []
    for f in range(5):
        kp, cov, err = [], [], []
        for j in range(len(JOINTS)):
            if (f, j) in {(1, 2), (3, 0)}:
                kp.append(None), cov.append(None), err.append(None)
                continue
            kp.append((rng.normal(size=3) * 500 + [0, 0, 900]).round(3).tolist())
            a = rng.normal(size=(3, 3))
            c = a @ a.T + np.eye(3)
            cov.append([c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2]])
            err.append(None if (f, j) == (2, 1) else (30.0 if (f, j) == (4, 1) else float(rng.uniform(0, 5))))
        frames.append({"keypoints3d": kp, "covariance": cov, "reprojection_error_px": err})
    return {"joints": JOINTS, "units": "mm", "frame_rate": RATE, "frames": frames}


def write_c3d(path: Path, result: dict) -> None:
    """The result as the Rust writer is specified to store it, written with py-c3d's own Writer."""
    units = "    " if result["units"] == "unknown" else result["units"]  # blank: stripped to ""
    w = c3d.Writer(point_rate=RATE, analog_rate=RATE, point_scale=-SCALE, point_units=units)
    w.set_point_labels(result["joints"])
    w.set_analog_labels([f"{j}_sd" for j in result["joints"]])
    for fr in result["frames"]:
        points = np.zeros((len(JOINTS), 5), np.float32)
        analog = np.zeros((len(JOINTS), 1), np.float32)
        for j, (p, c, e) in enumerate(zip(fr["keypoints3d"], fr["covariance"], fr["reprojection_error_px"])):
            if p is None:
                points[j, 3] = -1
                continue
            points[j, :3] = p
            points[j, 3] = 0.0 if e is None else min(round(e / SCALE), 255) * SCALE
            analog[j, 0] = ce.max_sd(np.asarray(c))
        frame = np.empty((1, 2), dtype=object)  # py-c3d 0.6.0 cannot np.array() a pair of (3, n) arrays
        frame[0, 0], frame[0, 1] = points, analog
        w.add_frames(frame)
    with open(path, "wb") as fh:
        w.write(fh)


def run_c3d(tmp_path, result: dict, stored: dict | None = None) -> int:
    """The checker's exit status on ``result`` and a C3D of ``stored`` (default: the result itself)."""
    r, f = tmp_path / "result.json", tmp_path / "take.c3d"
    r.write_text(json.dumps(result))
    write_c3d(f, stored or result)
    return ce.main(["--result", str(r), "--c3d", str(f)])


def test_c3d_checks_pass(tmp_path, capsys):
    assert run_c3d(tmp_path, tiny_result()) == 0, capsys.readouterr().out
    out = capsys.readouterr().out
    assert "pelvis_sd, knee_sd, ankle_sd" in out


def test_c3d_empty_units_stand_for_unknown(tmp_path):
    result = tiny_result()
    result["units"] = "unknown"
    assert run_c3d(tmp_path, result) == 0
    stored = json.loads(json.dumps(result))
    stored["units"] = "mm"
    assert run_c3d(tmp_path, result, stored) == 1


def test_c3d_moved_point_fails(tmp_path, capsys):
    result = tiny_result()
    stored = json.loads(json.dumps(result))
    stored["frames"][2]["keypoints3d"][1][0] += 10 * ce.DEFAULT_TOL
    assert run_c3d(tmp_path, result, stored) == 1
    out = capsys.readouterr().out
    assert "FAIL  c3d non-null keypoints stored" in out and "frame 2, knee" in out


def test_c3d_other_mismatches_fail(tmp_path):
    result = tiny_result()
    labels = json.loads(json.dumps(result))
    labels["joints"] = ["pelvis", "ankle", "knee"]
    assert run_c3d(tmp_path, labels, result) == 1
    null = json.loads(json.dumps(result))
    null["frames"][0]["keypoints3d"][0] = None  # stored valid, expected null
    assert run_c3d(tmp_path, null, result) == 1
    err = json.loads(json.dumps(result))
    err["frames"][0]["reprojection_error_px"][0] += 3 * SCALE
    assert run_c3d(tmp_path, err, result) == 1
    cov = json.loads(json.dumps(result))
    cov["frames"][0]["covariance"][0][0] *= 1.5
    assert run_c3d(tmp_path, cov, result) == 1
