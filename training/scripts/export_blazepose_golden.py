#!/usr/bin/env python3
"""Write the BlazePose golden fixtures: real JPEG frames and the reference decoding.

Output, in tests/fixtures/blazepose/:

* ``cam01_f050.jpg`` .. ``cam04_f050.jpg``: frame 50 of each Pose2Sim S00 camera, and
  ``cam01_f051.jpg`` (frame 51 of cam01, for tracking), extracted with ffmpeg;
* ``LICENSE-pose2sim``: the videos' BSD-3-Clause licence;
* ``golden.json``: what the reference pipeline of ``convert_blazepose.py`` computes from
  those JPEGs (decoded with OpenCV, BGR -> RGB) with onnxruntime (default session
  options) on ``models/blazepose-detector.onnx`` and ``models/blazepose-landmark-full.onnx``:
  detection, ROI, landmarks, z, visibility, presence, heatmap refinement flags, the
  uncalibrated and calibrated sigma (calibration from
  ``models/blazepose-landmark-full.sigma.json``) and the tracking ROI; and the same for
  ``cam01_f051.jpg`` processed with the tracking ROI of ``cam01_f050.jpg``.

Run from the repository root (needs ffmpeg and the .venv-convert venv)::

    .venv-convert/bin/python training/scripts/export_blazepose_golden.py
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "training" / "scripts"))

import convert_blazepose as cb  # noqa: E402

SHARED = Path(os.environ.get("UPOSE3D_SHARED") or REPO.parent / "shared")
DEFAULT_DATA = SHARED / "data" / "video" / "pose2sim-s00"
TRIAL = "S00_P00_T01_BalancingTrial"
STATIC = [("cam01.mp4", 50), ("cam02.mp4", 50), ("cam03.mp4", 50), ("cam04.mp4", 50)]
TRACKING = ("cam01.mp4", 51, "cam01_f050.jpg")
PROVENANCE = (
    "Frames of the Pose2Sim demo S00_P00_T01_BalancingTrial videos (cam01..cam04.mp4, 60 fps; cam01 and cam02 "
    "1080x1920, cam03 and cam04 1088x1920; "
    "Pose2Sim, BSD-3-Clause, licence in LICENSE-pose2sim), extracted as JPEG with ffmpeg; golden values from the "
    "Python reference decoder of training/scripts/convert_blazepose.py on the decoded JPEGs (OpenCV imdecode, "
    "BGR->RGB) with onnxruntime CPU, default session options."
)


def log(msg: str) -> None:
    print(msg, flush=True)


def sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def extract_jpeg(video: Path, index: int, out: Path) -> None:
    subprocess.run(
        ["ffmpeg", "-v", "error", "-y", "-i", str(video), "-vf", f"select=eq(n\\,{index})", "-frames:v", "1",
         "-q:v", "2", str(out)],
        check=True,
    )


def decode_jpeg_cv2(data: bytes) -> np.ndarray:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise RuntimeError("cv2.imdecode failed")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def decode_jpeg_ffmpeg(path: Path, w: int, h: int) -> np.ndarray:
    """The same JPEG through ffmpeg's own (different) JPEG decoder: a decoder-sensitivity check."""
    raw = subprocess.run(
        ["ffmpeg", "-v", "error", "-i", str(path), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
        check=True, capture_output=True,
    ).stdout
    return np.frombuffer(raw, np.uint8).reshape(h, w, 3)


class Session:
    """onnxruntime with default session options, CPU."""

    def __init__(self, path: Path):
        import onnxruntime as ort

        self.sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        self.input_name = self.sess.get_inputs()[0].name
        self.output_names = [o.name for o in self.sess.get_outputs()]

    def __call__(self, x: np.ndarray) -> dict[str, np.ndarray]:
        outs = self.sess.run(None, {self.input_name: x.astype(np.float32)})
        return dict(zip(self.output_names, outs, strict=True))


def roi_json(roi) -> dict:
    cx, cy, w, h, rot = roi
    if w != h:
        raise RuntimeError("non-square ROI")
    return {"centre": [float(cx), float(cy)], "size": float(w), "rotation": float(rot)}


def landmark_fields(d: dict) -> dict:
    return {
        "pose_flag": d["pose_flag"],
        "landmarks": d["pixels"].tolist(),
        "z": d["z"].tolist(),
        "visibility": d["visibility"].tolist(),
        "presence": d["presence"].tolist(),
        "refined": [bool(b) for b in d["refined"]],
        "sigma_heatmap": d["sigma_heatmap"].tolist(),
        "sigma": d["sigma"].tolist(),
        "aux_landmarks": d["all_pixels"][33:35].tolist(),
        "next_roi": roi_json(d["next_roi"]),
    }


def run_static(rgb, det, lm, anchors, calibration):
    d = cb.detect_pose(rgb, det, anchors)
    if d is None:
        raise RuntimeError("no detection")
    r = cb.landmarks_in_roi(rgb, d["roi"], lm, calibration=calibration)
    return d, r


def max_diff(a: dict, b: dict) -> dict:
    return {
        "landmarks_px": float(np.max(np.abs(a["pixels"] - b["pixels"]))),
        "sigma_px": float(np.max(np.abs(a["sigma"] - b["sigma"]))),
        "sigma_heatmap_px": float(np.max(np.abs(a["sigma_heatmap"] - b["sigma_heatmap"]))),
        "visibility": float(np.max(np.abs(a["visibility"] - b["visibility"]))),
        "refined_flags_differ": int(np.sum(a["refined"] != b["refined"])),
    }


#: Seeds of the ±1-LSB perturbation of the sensitivity check.
NOISE_SEEDS = (0, 1)
NOISE_FRACTION = 0.3


def lsb_noise(rgb: np.ndarray, seed: int) -> np.ndarray:
    """``rgb`` with ±1 added to a random NOISE_FRACTION of its values (clipped): about what
    another JPEG decoder's rounding does."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(-1, 2, rgb.shape) * (rng.random(rgb.shape) < NOISE_FRACTION)
    return np.clip(rgb.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def roi_diff(a, b) -> dict:
    return {"roi_centre_size_max_abs_diff_px": float(np.max(np.abs(np.subtract(a[:4], b[:4])))),
            "roi_rotation_abs_diff_rad": float(abs(a[4] - b[4]))}


def sensitivity_checks(path, rgb, meta, d, r, det, lm, anchors, calibration) -> dict:
    """How far the golden values move under small input changes (for the Rust test's tolerances)."""
    out = {}
    alt = decode_jpeg_ffmpeg(path, meta["width"], meta["height"])
    diff = np.abs(alt.astype(int) - rgb.astype(int))
    d2, r2 = run_static(alt, det, lm, anchors, calibration)
    out["ffmpeg_decoder"] = {"pixel_max_abs_diff": int(diff.max()), "pixel_mean_abs_diff": float(diff.mean())} | \
        roi_diff(d2["roi"], d["roi"]) | max_diff(r, r2)
    for seed in NOISE_SEEDS:
        p = lsb_noise(rgb, seed)
        d2, r2 = run_static(p, det, lm, anchors, calibration)
        out[f"lsb_noise_seed{seed}"] = roi_diff(d2["roi"], d["roi"]) | max_diff(r, r2)
        out[f"lsb_noise_seed{seed}_same_roi"] = max_diff(r, cb.landmarks_in_roi(p, d["roi"], lm,
                                                                                calibration=calibration))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out-dir", type=Path, default=REPO / "tests" / "fixtures" / "blazepose")
    ap.add_argument("--detector", type=Path, default=REPO / "models" / cb.DETECTOR_OUT)
    ap.add_argument("--landmark", type=Path, default=REPO / "models" / cb.LANDMARK_OUT)
    ap.add_argument("--sigma-file", type=Path, default=REPO / "models" / "blazepose-landmark-full.sigma.json")
    ap.add_argument("--licence", type=Path, default=SHARED / "data" / "video" / "LICENSE-pose2sim")
    args = ap.parse_args()
    exe = os.path.relpath(sys.executable, Path.cwd())
    command = shlex.join([exe, os.path.relpath(__file__, Path.cwd()), *sys.argv[1:]])
    if not (shutil.which("ffmpeg") and shutil.which("ffprobe")):
        raise SystemExit("ffmpeg/ffprobe not found (Debian package ffmpeg)")

    sig_doc = json.loads(args.sigma_file.read_text())
    kernel = cb.HEATMAP_REFINEMENT["kernel_size"]
    if sig_doc["heatmap_kernel"] != kernel or sig_doc["unrefined_sigma_crop_px"] != cb.unrefined_sigma_crop_px():
        raise SystemExit(f"{args.sigma_file}: kernel / unrefined sigma do not match the reference decoder")
    calibration = {k: sig_doc[k] for k in ("scale", "floor_crop_px", "visibility_floor", "visibility_exponent")}

    args.out_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.licence, args.out_dir / "LICENSE-pose2sim")
    videos = args.data / TRIAL / "videos"
    det, lm = Session(args.detector), Session(args.landmark)
    anchors = cb.ssd_anchors()

    def load(video: str, index: int):
        name = f"{Path(video).stem}_f{index:03d}.jpg"
        path = args.out_dir / name
        extract_jpeg(videos / video, index, path)
        data = path.read_bytes()
        rgb = decode_jpeg_cv2(data)
        meta = {"file": name, "source": f"{TRIAL}/videos/{video} frame {index}", "width": int(rgb.shape[1]),
                "height": int(rgb.shape[0]), "jpeg_bytes": len(data), "jpeg_sha256": sha256_bytes(data),
                "rgb_sha256": sha256_bytes(rgb.tobytes())}
        log(f"{name}: {len(data)} bytes, {rgb.shape[1]}x{rgb.shape[0]}")
        return path, rgb, meta

    images, sensitivity, decoded = [], {}, {}
    for video, index in STATIC:
        path, rgb, meta = load(video, index)
        d, r = run_static(rgb, det, lm, anchors, calibration)
        decoded[meta["file"]] = r
        entry = dict(meta)
        entry["detection"] = {
            "score": d["score"],
            "keypoints_normalized": d["keypoints_normalized"].tolist(),
            "box_normalized": d["box_normalized"].tolist(),
            "detections_after_nms": d["detections"],
        }
        entry["roi"] = roi_json(d["roi"])
        entry.update(landmark_fields(r))
        images.append(entry)
        sensitivity[meta["file"]] = sensitivity_checks(path, rgb, meta, d, r, det, lm, anchors, calibration)
        log(f"  score {d['score']:.5f}, roi {np.round(d['roi'], 3).tolist()}, pose_flag {r['pose_flag']:.6f}, "
            f"refined {int(r['refined'].sum())}/33, sigma {r['sigma'].min():.2f}..{r['sigma'].max():.2f} px")

    video, index, previous = TRACKING
    path, rgb, meta = load(video, index)
    prev = next(e for e in images if e["file"] == previous)
    roi = decoded[previous]["next_roi"]
    r = cb.landmarks_in_roi(rgb, roi, lm, calibration=calibration)
    tracking = dict(meta)
    tracking["previous"] = previous
    tracking["roi"] = roi_json(roi)
    if tracking["roi"] != prev["next_roi"]:
        raise RuntimeError("tracking ROI differs from the stored next_roi")
    tracking.update(landmark_fields(r))
    sensitivity[meta["file"]] = {
        f"lsb_noise_seed{seed}_same_roi": max_diff(r, cb.landmarks_in_roi(lsb_noise(rgb, seed), roi, lm,
                                                                            calibration=calibration))
        for seed in NOISE_SEEDS
    }
    log(f"  tracking: roi {np.round(roi, 3).tolist()}, pose_flag {r['pose_flag']:.6f}")

    import cv2
    import onnxruntime

    ffmpeg_version = subprocess.run(["ffmpeg", "-version"], capture_output=True, text=True).stdout.splitlines()[0]
    doc = {
        "format": "upose3d-blazepose-golden/1",
        "provenance": PROVENANCE,
        "command": command,
        "versions": {"onnxruntime": onnxruntime.__version__, "opencv": cv2.__version__,
                     "numpy": importlib_metadata.version("numpy"), "ffmpeg": ffmpeg_version},
        "onnxruntime": onnxruntime.__version__,
        "session_options": "onnxruntime defaults, CPUExecutionProvider",
        "models": {
            "detector": {"file": f"models/{args.detector.name}", "sha256": cb.sha256(args.detector)},
            "landmark": {"file": f"models/{args.landmark.name}", "sha256": cb.sha256(args.landmark)},
        },
        "heatmap_kernel": kernel,
        "calibration": {
            "file": f"models/{args.sigma_file.name}",
            "sha256": cb.sha256(args.sigma_file),
            "unrefined_sigma_crop_px": sig_doc["unrefined_sigma_crop_px"],
            **calibration,
        },
        "joint_names": cb.BLAZEPOSE_33,
        "conventions": {
            "pixels": "image pixels, (0, 0) = centre of the top-left pixel",
            "keypoints_normalized": "detector keypoints (hip_center, full_body_size, shoulder_center, "
                                    "upper_body_size) after letterbox removal, divided by width / height",
            "box_normalized": "face box [xmin, ymin, w, h] after letterbox removal, normalized",
            "roi": "square ROI: centre (px), size (px), rotation (rad)",
            "z": "raw z / 256 * ROI size (px)",
            "sigma_heatmap": "per-axis sqrt(diag((size/256)^2 R Sigma_crop R^T)), image px, uncalibrated",
            "sigma": "the same with Sigma_cal = (scale^2 Sigma_crop + floor^2 I) max(vis, visibility_floor)"
                     "^(-2 visibility_exponent)",
            "aux_landmarks": "rows 33 (hip_center) and 34 (full_body_size) of the landmark output, image px",
            "next_roi": "tracking ROI from aux_landmarks: centre aux0, size 2.5 |aux1 - aux0|, "
                        "rotation normalize(pi/2 - atan2(-(y1 - y0), x1 - x0))",
        },
        "images": images,
        "tracking": tracking,
        "sensitivity": {
            "what": "max differences from the golden values when the input changes a little. ffmpeg_decoder: the "
                    "JPEG decoded by ffmpeg's own decoder instead of OpenCV (libjpeg-turbo), static pipeline. "
                    f"lsb_noise_seedN: +-1 added to a random {NOISE_FRACTION:.0%} of the RGB values "
                    "(numpy default_rng(N)), static pipeline; ..._same_roi: the same, landmark stage only, "
                    "with the golden ROI",
            "per_image": sensitivity,
        },
    }
    out = args.out_dir / "golden.json"
    out.write_text(json.dumps(doc, indent=1) + "\n")
    log(f"wrote {out} ({out.stat().st_size / 1024:.1f} KiB)")
    for name, checks in sensitivity.items():
        for check, v in checks.items():
            roi = v.get("roi_centre_size_max_abs_diff_px")
            log(f"  sensitivity {name} {check}: landmarks {v['landmarks_px']:.2f} px, sigma {v['sigma_px']:.2f} px"
                + ("" if roi is None else f", roi {roi:.2f} px"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
