"""Training, evaluation and export of the RLE 2D estimator (``estimator2d``) on COCO-format keypoints.

Owns: reading a COCO keypoint annotation file (``images``, ``annotations`` with
``keypoints`` [x, y, v] * J and ``bbox`` [x, y, w, h]; joints in the order of
``joint_names``; COCO-WholeBody files work too, their ``keypoints`` field being the 17
body joints), the top-down crop of each person, the training augmentation, the RLE
loss, the training loop (AdamW, warm-up + cosine, resumable checkpoints, JSONL log,
periodic validation by OKS AP and PCK, ``eval2d``), and the ``eval`` and ``export``
commands.

**Crop** (the server's ``rle.rs`` ``box_crop``, exactly): the box grown to the input's
aspect ratio (the shorter side lengthened), times ``BOX_PADDING``; the box centre
``(x + w / 2, y + h / 2)`` sits at the crop's centre pixel ``((W - 1) / 2, (H - 1) / 2)``;
pixel (0, 0) is the centre of the top-left pixel in both images. Training samples the
crop bilinearly in float (``warp_crop``); ``warp_crop_u8`` reproduces the server's
sampler (OpenCV ``warpAffine``: 1/32-px coordinates, integer weights, uint8, black
outside) for golden files. The input is ``(pixel / 255 - mean) / std`` (ImageNet), NCHW.

**Augmentation** (training only; as in the HRNet / RLE COCO recipes): half-body (with
probability ``HALF_BODY_PROBABILITY``, when more than ``HALF_BODY_MIN_JOINTS`` joints are
labelled: the box of the labelled upper-body or lower-body joints, grown so that the
crop is ``HALF_BODY_CROP`` x that box), random scale, rotation about the box centre, and
a horizontal flip with the left/right relabelling of ``skeleton.mirror_permutation``.
Each sample's random numbers come from ``(seed, step, slot in batch)`` and the batch
order from ``(seed, epoch)``, so a resumed run continues exactly as an uninterrupted one.

**Log** ``<run>/log.jsonl``: ``{"event": "train", "step", "loss", "lr", "step_s",
"data_s", "elapsed_min"}`` every ``log_every`` steps; ``{"event": "val", "step",
"val_loss", "ap", "ap50", "ap75", "ar", "pck@0.05", "pck@0.1", "mean_error_px",
"mean_oks", "people"}`` every ``eval_every`` steps and at the end. ``best.pt`` holds the
weights of the highest validation AP, ``checkpoint.pt`` the latest state.

From ``training/`` (``cd training``), one command per step:

    # train (GPU if present; resumable with --resume)
    ../.venv/bin/python -m upose3d_train.train2d train --preset hrnet-w32-256x192 \\
        --annotations coco/annotations/person_keypoints_train2017.json --images coco/train2017 \\
        --val-annotations coco/annotations/person_keypoints_val2017.json --val-images coco/val2017 \\
        --run-dir runs/hrnet-w32-rle --device cuda --batch-size 64 --steps 210000 --workers 8
    # evaluate (OKS AP / PCK on ground-truth boxes)
    ../.venv/bin/python -m upose3d_train.train2d eval --checkpoint runs/hrnet-w32-rle/best.pt \\
        --annotations coco/annotations/person_keypoints_val2017.json --images coco/val2017
    # export to the RLE 2D contract (ONNX + flow.json + parity golden)
    ../.venv/bin/python -m upose3d_train.train2d export --checkpoint runs/hrnet-w32-rle/best.pt \\
        --out-dir ../models --name hrnet-w32-rle --trained-on "COCO 2017 train" --license "..."
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.nn import functional as nnf

from . import __version__
from . import compiler as comp
from . import estimator2d as est
from . import eval2d, skeleton
from .train import OptimConfig, learning_rate, read_checkpoint_file, resume_state, schedule_progress, write_checkpoint_file

#: The person box is enlarged by this factor before cropping (the server's BOX_ROI_SCALE).
BOX_PADDING = 1.25
SCALE_JITTER = (0.75, 1.25)
ROTATION_DEG = 30.0
ROTATION_PROBABILITY = 0.6
FLIP_PROBABILITY = 0.5
HALF_BODY_PROBABILITY = 0.3
HALF_BODY_MIN_JOINTS = 8
#: A half-body crop spans this many times the selected joints' box (HRNet: 1.5).
HALF_BODY_CROP = 1.5
#: Joints of the lower body (by name suffix); everything else is upper body.
LOWER_BODY = ("hip", "knee", "ankle", "heel", "foot_index", "big_toe", "small_toe")
MIN_VISIBLE = 1
CHECKPOINT_FORMAT = "upose3d-estimator2d-checkpoint-v1"
CHECKPOINT_NAME = "checkpoint.pt"
BEST_NAME = "best.pt"
CONFIG_NAME = "config.json"
LOG_NAME = "log.jsonl"
#: Crops the export's parity check runs through PyTorch and ONNX Runtime.
PARITY_CROPS = 4
PARITY_TOLERANCE_PX = 1e-3
#: Residual points the flow golden lists (the compiler export's set).
DEFAULT_LICENSE = "unspecified: set --license to what the training data allows"


def pillow_loader(path: Path) -> np.ndarray:
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - optional dependency
        raise RuntimeError("decoding images needs Pillow (pip install pillow) or a loader argument") from err
    with Image.open(path) as img:
        return np.array(img.convert("RGB"))


@dataclass(frozen=True)
class PersonRecord:
    image: Path
    keypoints: np.ndarray  # (J, 2) image pixels
    visible: np.ndarray  # (J,) bool (COCO v > 0)
    bbox: np.ndarray  # (4,) x, y, w, h
    area: float = 0.0  # COCO "area" (0: use the box's)
    annotation_id: int = -1


def read_coco(annotation_file: Path, image_root: Path, num_joints: int) -> list[PersonRecord]:
    """Non-crowd people with at least ``MIN_VISIBLE`` labelled joints."""
    doc = json.loads(Path(annotation_file).read_text())
    files = {img["id"]: img["file_name"] for img in doc["images"]}
    people = []
    for ann in doc["annotations"]:
        if ann.get("iscrowd", 0) or ann.get("num_keypoints", 1) < MIN_VISIBLE:
            continue
        kp = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
        if kp.shape[0] != num_joints:
            raise ValueError(f"annotation {ann.get('id')} has {kp.shape[0]} joints, expected {num_joints}")
        if not (kp[:, 2] > 0).any():
            continue
        bbox = np.asarray(ann["bbox"], float)
        area = float(ann.get("area") or bbox[2] * bbox[3])
        people.append(PersonRecord(Path(image_root) / files[ann["image_id"]], kp[:, :2], kp[:, 2] > 0, bbox, area, int(ann.get("id", -1))))
    return people


# --------------------------------------------------------------------------- crops


def crop_box(bbox: np.ndarray, input_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Centre and (width, height) of the padded crop with the input's aspect ratio.

    COCO boxes and keypoints are taken to be in the same pixel frame (no half-pixel shift).
    """
    x, y, w, h = bbox
    height, width = input_size
    aspect = width / height
    if w > aspect * h:
        h = w / aspect
    else:
        w = h * aspect
    return np.array([x + bbox[2] / 2.0, y + bbox[3] / 2.0]), np.array([w, h]) * BOX_PADDING


def crop_to_image_affine(centre, size, rotation_rad: float, flip: bool, input_size: tuple[int, int]) -> np.ndarray:
    """2x3 matrix mapping crop pixels to image pixels (rotation about the box centre)."""
    height, width = input_size
    sx, sy = size[0] / width, size[1] / height
    c, s = math.cos(rotation_rad), math.sin(rotation_rad)
    flip_sign = -1.0 if flip else 1.0
    linear = np.array([[c, -s], [s, c]]) @ np.diag([sx * flip_sign, sy])
    crop_centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    offset = np.asarray(centre) - linear @ crop_centre
    return np.hstack([linear, offset[:, None]])


def box_crop_affine(bbox, input_size: tuple[int, int]) -> np.ndarray:
    """The server's crop of a person box (``rle.rs`` ``box_crop``): upright, no flip."""
    centre, size = crop_box(np.asarray(bbox, float), input_size)
    return crop_to_image_affine(centre, size, 0.0, False, input_size)


def warp_crop(image: np.ndarray, affine: np.ndarray, input_size: tuple[int, int]) -> torch.Tensor:
    """(3, H, W) float crop of a uint8 (h, w, 3) image: bilinear, zeros outside."""
    height, width = input_size
    img = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float()[None] / 255.0
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
    crop_pts = torch.stack([u, v, torch.ones_like(u)], dim=-1)
    img_pts = crop_pts @ torch.from_numpy(affine).T  # (H, W, 2) image pixels
    ih, iw = image.shape[:2]
    grid = torch.stack([(2 * img_pts[..., 0] + 1) / iw - 1, (2 * img_pts[..., 1] + 1) / ih - 1], dim=-1).float()
    return nnf.grid_sample(img, grid[None], mode="bilinear", padding_mode="zeros", align_corners=False)[0]


SUBPIXEL_BITS = 5


def _round_half_away(x: np.ndarray) -> np.ndarray:
    """Rust's ``f64::round``."""
    return np.where(x >= 0, np.floor(x + 0.5), np.ceil(x - 0.5))


def warp_crop_u8(image: np.ndarray, affine: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 crop exactly as the server samples it (``estimator/image.rs`` ``warp``, zero border).

    Source coordinates ``linear . (u, v) + offset`` rounded to 1/32 px, integer bilinear
    weights summing to 1024, ``(sum + 512) >> 10``; corners outside the image read 0.
    """
    height, width = input_size
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    m = np.asarray(affine, dtype=np.float64)
    xs = m[0, 0] * u + m[0, 1] * v + m[0, 2]
    ys = m[1, 0] * u + m[1, 1] * v + m[1, 2]
    steps = 1 << SUBPIXEL_BITS
    xq = np.clip(_round_half_away(xs * steps), -(2**31), 2**31 - 1).astype(np.int64)
    yq = np.clip(_round_half_away(ys * steps), -(2**31), 2**31 - 1).astype(np.int64)
    x0, y0 = xq >> SUBPIXEL_BITS, yq >> SUBPIXEL_BITS
    fx, fy = xq & (steps - 1), yq & (steps - 1)
    ih, iw = image.shape[:2]
    img = np.asarray(image, dtype=np.int64)
    acc = np.zeros((height, width, 3), dtype=np.int64)
    for dx, dy, w in ((0, 0, (steps - fx) * (steps - fy)), (1, 0, fx * (steps - fy)), (0, 1, (steps - fx) * fy), (1, 1, fx * fy)):
        cx, cy = x0 + dx, y0 + dy
        inside = (cx >= 0) & (cx < iw) & (cy >= 0) & (cy < ih) & (w != 0)
        pix = img[np.clip(cy, 0, ih - 1), np.clip(cx, 0, iw - 1)]
        acc += np.where(inside[..., None], w[..., None] * pix, 0)
    half = 1 << (2 * SUBPIXEL_BITS - 1)
    return np.clip((acc + half) >> (2 * SUBPIXEL_BITS), 0, 255).astype(np.uint8)


def normalize_crop(crop_u8: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, H, W) float32 ``(pixel / 255 - mean) / std`` (as ``image.rs`` ``write_input``)."""
    mean = np.asarray(est.IMAGENET_MEAN, np.float32)
    std = np.asarray(est.IMAGENET_STD, np.float32)
    return np.ascontiguousarray(((crop_u8.astype(np.float32) / np.float32(255.0) - mean) / std).transpose(2, 0, 1))


def image_to_crop(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    linear, offset = affine[:, :2], affine[:, 2]
    return (np.asarray(points) - offset) @ np.linalg.inv(linear).T


def crop_to_image(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    return np.asarray(points) @ affine[:, :2].T + affine[:, 2]


def decode_to_image(mu_crop: np.ndarray, sigma_crop: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Crop-pixel mu, sigma (J, 2) -> image pixels, as ``rle.rs`` ``decode`` (sigma times |diag(linear)|)."""
    scale = np.abs(np.diag(affine[:, :2]))
    return crop_to_image(mu_crop, affine), np.asarray(sigma_crop) * scale


# --------------------------------------------------------------------------- augmentation and dataset


def lower_body_mask(joint_names) -> np.ndarray:
    return np.array([any(n.endswith(s) for s in LOWER_BODY) for n in joint_names])


def half_body_box(keypoints: np.ndarray, visible: np.ndarray, lower: np.ndarray, rng: np.random.Generator, input_size) -> np.ndarray | None:
    """A box [x, y, w, h] around the labelled upper- or lower-body joints (``None`` if too few).

    Upper body first with probability 1/2 (as HRNet); a part needs at least 2 labelled
    joints (else the other part is used). The box is grown so that the crop of
    ``crop_box`` (which pads by ``BOX_PADDING``) spans ``HALF_BODY_CROP`` x the joints' box.
    """
    if visible.sum() <= HALF_BODY_MIN_JOINTS:
        return None
    upper_ids, lower_ids = np.flatnonzero(visible & ~lower), np.flatnonzero(visible & lower)
    chosen = upper_ids if (rng.random() < 0.5 and upper_ids.size > 2) else lower_ids
    if chosen.size < 2:
        chosen = upper_ids if chosen is lower_ids else lower_ids
    if chosen.size < 2:
        return None
    pts = keypoints[chosen]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, size = (lo + hi) / 2.0, (hi - lo) * (HALF_BODY_CROP / BOX_PADDING)
    size = np.maximum(size, 1.0)
    return np.array([*(centre - size / 2.0), *size])


@dataclass(frozen=True)
class Augmentation:
    bbox: np.ndarray
    scale: float = 1.0
    rotation: float = 0.0  # radians
    flip: bool = False


class CocoKeypoints(torch.utils.data.Dataset):
    """Crops, normalized targets and joint weights for the RLE loss.

    Items are indexed by ``int`` (random numbers from a per-worker stream) or by
    ``(index, key)`` with ``key`` a tuple of ints seeding that sample's augmentation
    (``StepBatches``: reproducible, resumable).
    """

    def __init__(self, people: list[PersonRecord], cfg: est.Estimator2dConfig, train: bool, loader: Callable | None = None,
                 seed: int = 0, half_body: float = HALF_BODY_PROBABILITY):  # fmt: skip
        self.people = people
        self.cfg = cfg
        self.train = train
        self.loader = loader or pillow_loader
        self.seed = seed
        self.half_body = half_body
        self._rngs: dict[int, np.random.Generator] = {}
        self.mirror = skeleton.mirror_permutation(cfg.joint_names)
        self.lower = lower_body_mask(cfg.joint_names)
        self.mean = torch.tensor(est.IMAGENET_MEAN)[:, None, None]
        self.std = torch.tensor(est.IMAGENET_STD)[:, None, None]

    def __len__(self) -> int:
        return len(self.people)

    def _rng(self) -> np.random.Generator:
        """One generator per data-loader worker (each worker gets its own stream)."""
        info = torch.utils.data.get_worker_info()
        worker = info.id if info is not None else -1
        if worker not in self._rngs:
            self._rngs[worker] = np.random.default_rng([self.seed, worker + 1])
        return self._rngs[worker]

    def augmentation(self, person: PersonRecord, rng: np.random.Generator) -> Augmentation:
        if not self.train:
            return Augmentation(person.bbox)
        bbox = person.bbox
        if rng.random() < self.half_body:
            half = half_body_box(person.keypoints, person.visible, self.lower, rng, self.cfg.input_size)
            bbox = half if half is not None else bbox
        scale = float(rng.uniform(*SCALE_JITTER))
        rotation = math.radians(rng.uniform(-ROTATION_DEG, ROTATION_DEG)) if rng.random() < ROTATION_PROBABILITY else 0.0
        return Augmentation(bbox, scale, rotation, bool(rng.random() < FLIP_PROBABILITY))

    def affine(self, aug: Augmentation) -> np.ndarray:
        centre, size = crop_box(aug.bbox, self.cfg.input_size)
        return crop_to_image_affine(centre, size * aug.scale, aug.rotation, aug.flip, self.cfg.input_size)

    def __getitem__(self, item) -> dict[str, torch.Tensor]:
        index, key = (item, None) if isinstance(item, (int, np.integer)) else item
        rng = self._rng() if key is None else np.random.default_rng([self.seed, *key])
        person = self.people[index]
        aug = self.augmentation(person, rng)
        affine = self.affine(aug)
        crop = warp_crop(self.loader(person.image), affine, self.cfg.input_size)
        keypoints, visible = image_to_crop(person.keypoints, affine), person.visible.copy()
        if aug.flip:  # the image is mirrored: slot k now shows the mirror joint
            keypoints, visible = keypoints[self.mirror], visible[self.mirror]
        height, width = self.cfg.input_size
        inside = (keypoints[:, 0] >= -0.5) & (keypoints[:, 0] <= width - 0.5) & (keypoints[:, 1] >= -0.5) & (keypoints[:, 1] <= height - 0.5)
        target = (keypoints + 0.5) / np.array([width, height]) - 0.5
        return {
            "image": (crop - self.mean) / self.std,
            "target": torch.from_numpy(target).float(),
            "weight": torch.from_numpy((visible & inside).astype(np.float32)),
            "index": torch.tensor(index),
            "affine": torch.from_numpy(affine),
        }


class StepBatches(torch.utils.data.Sampler):
    """Batches of ``(index, (step, slot))`` from ``start_step`` on, forever.

    Epoch ``e`` visits a permutation drawn from ``(seed, e)``; incomplete last batches
    are dropped. The batch of step ``s`` depends only on ``(seed, s)``.
    """

    def __init__(self, size: int, batch_size: int, seed: int, start_step: int = 0) -> None:
        if size < batch_size:
            raise ValueError(f"{size} training people, fewer than a batch of {batch_size}")
        self.size, self.batch_size, self.seed, self.start_step = size, batch_size, seed, start_step
        self.per_epoch = size // batch_size

    def batch(self, step: int) -> list[tuple[int, tuple[int, int]]]:
        epoch, b = divmod(step, self.per_epoch)
        order = np.random.default_rng([self.seed, 7, epoch]).permutation(self.size)
        return [(int(i), (step, slot)) for slot, i in enumerate(order[b * self.batch_size : (b + 1) * self.batch_size])]

    def __iter__(self):
        step = self.start_step
        while True:
            yield self.batch(step)
            step += 1


# --------------------------------------------------------------------------- loss


def rle_loss(model: est.Estimator2d, batch: dict[str, torch.Tensor], amp: bool = False) -> torch.Tensor:
    image = batch["image"]
    with torch.autocast(image.device.type, dtype=torch.bfloat16, enabled=amp):
        features = model.backbone(image)
    mu, sigma = model.head(features.float())
    return comp.masked_mean(comp.rle_nll(mu, sigma, batch["target"], model.flow), batch["weight"])


# --------------------------------------------------------------------------- configuration and checkpoints


@dataclass(frozen=True)
class Train2dConfig:
    preset: str = "hrnet-w32-256x192"
    model: est.Estimator2dConfig = field(default_factory=lambda: est.PRESETS["hrnet-w32-256x192"])
    annotations: str = ""
    images: str = ""
    val_annotations: str | None = None
    val_images: str | None = None
    batch_size: int = 32
    workers: int = 2
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-3, weight_decay=1e-4, warmup_steps=1000, steps=200_000))
    seed: int = 0
    threads: int | None = None
    log_every: int = 20
    eval_every: int = 2000
    val_limit: int | None = None  # people per validation (None: all)
    checkpoint_minutes: float = 10.0
    half_body: float = HALF_BODY_PROBABILITY
    amp: bool = False
    # "Precise BN": before every validation (and so in best.pt and the export) the BatchNorm
    # statistics are recomputed as exact averages over this many training batches (0: keep
    # the running averages). With small batches and a fast-moving network the running
    # averages lag far behind (validation error 10x the training error in the demo run).
    precise_bn_batches: int = 20

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Train2dConfig":
        values = dict(data)
        values["model"] = est.Estimator2dConfig.from_dict(values["model"])
        optim = dict(values["optim"])
        optim["betas"] = tuple(optim.get("betas", (0.9, 0.999)))
        values["optim"] = OptimConfig(**optim)
        return cls(**values)


def make_optimizer(model: est.Estimator2d, optim: OptimConfig) -> torch.optim.Optimizer:
    """AdamW; no weight decay on biases and norms."""
    decay, no_decay = [], []
    for _, param in model.named_parameters():
        (no_decay if param.ndim < 2 else decay).append(param)
    groups = [{"params": decay, "weight_decay": optim.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=optim.lr, betas=optim.betas)


def save_checkpoint(path: Path, model, optimizer, step: int, cfg: Train2dConfig, best: dict | None, elapsed_s: float) -> None:
    """Atomic write (temporary file, then rename)."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "config": cfg.to_dict(),
        "model_config": model.cfg.to_dict(),
        "step": step,
        "elapsed_s": elapsed_s,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "best": best,
        "saved_at": time.time(),
    }
    write_checkpoint_file(state, path)


def load_checkpoint(path: Path) -> dict:
    return read_checkpoint_file(path, CHECKPOINT_FORMAT, "2D estimator")


def model_from_checkpoint(path: Path) -> tuple[est.Estimator2d, dict]:
    state = load_checkpoint(path)
    model = est.Estimator2d(est.Estimator2dConfig.from_dict(state["model_config"]))
    model.load_state_dict(state["model"])
    return model.eval(), state


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def log_line(path: Path, record: dict, echo: bool = True) -> None:
    line = json.dumps(record)
    with path.open("a") as f:
        f.write(line + "\n")
    if echo:
        print(line, flush=True)


# --------------------------------------------------------------------------- evaluation


@torch.no_grad()
def precise_batchnorm(model: est.Estimator2d, dataset: CocoKeypoints, sampler: "StepBatches", step: int, batches: int,
                      device: torch.device) -> None:  # fmt: skip
    """Recompute every BatchNorm's running mean / variance as the average over ``batches``
    training batches (those of steps ``step - batches .. step - 1``, augmented as in training)."""
    if batches <= 0:
        return
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    was_training = model.training
    model.train()
    for s in range(max(0, step - batches), max(0, step - batches) + batches):
        items = [dataset[item] for item in sampler.batch(s)]
        model.backbone(torch.stack([it["image"] for it in items]).to(device))
    for m, momentum in zip(norms, momenta):
        m.momentum = momentum
    model.train(was_training)



@torch.no_grad()
def predict(model: est.Estimator2d, dataset: CocoKeypoints, device: torch.device, batch_size: int = 32, workers: int = 0,
            limit: int | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """Un-augmented crops of every person -> mu, sigma in image pixels, normalized sigma, val loss."""
    model.eval()
    indices = list(range(len(dataset) if limit is None else min(limit, len(dataset))))
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, indices), batch_size=batch_size, shuffle=False, num_workers=workers)
    mus, sigmas, sigmas_n, nll_sum, weight_sum = [], [], [], 0.0, 0.0
    for batch in loader:
        mu_n, sigma_n = model(batch["image"].to(device))
        nll = comp.rle_nll(mu_n, sigma_n, batch["target"].to(device), model.flow)
        w = batch["weight"].to(device)
        nll_sum += float(torch.where(w > 0, nll, torch.zeros_like(nll)).mul(w).sum())
        weight_sum += float(w.sum())
        mu_px, sigma_px = model.to_pixels(mu_n, sigma_n)
        for k in range(mu_px.shape[0]):
            affine = batch["affine"][k].numpy()
            m, s = decode_to_image(mu_px[k].double().cpu().numpy(), sigma_px[k].double().cpu().numpy(), affine)
            mus.append(m)
            sigmas.append(s)
        sigmas_n.append(sigma_n.double().cpu().numpy())
    return {"mu": np.stack(mus), "sigma": np.stack(sigmas), "sigma_normalized": np.concatenate(sigmas_n),
            "val_loss": nll_sum / max(weight_sum, 1.0), "indices": np.asarray(indices)}  # fmt: skip


def evaluate(model: est.Estimator2d, dataset: CocoKeypoints, device: torch.device, batch_size: int = 32, workers: int = 0,
             limit: int | None = None) -> dict[str, float]:  # fmt: skip
    """Validation loss, OKS AP/AR, PCK and mean error (``eval2d``) on ground-truth boxes."""
    out = predict(model, dataset, device, batch_size, workers, limit)
    people = [dataset.people[i] for i in out["indices"]]
    gt = np.stack([p.keypoints for p in people])
    visible = np.stack([p.visible for p in people])
    bbox = np.stack([p.bbox for p in people])
    area = np.array([p.area or p.bbox[2] * p.bbox[3] for p in people])
    metrics = eval2d.keypoint_metrics(out["mu"], out["sigma_normalized"], gt, visible, bbox, area, dataset.cfg.joint_names)
    return {"val_loss": out["val_loss"], **metrics}


# --------------------------------------------------------------------------- the loop


def train(cfg: Train2dConfig, run_dir: Path, resume: bool = False, device: str = "auto", loader: Callable | None = None,
          max_steps: int | None = None, echo: bool = True) -> dict:  # fmt: skip
    """Train (or continue) a run; returns the last validation record (empty without a validation set).

    ``max_steps`` stops early (tests) without changing the schedule.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dev = resolve_device(device)
    run_dir.mkdir(parents=True, exist_ok=True)
    log_path = run_dir / LOG_NAME
    torch.manual_seed(cfg.seed)
    model = est.Estimator2d(cfg.model).to(dev)
    optimizer = make_optimizer(model, cfg.optim)
    checkpoint = run_dir / CHECKPOINT_NAME
    step, best, elapsed = resume_state(checkpoint if resume else None, load_checkpoint, model, optimizer)
    (run_dir / CONFIG_NAME).write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    people = read_coco(Path(cfg.annotations), Path(cfg.images), cfg.model.num_joints)
    dataset = CocoKeypoints(people, cfg.model, train=True, loader=loader, seed=cfg.seed, half_body=cfg.half_body)
    val_set = None
    if cfg.val_annotations:
        val_people = read_coco(Path(cfg.val_annotations), Path(cfg.val_images or cfg.images), cfg.model.num_joints)
        val_set = CocoKeypoints(val_people, cfg.model, train=False, loader=loader)
    log_line(log_path, {"event": "start", "step": step, "resumed": bool(resume and step > 0), "parameters": model.num_parameters(),
                        "preset": cfg.preset, "train_people": len(people), "val_people": len(val_set) if val_set else 0,
                        "device": str(dev), "threads": torch.get_num_threads(), "time": time.time()}, echo)  # fmt: skip
    sampler = StepBatches(len(dataset), cfg.batch_size, cfg.seed, start_step=step)
    batches = iter(torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=cfg.workers, persistent_workers=cfg.workers > 0))
    last_save, last_val = time.monotonic(), {}
    window = {"loss": 0.0, "steps": 0, "time": 0.0, "data": 0.0}
    stop_at = cfg.optim.steps if max_steps is None else min(cfg.optim.steps, step + max_steps)
    done = step >= cfg.optim.steps

    def validate_now() -> dict:
        if step > 0:
            precise_batchnorm(model, dataset, sampler, step, cfg.precise_bn_batches, dev)
        record = {"event": "val", "step": step, **evaluate(model, val_set, dev, cfg.batch_size, 0, cfg.val_limit), "elapsed_min": elapsed / 60.0}
        log_line(log_path, record, echo)
        return record

    resumed = step > 0
    if val_set is not None and (step == 0 or resumed) and not done:
        last_val = validate_now()
    while step < stop_at and not done:
        t0 = time.perf_counter()
        batch = {k: v.to(dev, non_blocking=True) for k, v in next(batches).items()}
        t1 = time.perf_counter()
        lr = learning_rate(step, cfg.optim, elapsed)
        for group in optimizer.param_groups:
            group["lr"] = lr
        model.train()
        loss = rle_loss(model, batch, cfg.amp)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.optim.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
        optimizer.step()
        loss_value = float(loss.detach())
        if not math.isfinite(loss_value):
            raise FloatingPointError(f"non-finite loss at step {step + 1}")
        step += 1
        elapsed += time.perf_counter() - t0
        window["loss"] += loss_value
        window["steps"] += 1
        window["data"] += t1 - t0
        window["time"] += time.perf_counter() - t0
        done = step >= cfg.optim.steps or (step > cfg.optim.warmup_steps and schedule_progress(step, cfg.optim, elapsed) >= 1.0)
        if step % cfg.log_every == 0 or done:
            n = max(window["steps"], 1)
            log_line(log_path, {"event": "train", "step": step, "loss": window["loss"] / n, "lr": lr, "step_s": window["time"] / n,
                                "data_s": window["data"] / n, "elapsed_min": elapsed / 60.0}, echo)  # fmt: skip
            window = {"loss": 0.0, "steps": 0, "time": 0.0, "data": 0.0}
        if val_set is None and done:
            precise_batchnorm(model, dataset, sampler, step, cfg.precise_bn_batches, dev)
        if val_set is not None and (step % cfg.eval_every == 0 or done):
            last_val = validate_now()
            if best is None or last_val["ap"] > best["ap"]:
                best = {"step": step, "ap": last_val["ap"], "pck@0.05": last_val["pck@0.05"], "val_loss": last_val["val_loss"]}
                save_checkpoint(run_dir / BEST_NAME, model, None, step, cfg, best, elapsed)
        if time.monotonic() - last_save >= 60.0 * cfg.checkpoint_minutes or done or step % cfg.eval_every == 0 or step >= stop_at:
            save_checkpoint(checkpoint, model, optimizer, step, cfg, best, elapsed)
            last_save = time.monotonic()
    if done:
        if val_set is None:  # no validation: the last weights are the "best"
            save_checkpoint(run_dir / BEST_NAME, model, None, step, cfg, best, elapsed)
        log_line(log_path, {"event": "done", "step": step, "best": best, "elapsed_min": elapsed / 60.0, "time": time.time()}, echo)
    return last_val


def benchmark(cfg: Train2dConfig, steps: int, device: str = "auto") -> dict:
    """Seconds per training step (data and model) after one warm-up step."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dev = resolve_device(device)
    model = est.Estimator2d(cfg.model).to(dev)
    optimizer = make_optimizer(model, cfg.optim)
    dataset = CocoKeypoints(read_coco(Path(cfg.annotations), Path(cfg.images), cfg.model.num_joints), cfg.model, train=True, seed=cfg.seed)
    sampler = StepBatches(len(dataset), cfg.batch_size, cfg.seed)
    batches = iter(torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=cfg.workers))
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        batch = {k: v.to(dev) for k, v in next(batches).items()}
        t1 = time.perf_counter()
        model.train()
        loss = rle_loss(model, batch, cfg.amp)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append((t1 - t0, time.perf_counter() - t1))
    data_s, model_s = np.mean(times, axis=0)
    return {"preset": cfg.preset, "batch_size": cfg.batch_size, "data_s": float(data_s), "model_s": float(model_s),
            "step_s": float(data_s + model_s), "parameters": model.num_parameters(), "threads": torch.get_num_threads(), "device": str(dev)}  # fmt: skip


# --------------------------------------------------------------------------- export


def describe_training(state: dict) -> str:
    cfg = state.get("config", {})
    return f"{cfg.get('annotations', '?')} ({cfg.get('preset', '?')}, {state.get('step', '?')} steps)"


def parity_inputs(model: est.Estimator2d, annotations: Path | None, images: Path | None, count: int = PARITY_CROPS, seed: int = 0):
    """Inputs for the PyTorch vs ONNX Runtime check: server-style crops of real people, else random images."""
    height, width = model.cfg.input_size
    if annotations is not None:
        people = read_coco(annotations, images or annotations.parent, model.cfg.num_joints)[:count]
        crops = [normalize_crop(warp_crop_u8(pillow_loader(p.image), box_crop_affine(p.bbox, model.cfg.input_size), model.cfg.input_size)) for p in people]
        return np.stack(crops).astype(np.float32), "server-style crops of the first validation people"
    rng = np.random.default_rng(seed)
    crops = [normalize_crop(rng.integers(0, 256, (height, width, 3), dtype=np.uint8)) for _ in range(count)]
    return np.stack(crops).astype(np.float32), "uniform random uint8 images"


def parity_check(model: est.Estimator2d, onnx_path: Path, inputs: np.ndarray) -> dict:
    from .export import ort_session

    with torch.no_grad():
        mu_t, sigma_t = est.PixelOutputs(model.eval())(torch.from_numpy(inputs))
    mu_o, sigma_o = ort_session(onnx_path).run(None, {"image": inputs})
    return {"crops": int(inputs.shape[0]), "max_abs_diff_mu_px": float(np.abs(mu_o - mu_t.numpy()).max()),
            "max_abs_diff_sigma_px": float(np.abs(sigma_o - sigma_t.numpy()).max()),
            "mu": mu_t.numpy().tolist(), "sigma": sigma_t.numpy().tolist()}  # fmt: skip


def export_checkpoint(checkpoint: Path, out_dir: Path, name: str, version: str | None, license_text: str, trained_on: str | None,
                      annotations: Path | None = None, images: Path | None = None) -> dict:  # fmt: skip
    """``<name>.onnx`` + ``<name>.flow.json`` + ``<name>.flow.golden.json`` + ``<name>.parity.json``; returns a summary."""
    from .export import flow_golden, write_json

    model, state = model_from_checkpoint(checkpoint)
    version = version or f"{__version__}+step{state.get('step', 0)}"
    trained_on = trained_on or describe_training(state)
    path = est.export_estimator(model, out_dir, name, version, license_text, trained_on)
    write_json(out_dir / f"{name}.flow.golden.json", flow_golden(model.flow))
    inputs, what = parity_inputs(model, annotations, images)
    parity = parity_check(model, path, inputs)
    write_json(out_dir / f"{name}.parity.json", {"generated_by": "training/upose3d_train/train2d.py export", "inputs": what, **parity})
    worst = max(parity["max_abs_diff_mu_px"], parity["max_abs_diff_sigma_px"])
    if worst > PARITY_TOLERANCE_PX:
        raise AssertionError(f"ONNX Runtime and PyTorch differ by {worst} px (> {PARITY_TOLERANCE_PX})")
    return {"onnx": str(path), "flow": str(out_dir / f"{name}.flow.json"), "version": version, "trained_on": trained_on,
            "step": state.get("step"), "parity_inputs": what, "max_abs_diff_mu_px": parity["max_abs_diff_mu_px"],
            "max_abs_diff_sigma_px": parity["max_abs_diff_sigma_px"], "onnx_bytes": path.stat().st_size}  # fmt: skip


# --------------------------------------------------------------------------- CLI


def _train_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="hrnet-w32-256x192", choices=sorted(est.PRESETS))
    parser.add_argument("--annotations", type=Path, help="COCO keypoint JSON of the training split")
    parser.add_argument("--images", type=Path, help="image folder of the training split")
    parser.add_argument("--val-annotations", type=Path, help="COCO keypoint JSON of the validation split")
    parser.add_argument("--val-images", type=Path)
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--resume", action="store_true", help="continue <run-dir>/checkpoint.pt with its config.json")
    parser.add_argument("--steps", type=int, default=210_000)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--warmup-steps", type=int, default=None, help="default min(1000, steps / 10)")
    parser.add_argument("--time-budget-minutes", type=float, default=None, help="stop (and finish the cosine) after this much training time")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:1, ...")
    parser.add_argument("--amp", action="store_true", help="bfloat16 autocast of the backbone (GPU)")
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--log-every", type=int, default=20)
    parser.add_argument("--val-limit", type=int, default=None, help="people per validation (default all)")
    parser.add_argument("--checkpoint-minutes", type=float, default=10.0)
    parser.add_argument("--precise-bn-batches", type=int, default=20, help="training batches that re-estimate BatchNorm statistics before each validation (0: off)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--benchmark", type=int, metavar="N", help="only time N steps and print the result")


def config_from_args(args) -> Train2dConfig:
    if args.resume and (args.run_dir / CONFIG_NAME).is_file():
        cfg = Train2dConfig.from_dict(json.loads((args.run_dir / CONFIG_NAME).read_text()))
        return dataclasses.replace(cfg, threads=args.threads or cfg.threads, workers=args.workers)  # the saved run, as it was
    if args.annotations is None or args.images is None:
        raise SystemExit("train needs --annotations and --images (or --resume of a run)")
    warmup = args.warmup_steps if args.warmup_steps is not None else min(1000, args.steps // 10)
    optim = OptimConfig(lr=args.lr, weight_decay=args.weight_decay, warmup_steps=warmup, steps=args.steps,
                        time_budget_minutes=args.time_budget_minutes)  # fmt: skip
    return Train2dConfig(
        preset=args.preset, model=est.PRESETS[args.preset], annotations=str(args.annotations), images=str(args.images),
        val_annotations=str(args.val_annotations) if args.val_annotations else None,
        val_images=str(args.val_images) if args.val_images else None, batch_size=args.batch_size, workers=args.workers,
        optim=optim, seed=args.seed, threads=args.threads, log_every=args.log_every, eval_every=args.eval_every,
        val_limit=args.val_limit, checkpoint_minutes=args.checkpoint_minutes, amp=args.amp, precise_bn_batches=args.precise_bn_batches,
    )  # fmt: skip


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0].startswith("--"):  # the old flag-only form trains
        argv = ["train", *argv]
    parser = argparse.ArgumentParser(prog="python -m upose3d_train.train2d", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _train_args(sub.add_parser("train", help="train (or --resume) an RLE 2D estimator"))
    ev = sub.add_parser("eval", help="OKS AP / PCK of a checkpoint on a COCO-format split")
    ev.add_argument("--checkpoint", type=Path, required=True)
    ev.add_argument("--annotations", type=Path, required=True)
    ev.add_argument("--images", type=Path, required=True)
    ev.add_argument("--device", default="auto")
    ev.add_argument("--batch-size", type=int, default=32)
    ev.add_argument("--workers", type=int, default=2)
    ev.add_argument("--threads", type=int, default=None)
    ev.add_argument("--out", type=Path, help="also write the metrics JSON here")
    ex = sub.add_parser("export", help="ONNX (RLE 2D contract) + flow.json + parity check")
    ex.add_argument("--checkpoint", type=Path, required=True)
    ex.add_argument("--out-dir", type=Path, required=True)
    ex.add_argument("--name", required=True, help="file stem = the model's name in the server")
    ex.add_argument("--version", default=None, help="metadata version (default <toolkit version>+step<N>)")
    ex.add_argument("--license", default=DEFAULT_LICENSE)
    ex.add_argument("--trained-on", default=None)
    ex.add_argument("--parity-annotations", type=Path, help="COCO JSON whose first people give real crops for the parity check")
    ex.add_argument("--parity-images", type=Path)
    args = parser.parse_args(argv)
    if args.command == "train":
        cfg = config_from_args(args)
        if args.benchmark:
            print(json.dumps(benchmark(cfg, args.benchmark, args.device)))
            return 0
        train(cfg, args.run_dir, resume=args.resume, device=args.device)
    elif args.command == "eval":
        if args.threads:
            torch.set_num_threads(args.threads)
        dev = resolve_device(args.device)
        model, state = model_from_checkpoint(args.checkpoint)
        model.to(dev)
        dataset = CocoKeypoints(read_coco(args.annotations, args.images, model.cfg.num_joints), model.cfg, train=False)
        metrics = {"checkpoint": str(args.checkpoint), "step": state.get("step"), **evaluate(model, dataset, dev, args.batch_size, args.workers)}
        print(json.dumps(metrics, indent=2))
        if args.out:
            args.out.write_text(json.dumps(metrics, indent=2) + "\n")
    else:
        torch.set_num_threads(1)
        print(json.dumps(export_checkpoint(args.checkpoint, args.out_dir, args.name, args.version, args.license, args.trained_on,
                                           args.parity_annotations, args.parity_images), indent=2))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
