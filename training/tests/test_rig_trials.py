"""The rig-trial sets of training/scripts/make_rig_trials.py: shapes, noise, sigma, gross errors, true cameras."""

import json
import sys
from pathlib import Path

import numpy as np
from support import requires_mocap

from upose3d_train import camera as C
from upose3d_train.synth import Corruption

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import make_rig_trials as mrt  # noqa: E402

VIEWS, TRIALS, FRAMES, SEED = 3, 2, 20, 7
GROSS = Corruption.SWAPPED | Corruption.OUTLIER | Corruption.OCCLUDED_DROPPED | Corruption.OCCLUDED_GUESSED


def points(sample: dict, key: str) -> np.ndarray:
    """(T, V, J, 2) of a sample's per-view ``keypoints`` or ``sigma``, NaN for null."""
    nan = [np.nan, np.nan]
    return np.array([[[nan if k is None else k for k in v[key]] for v in f["views"]] for f in sample["frames"]])


def tiny_set(tmp_path) -> dict:
    args = ["--dir", str(tmp_path), "--views", str(VIEWS), "--trials", str(TRIALS), "--frames", str(FRAMES)]
    assert mrt.main([*args, "--seed", str(SEED)]) == 0
    return json.loads(mrt.trials_path(tmp_path, VIEWS).read_text())


@requires_mocap
def test_tiny_rig_trial_set(tmp_path):
    doc = tiny_set(tmp_path)
    joints = doc["joints"]
    assert doc["format"] == "upose3d-synthetic-bench-v1" and doc["units"] == "mm" and len(joints) == 17
    assert doc["centre_frame"] == FRAMES // 2 and doc["corruption_bits"]["SWAPPED"] == int(Corruption.SWAPPED)
    gen = doc["generator"]
    assert (gen["seed"], gen["views"], gen["frames"], gen["trials"]) == (SEED + VIEWS, VIEWS, FRAMES, TRIALS)
    assert gen["split"] == "val" and gen["noise_px_range"] == [2.0, 5.0]
    assert len(doc["samples"]) == TRIALS
    rng = np.random.default_rng(SEED + VIEWS)  # the generator's draws, replayed in memory
    clips, cfg = mrt.eligible_clips(FRAMES), mrt.synth_config(FRAMES)
    gross = 0
    for s in doc["samples"]:
        # the shapes src/eval/set.rs BenchSet::check wants
        assert len(s["cameras"]) == VIEWS and len(s["frames"]) == FRAMES
        assert len(s["joints3d_mm"]) == FRAMES and all(len(f) == len(joints) for f in s["joints3d_mm"])
        assert len(s["labels"]) == FRAMES
        assert all(len(f) == VIEWS and all(len(v) == len(joints) for v in f) for f in s["labels"])
        assert all(len(f["views"]) == VIEWS for f in s["frames"])
        names = [c["name"] for c in s["cameras"]]
        assert all([v["camera"] for v in f["views"]] == names for f in s["frames"])
        noise = s["noise_px"]
        assert 2.0 <= noise <= 5.0
        kp, sg = (points(s, key) for key in ("keypoints", "sigma"))
        reported = np.isfinite(kp[..., 0])
        assert (np.isfinite(sg[..., 0]) == reported).all() and (sg[reported] == noise).all()
        labels = np.array(s["labels"], dtype=np.int64)
        assert not (labels & int(Corruption.BAD_VIEW)).any()
        gross += int(np.count_nonzero(labels & int(GROSS)))
        # the file's cameras are the true ones: its 3D through them is the clean 2D
        trial = mrt.make_trial(rng, clips, VIEWS, cfg)
        assert trial.noise_px == noise and trial.clip.path.name == s["file"]
        cams = [C.camera_from_json(c) for c in s["cameras"]]
        assert all(c.width == t.width and c.height == t.height for c, t in zip(cams, trial.cameras))
        x = np.array(s["joints3d_mm"])
        proj = np.stack([C.project(c, x)[0] for c in cams], axis=1)  # (T, V, J, 2)
        np.testing.assert_allclose(proj, trial.true_keypoints, atol=0.25)  # the file's 3D is rounded to 0.1 mm
        exact = np.stack([C.project(c, trial.joints3d * 1000.0)[0] for c in cams], axis=1)
        np.testing.assert_allclose(exact, trial.true_keypoints, atol=1e-6)
        np.testing.assert_allclose(x, trial.joints3d * 1000.0, atol=0.05 + 1e-9)
        # where nothing else was done, the 2D is that projection plus N(0, noise_px^2)
        clean = reported & (labels == 0)
        residual = (kp - proj)[clean]
        assert residual.size > 500
        assert 0.85 * noise < residual.std() < 1.15 * noise and np.abs(residual).max() < 6 * noise
        assert abs(residual.mean()) < 0.2 * noise
    assert gross > 0
