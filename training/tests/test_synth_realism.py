"""The realism options of the synthetic corruption (``synth.CorruptionConfig``): temporally
correlated base noise, a shared 3D error per joint, near-miss gross errors, persistent swap
runs, a constant reported sigma; and that all of them are off (bit for bit) by default."""

import dataclasses
import json

import numpy as np
import pytest

from upose3d_train import camera as C, evaluate, paths, skeleton as S, synth, train as TR
from upose3d_train.synth import Corruption

NAMES = S.COCO_17
T = 9
CONFIGS = paths.TRAINING_DIR / "configs"
REAL1 = CONFIGS / "corruption-h36m-real1.json"

CLEAN = synth.CorruptionConfig(
    occlusion_blobs_per_view=0.0, swap_probability=0.0, truncation_probability=0.0,
    outlier_rate=(0.0, 0.0), bad_view_probability=0.0,
)  # fmt: skip

#: Every new field at its "off" value, spelled out as a JSON override.
OFF = {
    "noise_window_share": 0.0, "noise_ar_phi": 0.0,
    "shared_offset_sd_m": [0.0, 0.0, 0.0], "shared_drift_sd_m": [0.0, 0.0, 0.0],
    "shared_drift_window_share": 0.0, "shared_drift_phi": 0.0,
    "near_miss_joint_rate": {}, "near_miss_continuation": 0.0, "near_miss_spread_probability": 0.0,
    "swap_frame_rate": 0.0, "swap_continuation": 0.0, "constant_sigma_probability": 0.0,
}  # fmt: skip


def toy_window(rng, n_frames=T, names=NAMES) -> np.ndarray:
    """(T, J, 3): a crude standing body (1.7 m), joints spread over it, walking +X."""
    j = len(names)
    base = np.zeros((j, 3))
    base[:, 2] = np.linspace(0.05, 1.7, j)
    for k, name in enumerate(names):
        base[k, 1] = 0.15 if "left" in name else (-0.15 if "right" in name else 0.0)
    walk = np.linspace(0, 0.3, n_frames)[:, None, None] * np.array([1.0, 0.0, 0.0])
    return base[None] + walk + rng.normal(0, 0.01, (n_frames, j, 3))


def sample(seed: int, corruption: synth.CorruptionConfig, n_views=None, fps=None, window=T):
    rng = np.random.default_rng(seed)
    cfg = synth.SynthConfig(window=window, joints=NAMES, corruption=corruption)
    return synth.make_sample(rng, toy_window(rng, window), cfg, n_views=n_views, names=NAMES, fps=fps), rng


def has(labels: np.ndarray, flag: Corruption) -> np.ndarray:
    return (labels & np.uint16(flag)) != 0


def error_chains(s: synth.SynthSample) -> np.ndarray:
    """(chains, T) 2D error series of every view, joint and axis reported in all frames."""
    e = (s.keypoints - s.true_keypoints).transpose(1, 2, 3, 0).reshape(-1, s.keypoints.shape[0])
    return e[np.isfinite(e).all(axis=1)]


def lag_corr(e: np.ndarray, lag: int) -> float:
    """Pooled zero-mean correlation of (chains, T) series at ``lag`` frames."""
    return float(np.sum(e[:, :-lag] * e[:, lag:]) / np.sqrt(np.sum(e[:, :-lag] ** 2) * np.sum(e[:, lag:] ** 2)))


# --------------------------------------------------------------------------- defaults are unchanged

#: Fingerprints of ``sample(seed, cfg)`` computed with synth.py before these options existed:
#: (sum of reported keypoints, sum of sigma, sum of label bits, reported count, next uniform draw).
FINGERPRINTS = {
    ("default", 0): (568849.3588884478, 8345.157207865772, 1462, 445, 0.5125847434346689),
    ("default", 1): (1420497.2715693123, 36074.796293824475, 4664, 1027, 0.14222436593116106),
    ("default", 2): (281752.9198178551, 6216.520479491307, 1136, 284, 0.9431815962864833),
    ("t9", 0): (570780.0570629733, 10146.769103994897, 518, 445, 0.5139689760584175),
    ("t9", 1): (1419677.5229703253, 32890.57530214543, 2472, 1027, 0.9101035350309822),
    ("t9", 2): (282201.0795102891, 4855.456376624499, 640, 284, 0.9318201139281118),
}  # fmt: skip


def _mix(name: str) -> synth.CorruptionConfig:
    return synth.CorruptionConfig() if name == "default" else TR.load_config(str(CONFIGS / "compiler-t9.json")).data.corruption_config()


@pytest.mark.parametrize("key", sorted(FINGERPRINTS))
def test_defaults_reproduce_the_old_draws(key):
    s, rng = sample(key[1], _mix(key[0]))
    kp_sum, sigma_sum, label_sum, reported, next_draw = FINGERPRINTS[key]
    assert np.nansum(s.keypoints) == pytest.approx(kp_sum, rel=1e-9)
    assert np.nansum(s.sigma) == pytest.approx(sigma_sum, rel=1e-9)
    assert int(s.corruption.sum()) == label_sum and int(np.isfinite(s.keypoints).all(-1).sum()) == reported
    assert rng.random() == next_draw  # the same number of random draws, too


@pytest.mark.parametrize("mix", ["default", "t9"])
def test_explicit_off_values_are_the_defaults(mix):
    base = _mix(mix)
    off = synth.corruption_config(OFF, base=base)
    assert off == base
    for seed in range(3):
        for fps in (None, 10.0, 60.0):  # the frame rate only matters when an option is on
            a, ra = sample(seed, base, fps=fps)
            b, rb = sample(seed, off)
            np.testing.assert_array_equal(a.keypoints, b.keypoints)
            np.testing.assert_array_equal(a.sigma, b.sigma)
            np.testing.assert_array_equal(a.corruption, b.corruption)
            assert ra.random() == rb.random()


def test_new_fields_are_validated():
    with pytest.raises(ValueError, match="unknown near_miss_joint_rate"):
        synth.corruption_config({"near_miss_joint_rate": {"wrists": 0.1}})
    with pytest.raises(ValueError, match=r"noise_window_share must be in \[0, 1\]"):
        synth.corruption_config({"noise_window_share": 1.5})
    with pytest.raises(ValueError, match="near_miss_snap_candidates"):
        synth.CorruptionConfig(near_miss_snap_candidates=0)
    cfg = synth.corruption_config({"near_miss_joint_rate": {"wrist": 0.1}, "shared_offset_sd_m": [0.01, 0.02, 0.03]})
    assert cfg.near_miss_joint_rate == (("wrist", 0.1),) and cfg.shared_offset_sd_m == (0.01, 0.02, 0.03)


# --------------------------------------------------------------------------- helpers


def test_per_frame_conversion():
    assert synth.per_frame(0.54, 10.0) == pytest.approx(0.54)
    assert synth.per_frame(0.77, 30.0) == pytest.approx(0.77 ** (1 / 3))  # about 0.92
    assert synth.per_frame(0.54, 60.0) == pytest.approx(0.902, abs=1e-3)
    assert synth.per_frame(0.0, 25.0) == 0.0
    with pytest.raises(ValueError):
        synth.per_frame(0.5, 0.0)


def test_correlated_normal_has_unit_variance_and_the_configured_correlation():
    rng = np.random.default_rng(0)
    c, phi = 0.46, 0.8
    z = synth.correlated_normal(rng, (T, 40000), c, phi)
    assert np.var(z) == pytest.approx(1.0, abs=0.03)
    for lag in (1, 4, 8):
        rho = np.mean(z[:-lag] * z[lag:])
        assert rho == pytest.approx(c + (1 - c) * phi**lag, abs=0.03), lag
    a = synth.correlated_normal(np.random.default_rng(3), (T, 5))
    np.testing.assert_array_equal(a, np.random.default_rng(3).normal(size=(T, 5)))


def test_markov_runs_rate_and_persistence():
    rng = np.random.default_rng(1)
    on = synth.markov_runs(rng, 12, np.full(50000, 0.1), 0.8)
    assert on.mean() == pytest.approx(0.1, abs=0.005)
    assert on[0].mean() == pytest.approx(0.1, abs=0.01)  # stationary from the first frame
    assert on[1:][on[:-1]].mean() == pytest.approx(0.8, abs=0.02)
    runs = synth.run_spans(on[:, :200])
    assert sum(span.stop - span.start for _, span in runs) == int(on[:, :200].sum())


# --------------------------------------------------------------------------- base noise


def test_base_noise_autocorrelation_is_the_configured_one():
    c, phi = 0.46, 0.54  # per 0.1 s; at 10 fps phi_frame = phi
    cfg = dataclasses.replace(CLEAN, noise_window_share=c, noise_ar_phi=phi)
    e = np.concatenate([error_chains(sample(seed, cfg, n_views=4, fps=10.0)[0]) for seed in range(60)])
    for lag in (1, 4):
        assert lag_corr(e, lag) == pytest.approx(c + (1 - c) * phi**lag, abs=0.05), lag
    # i.i.d. by default
    e0 = np.concatenate([error_chains(sample(seed, CLEAN, n_views=4, fps=10.0)[0]) for seed in range(20)])
    assert abs(lag_corr(e0, 1)) < 0.05


def test_base_noise_persistence_follows_the_frame_rate():
    cfg = dataclasses.replace(CLEAN, noise_ar_phi=0.54)
    rho = {}
    for fps in (10.0, 60.0):
        rho[fps] = lag_corr(np.concatenate([error_chains(sample(seed, cfg, n_views=4, fps=fps)[0]) for seed in range(20)]), 1)
    assert rho[10.0] == pytest.approx(0.54, abs=0.06)
    assert rho[60.0] == pytest.approx(synth.per_frame(0.54, 60.0), abs=0.04)


def test_correlated_noise_keeps_the_marginal_scale():
    """Same sigma draws, same marginal error distribution: |error| / sigma matches i.i.d. noise."""
    corr = dataclasses.replace(CLEAN, noise_window_share=0.46, noise_ar_phi=0.54)
    ratios = {}
    for name, cfg in (("iid", CLEAN), ("corr", corr)):
        z = []
        for seed in range(60):
            s, _ = sample(seed, cfg, n_views=4, fps=10.0)
            ok = np.isfinite(s.keypoints).all(-1)
            z.append(((s.keypoints - s.true_keypoints) / s.sigma)[ok].ravel())
        ratios[name] = np.sqrt(np.mean(np.concatenate(z) ** 2))
    assert ratios["corr"] == pytest.approx(ratios["iid"], rel=0.08)


# --------------------------------------------------------------------------- shared 3D error


def pinhole_rig(rng, joints3d, n_views=4):
    rig = synth.RigConfig(opencv_probability=0.0, fisheye_probability=0.0, skew_probability=0.0)
    return synth.random_rig(rng, joints3d, n_views, rig)


def test_shared_3d_error_is_constant_shared_across_views_and_truth_stays_true():
    sd = (0.02, 0.03, 0.01)
    cfg = dataclasses.replace(CLEAN, noise_frac=(1e-7, 1e-7), min_sigma_px=1e-6, shared_offset_sd_m=sd)
    deltas = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        joints = toy_window(rng)
        cams = pinhole_rig(rng, joints)
        cams, truth, obs, _ = synth.corrupt(rng, cams, joints, NAMES, cfg, fps=30.0)
        np.testing.assert_allclose(truth, synth.project_views(cams, joints)[0])  # the target is the true 3D
        uv = np.moveaxis(obs.keypoints, 1, 0)  # (V, T, J, 2), pinhole: raw = undistorted
        X, ok = evaluate.weighted_dlt(cams, uv, np.ones_like(uv), np.moveaxis(obs.present, 1, 0))
        assert ok.all()
        delta = X - joints  # (T, J, 3): one 3D displacement per joint seen by every view
        np.testing.assert_allclose(delta, np.broadcast_to(delta[:1], delta.shape), atol=1e-4)  # constant in time
        reprojected = synth.project_views(cams, X)[0]
        np.testing.assert_allclose(reprojected, obs.keypoints, atol=1e-3)  # consistent in every view
        deltas.append(delta[0] @ synth.body_axes(joints, NAMES).T)  # in the body frame
    deltas = np.concatenate(deltas)
    np.testing.assert_allclose(deltas.mean(axis=0), 0.0, atol=0.004)
    np.testing.assert_allclose(deltas.std(axis=0), sd, rtol=0.15)


def test_shared_offset_mean_is_the_table_mirrored_and_forward_is_the_body_front():
    table = {"hip": [0.04, 0.01, -0.02], "ankle": [0.005, 0.03, 0.035]}
    cfg = synth.corruption_config({"shared_offset_mean_m": table}, base=dataclasses.replace(CLEAN, noise_frac=(1e-7, 1e-7), min_sigma_px=1e-6))
    assert cfg.shared_offset_mean_m == (("ankle", (0.005, 0.03, 0.035)), ("hip", (0.04, 0.01, -0.02)))
    rng = np.random.default_rng(3)
    joints = toy_window(rng)
    cams = pinhole_rig(rng, joints)
    cams, truth, obs, _ = synth.corrupt(rng, cams, joints, NAMES, cfg, fps=30.0)
    np.testing.assert_allclose(truth, synth.project_views(cams, joints)[0])
    uv = np.moveaxis(obs.keypoints, 1, 0)
    X, ok = evaluate.weighted_dlt(cams, uv, np.ones_like(uv), np.moveaxis(obs.present, 1, 0))
    assert ok.all()
    axes = synth.body_axes(joints, NAMES)
    lateral, up = axes[0], axes[2]
    forward = np.cross(lateral, up)
    assert forward @ [1.0, 0.0, 0.0] > 0.99  # the toy body faces +X, its walking direction
    delta = (X - joints).mean(axis=0)  # (J, 3) in world
    for k, name in enumerate(NAMES):
        part = synth.joint_part(name)
        if part not in table:
            np.testing.assert_allclose(delta[k], 0.0, atol=1e-4)
            continue
        medial, fwd, rise = table[part]
        towards_midline = -lateral if name.startswith("left") else lateral
        np.testing.assert_allclose(delta[k], medial * towards_midline + fwd * forward + rise * up, atol=1e-4)


def test_shared_offset_mean_table_is_validated():
    with pytest.raises(ValueError, match="unknown shared_offset_mean_m part"):
        synth.corruption_config({"shared_offset_mean_m": {"elbw": [0.0, 0.0, 0.0]}})
    with pytest.raises(ValueError, match="3 finite numbers"):
        synth.corruption_config({"shared_offset_mean_m": {"elbow": [0.0, 0.0]}})
    assert synth.joint_offset_means(NAMES, ()) is None


def test_body_axes():
    joints = toy_window(np.random.default_rng(0))
    axes = synth.body_axes(joints, NAMES)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(axes[2], [0, 0, 1])
    assert abs(axes[0] @ [0, 1, 0]) > 0.99  # the toy body's hips lie along +-Y
    np.testing.assert_array_equal(synth.body_axes(joints[:, :5], NAMES[:5]), np.eye(3))


def test_shared_drift_varies_in_time():
    cfg = dataclasses.replace(CLEAN, noise_frac=(1e-7, 1e-7), min_sigma_px=1e-6, shared_drift_sd_m=(0.02, 0.02, 0.02), shared_drift_phi=0.5)
    rng = np.random.default_rng(4)
    joints = toy_window(rng)
    cams = pinhole_rig(rng, joints)
    cams, truth, obs, _ = synth.corrupt(rng, cams, joints, NAMES, cfg, fps=10.0)
    uv = np.moveaxis(obs.keypoints, 1, 0)
    X, _ = evaluate.weighted_dlt(cams, uv, np.ones_like(uv), np.moveaxis(obs.present, 1, 0))
    delta = X - joints
    assert np.std(delta, axis=0).mean() > 0.005  # not constant over the window
    np.testing.assert_allclose(synth.project_views(cams, X)[0], obs.keypoints, atol=1e-3)  # still 3D-consistent


# --------------------------------------------------------------------------- near misses


def near_miss_cfg(**kw) -> synth.CorruptionConfig:
    fields = {"near_miss_joint_rate": (("wrist", 0.2), ("knee", 0.05)), "near_miss_continuation": 0.77}
    fields.update(kw)
    return dataclasses.replace(CLEAN, **fields)


def test_near_miss_rate_and_persistence():
    nm_wrist, nm_knee, nm_other, pairs = [], [], [], []
    wrists = [NAMES.index("left_wrist"), NAMES.index("right_wrist")]
    knees = [NAMES.index("left_knee"), NAMES.index("right_knee")]
    other = [k for k in range(len(NAMES)) if k not in wrists + knees]
    for seed in range(150):
        s, _ = sample(seed, near_miss_cfg(), n_views=4, fps=10.0)
        nm = has(s.corruption, Corruption.NEAR_MISS)
        assert np.all(has(s.corruption[nm], Corruption.SIGMA_BLIND))
        nm_wrist.append(nm[..., wrists].ravel())
        nm_knee.append(nm[..., knees].ravel())
        nm_other.append(nm[..., other].ravel())
        pairs.append(np.stack([nm[:-1].ravel(), nm[1:].ravel()]))
    assert np.concatenate(nm_wrist).mean() == pytest.approx(0.2, abs=0.02)
    assert np.concatenate(nm_knee).mean() == pytest.approx(0.05, abs=0.01)
    assert not np.concatenate(nm_other).any()
    a, b = np.concatenate(pairs, axis=1)
    assert b[a].mean() == pytest.approx(0.77, abs=0.04)  # P(again next frame), 10 fps
    assert b[~a].mean() < 0.05


def test_near_miss_leaves_sigma_and_other_keypoints_alone():
    for seed in range(20):
        off, _ = sample(seed, CLEAN, n_views=3)
        on, _ = sample(seed, near_miss_cfg(), n_views=3)
        nm = has(on.corruption, Corruption.NEAR_MISS)
        both = np.isfinite(off.keypoints).all(-1) & np.isfinite(on.keypoints).all(-1)
        np.testing.assert_array_equal(off.sigma[both], on.sigma[both])  # no sigma warning
        np.testing.assert_array_equal(off.keypoints[both & ~nm], on.keypoints[both & ~nm])
        assert np.all(np.linalg.norm(on.keypoints - off.keypoints, axis=-1)[both & nm] > 0)
        reported_off, reported_on = np.isfinite(off.keypoints).all(-1), np.isfinite(on.keypoints).all(-1)
        assert not (reported_on & ~reported_off).any()
        assert nm[reported_off & ~reported_on].all()  # only a near miss off the image is dropped


def test_near_miss_displacement_is_log_normal_of_the_box():
    cfg = near_miss_cfg(near_miss_snap_probability=0.0, near_miss_median_frac=0.185, near_miss_log_sd=0.4)
    ratios = []
    for seed in range(80):
        off, _ = sample(seed, CLEAN, n_views=3)
        on, _ = sample(seed, cfg, n_views=3)
        truth = on.true_keypoints
        box = synth.view_box_size(truth, np.isfinite(truth).all(-1) & np.stack(
            [C.inside_image(c, truth[:, v]) for v, c in enumerate(on.cameras)], axis=1))  # fmt: skip
        nm = has(on.corruption, Corruption.NEAR_MISS) & np.isfinite(on.keypoints).all(-1)
        shift = np.linalg.norm(on.keypoints - off.keypoints, axis=-1)
        ratios.append((shift / box[None, :, None])[nm])
        # a displacement run (a block of consecutive frames without spreading) is one fixed vector
        for v in range(3):
            for k in range(len(NAMES)):
                frames = np.flatnonzero(nm[:, v, k])
                for block in np.split(frames, np.flatnonzero(np.diff(frames) > 1) + 1):
                    d = on.keypoints[block, v, k] - off.keypoints[block, v, k]
                    np.testing.assert_allclose(d, np.broadcast_to(d[:1], d.shape), atol=1e-6)
    log_r = np.log(np.concatenate(ratios))
    assert np.exp(np.median(log_r)) == pytest.approx(0.185, rel=0.1)
    assert np.std(log_r) == pytest.approx(0.4, rel=0.15)


def test_near_miss_snaps_onto_another_joint():
    cfg = near_miss_cfg(near_miss_snap_probability=1.0)
    mirror = S.mirror_permutation(NAMES)
    snapped = 0
    for seed in range(30):
        off, _ = sample(seed, CLEAN, n_views=3)
        on, _ = sample(seed, cfg, n_views=3)
        nm = has(on.corruption, Corruption.NEAR_MISS) & np.isfinite(on.keypoints).all(-1)
        for t, v, k in zip(*np.nonzero(nm)):
            shift = on.keypoints[t, v, k] - off.keypoints[t, v, k]  # = truth of the other joint - own truth
            target = on.true_keypoints[t, v] - on.true_keypoints[t, v, k]
            j = int(np.argmin(np.linalg.norm(target - shift, axis=-1)))
            assert np.linalg.norm(target[j] - shift) < 1e-6 and j not in (k, mirror[k])
            snapped += 1
    assert snapped > 50


def test_near_miss_spreads_across_views():
    views = 4
    for spread, expect_all in ((1.0, True), (0.0, False)):
        counts, reported = [], []
        cfg = near_miss_cfg(near_miss_joint_rate=(("wrist", 0.05),), near_miss_spread_probability=spread)
        for seed in range(60):
            s, _ = sample(seed, cfg, n_views=views)
            counts.append(has(s.corruption, Corruption.NEAR_MISS).sum(axis=1).ravel())  # views per joint-frame
            off, _ = sample(seed, CLEAN, n_views=views)
            reported.append(np.isfinite(off.keypoints).all(-1).sum(axis=1).ravel())  # views that report it
        counts, reported = np.concatenate(counts), np.concatenate(reported)
        hit = counts > 0
        assert hit.sum() > 100
        if expect_all:
            np.testing.assert_array_equal(counts[hit], reported[hit])
        else:
            assert np.mean(counts[hit] >= 2) < 0.2  # independent views: about 0.08


# --------------------------------------------------------------------------- persistent swaps


def test_persistent_swap_runs():
    cfg = dataclasses.replace(CLEAN, swap_frame_rate=0.3, swap_continuation=0.66, swap_group_weights=(("ankles", 1.0),))
    on_frames = []
    for seed in range(100):
        s, _ = sample(seed, cfg, n_views=4, fps=10.0)
        swapped = has(s.corruption, Corruption.SWAPPED)
        assert np.array_equal(swapped, s.source_joint != np.arange(len(NAMES)))
        assert {NAMES[k] for k in np.flatnonzero(swapped.any(axis=(0, 1)))} <= {"left_ankle", "right_ankle"}
        on_frames.append(swapped.any(axis=2))  # (T, V)
    on = np.concatenate(on_frames, axis=1)
    assert on.mean() == pytest.approx(0.3, abs=0.03)
    assert on[1:][on[:-1]].mean() == pytest.approx(0.66, abs=0.05)


# --------------------------------------------------------------------------- constant sigma


def test_constant_sigma():
    cfg = synth.CorruptionConfig(constant_sigma_probability=1.0, outlier_rate=(0.05, 0.05))
    for seed in range(10):
        s, _ = sample(seed, cfg, n_views=3)
        sig = s.sigma[np.isfinite(s.sigma)]
        assert np.all(sig == sig[0]) and 3.0 <= sig[0] <= 10.0
        outlier = has(s.corruption, Corruption.OUTLIER)
        assert np.all(has(s.corruption[outlier], Corruption.SIGMA_BLIND))
    half = dataclasses.replace(CLEAN, constant_sigma_probability=0.5)
    constant = []
    for seed in range(200):
        sig = sample(seed, half, n_views=2, window=2)[0].sigma
        sig = sig[np.isfinite(sig)]
        constant.append(bool(np.all(sig == sig[0])))
    assert np.mean(constant) == pytest.approx(0.5, abs=0.1)


# --------------------------------------------------------------------------- configs


def test_data_target_fps_flows_into_synth():
    assert TR.synth_config(TR.PRESETS["shipped"]).target_fps == synth.SynthConfig().target_fps
    cfg = TR.merge_config(TR.PRESETS["shipped"], {"data": {"target_fps": [10, 30]}})
    assert cfg.data.target_fps == (10.0, 30.0) and TR.synth_config(cfg).target_fps == (10.0, 30.0)
    assert TR.TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="target_fps"):
        TR.DataConfig(target_fps=(0.0,))


@pytest.mark.skipif(not REAL1.is_file(), reason="preset not written yet")
def test_real1_preset_loads_and_turns_the_options_on():
    cfg = TR.merge_config(TR.PRESETS["shipped"], json.loads(REAL1.read_text()))
    cc = TR.synth_config(cfg).corruption
    assert dict(cc.near_miss_joint_rate)["wrist"] == 0.065 and cc.near_miss_continuation == 0.77
    assert cc.noise_window_share == 0.46 and cc.noise_ar_phi == 0.54
    assert cc.shared_offset_sd_m == (0.014, 0.022, 0.018) and cc.constant_sigma_probability == 0.5
    assert 10.0 in TR.synth_config(cfg).target_fps
    s, _ = sample(0, cc, n_views=4, fps=10.0)
    assert np.isfinite(s.keypoints).any()


@pytest.mark.skipif(not (CONFIGS / "compiler-t9-real1.json").is_file(), reason="config not written yet")
def test_real1_training_config_fine_tunes_the_t9_compiler():
    cfg = TR.load_config(str(CONFIGS / "compiler-t9-real1.json"))
    base = TR.load_config(str(CONFIGS / "compiler-t9.json"))
    assert cfg.model == base.model  # init_from needs the same architecture
    assert cfg.init_from and cfg.init_from.startswith("runs/compiler-t9/")
    preset = TR.merge_config(cfg, json.loads(REAL1.read_text()))
    assert preset.data == cfg.data  # the training config carries the preset exactly
