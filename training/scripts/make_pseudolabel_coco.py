#!/usr/bin/env python3
"""A small COCO-format keypoint set of PSEUDO-LABELS from the Pose2Sim S00 take.

Not ground truth: the labels are upose3d's own multi-view 3D result (``upose3d run``:
BlazePose 2D + pose compiler + MLE on the four calibrated videos), reprojected into
every camera with its calibration (distortion included). The set exists to show that
the RLE 2D estimator's training, evaluation, export and serving path runs end to end
on real images (issue 7); a model trained on it is a DEMONSTRATION, never a default.

Steps:

1. ``target/release/upose3d run`` on the take (``--format pose2sim`` TOML calibration),
   which writes ``<name>.json`` with 3D keypoints (33 BlazePose names, metres) per frame;
2. the calibration as the server reads it (``PUT`` then ``GET /v1/rigs/{id}`` on a
   server started with no models), so the reprojection uses exactly the server's cameras;
3. the COCO-17 subset of the 3D joints projected into each camera (raw, distorted
   pixels): keypoint ``[x, y, 2]`` when the 3D point exists, lies in front of the
   camera and projects inside the decoded image, else ``[0, 0, 0]`` (occlusion is not
   known: every labelled joint gets v = 2);
4. the box: the labelled keypoints' bounds grown by ``BOX_GROWTH`` about their centre
   (``area`` = box width x height);
5. each frame decoded by ffmpeg; the stored JPEG is the region ``CROP_CONTEXT`` x the
   box (clipped to the frame), downscaled (antialiased) so the box is at most
   ``MAX_BOX_HEIGHT`` px tall; keypoints and box are in the stored image's pixels
   (pixel (0, 0) = centre of the top-left pixel). Each image entry records the crop
   (``frame_px = offset + (crop_px + 0.5) * scale - 0.5``) and its source frame.

Split by time within the take: the first ``TRAIN_FRACTION`` of the frames (minus a gap
of ``--gap`` frames before the validation part) train, the last 20 % validate.

The Pose2Sim demo take (``pose2sim-demo``) has byte-identical videos to S00 (same
md5), so it adds no images; the script checks and skips a take whose videos
duplicate an earlier one.

    .venv/bin/python training/scripts/make_pseudolabel_coco.py
writes ``training/.cache/pseudo_coco/{images/, train.json, val.json, README.md}``.
Licence of the images and labels: Pose2Sim data, BSD-3-Clause (../shared/data/README.md).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as nnf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from upose3d_train import camera as cam_mod, paths, skeleton  # noqa: E402
from upose3d_train.serving import Http, start_server  # noqa: E402

TRAIN_FRACTION = 0.8
BOX_GROWTH = 1.15
CROP_CONTEXT = 2.0
MAX_BOX_HEIGHT = 320
JPEG_QUALITY = 90
DEFAULT_GAP = 5
ORT_LIB = paths.REPO_ROOT / ".venv" / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages" / "onnxruntime" / "capi" / "libonnxruntime.so.1.31.1"

TAKES = [
    {
        "name": "s00",
        "videos": "video/pose2sim-s00/S00_P00_T01_BalancingTrial/videos",
        "calibration": "video/pose2sim-s00/Calib_qualisys.toml",
        "format": "pose2sim",
    },
    {
        "name": "demo",
        "videos": "video/pose2sim-demo/videos",
        "calibration": "video/pose2sim-demo/calibration/Calib.qca.txt",
        "format": "qualisys",
    },
]

README = """# Pose2Sim S00 pseudo-label keypoint set (COCO format) - DEMONSTRATION DATA

Written by `training/scripts/make_pseudolabel_coco.py`. **Pseudo-labels, not ground
truth**: the keypoints are upose3d's own multi-view 3D result (`upose3d run`, BlazePose
2D + pose compiler + MLE) on the Pose2Sim S00 balancing trial, reprojected into each of
the four calibrated cameras (distortion included). v = 2 for every joint whose 3D point
exists and projects inside the image (occlusion unknown), else 0.

- images: `images/<take>_<camera>_<frame>.jpg`, a region around the person,
  downscaled; each image entry in the JSON records its crop of the source frame.
- split by time within the take: frames {train_range} train, {val_range} validate
  (a gap of {gap} frames between them); `train.json` {n_train} people, `val.json` {n_val}.
- takes: {takes}
- licence: the Pose2Sim data is BSD-3-Clause (Pose2Sim, David Pagnon; see
  `../shared/data/README.md`); the derived images and labels keep that licence.

A model trained on this set is a demonstration of the training path, never a
production model.
"""


def run_upose3d(binary: Path, take: dict, data: Path, out: Path, models: Path) -> Path:
    result = out / f"{take['name']}.json"
    if result.is_file():
        return result
    cmd = [str(binary), "run", "--input", str(data / take["videos"]), "--calibration", str(data / take["calibration"]),
           "--format", take["format"], "--out", str(out), "--name", take["name"], "--models", str(models),
           "--intra-threads", "1", "--trc-axes", "world"]  # fmt: skip
    env = dict(os.environ)
    env.setdefault("UPOSE3D_ORT_LIB", str(ORT_LIB))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=paths.REPO_ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"upose3d run failed on {take['name']}:\n{proc.stderr[-4000:]}")
    return result


def server_cameras(binary: Path, takes: list[dict], data: Path) -> dict[str, list[cam_mod.Camera]]:
    """The calibration of every take as the server parses it."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "models").mkdir()
        env_before = os.environ.get("UPOSE3D_ORT_LIB")
        os.environ.setdefault("UPOSE3D_ORT_LIB", str(ORT_LIB))
        proc, base, log, _ = start_server(binary, tmp / "models", tmp / "data", rayon_threads=1)
        try:
            http = Http(base)
            for take in takes:
                body = (data / take["calibration"]).read_bytes()
                status, doc, _, _ = http.call("PUT", f"/v1/rigs/{take['name']}?format={take['format']}", body, "application/octet-stream")
                if status not in (200, 201):
                    raise RuntimeError(f"rig {take['name']}: {status} {doc}")
                status, doc, _, _ = http.call("GET", f"/v1/rigs/{take['name']}", ctype=None)
                out[take["name"]] = [cam_mod.camera_from_json(c) for c in doc["cameras"]]
        finally:
            proc.terminate()
            proc.wait(timeout=30)
            if env_before is None:
                os.environ.pop("UPOSE3D_ORT_LIB", None)
    return out


def video_for(camera: str, folder: Path) -> Path:
    """cam_01 <-> cam01.mp4 (the number in the name)."""
    digits = "".join(ch for ch in camera if ch.isdigit())
    for video in sorted(folder.iterdir()):
        if "".join(ch for ch in video.stem if ch.isdigit()).lstrip("0") == digits.lstrip("0"):
            return video
    raise FileNotFoundError(f"no video for {camera} in {folder}")


def video_size(video: Path) -> tuple[int, int]:
    out = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "stream=width,height", "-of", "csv=p=0", str(video)],
                         capture_output=True, text=True, check=True).stdout  # fmt: skip
    width, height = out.strip().split(",")[:2]
    return int(width), int(height)


def frames_of(video: Path):
    """Decoded RGB frames (H, W, 3) uint8, in order."""
    width, height = video_size(video)
    proc = subprocess.Popen(["ffmpeg", "-v", "error", "-i", str(video), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"], stdout=subprocess.PIPE)
    size = width * height * 3
    try:
        while True:
            buf = proc.stdout.read(size)
            if len(buf) < size:
                break
            yield np.frombuffer(buf, np.uint8).reshape(height, width, 3)
    finally:
        proc.stdout.close()
        proc.wait()


def label(cam: cam_mod.Camera, X: np.ndarray, width: int, height: int) -> np.ndarray:
    """COCO [x, y, v] (J, 3) of 3D joints X (J, 3) (NaN = missing) in raw pixels of a width x height image."""
    uv, in_front = cam_mod.project(cam, np.nan_to_num(X))
    ok = np.isfinite(X).all(axis=1) & in_front & np.isfinite(uv).all(axis=1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
    out = np.zeros((len(X), 3))
    out[ok, :2] = uv[ok]
    out[ok, 2] = 2
    return out


def box_of(kp: np.ndarray) -> np.ndarray:
    pts = kp[kp[:, 2] > 0, :2]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, size = (lo + hi) / 2, (hi - lo) * BOX_GROWTH
    return np.array([*(centre - size / 2), *size])


def crop_region(frame: np.ndarray, bbox: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(stored image, offset, scale): frame_px = offset + (px + 0.5) * scale - 0.5."""
    h, w = frame.shape[:2]
    x, y, bw, bh = bbox
    cx, cy = x + bw / 2, y + bh / 2
    half = np.array([bw, bh]) * CROP_CONTEXT / 2
    x0, y0 = int(max(0, np.floor(cx - half[0]))), int(max(0, np.floor(cy - half[1])))
    x1, y1 = int(min(w, np.ceil(cx + half[0]))), int(min(h, np.ceil(cy + half[1])))
    region = frame[y0:y1, x0:x1]
    scale = max(1.0, bh / MAX_BOX_HEIGHT)
    out_w, out_h = max(1, round((x1 - x0) / scale)), max(1, round((y1 - y0) / scale))
    if (out_w, out_h) == (x1 - x0, y1 - y0):
        return np.ascontiguousarray(region), np.array([x0, y0], float), 1.0
    t = torch.from_numpy(np.ascontiguousarray(region)).permute(2, 0, 1)[None].float()
    small = nnf.interpolate(t, size=(out_h, out_w), mode="bilinear", antialias=True, align_corners=False)
    image = small[0].permute(1, 2, 0).round().clamp(0, 255).byte().numpy()
    # interpolate (align_corners=False): out px u <-> in (u + 0.5) * (in / out) - 0.5, per axis.
    return image, np.array([x0, y0], float), np.array([(x1 - x0) / out_w, (y1 - y0) / out_h])


def to_crop(points: np.ndarray, offset: np.ndarray, scale) -> np.ndarray:
    return (points - offset + 0.5) / scale - 0.5


def videos_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for video in sorted(folder.iterdir()):
        h.update(hashlib.md5(video.read_bytes()).digest())
    return h.hexdigest()


def main() -> int:
    from PIL import Image

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=paths.shared_dir() / "data")
    ap.add_argument("--binary", type=Path, default=paths.REPO_ROOT / "target" / "release" / "upose3d")
    ap.add_argument("--models", type=Path, default=paths.REPO_ROOT / "models")
    ap.add_argument("--out", type=Path, default=paths.cache_dir() / "pseudo_coco")
    ap.add_argument("--gap", type=int, default=DEFAULT_GAP, help="frames left out between the train and validation parts")
    args = ap.parse_args()
    (args.out / "images").mkdir(parents=True, exist_ok=True)
    runs = args.out / "upose3d_run"
    runs.mkdir(exist_ok=True)
    takes, seen, notes = [], {}, []
    for take in TAKES:
        folder = args.data / take["videos"]
        if not folder.is_dir():
            notes.append(f"{take['name']}: {folder} absent, skipped")
            continue
        digest = videos_digest(folder)
        if digest in seen:
            notes.append(f"{take['name']}: videos byte-identical to {seen[digest]}'s, skipped (no new images)")
            continue
        seen[digest] = take["name"]
        takes.append(take)
    cameras = server_cameras(args.binary, takes, args.data)
    coco_index = [skeleton.BLAZEPOSE_33.index(n) for n in skeleton.COCO_17]
    docs = {split: {"images": [], "annotations": []} for split in ("train", "val")}
    counts = {}
    for take in takes:
        result = json.loads(run_upose3d(args.binary, take, args.data, runs, args.models).read_text())
        joint_index = [result["joints"].index(n) for n in skeleton.COCO_17] if all(n in result["joints"] for n in skeleton.COCO_17) else coco_index
        T = len(result["frames"])
        X = np.full((T, len(skeleton.COCO_17), 3), np.nan)
        for t, frame in enumerate(result["frames"]):
            for j, k in enumerate(joint_index):
                if frame["keypoints3d"][k] is not None:
                    X[t, j] = frame["keypoints3d"][k]
        first_val = int(round(TRAIN_FRACTION * T))
        train_end = first_val - args.gap
        counts[take["name"]] = {"frames": T, "train_frames": [0, train_end - 1], "val_frames": [first_val, T - 1]}
        for cam in cameras[take["name"]]:
            video = video_for(cam.name, args.data / take["videos"])
            for t, frame in enumerate(frames_of(video)):
                if t >= T:
                    break
                split = "train" if t < train_end else "val" if t >= first_val else None
                if split is None:
                    continue
                kp = label(cam, X[t], frame.shape[1], frame.shape[0])
                if (kp[:, 2] > 0).sum() < 2:
                    continue
                bbox = box_of(kp)
                image, offset, scale = crop_region(frame, bbox)
                doc = docs[split]
                image_id = len(docs["train"]["images"]) + len(docs["val"]["images"]) + 1
                name = f"{take['name']}_{cam.name}_{t:04d}.jpg"
                Image.fromarray(image).save(args.out / "images" / name, quality=JPEG_QUALITY)
                kp_c = kp.copy()
                kp_c[kp[:, 2] > 0, :2] = to_crop(kp[kp[:, 2] > 0, :2], offset, scale)
                box_c = np.concatenate([to_crop(bbox[:2], offset, scale), bbox[2:] / scale])
                scale_list = np.broadcast_to(np.asarray(scale, float), (2,)).tolist()
                doc["images"].append({"id": image_id, "file_name": name, "width": int(image.shape[1]), "height": int(image.shape[0]),
                                      "take": take["name"], "camera": cam.name, "frame": t, "video": str(video.relative_to(args.data)),
                                      "crop_of_frame": {"offset": offset.tolist(), "scale": scale_list,
                                                        "convention": "frame_px = offset + (px + 0.5) * scale - 0.5"}})  # fmt: skip
                doc["annotations"].append({"id": image_id, "image_id": image_id, "category_id": 1, "iscrowd": 0,
                                           "keypoints": [round(float(v), 3) for v in kp_c.reshape(-1)],
                                           "num_keypoints": int((kp[:, 2] > 0).sum()), "bbox": [round(float(v), 3) for v in box_c],
                                           "area": round(float(box_c[2] * box_c[3]), 3)})  # fmt: skip
    info = {
        "description": "PSEUDO-LABELS (not ground truth): upose3d multi-view 3D of the Pose2Sim S00 balancing trial reprojected into each camera",
        "generated_by": "training/scripts/make_pseudolabel_coco.py",
        "license": "BSD-3-Clause (Pose2Sim data, see ../shared/data/README.md)",
        "split": f"by time within each take: first {TRAIN_FRACTION:.0%} of frames minus a {args.gap}-frame gap train, last {1 - TRAIN_FRACTION:.0%} validate",
        "takes": counts,
        "notes": notes,
    }
    category = {"id": 1, "name": "person", "supercategory": "person", "keypoints": list(skeleton.COCO_17)}
    for split, doc in docs.items():
        doc.update({"info": info, "categories": [category]})
        (args.out / f"{split}.json").write_text(json.dumps(doc) + "\n")
    fmt_range = lambda key: ", ".join(f"{k} {v[key][0]}-{v[key][1]}" for k, v in counts.items())  # noqa: E731
    (args.out / "README.md").write_text(README.format(
        train_range=fmt_range("train_frames"), val_range=fmt_range("val_frames"), gap=args.gap,
        n_train=len(docs["train"]["annotations"]), n_val=len(docs["val"]["annotations"]),
        takes="; ".join([t["name"] for t in takes] + notes)))  # fmt: skip
    print(json.dumps({"out": str(args.out), "train": len(docs["train"]["annotations"]), "val": len(docs["val"]["annotations"]), **info}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
