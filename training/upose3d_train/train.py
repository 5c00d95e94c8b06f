"""Training of the pose compiler on synthetic multi-view windows.

Owns: the training configuration (``TrainConfig``: model, data, optimizer, run
settings; presets and JSON files), the on-the-fly batches (``synth.SynthDataset`` of
the train split -> ``pointcloud`` clouds -> normalized targets), the RLE loss, AdamW
with linear warm-up then cosine decay, resumable checkpoints, the fixed validation
set (validation split, by file) and the JSONL log.

Targets: for reference view i, the ground-truth 2D keypoint of that view (the true
3D joint projected to **undistorted** pixels), normalized by view i's box:
``(x - c_i) / s_i``. A target counts when it is in front of the camera, within
``target_limit`` half-boxes of the box centre, and the view's box came from its
keypoints (at least 2 valid ones in the window), not from the image fallback.

Log (``<run>/log.jsonl``, one JSON object a line): ``{"event": "train", "step",
"loss", "lr", "step_s", "data_s", ...}`` every ``log_every`` steps and ``{"event":
"val", "step", "val_loss", "val_2d_px", "val_2d_input_px", "val_mpjpe_mm", ...}``
every ``eval_every`` steps (3D errors from a weighted DLT of mu', ``evaluate.py``).

Run from ``training/`` (``cd training``):

    ../.venv/bin/python -m upose3d_train.train --config shipped --run-dir runs/compiler-shipped
    ../.venv/bin/python -m upose3d_train.train --run-dir runs/compiler-shipped --resume
    ../.venv/bin/python -m upose3d_train.train --config tiny --benchmark 5   # time steps only

``--config`` takes a preset (``shipped``, ``paper``, ``tiny``) or a JSON file (e.g.
``configs/compiler-shipped.json``). Resuming reads ``<run>/config.json`` and restores
model, optimizer, step, elapsed time and best validation; the data stream is re-seeded
from (seed, step), so a resumed run sees fresh (not identical) samples. ``best.pt``
holds the weights of the lowest validation loss, ``checkpoint.pt`` the latest state.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import camera as cam_mod
from . import compiler as comp
from . import evaluate, mocap, paths, synth
from .compiler import CompilerConfig, PoseCompiler

CHECKPOINT_NAME = "checkpoint.pt"
BEST_NAME = "best.pt"
CONFIG_NAME = "config.json"
LOG_NAME = "log.jsonl"
RUNS_DIR = paths.TRAINING_DIR / "runs"
CONFIGS_DIR = paths.TRAINING_DIR / "configs"
CHECKPOINT_FORMAT = "upose3d-compiler-checkpoint-v1"
#: A view needs this many valid keypoints in the window for its box to come from them.
MIN_BOX_KEYPOINTS = 2
#: Items (reference-view windows) per forward pass during validation.
EVAL_CHUNK_ITEMS = 512


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class DataConfig:
    """Synthetic batches: views per sample, batch size, validation set."""

    min_views: int = 2
    max_views: int = 6
    # Reference-view windows per step (approximately: samples = round(items / views)).
    batch_items: int = 128
    target_limit: float = 5.0  # half-boxes
    # Replay: each step draws ``batch / reuse`` fresh samples into a pool (one per view
    # count, ``pool_samples`` long) and its batch from that pool, so each sample is used
    # ``reuse`` times on average. 1 = every batch fresh. Sample synthesis costs more CPU
    # than a step of the small compiler (mostly random lenses being checked).
    reuse: int = 1
    pool_samples: int = 1024
    val_samples: int = 200
    val_seed: int = 20240917
    # Overrides of ``synth.CorruptionConfig`` fields (JSON values; lists become tuples) and
    # of ``synth.JOINT_NOISE_FACTOR`` by body part; empty = the synth defaults exactly.
    # E.g. ``configs/corruption-h36m-sh.json`` (fitted to Human3.6M detections).
    corruption: dict = field(default_factory=dict)
    joint_noise_factor: dict = field(default_factory=dict)
    # Frame rates the windows are resampled to (``synth.SynthConfig.target_fps``, one drawn
    # per sample); empty = the synth default.
    target_fps: tuple[float, ...] = ()
    # Other corruption mixes drawn in place of ``corruption`` for a share of the training
    # samples: ``[{"weight": w, "corruption": {...}, "joint_noise_factor": {...}}, ...]``,
    # each a full set of overrides of the synth defaults (``{}`` = the defaults), the
    # weights summing to < 1; ``corruption`` takes the rest. Validation uses ``corruption``
    # alone, so its figures stay comparable with runs without a mix. Empty = no extra draw.
    corruption_mix: tuple[dict, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "target_fps", tuple(float(f) for f in self.target_fps))
        if any(f <= 0 for f in self.target_fps):
            raise ValueError(f"data.target_fps must be positive, got {list(self.target_fps)}")
        object.__setattr__(self, "corruption_mix", tuple(dict(m) for m in self.corruption_mix))
        self.corruption_config()  # unknown keys fail at load time, not in a data worker
        self.mixed_corruption_configs()

    def corruption_config(self) -> synth.CorruptionConfig:
        return synth.corruption_config(self.corruption, self.joint_noise_factor)

    def mixed_corruption_configs(self) -> list[tuple[float, synth.CorruptionConfig]]:
        """(share, config) of every training corruption mix, ``corruption`` first."""
        mixed = []
        for entry in self.corruption_mix:
            unknown = sorted(set(entry) - {"weight", "corruption", "joint_noise_factor"})
            if unknown:
                raise ValueError(f"unknown data.corruption_mix key(s) {unknown}")
            weight = float(entry.get("weight", 0.0))
            if not weight > 0.0:
                raise ValueError(f"data.corruption_mix weights must be positive, got {weight}")
            mixed.append((weight, synth.corruption_config(entry.get("corruption"), entry.get("joint_noise_factor"))))
        rest = 1.0 - sum(w for w, _ in mixed)
        if rest <= 0.0:
            raise ValueError(f"data.corruption_mix weights must sum to < 1, got {1.0 - rest:.3f}")
        return [(rest, self.corruption_config())] + mixed


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-3
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 200
    steps: int = 4000
    # Wall-clock budget of the training loop (minutes, summed over resumes); when set, the
    # cosine runs over whichever of steps / time is further along and training stops at
    # either end. Keeps a run on a shared CPU within its budget whatever the load.
    time_budget_minutes: float | None = None
    min_lr_ratio: float = 0.02
    grad_clip: float = 1.0
    # 1 = the exact negative log-density the server evaluates; 2 = the original RLE code.
    loss_log_sigma_weight: float = 1.0


@dataclass(frozen=True)
class TrainConfig:
    name: str = "compiler-shipped"
    model: CompilerConfig = field(default_factory=lambda: comp.SHIPPED_CONFIG)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    seed: int = 0
    threads: int = 2
    workers: int = 0  # data worker processes (0 = build batches in the training process)
    log_every: int = 20
    eval_every: int = 250
    checkpoint_minutes: float = 5.0
    # A fresh run (no checkpoint of its own) starts from this checkpoint's weights, with its
    # own optimizer and schedule: a fine-tune (path relative to training/, or absolute).
    init_from: str | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        values = dict(data)
        if "model" in values:
            values["model"] = CompilerConfig.from_dict(values["model"])
        if "data" in values:
            values["data"] = DataConfig(**values["data"])
        if "optim" in values:
            optim = dict(values["optim"])
            if "betas" in optim:
                optim["betas"] = tuple(optim["betas"])
            values["optim"] = OptimConfig(**optim)
        return cls(**values)


PRESETS: dict[str, TrainConfig] = {
    "shipped": TrainConfig(
        data=DataConfig(min_views=2, max_views=6, batch_items=128, reuse=4),
        optim=OptimConfig(lr=1e-3, steps=8000, warmup_steps=200, time_budget_minutes=85.0),
        threads=1, workers=0,
    ),
    "paper": TrainConfig(
        name="compiler-paper", model=comp.PAPER_CONFIG,
        data=DataConfig(min_views=4, max_views=4, batch_items=256), optim=OptimConfig(steps=100_000, warmup_steps=2000),
    ),
    "tiny": TrainConfig(
        name="compiler-tiny", model=comp.TINY_CONFIG,
        data=DataConfig(min_views=2, max_views=3, batch_items=8, val_samples=4),
        optim=OptimConfig(steps=4, warmup_steps=1), log_every=1, eval_every=2,
    ),
}  # fmt: skip


def _config_json(spec: str) -> dict:
    path = Path(spec)
    if not path.is_file() and (CONFIGS_DIR / spec).is_file():
        path = CONFIGS_DIR / spec
    return json.loads(path.read_text())


def load_config(spec: str) -> TrainConfig:
    """A preset name, or a JSON file (a full or partial ``TrainConfig``)."""
    if spec in PRESETS:
        return PRESETS[spec]
    return TrainConfig.from_dict(_config_json(spec))


def merge_config(cfg: TrainConfig, overlay: dict) -> TrainConfig:
    """``cfg`` with a partial ``TrainConfig`` dict merged in (nested dicts key by key;
    ``data.corruption`` / ``data.joint_noise_factor`` too, so overlays stack)."""

    def merge(base, extra):
        if isinstance(base, dict) and isinstance(extra, dict):
            return {**base, **{k: merge(base.get(k), v) for k, v in extra.items()}}
        return extra

    return TrainConfig.from_dict(merge(cfg.to_dict(), overlay))


# --------------------------------------------------------------------------- windows and batches


@dataclass(frozen=True)
class Window:
    """One synthetic sample as V compiler items, with what evaluation needs."""

    points: np.ndarray  # (V, T, J, V, F) float32
    mask: np.ndarray  # (V, T, J, V) float32
    target: np.ndarray  # (V, T, J, 2) float32, normalized by each reference view's box
    weight: np.ndarray  # (V, T, J) float32
    cameras: list
    centre: np.ndarray  # (V, 2)
    scale: np.ndarray  # (V,)
    joints3d: np.ndarray  # (T, J, 3) metres
    truth_px: np.ndarray  # (V, T, J, 2) undistorted pixels (NaN behind the camera)
    input_px: np.ndarray  # (T, V, J, 2) undistorted input keypoints (NaN where invalid)
    input_sigma: np.ndarray  # (T, V, J, 2)
    input_valid: np.ndarray  # (T, V, J)


def window_from_sample(sample: synth.SynthSample, target_limit: float) -> Window:
    clouds = sample.point_clouds()
    truth = np.stack([cam_mod.project_undistorted(c, sample.joints3d)[0] for c in sample.cameras])  # (V, T, J, 2)
    target = (truth - clouds.centre[:, None, None, :]) / clouds.scale[:, None, None, None]
    box_from_keypoints = clouds.valid.sum(axis=(0, 2)) >= MIN_BOX_KEYPOINTS  # (V,)
    with np.errstate(invalid="ignore"):
        usable = np.all(np.isfinite(target) & (np.abs(target) <= target_limit), axis=-1)
    usable &= box_from_keypoints[:, None, None]
    return Window(
        points=clouds.points.astype(np.float32),
        mask=clouds.mask.astype(np.float32),
        target=np.nan_to_num(target).astype(np.float32),
        weight=usable.astype(np.float32),
        cameras=sample.cameras,
        centre=clouds.centre,
        scale=clouds.scale,
        joints3d=sample.joints3d,
        truth_px=truth,
        input_px=clouds.undistorted,
        input_sigma=sample.sigma,
        input_valid=clouds.valid,
    )


def collate(windows: list[Window]) -> dict[str, torch.Tensor]:
    """Concatenate the items of windows with the same view count."""
    return {
        key: torch.from_numpy(np.concatenate([getattr(w, key) for w in windows]))
        for key in ("points", "mask", "target", "weight")
    }


def synth_config(cfg: TrainConfig) -> synth.SynthConfig:
    fps = {"target_fps": cfg.data.target_fps} if cfg.data.target_fps else {}
    return synth.SynthConfig(window=cfg.model.window, joints=cfg.model.joint_names, corruption=cfg.data.corruption_config(), **fps)


class BatchStream(torch.utils.data.IterableDataset):
    """Endless training batches; each batch draws one view count and enough samples.

    With ``data.reuse > 1`` the samples come from a replay pool per view count.
    """

    def __init__(self, cfg: TrainConfig, seed: tuple[int, ...]) -> None:
        super().__init__()
        self.cfg = cfg
        self.seed = seed
        self.dataset = synth.SynthDataset(split=mocap.TRAIN, config=synth_config(cfg))
        self.pools: dict[int, collections.deque] = {}
        mixed = cfg.data.mixed_corruption_configs()
        self.mix_shares = np.array([w for w, _ in mixed])
        self.mix_configs = [dataclasses.replace(self.dataset.config, corruption=c) for _, c in mixed]

    def synth_config_for_sample(self, rng: np.random.Generator) -> synth.SynthConfig:
        """The synth config of the next sample: ``data.corruption``'s, or one of the mix
        drawn by its share (no draw without a mix, so such runs keep their exact stream)."""
        if len(self.mix_configs) == 1:
            return self.mix_configs[0]
        return self.mix_configs[int(rng.choice(len(self.mix_configs), p=self.mix_shares))]

    def fresh(self, rng: np.random.Generator, n_views: int) -> Window:
        sample = self.dataset.sample(rng, n_views, self.synth_config_for_sample(rng))
        return window_from_sample(sample, self.cfg.data.target_limit)

    def batch(self, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        data = self.cfg.data
        n_views = int(rng.integers(data.min_views, data.max_views + 1))
        n_samples = max(1, round(data.batch_items / n_views))
        if data.reuse <= 1:
            return collate([self.fresh(rng, n_views) for _ in range(n_samples)])
        pool = self.pools.setdefault(n_views, collections.deque(maxlen=data.pool_samples))
        pool.extend(self.fresh(rng, n_views) for _ in range(max(1, round(n_samples / data.reuse))))
        picks = rng.choice(len(pool), size=n_samples, replace=len(pool) < n_samples)
        return collate([pool[int(i)] for i in picks])

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker = info.id if info is not None else 0
        rng = np.random.default_rng(list(self.seed) + [worker])
        while True:
            yield self.batch(rng)


def batch_iterator(cfg: TrainConfig, start_step: int):
    stream = BatchStream(cfg, (cfg.seed, start_step))
    if cfg.workers <= 0:
        return iter(stream)
    loader = torch.utils.data.DataLoader(
        stream, batch_size=None, num_workers=cfg.workers, prefetch_factor=2, persistent_workers=True,
        worker_init_fn=_worker_init,
    )  # fmt: skip
    return iter(loader)


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def validation_windows(cfg: TrainConfig) -> list[Window]:
    """The fixed validation set: samples of the validation split, varied view counts."""
    dataset = synth.SynthDataset(split=mocap.VALIDATION, config=synth_config(cfg))
    rng = np.random.default_rng(cfg.data.val_seed)
    views = np.arange(cfg.data.val_samples) % (cfg.data.max_views - cfg.data.min_views + 1) + cfg.data.min_views
    return [window_from_sample(dataset.sample(rng, int(v)), cfg.data.target_limit) for v in views]


# --------------------------------------------------------------------------- optimization


def schedule_progress(step: int, optim: OptimConfig, elapsed_s: float = 0.0) -> float:
    """Fraction (0..1) of the decay phase done, by steps or by the time budget."""
    progress = (step - optim.warmup_steps) / max(1, optim.steps - optim.warmup_steps)
    if optim.time_budget_minutes:
        progress = max(progress, elapsed_s / (60.0 * optim.time_budget_minutes))
    return min(1.0, max(0.0, progress))


def learning_rate(step: int, optim: OptimConfig, elapsed_s: float = 0.0) -> float:
    """Linear warm-up to ``lr``, then cosine decay to ``min_lr_ratio * lr`` (``schedule_progress``)."""
    if step < optim.warmup_steps:
        return optim.lr * (step + 1) / optim.warmup_steps
    progress = schedule_progress(step, optim, elapsed_s)
    cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
    return optim.lr * (optim.min_lr_ratio + (1.0 - optim.min_lr_ratio) * cosine)


def make_optimizer(model: PoseCompiler, optim: OptimConfig) -> torch.optim.Optimizer:
    """AdamW; no weight decay on biases, norms, embeddings and the missing token."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        (no_decay if param.ndim < 2 or "embedding" in name else decay).append(param)
    groups = [{"params": decay, "weight_decay": optim.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=optim.lr, betas=optim.betas)


def batch_loss(model: PoseCompiler, batch: dict[str, torch.Tensor], log_sigma_weight: float) -> torch.Tensor:
    mu, sigma = model(batch["points"], batch["mask"])
    nll = comp.rle_nll(mu, sigma, batch["target"], model.flow, log_sigma_weight)
    return comp.masked_mean(nll, batch["weight"])


def train_step(model, optimizer, batch, step: int, optim: OptimConfig, elapsed_s: float = 0.0) -> float:
    lr = learning_rate(step, optim, elapsed_s)
    for group in optimizer.param_groups:
        group["lr"] = lr
    model.train()
    loss = batch_loss(model, batch, optim.loss_log_sigma_weight)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if optim.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), optim.grad_clip)
    optimizer.step()
    return float(loss.detach())


# --------------------------------------------------------------------------- validation


@torch.no_grad()
def predict_windows(model: PoseCompiler, windows: list[Window]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(mu, sigma) per window, each (V, T, J, 2) normalized."""
    model.eval()
    out, pending = [], []

    def flush():
        if not pending:
            return
        points = torch.from_numpy(np.concatenate([w.points for w in pending]))
        mask = torch.from_numpy(np.concatenate([w.mask for w in pending]))
        mu, sigma = model(points, mask)
        offsets = np.cumsum([0] + [len(w.cameras) for w in pending])
        for a, b in zip(offsets[:-1], offsets[1:]):
            out.append((mu[a:b].numpy().astype(np.float64), sigma[a:b].numpy().astype(np.float64)))
        pending.clear()

    for w in windows:  # windows of equal view count share a forward pass
        if pending and (len(pending[0].cameras) != len(w.cameras) or sum(len(p.cameras) for p in pending) >= EVAL_CHUNK_ITEMS):
            flush()
        pending.append(w)
    flush()
    return out


@torch.no_grad()
def validate(model: PoseCompiler, windows: list[Window], log_sigma_weight: float = 1.0) -> dict[str, float]:
    """Validation loss, 2D errors (px, undistorted) and 3D errors (mm) of DLT on mu'."""
    predictions = predict_windows(model, windows)
    losses, weights = [], []
    err2d, err2d_common, err2d_in, err3d_all, err3d, err3d_in = [], [], [], [], [], []
    for w, (mu, sigma) in zip(windows, predictions):
        nll = comp.rle_nll(torch.from_numpy(mu).float(), torch.from_numpy(sigma).float(), torch.from_numpy(w.target), model.flow, log_sigma_weight)
        losses.append(float((torch.nan_to_num(nll) * torch.from_numpy(w.weight)).sum()))
        weights.append(float(w.weight.sum()))
        use = w.weight > 0
        mu_px = mu * w.scale[:, None, None, None] + w.centre[:, None, None, :]
        sigma_px = sigma * w.scale[:, None, None, None]
        input_px = np.moveaxis(w.input_px, 1, 0)  # (V, T, J, 2)
        input_valid = np.moveaxis(w.input_valid, 1, 0)
        e2d = np.linalg.norm(mu_px - w.truth_px, axis=-1)
        err2d.append(e2d[use])
        err2d_common.append(e2d[use & input_valid])
        err2d_in.append(np.linalg.norm(input_px - w.truth_px, axis=-1)[use & input_valid])
        X, ok = evaluate.weighted_dlt(w.cameras, mu_px, sigma_px, np.ones(mu.shape[:-1], dtype=bool))
        X_in, ok_in = evaluate.weighted_dlt(w.cameras, input_px, np.moveaxis(np.nan_to_num(w.input_sigma, nan=1.0), 1, 0), input_valid)
        e = np.linalg.norm(X - w.joints3d, axis=-1) * evaluate.METRES_TO_MM
        e_in = np.linalg.norm(X_in - w.joints3d, axis=-1) * evaluate.METRES_TO_MM
        err3d_all.append(e[ok])
        err3d.append(e[ok & ok_in])
        err3d_in.append(e_in[ok & ok_in])
    s2, s2c, s2i = evaluate.error_summary(err2d), evaluate.error_summary(err2d_common), evaluate.error_summary(err2d_in)
    s3a, s3, s3i = evaluate.error_summary(err3d_all), evaluate.error_summary(err3d), evaluate.error_summary(err3d_in)
    return {
        "val_loss": sum(losses) / max(sum(weights), 1.0),
        "val_2d_px": s2["mean"], "val_2d_median_px": s2["median"],
        "val_2d_common_px": s2c["mean"], "val_2d_common_median_px": s2c["median"],
        "val_2d_input_px": s2i["mean"], "val_2d_input_median_px": s2i["median"],
        "val_mpjpe_mm": s3a["mean"], "val_mpjpe_median_mm": s3a["median"],
        "val_mpjpe_common_mm": s3["mean"], "val_mpjpe_input_dlt_mm": s3i["mean"],
        "val_mpjpe_input_dlt_median_mm": s3i["median"],
    }  # fmt: skip


# --------------------------------------------------------------------------- checkpoints and logs


def save_checkpoint(path: Path, model, optimizer, step: int, cfg: TrainConfig, best: dict | None, elapsed_s: float = 0.0) -> None:
    """Atomic write (temporary file, then rename)."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "config": cfg.to_dict(),
        "step": step,
        "elapsed_s": elapsed_s,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "best": best,
        "saved_at": time.time(),
    }
    write_checkpoint_file(state, path)


def write_checkpoint_file(state: dict, path: Path) -> None:
    """``torch.save`` to a temporary file, then rename: a crash never leaves half a checkpoint."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def read_checkpoint_file(path: Path, fmt: str, what: str) -> dict:
    """A checkpoint of ``format`` ``fmt``; ``ValueError`` naming ``what`` for anything else."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("format") != fmt:
        raise ValueError(f"{path} is not a {what} checkpoint")
    return state


def load_checkpoint(path: Path) -> dict:
    return read_checkpoint_file(path, CHECKPOINT_FORMAT, "compiler")


def resume_state(checkpoint: Path | None, load, model: torch.nn.Module, optimizer) -> tuple[int, dict | None, float]:
    """(step, best, elapsed seconds) of a run: restored from ``checkpoint`` (read by
    ``load``) into ``model`` and ``optimizer`` when it exists, else a fresh start."""
    if checkpoint is None or not checkpoint.is_file():
        return 0, None, 0.0
    state = load(checkpoint)
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    return state["step"], state["best"], state.get("elapsed_s", 0.0)


def initial_weights(cfg: TrainConfig, model: torch.nn.Module) -> dict | None:
    """Load ``cfg.init_from``'s weights into ``model`` (a fresh fine-tune); what was loaded
    (path and step), or None without ``init_from``. The architectures must match."""
    if cfg.init_from is None:
        return None
    path = Path(cfg.init_from)
    if not path.is_absolute():
        path = paths.TRAINING_DIR / path
    state = load_checkpoint(path)
    source = CompilerConfig.from_dict(state["config"]["model"])
    if source == cfg.model:
        model.load_state_dict(state["model"])
        return {"path": cfg.init_from, "step": state["step"]}
    if not is_shallower(cfg.model, source):
        raise ValueError(
            f"init_from {path}: its model configuration differs from this run's in more than "
            f"the number of point or spatiotemporal blocks (which may only shrink) and the point "
            f"attention (which may only be dropped)")
    model.load_state_dict({key: state["model"][key] for key in model.state_dict()})
    return {"path": cfg.init_from, "step": state["step"],
            "blocks_from": {"point_blocks": source.point_blocks, "st_blocks": source.st_blocks,
                            "point_attention": source.point_attention}}  # fmt: skip


def is_shallower(model: CompilerConfig, source: CompilerConfig) -> bool:
    """Whether ``model`` is ``source`` with fewer point or spatiotemporal blocks, or without
    its point attention, and nothing else changed: such a fine-tune keeps the first blocks
    and every other weight."""
    same_otherwise = dataclasses.replace(
        model, point_blocks=source.point_blocks, st_blocks=source.st_blocks, point_attention=source.point_attention
    ) == source  # fmt: skip
    attention_kept_or_dropped = source.point_attention or not model.point_attention
    return (same_otherwise and attention_kept_or_dropped
            and model.point_blocks <= source.point_blocks and model.st_blocks <= source.st_blocks)  # fmt: skip


def model_from_checkpoint(path: Path) -> tuple[PoseCompiler, TrainConfig, dict]:
    state = load_checkpoint(path)
    cfg = TrainConfig.from_dict(state["config"])
    model = PoseCompiler(cfg.model)
    model.load_state_dict(state["model"])
    model.eval()
    return model, cfg, state


class JsonlLog:
    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, record: dict) -> None:
        line = json.dumps(record)
        with self.path.open("a") as f:
            f.write(line + "\n")
        print(line, flush=True)


# --------------------------------------------------------------------------- the loop


def default_run_dir(cfg: TrainConfig) -> Path:
    return RUNS_DIR / cfg.name


def release_freed_memory() -> None:
    """Hand the heap memory freed since the last call back to the system (glibc's
    ``malloc_trim``; elsewhere nothing). Each step frees activations and samples of
    other shapes than the last; glibc keeps those pages, and a run of thousands of
    steps grew by ~10 MB a step until the machine ran out of memory (measured: 22 GB
    after 2,180 steps, flat at ~1.7 GB with a trim every 10 steps)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return
    trim(0)


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False) -> dict:
    """Train (or continue) a run; returns the last validation record."""
    torch.set_num_threads(cfg.threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = JsonlLog(run_dir / LOG_NAME)
    torch.manual_seed(cfg.seed)
    model = PoseCompiler(cfg.model)
    optimizer = make_optimizer(model, cfg.optim)
    checkpoint = run_dir / CHECKPOINT_NAME
    step, best, elapsed = resume_state(checkpoint if resume else None, load_checkpoint, model, optimizer)
    initialized_from = initial_weights(cfg, model) if step == 0 else None
    (run_dir / CONFIG_NAME).write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    log.write({"event": "start", "step": step, "resumed": bool(resume and step > 0), "parameters": model.num_parameters(),
               "threads": cfg.threads, "workers": cfg.workers, "init_from": initialized_from, "time": time.time()})  # fmt: skip
    val_windows = validation_windows(cfg)
    batches = batch_iterator(cfg, step)
    last_save = time.monotonic()
    window_loss, window_steps, window_time, window_data = 0.0, 0, 0.0, 0.0
    last_val: dict = {}
    done = step >= cfg.optim.steps
    # SIGTERM (the end of a sitting): finish the step, save the checkpoint, stop; resumable.
    stop_requested: list[bool] = []
    in_main_thread = threading.current_thread() is threading.main_thread()  # signal handlers live there
    previous_handler = signal.signal(signal.SIGTERM, lambda *_: stop_requested.append(True)) if in_main_thread else None
    while not done and not stop_requested:
        t0 = time.perf_counter()
        batch = next(batches)
        t1 = time.perf_counter()
        lr = learning_rate(step, cfg.optim, elapsed)
        loss = train_step(model, optimizer, batch, step, cfg.optim, elapsed)
        step += 1
        elapsed += time.perf_counter() - t0
        window_loss += loss
        window_steps += 1
        window_data += t1 - t0
        window_time += time.perf_counter() - t0
        if not math.isfinite(loss):
            raise FloatingPointError(f"non-finite loss at step {step}")
        done = step >= cfg.optim.steps or (step > cfg.optim.warmup_steps and schedule_progress(step, cfg.optim, elapsed) >= 1.0)
        if step % cfg.log_every == 0:
            release_freed_memory()
            log.write({"event": "train", "step": step, "loss": window_loss / window_steps, "lr": lr,
                       "step_s": window_time / window_steps, "data_s": window_data / window_steps,
                       "elapsed_min": elapsed / 60.0, "items": int(batch["points"].shape[0]),
                       "views": int(batch["points"].shape[3])})  # fmt: skip
            window_loss, window_steps, window_time, window_data = 0.0, 0, 0.0, 0.0
        if step % cfg.eval_every == 0 or done:
            last_val = {"event": "val", "step": step, **validate(model, val_windows, cfg.optim.loss_log_sigma_weight)}
            log.write(last_val)
            if best is None or last_val["val_loss"] < best["val_loss"]:
                best = {"step": step, "val_loss": last_val["val_loss"], "val_mpjpe_mm": last_val["val_mpjpe_mm"]}
                save_checkpoint(run_dir / BEST_NAME, model, None, step, cfg, best, elapsed)
        if time.monotonic() - last_save >= 60.0 * cfg.checkpoint_minutes or done:
            save_checkpoint(checkpoint, model, optimizer, step, cfg, best, elapsed)
            last_save = time.monotonic()
    if in_main_thread:
        signal.signal(signal.SIGTERM, previous_handler)
    if stop_requested and not done:
        save_checkpoint(checkpoint, model, optimizer, step, cfg, best, elapsed)
        log.write({"event": "stopped", "step": step, "reason": "SIGTERM", "elapsed_min": elapsed / 60.0, "time": time.time()})
        return last_val
    log.write({"event": "done", "step": step, "best": best, "elapsed_min": elapsed / 60.0, "time": time.time()})
    return last_val


def benchmark(cfg: TrainConfig, steps: int) -> dict:
    """Time ``steps`` training steps (after one warm-up step): data and model seconds per step."""
    torch.set_num_threads(cfg.threads)
    model = PoseCompiler(cfg.model)
    optimizer = make_optimizer(model, cfg.optim)
    stream = BatchStream(cfg, (cfg.seed, 0))
    rng = np.random.default_rng(cfg.seed)
    train_step(model, optimizer, stream.batch(rng), 0, cfg.optim)
    data_s, model_s = 0.0, 0.0
    for step in range(steps):
        t0 = time.perf_counter()
        batch = stream.batch(rng)
        t1 = time.perf_counter()
        train_step(model, optimizer, batch, step + 1, cfg.optim)
        data_s += t1 - t0
        model_s += time.perf_counter() - t1
    return {"data_s": data_s / steps, "model_s": model_s / steps, "parameters": model.num_parameters(), "threads": cfg.threads}


# --------------------------------------------------------------------------- CLI


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m upose3d_train.train", description="Train the UPose3D pose compiler.")
    parser.add_argument("--config", default="shipped", help="preset (" + ", ".join(PRESETS) + ") or a JSON file")
    parser.add_argument("--run-dir", type=Path, help="run folder (default training/runs/<name>)")
    parser.add_argument("--resume", action="store_true", help="continue from <run-dir>/checkpoint.pt and its config.json")
    parser.add_argument(
        "--overlay", action="append", default=[], metavar="JSON",
        help="partial config merged over --config (repeatable), e.g. configs/corruption-h36m-sh.json",
    )
    parser.add_argument("--threads", type=int, help="torch threads (overrides the config)")
    parser.add_argument("--workers", type=int, help="data worker processes (overrides the config)")
    parser.add_argument("--steps", type=int, help="total steps (overrides the config)")
    parser.add_argument("--benchmark", type=int, metavar="N", help="only time N steps and print the result")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    cfg = load_config(args.config)
    for overlay in args.overlay:
        cfg = merge_config(cfg, _config_json(overlay))
    if args.resume:
        if args.run_dir is None:
            raise SystemExit("--resume needs --run-dir")
        saved = args.run_dir / CONFIG_NAME
        if saved.is_file():
            cfg = TrainConfig.from_dict(json.loads(saved.read_text()))
    overrides = {k: v for k, v in (("threads", args.threads), ("workers", args.workers)) if v is not None}
    cfg = dataclasses.replace(cfg, **overrides)
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, steps=args.steps))
    if args.benchmark:
        print(json.dumps({"config": args.config, **benchmark(cfg, args.benchmark)}))
        return 0
    run_dir = args.run_dir or default_run_dir(cfg)
    train(cfg, run_dir, resume=args.resume)
    return 0


if __name__ == "__main__":
    sys.exit(main())
