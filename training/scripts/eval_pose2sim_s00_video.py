#!/usr/bin/env python3
"""Images in, 3D out on the Pose2Sim S00 balancing trial (4 cameras, 100 frames).

Two paths through the same Rust pipeline (BlazePose 2D with tracking, pose compiler,
MLE):

1. ``upose3d run`` on the four mp4 files and ``Calib_qualisys.toml`` (one command);
2. ``POST /v1/poses`` (multipart, JPEG frames decoded by ffmpeg) on a running server,
   in clips of ``--clip`` frames.

For each: 3D for every frame, mean reprojection error, bone-length stability (std /
mean of thigh, shank, upper-arm and forearm lengths over frames) and the mean distance
to Pose2Sim's own trc (BODY_25B OpenPose + Pose2Sim triangulation: a pseudo-reference,
not ground truth) for the joints both skeletons share.

Then a bounded loopback load test of ``/v1/poses``: one frame of four 1088 x 1920 JPEG
views per request (the frames padded to the calibrated size), at concurrency 1 and 2;
frames per second, p50/p99 latency, and the non-model share of the end-to-end time
(1 - ONNX Runtime seconds from ``/metrics`` / summed request latency, concurrency 1).

Usage (after ``scripts/run.sh`` has built the release binary once):
    .venv/bin/python training/scripts/eval_pose2sim_s00_video.py
writes ``docs/benchmarks/pose2sim_s00_video.json``.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from upose3d_train import paths  # noqa: E402
from upose3d_train.serving import Http, start_server  # noqa: E402
import eval_pose2sim_s00 as s00  # noqa: E402

TRIAL = "S00_P00_T01_BalancingTrial"
CAMERAS = ["cam_01", "cam_02", "cam_03", "cam_04"]
VIDEOS = ["cam01.mp4", "cam02.mp4", "cam03.mp4", "cam04.mp4"]
CALIBRATED_SIZE = (1088, 1920)
# The joints BlazePose and Pose2Sim's BODY_25B trc share (canonical names).
SHARED = [
    "nose", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
]
BONES = {
    "left_thigh": ("left_hip", "left_knee"), "right_thigh": ("right_hip", "right_knee"),
    "left_shank": ("left_knee", "left_ankle"), "right_shank": ("right_knee", "right_ankle"),
    "left_upper_arm": ("left_shoulder", "left_elbow"), "right_upper_arm": ("right_shoulder", "right_elbow"),
    "left_forearm": ("left_elbow", "left_wrist"), "right_forearm": ("right_elbow", "right_wrist"),
}


def frames_array(frames: list[dict], joints: list[str]) -> np.ndarray:
    X = np.full((len(frames), len(joints), 3), np.nan)
    for t, f in enumerate(frames):
        for j, p in enumerate(f["keypoints3d"]):
            if p is not None:
                X[t, j] = p
    return X


def summarize(frames: list[dict], joints: list[str], trc_world: np.ndarray, trc_joints: list[str], scale_mm: float) -> dict:
    X = frames_array(frames, joints)
    T = len(frames)
    answered = np.isfinite(X[..., 0])
    reproj = [e for f in frames for e in f["reprojection_error_px"] if e is not None]
    bones = {}
    for bone, (a, b) in BONES.items():
        L = np.linalg.norm(X[:, joints.index(a)] - X[:, joints.index(b)], axis=1) * scale_mm
        L = L[np.isfinite(L)]
        bones[bone] = {"frames": int(L.size), "mean_mm": float(L.mean()) if L.size else None,
                       "std_mm": float(L.std()) if L.size else None,
                       "std_over_mean": float(L.std() / L.mean()) if L.size else None}
    per_joint, all_d = {}, []
    for name in SHARED:
        if name not in trc_joints:
            continue
        ours = X[:, joints.index(name)]
        ref = trc_world[:T, trc_joints.index(name)]
        d = np.linalg.norm(ours - ref, axis=1) * scale_mm
        d = d[np.isfinite(d)]
        per_joint[name] = {"frames": int(d.size), "mean_mm": float(d.mean()) if d.size else None}
        all_d.extend(d.tolist())
    return {
        "frames": T,
        "frames_with_3d": int(answered.any(axis=1).sum()),
        "joint_positions_answered_percent": float(100 * answered.mean()),
        "shared_joints_answered_percent": float(100 * answered[:, [joints.index(n) for n in SHARED]].mean()),
        "mean_reprojection_error_px": float(np.mean(reproj)) if reproj else None,
        "median_reprojection_error_px": float(np.median(reproj)) if reproj else None,
        "bone_length_stability": bones,
        "distance_to_pose2sim_trc_mm": {
            "mean": float(np.mean(all_d)) if all_d else None,
            "median": float(np.median(all_d)) if all_d else None,
            "per_joint": per_joint,
        },
    }


def pose2sim_reference(data: Path, T: int) -> tuple[np.ndarray, list[str]]:
    trc = s00.read_trc(data / TRIAL / "pose-3d" / f"{TRIAL}_0-100.trc")
    names = [s00.TRC_MARKERS[m] for m in trc["markers"] if m in s00.TRC_MARKERS]
    cols = [i for i, m in enumerate(trc["markers"]) if m in s00.TRC_MARKERS]
    out = np.full((T, len(names), 3), np.nan)
    for row, frame in enumerate(trc["frames"]):
        t = int(frame) - s00.POSE2SIM_TRC_OFFSET
        if 0 <= t < T:
            out[t] = trc["xyz"][row][cols][:, list(s00.POSE2SIM_TRC_TO_WORLD)]
    return out, names


def extract_jpegs(video: Path, out_dir: Path, pad_to: tuple[int, int] | None) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    vf = ["-vf", f"pad={pad_to[0]}:{pad_to[1]}:0:0"] if pad_to else []
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(video), *vf, "-q:v", "2", str(out_dir / "%04d.jpg")], check=True)
    return sorted(out_dir.glob("*.jpg"))


def multipart(metadata: dict, parts: list[tuple[str, bytes]]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    chunks = []

    def part(name: str, payload: bytes, ctype: str):
        chunks.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\nContent-Type: {ctype}\r\n\r\n'.encode())
        chunks.append(payload)
        chunks.append(b"\r\n")

    part("metadata", json.dumps(metadata).encode(), "application/json")
    for name, payload in parts:
        part(name, payload, "image/jpeg")
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"


def poses_request(jpegs: list[list[Path]], frames: range) -> tuple[bytes, str]:
    metadata = {"rig": "s00", "frames": [{"views": [{"camera": c} for c in CAMERAS]} for _ in frames]}
    parts = [(f"{i}:{c}", jpegs[v][t].read_bytes()) for i, t in enumerate(frames) for v, c in enumerate(CAMERAS)]
    return multipart(metadata, parts)


def model_seconds(http: Http) -> float:
    status, text, _, _ = http.call("GET", "/metrics", ctype=None)
    total = 0.0
    for line in str(text).splitlines():
        if line.startswith("upose3d_model_inference_seconds_total{"):
            total += float(line.rsplit(" ", 1)[1])
    return total


def load_test(http: Http, jpegs: list[list[Path]], requests: int, concurrency: int) -> dict:
    bodies = [poses_request(jpegs, range(t, t + 1)) for t in range(min(requests, len(jpegs[0])))]
    bodies = (bodies * (requests // len(bodies) + 1))[:requests]
    before = model_seconds(http)
    latencies, statuses = [], []

    def one(body):
        status, doc, _, ms = http.call("POST", "/v1/poses", body[0], body[1])
        return status, ms, doc

    started = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(concurrency) as pool:
        for status, ms, _ in pool.map(one, bodies):
            statuses.append(status)
            latencies.append(ms)
    wall = time.perf_counter() - started
    model_s = model_seconds(http) - before
    lat = np.asarray(latencies)
    return {
        "requests": requests,
        "concurrency": concurrency,
        "views_per_frame": 4,
        "image": "JPEG 1088 x 1920 (q 2), one frame per request",
        "ok": int(sum(s == 200 for s in statuses)),
        "frames_per_second": requests / wall,
        "latency_ms": {"p50": float(np.percentile(lat, 50)), "p90": float(np.percentile(lat, 90)),
                       "p99": float(np.percentile(lat, 99)), "mean": float(lat.mean())},
        "onnx_runtime_seconds": model_s,
        "summed_latency_seconds": float(lat.sum() / 1e3),
        "non_model_share": float(1 - model_s / (lat.sum() / 1e3)) if concurrency == 1 else None,
    }


def session_append(http: Http, sid: str, jpegs: list[list[Path]], cameras: list[str], frames: range,
                   first: int, flush: bool) -> tuple[dict, float]:
    """One multipart append of the JPEG frames `frames` (one part per camera and
    frame) to session `sid`, starting at absolute index `first`: its answer and
    the client's milliseconds. Asserts a 200 and that no frame is answered twice
    within the answer."""
    metadata = {"first_index": first, "frames": [{"views": [{"camera": c} for c in cameras]} for _ in frames],
                "flush": flush}
    parts = [(f"{i}:{c}", jpegs[v][t].read_bytes()) for i, t in enumerate(frames) for v, c in enumerate(cameras)]
    body, ctype = multipart(metadata, parts)
    status, doc, _, ms = http.call("POST", f"/v1/sessions/{sid}/frames", body, ctype)
    assert status == 200, doc
    indices = [f["index"] for f in doc["frames"]]
    assert len(indices) == len(set(indices)), indices
    return doc, ms


def ready_with_rig(base: str, calib: Path, rig: str, fmt: str, ctype: str, timeout: float = 600) -> Http:
    """A client of the server at `base` once it is ready (up to a minute), with the
    calibration file `calib` (format `fmt`, content type `ctype`) registered as `rig`."""
    http = Http(base, timeout=timeout)
    for _ in range(600):
        if http.call("GET", "/health/ready", ctype=None)[0] == 200:
            break
        time.sleep(0.1)
    status, doc, _, _ = http.call("PUT", f"/v1/rigs/{rig}?format={fmt}", calib.read_bytes(), ctype)
    assert status in (200, 201), doc
    return http


def ready_with_s00_rig(base: str, calib: Path) -> Http:
    """`ready_with_rig` with the S00 calibration (Pose2Sim TOML) as rig `s00`."""
    return ready_with_rig(base, calib, "s00", "pose2sim", "application/toml")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=paths.shared_dir() / "data" / "video" / "pose2sim-s00")
    ap.add_argument("--binary", type=Path, default=paths.REPO_ROOT / "target" / "release" / "upose3d")
    ap.add_argument("--models", type=Path, default=paths.REPO_ROOT / "models")
    ap.add_argument("--clip", type=int, default=10, help="frames per /v1/poses request")
    ap.add_argument("--load-requests", type=int, default=40)
    ap.add_argument("--out", type=Path, default=paths.REPO_ROOT / "docs" / "benchmarks" / "pose2sim_s00_video.json")
    args = ap.parse_args()
    calib = args.data / "Calib_qualisys.toml"
    videos = args.data / TRIAL / "videos"
    report: dict = {"data": "Pose2Sim S00 balancing trial, 4 cameras, 100 frames, 60 fps (BSD-3-Clause)",
                    "reference": "Pose2Sim's trc (OpenPose BODY_25B + Pose2Sim triangulation): a pseudo-reference"}
    scale_mm = 1000.0  # the calibration is in metres
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # 1. upose3d run.
        cmd = [str(args.binary), "run", "--input", str(videos), "--calibration", str(calib), "--format", "pose2sim",
               "--out", str(tmp / "run"), "--name", "s00", "--models", str(args.models)]
        started = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=paths.REPO_ROOT)
        wall = time.perf_counter() - started
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return 1
        run_out = json.loads((tmp / "run" / "s00.json").read_text())
        trc_text = (tmp / "run" / "s00.trc").read_text()
        T = len(run_out["frames"])
        ref, ref_joints = pose2sim_reference(args.data, T)
        report["upose3d_run"] = {
            "command": "upose3d run --input <s00>/videos --calibration <s00>/Calib_qualisys.toml --format pose2sim --out OUT --name s00",
            "wall_seconds": wall,
            "timing_s": run_out["timing_s"],
            "trc_header": trc_text.splitlines()[:3],
            "trc_lines": len(trc_text.splitlines()),
            "summary_line": next((l for l in reversed(proc.stderr.splitlines()) if "mean reprojection error" in l), ""),
            **summarize(run_out["frames"], run_out["joints"], ref, ref_joints, scale_mm),
        }
        # 2. /v1/poses.
        jpegs = [extract_jpegs(videos / v, tmp / "jpeg" / v, None) for v in VIDEOS]
        padded = [extract_jpegs(videos / v, tmp / "padded" / v, CALIBRATED_SIZE) for v in VIDEOS]
        proc, base, log, _ = start_server(args.binary, args.models, tmp / "data", rayon_threads=2)
        try:
            http = ready_with_s00_rig(base, calib)
            frames, joints, warnings, timings = [], None, [], []
            for first in range(0, T, args.clip):
                body, ctype = poses_request(jpegs, range(first, min(T, first + args.clip)))
                status, doc, _, ms = http.call("POST", "/v1/poses", body, ctype)
                assert status == 200, doc
                frames += doc["frames"]
                joints = doc["joints"]
                warnings += doc.get("warnings", [])
                timings.append({"client_ms": ms, **doc["timing_ms"]})
            agree = np.nanmax(np.abs(frames_array(frames, joints) - frames_array(run_out["frames"], run_out["joints"])))
            report["v1_poses"] = {
                "request": f"multipart, {args.clip} frames x 4 JPEG views (ffmpeg -q:v 2) per request",
                "requests": len(timings),
                "mean_timing_ms_per_request": {k: float(np.mean([t[k] for t in timings if k in t])) for k in timings[0]},
                "distinct_warnings": sorted(set(re.sub(r"^frame \d+, ", "", w) for w in warnings)),
                "max_abs_difference_to_upose3d_run_m": float(agree),
                **summarize(frames, joints, ref, ref_joints, scale_mm),
            }
            # 3. Load test.
            http.call("POST", "/v1/poses", *poses_request(padded, range(0, 1)))  # warm
            report["load_test"] = [load_test(http, padded, args.load_requests, c) for c in (1, 2)]
            report["machine"] = f"{os.cpu_count()} cores; server default flags (pool 2, 1 intra-op thread), RAYON_NUM_THREADS=2"
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
