"""Synthetic samples: rig geometry, subject augmentation, corruption labels, shapes."""

import dataclasses

import numpy as np
import pytest
from support import requires_mocap

from upose3d_train import camera as C, mocap, skeleton as S, synth
from upose3d_train.synth import Corruption

NAMES = S.CANONICAL_JOINTS
T = 5


def toy_window(rng, n_frames=T) -> np.ndarray:
    """(T, J, 3): a crude standing body (1.7 m) with joints spread over it, walking +X."""
    j = len(NAMES)
    base = np.zeros((j, 3))
    base[:, 2] = np.linspace(0.05, 1.7, j)
    for k, name in enumerate(NAMES):
        base[k, 1] = 0.15 if "left" in name else (-0.15 if "right" in name else 0.0)
    walk = np.linspace(0, 0.3, n_frames)[:, None, None] * np.array([1.0, 0.0, 0.0])
    return base[None] + walk + rng.normal(0, 0.01, (n_frames, j, 3))


CLEAN = synth.CorruptionConfig(
    occlusion_blobs_per_view=0.0, swap_probability=0.0, truncation_probability=0.0,
    outlier_rate=(0.0, 0.0), bad_view_probability=0.0,
)  # fmt: skip


def test_sample_shapes_and_consistency(rng):
    cfg = synth.SynthConfig(window=T)
    for _ in range(30):
        s = synth.make_sample(rng, toy_window(rng), cfg)
        v = s.num_views
        assert cfg.rig.min_views <= v <= cfg.rig.max_views
        assert s.keypoints.shape == s.sigma.shape == s.true_keypoints.shape == (T, v, len(NAMES), 2)
        assert s.corruption.shape == (T, v, len(NAMES)) and s.corruption.dtype == np.uint16
        present = np.isfinite(s.keypoints).all(-1)
        assert np.array_equal(present, np.isfinite(s.sigma).all(-1))
        assert np.all(s.sigma[present] > 0)
        dropped = (s.corruption & np.uint16(Corruption.OCCLUDED_DROPPED)) > 0
        assert not present[dropped].any()
        # Noise may push a reported point just past the border (the cloud masks it).
        inside = [C.inside_image(cam, s.keypoints[:, view][present[:, view]]) for view, cam in enumerate(s.cameras)]
        assert np.concatenate(inside).mean() > 0.95
        pc = s.point_clouds()
        assert pc.points.shape == (v, T, len(NAMES), v, 5) and pc.mask.shape == (v, T, len(NAMES), v)


def test_many_views(rng):
    cfg = synth.SynthConfig(window=T)
    s = synth.make_sample(rng, toy_window(rng), cfg, n_views=cfg.rig.hard_max_views)
    assert s.num_views == 16 and len({c.name for c in s.cameras}) == 16
    with pytest.raises(ValueError):
        synth.make_sample(rng, toy_window(rng), cfg, n_views=17)


def test_cameras_look_at_subject_with_up_kept(rng):
    cfg = synth.RigConfig(roll_sd_deg=0.0)
    window = toy_window(rng)
    cams = synth.random_rig(rng, window, 8, cfg)
    centre = window.reshape(-1, 3).mean(0)
    for cam in cams:
        assert abs(cam.R[0] @ mocap.CANONICAL_UP) < 1e-9  # image x axis horizontal
        assert cam.R[1] @ mocap.CANONICAL_UP < 0  # image y points down
        uv, front = C.project(cam, centre)
        assert front and C.inside_image(cam, uv)
        long_side = max(cam.width, cam.height)
        assert cfg.image_long_side_px[0] <= long_side <= cfg.image_long_side_px[1]
        assert cfg.fx_per_width[0] <= cam.K[0, 0] / cam.width <= cfg.fx_per_width[1]
        assert synth.lens_is_sane(cam)


def test_distortion_mix(rng):
    cfg = synth.RigConfig()
    models = [synth.random_distortion(rng, cfg)[0] for _ in range(2000)]
    share = {m: models.count(m) / len(models) for m in ("none", "opencv", "fisheye")}
    assert abs(share["fisheye"] - cfg.fisheye_probability) < 0.03
    assert abs(share["opencv"] - cfg.opencv_probability) < 0.05


def test_mirror_relabels_consistently(rng):
    window = toy_window(rng)
    i = {n: k for k, n in enumerate(NAMES)}
    cfg = synth.SubjectConfig(mirror_probability=1.0, scale=(1.0, 1.0), position_m=0.0)
    out, aug = synth.augment_subject(rng, window, NAMES, cfg)
    assert aug.mirrored
    # After the mirror the label left_* holds the reflected right_* point.
    undo = out - aug.offset_m
    undo = undo @ synth.rotation_about_z(aug.yaw_rad)  # inverse rotation
    centre = np.nanmean(window.reshape(-1, 3), 0)
    reflected = (window - np.array([*centre[:2], window[..., 2].min()])) * np.array([-1, 1, 1])
    assert np.allclose(undo[:, i["left_hip"]], reflected[:, i["right_hip"]])
    assert np.allclose(undo[:, i["nose"]], reflected[:, i["nose"]])


def test_clean_sample_noise_matches_sigma(rng):
    cfg = synth.SynthConfig(window=T, corruption=CLEAN)
    z = []
    for _ in range(20):
        s = synth.make_sample(rng, toy_window(rng), cfg, n_views=4)
        ok = np.isfinite(s.keypoints).all(-1)
        assert not np.any(s.corruption[ok] & np.uint16(~Corruption.TRUNCATED & 0xFFFF))
        z.append(((s.keypoints - s.true_keypoints) / s.sigma)[ok].ravel())
    z = np.concatenate(z)
    # Reported sigma is a noisy estimate of the true scale: normalized errors are O(1).
    assert 0.6 < np.std(z) < 1.6


def test_corruptions_all_occur_and_are_labelled(rng):
    cfg = synth.SynthConfig(
        window=T,
        corruption=synth.CorruptionConfig(swap_probability=0.5, truncation_probability=0.3, bad_view_probability=0.5, outlier_rate=(0.02, 0.05)),
    )
    totals = {c.name: 0 for c in Corruption if c.value}
    for _ in range(40):
        s = synth.make_sample(rng, toy_window(rng), cfg, n_views=5)
        for key, count in s.corruption_summary().items():
            totals[key] += count
        if s.bad_view is not None:
            assert np.all(s.corruption[:, s.bad_view] & np.uint16(Corruption.BAD_VIEW))
        truncated = (s.corruption & np.uint16(Corruption.TRUNCATED)) > 0
        content = np.take_along_axis(s.true_keypoints, s.source_joint[..., None].astype(int), axis=2)
        inside = np.stack([C.inside_image(c, content[:, v]) for v, c in enumerate(s.cameras)], 1)
        assert not inside[truncated].any()
        swapped = (s.corruption & np.uint16(Corruption.SWAPPED)) > 0
        assert np.array_equal(swapped, s.source_joint != np.arange(len(NAMES)))
    for key in ("OCCLUDED_DROPPED", "OCCLUDED_GUESSED", "SWAPPED", "TRUNCATED", "OUTLIER", "BAD_VIEW", "SIGMA_BLIND"):
        assert totals[key] > 0, key


def test_swap_permutation_groups():
    names = list(NAMES)
    perm = synth.swap_permutation(names, "legs")
    assert names[perm[names.index("left_knee")]] == "right_knee"
    assert names[perm[names.index("left_wrist")]] == "left_wrist"
    body = synth.swap_permutation(names, "body")
    assert np.array_equal(body, S.mirror_permutation(names))


def test_window_frames(rng):
    cfg = synth.SynthConfig(window=9)
    for _ in range(50):
        start, stride = synth.window_frames(rng, 100, 120.0, cfg)
        assert start >= 0 and start + 8 * stride < 100 and stride >= 1
    with pytest.raises(ValueError):
        synth.window_frames(rng, 5, 30.0, cfg)


@requires_mocap
def test_dataset_samples_from_split(rng):
    val = synth.SynthDataset(mocap.VALIDATION, synth.SynthConfig(window=T))
    names = {p.name for _, p in val.files()}
    for _ in range(5):
        s = val.sample(rng)
        assert s.file in names and s.keypoints.shape[0] == T
        assert np.isfinite(s.joints3d).all()
    train = synth.SynthDataset(mocap.TRAIN)
    assert not names & {p.name for _, p in train.files()}


def test_sample_is_a_dataclass_copyable(rng):
    s = synth.make_sample(rng, toy_window(rng), synth.SynthConfig(window=T), n_views=2)
    assert dataclasses.replace(s, file="x").file == "x"
