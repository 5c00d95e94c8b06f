"""Training skeleton of the RLE 2D estimator (``estimator2d``) on a COCO-format keypoint set.

Owns: reading a COCO keypoint annotation file (``images``, ``annotations`` with
``keypoints`` [x, y, v] * J and ``bbox`` [x, y, w, h]; joints in the order of
``joint_names``), the top-down crop of each person (box centre, aspect fixed to the
input's, padded by ``BOX_PADDING``; random scale, rotation and flip for training,
with the left/right relabelling of ``skeleton.mirror_permutation``), the crop itself
(an affine ``grid_sample``, pixel (0, 0) = centre of the top-left pixel), the RLE
loss in normalized crop coordinates and a plain AdamW loop with the compiler's
warm-up + cosine schedule, checkpoints and a JSONL log.

No COCO data ships with the project and nothing trained here is shipped by default.
Image decoding uses Pillow when it is installed (``pip install pillow``) or any
``loader(path) -> uint8 array (H, W, 3)`` passed in.

    cd training && ../.venv/bin/python -m upose3d_train.train2d \\
        --annotations person_keypoints_train2017.json --images train2017/ --preset hrnet-w32 --run-dir runs/hrnet-w32
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.nn import functional as nnf

from . import compiler as comp
from . import estimator2d as est
from . import skeleton
from .train import OptimConfig, learning_rate

#: The person box is enlarged by this factor before cropping (as in the COCO top-down recipes).
BOX_PADDING = 1.25
SCALE_JITTER = (0.75, 1.25)
ROTATION_DEG = 30.0
ROTATION_PROBABILITY = 0.6
FLIP_PROBABILITY = 0.5
MIN_VISIBLE = 1


def pillow_loader(path: Path) -> np.ndarray:
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - optional dependency
        raise RuntimeError("decoding images needs Pillow (pip install pillow) or a loader argument") from err
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


@dataclass(frozen=True)
class PersonRecord:
    image: Path
    keypoints: np.ndarray  # (J, 2) image pixels
    visible: np.ndarray  # (J,) bool (COCO v > 0)
    bbox: np.ndarray  # (4,) x, y, w, h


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
        people.append(PersonRecord(Path(image_root) / files[ann["image_id"]], kp[:, :2], kp[:, 2] > 0, np.asarray(ann["bbox"], float)))
    return people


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


def image_to_crop(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    linear, offset = affine[:, :2], affine[:, 2]
    return (np.asarray(points) - offset) @ np.linalg.inv(linear).T


class CocoKeypoints(torch.utils.data.Dataset):
    """Crops, normalized targets and joint weights for the RLE loss."""

    def __init__(self, people: list[PersonRecord], cfg: est.Estimator2dConfig, train: bool, loader: Callable | None = None, seed: int = 0):
        self.people = people
        self.cfg = cfg
        self.train = train
        self.loader = loader or pillow_loader
        self.seed = seed
        self._rngs: dict[int, np.random.Generator] = {}
        self.mirror = skeleton.mirror_permutation(cfg.joint_names)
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

    def _augmentation(self) -> tuple[float, float, bool]:
        if not self.train:
            return 1.0, 0.0, False
        rng = self._rng()
        scale = rng.uniform(*SCALE_JITTER)
        rotation = math.radians(rng.uniform(-ROTATION_DEG, ROTATION_DEG)) if rng.random() < ROTATION_PROBABILITY else 0.0
        return scale, rotation, bool(rng.random() < FLIP_PROBABILITY)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        person = self.people[index]
        scale, rotation, flip = self._augmentation()
        centre, size = crop_box(person.bbox, self.cfg.input_size)
        affine = crop_to_image_affine(centre, size * scale, rotation, flip, self.cfg.input_size)
        crop = warp_crop(self.loader(person.image), affine, self.cfg.input_size)
        keypoints, visible = image_to_crop(person.keypoints, affine), person.visible.copy()
        if flip:  # the image is mirrored: slot k now shows the mirror joint
            keypoints, visible = keypoints[self.mirror], visible[self.mirror]
        height, width = self.cfg.input_size
        inside = (keypoints[:, 0] >= -0.5) & (keypoints[:, 0] <= width - 0.5) & (keypoints[:, 1] >= -0.5) & (keypoints[:, 1] <= height - 0.5)
        target = (keypoints + 0.5) / np.array([width, height]) - 0.5
        return {
            "image": (crop - self.mean) / self.std,
            "target": torch.from_numpy(target).float(),
            "weight": torch.from_numpy((visible & inside).astype(np.float32)),
        }


def rle_loss(model: est.Estimator2d, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    mu, sigma = model(batch["image"])
    return comp.masked_mean(comp.rle_nll(mu, sigma, batch["target"], model.flow), batch["weight"])


def train(
    cfg: est.Estimator2dConfig, dataset: torch.utils.data.Dataset, run_dir: Path, optim: OptimConfig, batch_size: int = 32, workers: int = 2
) -> None:
    """Plain loop: AdamW, warm-up + cosine (``train.learning_rate``), a checkpoint per epoch-equivalent."""
    run_dir.mkdir(parents=True, exist_ok=True)
    model = est.Estimator2d(cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=optim.lr, weight_decay=optim.weight_decay)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=workers, drop_last=True)
    step, log = 0, (run_dir / "log.jsonl").open("a")
    while step < optim.steps:
        for batch in loader:
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(step, optim)
            model.train()
            loss = rle_loss(model, batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), optim.grad_clip)
            optimizer.step()
            step += 1
            log.write(json.dumps({"step": step, "loss": float(loss.detach()), "time": time.time()}) + "\n")
            if step >= optim.steps:
                break
        torch.save({"config": cfg.to_dict(), "step": step, "model": model.state_dict()}, run_dir / "checkpoint.pt")
    log.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m upose3d_train.train2d", description=__doc__.splitlines()[0])
    parser.add_argument("--annotations", type=Path, required=True)
    parser.add_argument("--images", type=Path, required=True)
    parser.add_argument("--preset", default="hrnet-w32", choices=sorted(est.PRESETS))
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    cfg = est.PRESETS[args.preset]
    people = read_coco(args.annotations, args.images, cfg.num_joints)
    optim = OptimConfig(lr=args.lr, steps=args.steps, warmup_steps=min(1000, args.steps // 10))
    train(cfg, CocoKeypoints(people, cfg, train=True), args.run_dir, optim, args.batch_size, args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
