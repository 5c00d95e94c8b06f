#!/usr/bin/env python3
"""The RLE 2D estimator contract fixture: a tiny HRNet-RLE with random weights, its ONNX, flow and golden.

Writes ``tests/fixtures/rle/``:

- ``hrnet-rle-fixture.onnx``: ``estimator2d.Estimator2d`` of family ``hrnet`` (the same
  classes as the HRNet-W32/W48 presets, reduced: width 4, stem 8, one module of one
  block per stage, 64 x 48 input, a 4-layer flow of width 16) with deterministic
  random weights drawn by numpy (seed ``SEED``; BatchNorm statistics randomized too),
  exported by ``estimator2d.export_estimator`` (the RLE 2D contract, metadata
  ``trained_on`` = "untrained test fixture (random weights)"). **Not a model.**
- ``hrnet-rle-fixture.flow.json``: its RealNVP flow (docs/flow.md).
- ``synthetic.png`` (drawn here, seeded) and ``pose2sim_cam01_f050_small.png`` (frame
  50 of the Pose2Sim S00 ``cam01.mp4``, downscaled 10x by ffmpeg; reused when present).
- ``golden.json``: per case the image, the person box, the server's crop affine, the
  crop (uint8, as ``estimator/image.rs`` samples it), and mu / sigma in crop pixels and
  in image pixels from PyTorch and from ONNX Runtime (asserted to agree within
  ``TORCH_ORT_TOLERANCE_PX``); log G of the flow at residual points; and RLE
  negative log-densities of a few keypoints.

    .venv/bin/python training/scripts/export_rle_golden.py
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from upose3d_train import compiler as comp, estimator2d as est, export as X, paths, skeleton, train2d as T2  # noqa: E402

OUT = paths.REPO_ROOT / "tests" / "fixtures" / "rle"
NAME = "hrnet-rle-fixture"
SEED = 20260707
TORCH_ORT_TOLERANCE_PX = 1e-4
#: What a Rust test reproducing these outputs should allow (image pixels).
RUST_TOLERANCE_PX = 1e-3
FIXTURE_CONFIG = est.Estimator2dConfig(
    family="hrnet",
    hrnet=est.HRNetConfig(width=4, stem_channels=8, stage1_blocks=1, stage_modules=(1, 1, 1), blocks=1),
    input_size=(64, 48),
    flow_layers=4,
    flow_hidden=16,
)
SYNTHETIC = "synthetic.png"
REAL = "pose2sim_cam01_f050_small.png"
REAL_SOURCE = "video/pose2sim-s00/S00_P00_T01_BalancingTrial/videos/cam01.mp4"
#: (name, image, bbox [x, y, w, h] in that image's pixels)
CASES = [
    ("synthetic_tall_box", SYNTHETIC, [50.3, 20.7, 40.0, 70.0]),
    ("synthetic_wide_box_partly_outside", SYNTHETIC, [-15.2, 60.5, 90.0, 40.0]),
    ("pose2sim_person", REAL, [6.43, 36.45, 72.08, 78.84]),  # upose3d pseudo-label box of this frame, /10
]
RLE_EXAMPLE_OFFSETS = [[0.0, 0.0], [1.5, -0.5], [-4.0, 3.0], [20.0, -12.0]]  # image px from mu


def fill_weights(model: est.Estimator2d, seed: int) -> None:
    """Deterministic random parameters (numpy, independent of torch's RNG); BatchNorm statistics
    are then measured on random images (``calibrate_batchnorm``) so activations stay O(1) as in a
    trained network."""
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        for name, module in model.named_modules():
            if isinstance(module, torch.nn.Conv2d):
                fan_in = module.in_channels * module.kernel_size[0] * module.kernel_size[1]
                module.weight.copy_(torch.from_numpy(rng.normal(0, np.sqrt(2.0 / fan_in), module.weight.shape)))
            elif isinstance(module, torch.nn.BatchNorm2d):
                c = module.num_features
                module.weight.copy_(torch.from_numpy(rng.uniform(0.8, 1.2, c)))
                module.bias.copy_(torch.from_numpy(rng.normal(0, 0.1, c)))
        features = model.head.mu.in_features
        head = {
            "mu": (rng.normal(0, 0.1 / np.sqrt(features), model.head.mu.weight.shape), rng.uniform(-0.25, 0.25, model.head.mu.bias.shape)),
            "sigma": (rng.normal(0, 0.5 / np.sqrt(features), model.head.sigma.weight.shape), rng.normal(-2.0, 0.5, model.head.sigma.bias.shape)),
        }  # fmt: skip
        for key, (w, b) in head.items():
            layer = getattr(model.head, key)
            layer.weight.copy_(torch.from_numpy(w))
            layer.bias.copy_(torch.from_numpy(b))
        for layer in model.flow.modules():  # a gentle flow, like a trained one (a perturbed Gaussian)
            if isinstance(layer, torch.nn.Linear):
                layer.weight.copy_(torch.from_numpy(rng.normal(0, 0.15, layer.weight.shape)))
                layer.bias.copy_(torch.from_numpy(rng.normal(0, 0.1, layer.bias.shape)))


def calibrate_batchnorm(model: est.Estimator2d, seed: int) -> None:
    """BatchNorm running statistics = the exact mean / variance over 16 random normalized images."""
    rng = np.random.default_rng(seed + 2)
    height, width = model.cfg.input_size
    images = np.stack([T2.normalize_crop(rng.integers(0, 256, (height, width, 3), dtype=np.uint8)) for _ in range(16)])
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.reset_running_stats()
            module.momentum = None  # cumulative average
    model.train()
    with torch.no_grad():
        model(torch.from_numpy(images))
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.momentum = est.BN_MOMENTUM
    model.eval()


def synthetic_image() -> np.ndarray:
    """160 x 120 RGB: smooth gradients, a few discs and bars (seeded)."""
    rng = np.random.default_rng(SEED + 1)
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w].astype(float)
    img = np.stack([u / w * 200 + 20, v / h * 180 + 30, 128 + 100 * np.sin(u / 9.0) * np.cos(v / 13.0)], axis=-1)
    for _ in range(6):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(6, 20)
        img[(u - cx) ** 2 + (v - cy) ** 2 < r * r] = rng.uniform(0, 255, 3)
    for _ in range(3):
        x0, y0 = rng.integers(0, w - 20), rng.integers(0, h - 10)
        img[y0 : y0 + 8, x0 : x0 + 30] = rng.uniform(0, 255, 3)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def real_image(path: Path) -> None:
    video = paths.shared_dir() / "data" / REAL_SOURCE
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(video), "-vf", r"select=eq(n\,50),scale=108:192:flags=area",
                    "-frames:v", "1", str(path)], check=True)  # fmt: skip


def load_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as img:
        return np.array(img.convert("RGB"))


def main() -> int:
    from PIL import Image

    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    Image.fromarray(synthetic_image()).save(OUT / SYNTHETIC, optimize=True)
    if not (OUT / REAL).is_file():
        real_image(OUT / REAL)
    model = est.Estimator2d(FIXTURE_CONFIG)
    fill_weights(model, SEED)
    calibrate_batchnorm(model, SEED)
    onnx_path = est.export_estimator(model, OUT, NAME, "fixture-1", "Apache-2.0 (test fixture: random weights, no data)",
                                     "untrained test fixture (random weights)")  # fmt: skip
    size = FIXTURE_CONFIG.input_size
    images = {name: load_png(OUT / name) for name in (SYNTHETIC, REAL)}
    crops, affines = [], []
    for _, image, bbox in CASES:
        affine = T2.box_crop_affine(bbox, size)
        affines.append(affine)
        crops.append(T2.warp_crop_u8(images[image], affine, size))
    inputs = np.stack([T2.normalize_crop(c) for c in crops]).astype(np.float32)
    with torch.no_grad():
        mu_t, sigma_t = (t.numpy().astype(np.float64) for t in est.PixelOutputs(model)(torch.from_numpy(inputs)))
    mu_o, sigma_o = (np.asarray(t, np.float64) for t in X.ort_session(onnx_path).run(None, {"image": inputs}))
    cases, worst = [], 0.0
    flow_doc = json.loads((OUT / f"{NAME}.flow.json").read_text())
    rle_examples = []
    for n, (name, image, bbox) in enumerate(CASES):
        mu_img_t, sigma_img_t = T2.decode_to_image(mu_t[n], sigma_t[n], affines[n])
        mu_img_o, sigma_img_o = T2.decode_to_image(mu_o[n], sigma_o[n], affines[n])
        diff = float(max(np.abs(mu_img_t - mu_img_o).max(), np.abs(sigma_img_t - sigma_img_o).max()))
        worst = max(worst, diff)
        img = images[image]
        cases.append({
            "name": name, "image": image, "image_size": [int(img.shape[1]), int(img.shape[0])],
            "image_rgb_sha256": hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest(), "bbox": bbox,
            "image_from_crop": {"linear": affines[n][:, :2].tolist(), "offset": affines[n][:, 2].tolist()},
            "crop_u8": crops[n].reshape(-1).astype(int).tolist(), "input_sum": float(inputs[n].astype(np.float64).sum()),
            "crop_mu": mu_t[n].tolist(), "crop_sigma": sigma_t[n].tolist(),
            "mu": mu_img_t.tolist(), "sigma": sigma_img_t.tolist(),
            "mu_ort": mu_img_o.tolist(), "sigma_ort": sigma_img_o.tolist(), "max_abs_diff_torch_ort_px": diff,
        })  # fmt: skip
        if n == 0:  # -log P of keypoints near mu, in image pixels (docs/flow.md, log_sigma_weight 1)
            for j, offset in zip((0, 5, 9, 16), RLE_EXAMPLE_OFFSETS):
                x = mu_img_t[j] + np.asarray(offset)
                residual = (x - mu_img_t[j]) / sigma_img_t[j]
                nll = float(np.log(sigma_img_t[j]).sum() - comp.numpy_log_g(flow_doc, residual) + comp.laplace_nll(torch.from_numpy(residual)).sum())
                rle_examples.append({"joint": skeleton.COCO_17[j], "x": x.tolist(), "mu": mu_img_t[j].tolist(), "sigma": sigma_img_t[j].tolist(),
                                     "residual": residual.tolist(), "neg_log_p": nll})  # fmt: skip
    if worst > TORCH_ORT_TOLERANCE_PX:
        raise AssertionError(f"PyTorch and ONNX Runtime differ by {worst} px (> {TORCH_ORT_TOLERANCE_PX})")
    flow = X.flow_golden(model.flow)
    numpy_g = comp.numpy_log_g(flow_doc, np.asarray(flow["points"]))
    assert np.abs(numpy_g - np.asarray(flow["log_g"])).max() < 1e-9
    golden = {
        "generated_by": "training/scripts/export_rle_golden.py",
        "what": "contract test fixture of the rle 2D estimator family: random weights, not a model",
        "model": onnx_path.name,
        "flow_file": f"{NAME}.flow.json",
        "joint_names": list(FIXTURE_CONFIG.joint_names),
        "input_size": list(size),
        "mean": list(est.IMAGENET_MEAN),
        "std": list(est.IMAGENET_STD),
        "box_padding": T2.BOX_PADDING,
        "tolerance_px": RUST_TOLERANCE_PX,
        "torch_ort_tolerance_px": TORCH_ORT_TOLERANCE_PX,
        "max_abs_diff_torch_ort_px": worst,
        "cases": cases,
        "flow": {"points": flow["points"], "log_g": flow["log_g"], "tolerance": flow["tolerance"]},
        "rle_nll": {
            "formula": "sum_d log sigma_d - log G(r) + sum_d (log(2 b) + |r_d| / b), r = (x - mu) / sigma, b = q.scale of the flow file",
            "tolerance": 1e-5,
            "examples": rle_examples,
        },
    }
    (OUT / "golden.json").write_text(json.dumps(golden) + "\n")
    sizes = {p.name: p.stat().st_size for p in sorted(OUT.iterdir()) if p.is_file()}
    print(json.dumps({"max_abs_diff_torch_ort_px": worst, "parameters": model.num_parameters(), "files": sizes, "total_bytes": sum(sizes.values())}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
