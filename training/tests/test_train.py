"""Training: targets, schedule, evaluation geometry, a short run with checkpoint and resume."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from support import requires_mocap

from upose3d_train import camera as cam_mod
from upose3d_train import compiler as C, evaluate, skeleton, synth, train as TR

torch.set_num_threads(1)
NAMES = skeleton.COCO_17


def toy_window(rng, n_frames: int) -> np.ndarray:
    """(T, 17, 3) metres: a crude standing body."""
    base = np.zeros((len(NAMES), 3))
    base[:, 2] = np.linspace(1.7, 0.05, len(NAMES))
    for k, name in enumerate(NAMES):
        base[k, 1] = 0.15 if "left" in name else (-0.15 if "right" in name else 0.0)
    return base[None] + rng.normal(0, 0.01, (n_frames, len(NAMES), 3))


def test_targets_are_normalized_undistorted_truth(rng):
    cfg = synth.SynthConfig(window=3, joints=NAMES)
    for _ in range(5):
        sample = synth.make_sample(rng, toy_window(rng, 3), cfg, n_views=3)
        w = TR.window_from_sample(sample, target_limit=5.0)
        assert w.points.shape == (3, 3, len(NAMES), 3, 5) and w.target.shape == (3, 3, len(NAMES), 2)
        for v, cam in enumerate(sample.cameras):
            truth, front = cam_mod.project_undistorted(cam, sample.joints3d)
            use = w.weight[v] > 0
            assert not (use & ~front).any()
            back = w.target[v] * w.scale[v] + w.centre[v]
            np.testing.assert_allclose(back[use], truth[use], rtol=1e-5, atol=1e-3)
            assert (np.abs(w.target[v][use]) <= 5.0).all()


def test_schedule_warmup_cosine_and_time_budget():
    optim = TR.OptimConfig(lr=1.0, warmup_steps=10, steps=110, min_lr_ratio=0.1)
    assert TR.learning_rate(0, optim) == pytest.approx(0.1)
    assert TR.learning_rate(9, optim) == pytest.approx(1.0)
    assert TR.learning_rate(60, optim) == pytest.approx(0.55)
    assert TR.learning_rate(110, optim) == pytest.approx(0.1)
    timed = dataclasses.replace(optim, time_budget_minutes=1.0)
    assert TR.learning_rate(20, timed, elapsed_s=60.0) == pytest.approx(0.1)
    assert TR.schedule_progress(20, timed, elapsed_s=30.0) == pytest.approx(0.5)


def test_weighted_dlt_recovers_points(rng):
    cfg = synth.SynthConfig(window=2, joints=NAMES)
    sample = synth.make_sample(rng, toy_window(rng, 2), cfg, n_views=4)
    truth = np.stack([cam_mod.project_undistorted(c, sample.joints3d)[0] for c in sample.cameras])
    sigma = np.ones(truth.shape)
    use = np.all(np.isfinite(truth), axis=-1)
    X, ok = evaluate.weighted_dlt(sample.cameras, truth, sigma, use)
    assert ok.all()
    np.testing.assert_allclose(X, sample.joints3d, atol=1e-6)
    use[1:] = False  # a single view cannot triangulate
    _, ok = evaluate.weighted_dlt(sample.cameras, truth, sigma, use)
    assert not ok.any()


def test_config_presets_round_trip(tmp_path):
    for cfg in TR.PRESETS.values():
        assert TR.TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    path = tmp_path / "c.json"
    path.write_text(json.dumps(TR.PRESETS["tiny"].to_dict()))
    assert TR.load_config(str(path)) == TR.PRESETS["tiny"]


@requires_mocap
def test_short_run_checkpoints_and_resumes(tmp_path):
    tiny = TR.PRESETS["tiny"]
    cfg = dataclasses.replace(tiny, threads=1, data=dataclasses.replace(tiny.data, val_samples=2, reuse=2, pool_samples=8))
    run = tmp_path / "run"
    TR.train(dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, steps=2)), run)
    state = TR.load_checkpoint(run / TR.CHECKPOINT_NAME)
    assert state["step"] == 2 and (run / TR.BEST_NAME).is_file()
    TR.train(cfg, run, resume=True)
    records = [json.loads(line) for line in (run / TR.LOG_NAME).read_text().splitlines()]
    assert [r["step"] for r in records if r["event"] == "train"] == [1, 2, 3, 4]
    assert records[-1]["event"] == "done" and records[-1]["step"] == 4
    val = [r for r in records if r["event"] == "val"]
    assert val and all(np.isfinite(r["val_loss"]) and np.isfinite(r["val_2d_px"]) for r in val)
    model, loaded_cfg, _ = TR.model_from_checkpoint(run / TR.CHECKPOINT_NAME)
    assert isinstance(model, C.PoseCompiler) and loaded_cfg.model == cfg.model


@requires_mocap
def test_sigterm_saves_a_checkpoint_and_the_run_resumes(tmp_path, monkeypatch):
    """The end of a sitting: SIGTERM finishes the step, saves the checkpoint, logs
    `stopped`; the next sitting resumes from that step."""
    import os
    import signal

    tiny = TR.PRESETS["tiny"]
    cfg = dataclasses.replace(tiny, threads=1, data=dataclasses.replace(tiny.data, val_samples=2, reuse=2, pool_samples=8))
    run = tmp_path / "run"
    real_step = TR.train_step
    calls = []

    def step_then_sigterm(*args, **kwargs):
        loss = real_step(*args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return loss

    monkeypatch.setattr(TR, "train_step", step_then_sigterm)
    TR.train(cfg, run)
    records = [json.loads(line) for line in (run / TR.LOG_NAME).read_text().splitlines()]
    assert records[-1]["event"] == "stopped" and records[-1]["step"] == 2
    assert TR.load_checkpoint(run / TR.CHECKPOINT_NAME)["step"] == 2
    monkeypatch.setattr(TR, "train_step", real_step)
    TR.train(cfg, run, resume=True)
    records = [json.loads(line) for line in (run / TR.LOG_NAME).read_text().splitlines()]
    assert records[-1]["event"] == "done" and records[-1]["step"] == 4


@requires_mocap
def test_init_from_starts_a_fresh_run_from_another_runs_weights(tmp_path):
    """A fine-tune: step 0 with the other run's weights (not a fresh initialization), and
    a checkpoint of another architecture is refused."""
    tiny = TR.PRESETS["tiny"]
    data = dataclasses.replace(tiny.data, val_samples=2, reuse=2, pool_samples=8)
    cfg = dataclasses.replace(tiny, threads=1, data=data, optim=dataclasses.replace(tiny.optim, steps=2))
    TR.train(cfg, tmp_path / "base")
    base = TR.load_checkpoint(tmp_path / "base" / TR.CHECKPOINT_NAME)
    fine = dataclasses.replace(cfg, seed=cfg.seed + 1, init_from=str(tmp_path / "base" / TR.CHECKPOINT_NAME))
    model = C.PoseCompiler(fine.model)
    loaded = TR.initial_weights(fine, model)
    assert loaded == {"path": fine.init_from, "step": 2}
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, base["model"][name]), name
    TR.train(fine, tmp_path / "fine")
    start = json.loads((tmp_path / "fine" / TR.LOG_NAME).read_text().splitlines()[0])
    assert start["event"] == "start" and start["step"] == 0 and start["init_from"]["step"] == 2
    other = dataclasses.replace(fine, model=dataclasses.replace(fine.model, hidden=fine.model.hidden * 2))
    with pytest.raises(ValueError, match="model configuration differs"):
        TR.initial_weights(other, C.PoseCompiler(other.model))


def test_a_shallower_fine_tune_keeps_the_first_blocks_and_every_other_weight(tmp_path):
    """init_from a deeper checkpoint: the first point / spatiotemporal blocks and every
    weight outside the dropped blocks are the checkpoint's; a wider model is refused."""
    tiny = TR.PRESETS["tiny"]
    deep_model = dataclasses.replace(tiny.model, point_blocks=2, st_blocks=2)
    deep = dataclasses.replace(tiny, model=deep_model)
    deep_compiler = C.PoseCompiler(deep_model)
    optimizer = torch.optim.AdamW(deep_compiler.parameters())
    TR.save_checkpoint(tmp_path / "deep.pt", deep_compiler, optimizer, 7, deep, None)
    shallow = dataclasses.replace(tiny, init_from=str(tmp_path / "deep.pt"))
    model = C.PoseCompiler(shallow.model)
    loaded = TR.initial_weights(shallow, model)
    assert loaded["step"] == 7 and loaded["blocks_from"] == {"point_blocks": 2, "st_blocks": 2, "point_attention": True}
    source = deep_compiler.state_dict()
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, source[name]), name
    assert any(name not in model.state_dict() for name in source)
    deeper = dataclasses.replace(shallow, model=dataclasses.replace(tiny.model, point_blocks=3))
    with pytest.raises(ValueError, match="more than"):
        TR.initial_weights(deeper, C.PoseCompiler(deeper.model))


def test_a_fine_tune_may_drop_the_point_attention_but_not_add_it(tmp_path):
    """init_from a model with point attention into one without: every weight but the point
    blocks' attention (and its norm) is the checkpoint's; the other way round is refused."""
    tiny = TR.PRESETS["tiny"]
    with_attention = C.PoseCompiler(tiny.model)
    TR.save_checkpoint(tmp_path / "attn.pt", with_attention, torch.optim.AdamW(with_attention.parameters()), 5, tiny, None)
    pointwise_model = dataclasses.replace(tiny.model, point_attention=False)
    pointwise = dataclasses.replace(tiny, model=pointwise_model, init_from=str(tmp_path / "attn.pt"))
    model = C.PoseCompiler(pointwise_model)
    loaded = TR.initial_weights(pointwise, model)
    assert loaded["blocks_from"]["point_attention"] is True
    source = with_attention.state_dict()
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, source[name]), name
    dropped = sorted(set(source) - set(model.state_dict()))
    assert dropped and all(".attn." in n or ".norm1." in n for n in dropped) and all("point_encoder" in n for n in dropped)
    TR.save_checkpoint(tmp_path / "pointwise.pt", model, torch.optim.AdamW(model.parameters()), 5, pointwise, None)
    back = dataclasses.replace(tiny, init_from=str(tmp_path / "pointwise.pt"))
    with pytest.raises(ValueError, match="point attention"):
        TR.initial_weights(back, C.PoseCompiler(back.model))


def test_a_point_block_without_attention_is_its_feed_forward_alone():
    torch.manual_seed(0)
    block = C.PointBlock(8, 2, 2.0, 0.0, attention=False)
    x = torch.randn(3, 4, 8)
    bias = torch.zeros(3, 1, 1, 4)
    torch.testing.assert_close(block(x, bias), x + block.ffn(block.norm2(x)))
    assert not hasattr(block, "attn")
    # the points of a cloud no longer see each other: changing one leaves the others alone
    y = x.clone()
    y[:, 0] += 1.0
    torch.testing.assert_close(block(y, bias)[:, 1:], block(x, bias)[:, 1:])
