#!/usr/bin/env python3
"""Serve an exported RLE 2D estimator through ``POST /v1/poses`` (``options.estimator``) on Pose2Sim S00 frames.

Starts ``upose3d serve`` on a temporary model folder holding links to everything in
``--models`` (the default stack) plus the RLE model's ``.onnx`` and ``.flow.json``,
registers the S00 rig, and sends validation frames of the pseudo-label set (four
views, JPEG from ffmpeg, each view with its pseudo-label person box) twice: with
``options.estimator`` naming the RLE model and with the default estimator. Prints
status, the 2D error of each against the pseudo-labels (raw image pixels), the median
sigma the RLE model reported, and how many 3D joints came back.

    .venv/bin/python training/scripts/serve_rle_demo.py --model-dir models-demo/hrnet-w32-rle-pseudo --name hrnet-w32-rle-pseudo
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from upose3d_train import paths, skeleton  # noqa: E402
from upose3d_train.serving import Http, start_server  # noqa: E402
import eval_pose2sim_s00_video as video  # noqa: E402
from make_pseudolabel_coco import ORT_LIB  # noqa: E402

TRIAL = "video/pose2sim-s00/S00_P00_T01_BalancingTrial/videos"
CALIBRATION = "video/pose2sim-s00/Calib_qualisys.toml"


def frame_labels(dataset: Path, frames: list[int]) -> dict[tuple[str, int], dict]:
    """(camera, frame) -> keypoints / visibility / box in full-frame pixels, from val.json."""
    doc = json.loads((dataset / "val.json").read_text())
    anns = {a["image_id"]: a for a in doc["annotations"]}
    out = {}
    for img in doc["images"]:
        if img["frame"] not in frames:
            continue
        a = anns[img["id"]]
        offset, scale = np.asarray(img["crop_of_frame"]["offset"]), np.asarray(img["crop_of_frame"]["scale"])
        kp = np.asarray(a["keypoints"], float).reshape(-1, 3)
        xy = offset + (kp[:, :2] + 0.5) * scale - 0.5
        x, y, w, h = a["bbox"]
        box = [*(offset + (np.array([x, y]) + 0.5) * scale - 0.5), w * scale[0], h * scale[1]]
        out[(img["camera"], img["frame"])] = {"keypoints": xy, "visible": kp[:, 2] > 0, "bbox": [float(v) for v in box]}
    return out


def jpeg_of(video_path: Path, frame: int) -> bytes:
    return subprocess.run(["ffmpeg", "-v", "error", "-i", str(video_path), "-vf", f"select=eq(n\\,{frame})", "-frames:v", "1",
                           "-q:v", "2", "-f", "image2pipe", "-vcodec", "mjpeg", "-"], capture_output=True, check=True).stdout  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir", type=Path, required=True, help="folder with <name>.onnx and <name>.flow.json")
    ap.add_argument("--name", required=True)
    ap.add_argument("--binary", type=Path, default=paths.REPO_ROOT / "target" / "release" / "upose3d")
    ap.add_argument("--models", type=Path, default=paths.REPO_ROOT / "models")
    ap.add_argument("--data", type=Path, default=paths.shared_dir() / "data")
    ap.add_argument("--dataset", type=Path, default=paths.cache_dir() / "pseudo_coco")
    ap.add_argument("--frames", type=int, nargs="+", default=[85, 90, 95])
    ap.add_argument("--out", type=Path, help="also write the summary JSON here")
    ap.add_argument("--png", action="store_true", help="send the frames as PNG (decoded here from the JPEG: identical pixels on both sides)")
    ap.add_argument("--dump", type=Path, help="also write the raw /v1/poses responses here (<label>.json)")
    args = ap.parse_args()
    os.environ.setdefault("UPOSE3D_ORT_LIB", str(ORT_LIB))
    labels = frame_labels(args.dataset, args.frames)
    cameras = video.CAMERAS
    jpegs = {(c, t): jpeg_of(args.data / TRIAL / v, t) for c, v in zip(cameras, video.VIDEOS) for t in args.frames}
    if args.png:
        import io

        from PIL import Image

        def to_png(data: bytes) -> bytes:
            out = io.BytesIO()
            Image.open(io.BytesIO(data)).convert("RGB").save(out, format="PNG")
            return out.getvalue()

        jpegs = {k: to_png(v) for k, v in jpegs.items()}
    summary: dict = {"model": args.name, "frames": args.frames, "labels": "pseudo-labels (upose3d 3D reprojected), not ground truth"}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        models = tmp / "models"
        models.mkdir()
        for f in sorted(args.models.iterdir()):
            (models / f.name).symlink_to(f.resolve())
        for suffix in (".onnx", ".flow.json"):
            (models / f"{args.name}{suffix}").symlink_to((args.model_dir / f"{args.name}{suffix}").resolve())
        proc, base, log, _ = start_server(args.binary, models, tmp / "data", rayon_threads=1)
        try:
            http = Http(base, timeout=600)
            for _ in range(1200):
                if http.call("GET", "/health/ready", ctype=None)[0] == 200:
                    break
                time.sleep(0.1)
            status, doc, _, _ = http.call("GET", "/v1/models", ctype=None)
            summary["models"] = doc
            status, doc, _, _ = http.call("PUT", "/v1/rigs/s00?format=pose2sim", (args.data / CALIBRATION).read_bytes(), "application/toml")
            assert status in (200, 201), doc
            for label, estimator in (("rle", args.name), ("default", None)):
                options = {"return_2d": True, **({"estimator": estimator} if estimator else {})}
                frames = [{"views": [{"camera": c, "bbox": labels[(c, t)]["bbox"]} for c in cameras]} for t in args.frames]
                metadata = {"rig": "s00", "frames": frames, "options": options}
                parts = [(f"{i}:{c}", jpegs[(c, t)]) for i, t in enumerate(args.frames) for c in cameras]
                body, ctype = video.multipart(metadata, parts)
                status, doc, _, ms = http.call("POST", "/v1/poses", body, ctype)
                result = {"status": status, "client_ms": ms}
                if args.dump:
                    args.dump.mkdir(parents=True, exist_ok=True)
                    (args.dump / f"{label}.json").write_text(json.dumps(doc))
                if status != 200:
                    result["error"] = doc
                    summary[label] = result
                    continue
                joints = doc["joints"]
                errors, sigmas = [], []
                for t, views in zip(args.frames, doc.get("views_2d") or [[] for _ in args.frames]):
                    for view in views:
                        lab = labels[(view["camera"], t)]
                        for j, name in enumerate(skeleton.COCO_17):
                            if name not in joints or not lab["visible"][j]:
                                continue
                            k = joints.index(name)
                            if view["keypoints"][k] is not None:
                                errors.append(float(np.linalg.norm(np.asarray(view["keypoints"][k]) - lab["keypoints"][j])))
                            if view.get("sigma") and view["sigma"][k] is not None:
                                sigmas.append(float(np.mean(view["sigma"][k])))
                answered = [p is not None for f in doc["frames"] for p in f["keypoints3d"]]
                result.update({"joints": len(joints), "keypoints3d_answered": f"{sum(answered)}/{len(answered)}",
                               "mean_2d_error_px_vs_pseudo_labels": float(np.mean(errors)) if errors else None,
                               "median_sigma_px": float(np.median(sigmas)) if sigmas else None,
                               "timing_ms": doc.get("timing_ms"), "crop_sources": sorted({v.get("crop") or "?" for vs in doc.get("views_2d") or [] for v in vs}),
                               "warnings": doc.get("warnings", [])[:5]})  # fmt: skip
                summary[label] = result
        finally:
            proc.terminate()
            proc.wait(timeout=30)
            summary["server_log_tail"] = log[-5:]
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0 if summary.get("rle", {}).get("status") == 200 else 1


if __name__ == "__main__":
    sys.exit(main())
