"""Corruption overrides: synth.corruption_config and DataConfig.corruption / joint_noise_factor."""

import json

import numpy as np
import pytest

from upose3d_train import paths, skeleton, synth, train as TR

NAMES = skeleton.COCO_17
PRESET = paths.TRAINING_DIR / "configs" / "corruption-h36m-sh.json"


def test_empty_overrides_are_the_defaults():
    assert synth.corruption_config() == synth.CorruptionConfig()
    assert synth.corruption_config({}, {}) == synth.CorruptionConfig()
    assert TR.DataConfig().corruption_config() == synth.CorruptionConfig()
    assert TR.synth_config(TR.PRESETS["shipped"]).corruption == synth.CorruptionConfig()
    for name in NAMES + skeleton.CANONICAL_JOINTS:
        assert synth.joint_noise_factor(name, ()) == synth.joint_noise_factor(name)


def test_override_changes_the_field_and_json_lists_become_tuples():
    cfg = synth.corruption_config({"swap_probability": 0.03, "noise_frac": [0.01, 0.02], "bad_view_probability": 0})
    assert cfg.swap_probability == 0.03 and cfg.noise_frac == (0.01, 0.02)
    assert isinstance(cfg.bad_view_probability, float) and cfg.bad_view_probability == 0.0
    assert cfg.occlusion_blobs_per_view == synth.CorruptionConfig().occlusion_blobs_per_view


def test_joint_noise_factor_override():
    cfg = synth.corruption_config(joint_noise_factor={"wrist": 2.5})
    assert synth.joint_noise_factor("left_wrist", cfg.joint_noise_factor) == 2.5
    assert synth.joint_noise_factor("left_knee", cfg.joint_noise_factor) == synth.JOINT_NOISE_FACTOR["knee"]
    data = TR.DataConfig(corruption={"swap_probability": 0.2}, joint_noise_factor={"ankle": 0.5})
    cc = data.corruption_config()
    assert cc.swap_probability == 0.2 and dict(cc.joint_noise_factor) == {"ankle": 0.5}


@pytest.mark.parametrize(
    "corruption, factors, match",
    [
        ({"swap_prob": 0.1}, {}, "unknown corruption override"),
        ({}, {"wrists": 1.0}, "unknown joint_noise_factor part"),
        ({"swap_group_weights": {"toes": 1.0}}, {}, "unknown swap_group_weights"),
        ({"outlier_joint_factor": {"tail": 1.0}}, {}, "unknown outlier_joint_factor"),
    ],
)
def test_unknown_keys_raise(corruption, factors, match):
    with pytest.raises(ValueError, match=match):
        synth.corruption_config(corruption, factors)
    with pytest.raises(ValueError, match=match):
        TR.DataConfig(corruption=corruption, joint_noise_factor=factors)


def test_train_config_round_trip_and_overlay(tmp_path):
    overlay = {"data": {"corruption": {"swap_probability": 0.05, "outlier_rate": [0.0, 0.01]}, "joint_noise_factor": {"hip": 1.2}}}
    cfg = TR.merge_config(TR.PRESETS["shipped"], overlay)
    assert cfg.data.reuse == TR.PRESETS["shipped"].data.reuse  # the rest of the preset survives
    assert cfg.optim == TR.PRESETS["shipped"].optim
    path = tmp_path / "config.json"
    path.write_text(json.dumps(cfg.to_dict()))
    back = TR.TrainConfig.from_dict(json.loads(path.read_text()))
    assert back == cfg
    sc = TR.synth_config(back).corruption
    assert sc.swap_probability == 0.05 and sc.outlier_rate == (0.0, 0.01) and dict(sc.joint_noise_factor) == {"hip": 1.2}
    # a config.json of before the fields existed still loads, with today's corruption
    old = cfg.to_dict()
    del old["data"]["corruption"], old["data"]["joint_noise_factor"]
    assert TR.synth_config(TR.TrainConfig.from_dict(old)).corruption == synth.CorruptionConfig()


def test_default_corruption_draws_are_unchanged(rng):
    """Overrides equal to the defaults (explicitly spelled) give bit-identical samples."""
    joints = np.random.default_rng(1).normal(0, 0.3, (3, len(NAMES), 3)) + np.array([0, 0, 1.0])
    explicit = synth.corruption_config(
        {"swap_probability": 0.1, "outlier_rate": [0.0, 0.05]}, {p: f for p, f in synth.JOINT_NOISE_FACTOR.items()}
    )
    a = synth.make_sample(np.random.default_rng(5), joints, synth.SynthConfig(window=3, joints=NAMES), n_views=4)
    b = synth.make_sample(
        np.random.default_rng(5), joints, synth.SynthConfig(window=3, joints=NAMES, corruption=explicit), n_views=4
    )
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.corruption, b.corruption)


def test_swap_groups_and_outlier_factors_take_effect():
    joints = np.random.default_rng(1).normal(0, 0.3, (1, len(NAMES), 3)) + np.array([0, 0, 1.0])
    cfg = synth.corruption_config(
        {"swap_probability": 1.0, "swap_group_weights": {"ankles": 1.0}, "outlier_rate": [0.5, 0.5],
         "outlier_joint_factor": {"wrist": 0.0, "face": 0.0, "shoulder": 0.0, "elbow": 0.0, "hip": 0.0, "knee": 0.0}}
    )  # fmt: skip
    rng = np.random.default_rng(3)
    for _ in range(5):
        s = synth.make_sample(rng, joints, synth.SynthConfig(window=1, joints=NAMES, corruption=cfg), n_views=2)
        swapped = {NAMES[k] for k in np.flatnonzero(((s.corruption & int(synth.Corruption.SWAPPED)) != 0).any(axis=(0, 1)))}
        assert swapped <= {"left_ankle", "right_ankle"}
        outl = {NAMES[k] for k in np.flatnonzero(((s.corruption & int(synth.Corruption.OUTLIER)) != 0).any(axis=(0, 1)))}
        assert outl <= {"left_ankle", "right_ankle"}


@pytest.mark.skipif(not PRESET.is_file(), reason="fitted preset not written yet")
def test_fitted_preset_loads():
    cfg = TR.merge_config(TR.PRESETS["shipped"], json.loads(PRESET.read_text()))
    cc = TR.synth_config(cfg).corruption
    assert cc != synth.CorruptionConfig() and cc.joint_noise_factor


def test_corruption_mix_shares_and_configs():
    data = TR.DataConfig(
        corruption={"swap_probability": 0.02},
        corruption_mix=[{"weight": 0.25, "corruption": {}}, {"weight": 0.15, "corruption": {"bad_view_probability": 0.5}}],
    )
    mixed = data.mixed_corruption_configs()
    assert [round(w, 6) for w, _ in mixed] == [0.6, 0.25, 0.15]
    assert mixed[0][1].swap_probability == 0.02  # data.corruption comes first, with the rest
    assert mixed[1][1] == synth.CorruptionConfig()  # a mix entry overrides the defaults, not data.corruption
    assert mixed[2][1].bad_view_probability == 0.5 and mixed[2][1].swap_probability == synth.CorruptionConfig().swap_probability
    assert TR.DataConfig().mixed_corruption_configs() == [(1.0, synth.CorruptionConfig())]


@pytest.mark.parametrize(
    "mix, match",
    [
        ([{"weight": 0.6}, {"weight": 0.5}], "sum to < 1"),
        ([{"weight": 0.0}], "positive"),
        ([{"weight": 0.2, "corruptions": {}}], "unknown data.corruption_mix key"),
        ([{"weight": 0.2, "corruption": {"swap_prob": 0.1}}], "unknown corruption override"),
    ],
)
def test_bad_corruption_mix_fails_at_load(mix, match):
    with pytest.raises(ValueError, match=match):
        TR.DataConfig(corruption_mix=mix)


def test_corruption_mix_round_trips_through_config_json(tmp_path):
    cfg = TR.merge_config(TR.PRESETS["shipped"], {"data": {"corruption_mix": [{"weight": 0.3, "corruption": {"swap_probability": 0.2}}]}})
    path = tmp_path / "config.json"
    path.write_text(json.dumps(cfg.to_dict()))
    back = TR.TrainConfig.from_dict(json.loads(path.read_text()))
    assert back.data.mixed_corruption_configs() == cfg.data.mixed_corruption_configs()
    assert back.data.mixed_corruption_configs()[1][1].swap_probability == 0.2
