"""The multi-person benchmark of training/scripts/make_multiperson_set.py: format, owners,
shuffling, bystander, inter-person occlusion, ground truth against the 2D."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from support import requires_mocap

from upose3d_train import camera as C
from upose3d_train import synth

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import make_multiperson_set as mps  # noqa: E402

CLIPS, FRAMES, VIEWS, SEED = 2, 12, 4, 11
CLIP_KEYS = {"id", "actors", "frame_rate", "cameras", "frames", "owners", "joints3d_mm", "bystander_view",
             "min_pelvis_distance_mm", "occluded_keypoints"}  # fmt: skip
#: The toolkit's corruption switched off: only a negligible base noise (sigma at its floor).
CLEAN = synth.corruption_config({
    "noise_frac": (1e-6, 1e-6), "occlusion_blobs_per_view": 0.0, "swap_probability": 0.0,
    "outlier_rate": (0.0, 0.0), "bad_view_probability": 0.0, "truncation_probability": 0.0,
})  # fmt: skip


def keypoints(person: dict) -> np.ndarray:
    """(J, 2) of a listed person, NaN for null."""
    return np.array([[np.nan, np.nan] if k is None else k for k in person["keypoints"]], dtype=float)


def reprojection_errors(clip: dict) -> np.ndarray:
    """Pixel distance of every reported actor keypoint to its ground truth's projection."""
    cams = [C.camera_from_json(c) for c in clip["cameras"]]
    gt = np.array(clip["joints3d_mm"])
    out = []
    for f, frame in enumerate(clip["frames"]):
        for v, view in enumerate(frame["views"]):
            for person, owner in zip(view["persons"], clip["owners"][f][v]):
                if owner >= 0:
                    uv, _ = C.project(cams[v], gt[owner, f])
                    out.append(np.linalg.norm(keypoints(person) - uv, axis=-1))
    e = np.concatenate(out)
    return e[np.isfinite(e)]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("mp") / "set.json"
    args = ["--clips", str(CLIPS), "--frames", str(FRAMES), "--views", str(VIEWS), "--seed", str(SEED)]
    assert mps.main(["--out", str(out), *args]) == 0
    return json.loads(out.read_text())


@requires_mocap
def test_format_and_owners(tiny):
    doc = tiny
    assert set(doc) == {"format", "units", "joints", "generator", "clips"}
    assert doc["format"] == "upose3d-multiperson-bench-v1" and doc["units"] == "mm"
    assert doc["joints"] == list(mps.JOINTS) and len(doc["joints"]) == 17
    gen = doc["generator"]
    assert gen["script"] == "training/scripts/make_multiperson_set.py"
    assert (gen["seed"], gen["clips"], gen["frames"], gen["views"], gen["fps"]) == (SEED, CLIPS, FRAMES, VIEWS, 30.0)
    assert len(doc["clips"]) == CLIPS and gen["actor_counts"] == [2, 3]
    for i, clip in enumerate(doc["clips"]):
        assert set(clip) == CLIP_KEYS and clip["id"] == i and clip["frame_rate"] == 30.0
        K = clip["actors"]
        names = [c["name"] for c in clip["cameras"]]
        assert len(names) == VIEWS and clip["bystander_view"] in names
        assert np.array(clip["joints3d_mm"]).shape == (K, FRAMES, 17, 3)
        assert len(clip["frames"]) == len(clip["owners"]) == FRAMES
        assert 250.0 <= clip["min_pelvis_distance_mm"] <= 1000.0
        # ... and there in (nearly) every frame: unlisted only where the toolkit's own occlusion
        # blobs leave it fewer than MIN_LISTED_JOINTS keypoints
        view = names.index(clip["bystander_view"])
        assert np.mean([-1 in owners[view] for owners in clip["owners"]]) >= 0.9
        for frame, owners in zip(clip["frames"], clip["owners"]):
            assert [v["camera"] for v in frame["views"]] == names and len(owners) == VIEWS
            for v, (view, own) in enumerate(zip(frame["views"], owners)):
                assert len(own) == len(view["persons"]) and len(set(own)) == len(own)
                assert set(own) <= set(range(K)) | {-1}
                # the bystander: only in its view
                assert -1 not in own or names[v] == clip["bystander_view"]
                for person in view["persons"]:
                    assert len(person["keypoints"]) == len(person["sigma"]) == 17
                    assert [k is None for k in person["keypoints"]] == [s is None for s in person["sigma"]]
                    assert sum(k is not None for k in person["keypoints"]) >= mps.MIN_LISTED_JOINTS
                    assert all(s[0] > 0 and s[1] > 0 for s in person["sigma"] if s is not None)


@requires_mocap
def test_shuffled_and_occluded(tiny):
    orders = [tuple(own) for clip in tiny["clips"] for frame in clip["owners"] for own in frame]
    assert any(list(o) != sorted(o) for o in orders), "persons never shuffled"
    assert len(set(o for o in orders if len(o) >= 3)) > 1
    assert all(clip["occluded_keypoints"] > 0 for clip in tiny["clips"])
    nulls = sum(k is None for clip in tiny["clips"] for frame in clip["frames"] for view in frame["views"]
                for p in view["persons"] for k in p["keypoints"])  # fmt: skip
    assert nulls > 0
    # default corruption: the 2D still follows the truth (loosely)
    assert all(np.median(reprojection_errors(clip)) < 15.0 for clip in tiny["clips"])


@requires_mocap
def test_replay_bystander_outside_other_images(tiny):
    """The same seed in memory gives the file's owners; the bystander is in no other image."""
    clips = mps.eligible_clips(FRAMES, mps.DEFAULT_FPS)
    cfg = synth.corruption_config(mps.CORRUPTION_OVERRIDES)
    rng = np.random.default_rng(SEED)
    for i, stored in enumerate(tiny["clips"]):
        clip = mps.make_clip(rng, clips, mps.ACTOR_COUNTS[i], FRAMES, VIEWS, mps.DEFAULT_FPS, cfg)
        assert clip.owners() == stored["owners"]
        joints = clip.bystander[:, : mps.PELVIS_INDEX]
        others = [c for v, c in enumerate(clip.cameras) if v != clip.bystander_view]
        assert not mps.in_image(others, joints).any()
        own = mps.in_image([clip.cameras[clip.bystander_view]], joints)[:, 0]
        assert (own.sum(axis=-1) >= mps.BYSTANDER_IN_IMAGE_JOINTS).all()
        assert clip.layout.passes and all(0.3 <= p["closest_m"] <= 0.7 for p in clip.layout.passes)


@requires_mocap
def test_clean_2d_matches_truth(tmp_path):
    """Without the toolkit's corruption an actor's keypoints are its true projection, except
    the inter-person occlusion's replacements (a minority)."""
    out = tmp_path / "clean.json"
    mps.generate(out, SEED, 1, FRAMES, VIEWS, mps.DEFAULT_FPS, actor_counts=(3,), corruption=CLEAN)
    clip = json.loads(out.read_text())["clips"][0]
    e = reprojection_errors(clip)
    assert np.median(e) < 0.05 and np.mean(e < 0.5) > 0.85  # GT in 0.1 mm, pixels in 0.001


def test_occlusion_hides_the_farther_person():
    """Two persons, the same 2D, one nearer: the farther one is hidden and never the nearer."""
    rng = np.random.default_rng(0)
    T, J = 2, len(mps.JOINTS)
    truth = rng.uniform(100.0, 300.0, (T, J, 2))

    def person(owner, depth):
        return mps.PersonView(owner, truth.copy(), np.full((T, J), depth), np.ones((T, J), bool), truth.copy(),
                              np.ones((T, J, 2)), np.ones((T, J), bool), np.tile(np.arange(J), (T, 1)))  # fmt: skip

    near, far = person(0, 2.0), person(1, 5.0)
    mps.occlude(rng, [far, near])
    assert far.hidden.all() and not near.hidden.any() and near.present.all()
    assert far.present.sum() == far.replaced < T * J  # the rest dropped
