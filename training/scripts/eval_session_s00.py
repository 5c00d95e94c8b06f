#!/usr/bin/env python3
"""Live-capture sessions against ``upose3d run`` on the Pose2Sim S00 take (issue 19).

Acceptance line: "The S00 take fed frame by frame into a session with lag equal to
half the window gives 3D within 1 mm of ``upose3d run`` on the whole take with the
same options; with lag 0 the figures (reprojection, bone-length std/mean) are
reported beside it."

Configurations (each: ``upose3d run`` on the whole take with the matching flags, and a
session on the registered rig fed ONE frame of four JPEG views per append, then one
``flush`` append without frames):

  A  ``mle`` per frame (no temporal prior):        session lag 0
  B  ``mle``, acceleration_sd fixed:               session lag 24 / history 23, and lag 0 / history 23
  C  ``upose3d`` (default), acceleration_sd fixed: session lag 24 / history 23, and lag 0 / history 23

The sessions get the frames as the JPEGs ``eval_pose2sim_s00_video.py`` makes
(``ffmpeg -q:v 2``); ``upose3d run`` reads the mp4 files (raw decoded frames). So
that the session's own logic can be told from the JPEG re-encoding, ``upose3d run``
is also run on the JPEG folders themselves (image-sequence input: the very bytes the
session gets); both comparisons are reported.

Per pair (session vs run): max / p99 / mean 3D distance (mm) over the joint-frames
both answered, the joint-frames one answered and the other did not, the max distance
on frames within 4 frames of one of ``upose3d run``'s window seams (the kept
boundaries of ``take_windows``, ``src/pipeline/windows.rs``) and elsewhere; per
variant the mean reprojection error (px) and the mean over the 8 limb bones of the
bone-length std/mean (the definitions of ``eval_pose2sim_s00_video.py``); per
session the wall-clock latency of each append (p50 / p99 ms).

Usage (after the release binary is built):
    .venv/bin/python training/scripts/eval_session_s00.py
writes ``docs/benchmarks/session_s00.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from upose3d_train import paths  # noqa: E402
from upose3d_train.serving import Http, start_server, stop_server  # noqa: E402
import eval_pose2sim_s00_video as video  # noqa: E402

# src/pipeline/windows.rs
TAKE_WINDOW_FRAMES = 48
TAKE_WINDOW_OVERLAP = 16
SEAM_RADIUS = 4  # frames s-4 .. s+3 are "near" the seam between frames s-1 and s
ACCELERATION_SD_M = 0.002  # m / frame² (the S00 calibration is in metres): 2 mm / frame²
LAG = TAKE_WINDOW_FRAMES // 2
HISTORY = TAKE_WINDOW_FRAMES - LAG - 1  # history + lag + 1 = 48: one trajectory solve per append

CONFIGS = {
    "A": {"what": "mle per frame (no temporal prior)", "method": "mle", "acceleration_sd": None,
          "sessions": [{"lag": 0, "history": None}]},
    "B": {"what": f"mle, acceleration_sd {ACCELERATION_SD_M} m/frame²", "method": "mle",
          "acceleration_sd": ACCELERATION_SD_M,
          "sessions": [{"lag": LAG, "history": HISTORY}, {"lag": 0, "history": HISTORY}]},
    "C": {"what": f"upose3d, acceleration_sd {ACCELERATION_SD_M} m/frame²", "method": "upose3d",
          "acceleration_sd": ACCELERATION_SD_M,
          "sessions": [{"lag": LAG, "history": HISTORY}, {"lag": 0, "history": HISTORY}]},
}


def take_windows(frames: int) -> list[tuple[int, int, tuple[int, int]]]:
    """``(start, end, kept)`` per window: the formula of ``take_windows`` in windows.rs."""
    if frames <= TAKE_WINDOW_FRAMES:
        return [(0, frames, (0, frames))]
    step = TAKE_WINDOW_FRAMES - TAKE_WINDOW_OVERLAP
    starts = []
    i = 0
    while i * step + TAKE_WINDOW_FRAMES < frames:
        starts.append(i * step)
        i += 1
    starts.append(frames - TAKE_WINDOW_FRAMES)
    windows = [(s, s + TAKE_WINDOW_FRAMES) for s in starts]
    out = []
    for i, (start, end) in enumerate(windows):
        lo = 0 if i == 0 else (windows[i - 1][1] + start) // 2
        hi = (end + windows[i + 1][0]) // 2 if i + 1 < len(windows) else frames
        out.append((start, end, (lo, hi)))
    return out


def seams(frames: int) -> list[int]:
    """The kept boundaries between consecutive windows (frame ``s`` is the first of the later window)."""
    return [w[2][0] for w in take_windows(frames)[1:]]


def run_take(binary: Path, models: Path, inputs: Path, calib: Path, out: Path, cfg: dict, intra: int) -> tuple[dict, float]:
    cmd = [str(binary), "run", "--input", str(inputs), "--calibration", str(calib), "--format", "pose2sim",
           "--out", str(out), "--name", "s00", "--models", str(models), "--formats", "json",
           "--method", cfg["method"], "--intra-threads", str(intra)]
    if cfg["acceleration_sd"] is not None:
        cmd += ["--acceleration-sd", str(cfg["acceleration_sd"])]
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=paths.REPO_ROOT)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}\n{proc.stderr}")
    return json.loads((out / "s00.json").read_text()), wall


def run_flags(cfg: dict) -> str:
    flags = f"--method {cfg['method']}"
    if cfg["acceleration_sd"] is not None:
        flags += f" --acceleration-sd {cfg['acceleration_sd']}"
    return flags


def session_options(cfg: dict, lag: int, history: int | None) -> dict:
    options: dict = {"method": cfg["method"], "lag": lag}
    if history is not None:
        options["history"] = history
    if cfg["acceleration_sd"] is not None:
        options["acceleration_sd"] = cfg["acceleration_sd"]
    return options


def feed_session(http: Http, jpegs: list[list[Path]], T: int, options: dict) -> dict:
    """Creates a session, appends one frame per request, flushes; the frames by index and the timings."""
    status, info, _, _ = http.call("POST", "/v1/sessions", json.dumps({"rig": "s00", "options": options}).encode())
    assert status == 201, info
    sid = info["id"]
    frames: dict[int, dict] = {}
    latencies, per_append, warnings = [], [], set()
    joints = None
    try:
        for t in range(T + 1):
            flush = t == T
            ts = range(t, t + 1) if not flush else range(0)
            doc, ms = video.session_append(http, sid, jpegs, video.CAMERAS, ts, t, flush)
            joints = doc["joints"] or joints
            for f in doc["frames"]:
                assert f["index"] not in frames, f"frame {f['index']} answered twice"
                frames[f["index"]] = f
            # Rig-health warnings repeat every append with other figures: kept with the digits masked.
            warnings.update(re.sub(r"(?<!\w)\d+(\.\d+)?", "#", w) for w in doc.get("warnings", []) if not w.startswith("frame "))
            if not flush:
                latencies.append(ms)
            per_append.append({"index": t, "flush": flush, "client_ms": ms, "answered": len(doc["frames"]),
                               "pending": doc["pending"], **{f"server_{k}_ms": v for k, v in doc["timing_ms"].items()}})
    finally:
        http.call("DELETE", f"/v1/sessions/{sid}", ctype=None)
    assert sorted(frames) == list(range(T)), f"answered {len(frames)} of {T} frames"
    lat = np.asarray(latencies)
    flush_ms = per_append[-1]["client_ms"]
    server_keys = sorted({k for a in per_append[:-1] for k in a if k.startswith("server_")})
    return {
        "info": {k: info[k] for k in ("method", "lag", "history", "max_buffered")},
        "joints": joints,
        "frames": [frames[t] for t in range(T)],
        "latency": {
            "appends": len(latencies),
            "append_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                          "mean": float(lat.mean()), "max": float(lat.max())},
            "flush_ms": flush_ms,
            "flush_answered": per_append[-1]["answered"],
            "mean_server_timing_ms": {k[len("server_"):-len("_ms")]: float(np.mean([a.get(k, 0.0) for a in per_append[:-1]]))
                                      for k in server_keys},
        },
        "distinct_warnings": sorted(warnings),
    }


def figures(frames: list[dict], joints: list[str], ref: np.ndarray, ref_joints: list[str]) -> dict:
    s = video.summarize(frames, joints, ref, ref_joints, 1000.0)
    ratios = [b["std_over_mean"] for b in s["bone_length_stability"].values() if b["std_over_mean"] is not None]
    return {
        "mean_reprojection_error_px": s["mean_reprojection_error_px"],
        "mean_bone_length_std_over_mean": float(np.mean(ratios)) if ratios else None,
        "bone_length_std_over_mean": {k: v["std_over_mean"] for k, v in s["bone_length_stability"].items()},
        "joint_positions_answered_percent": s["joint_positions_answered_percent"],
        "mean_distance_to_pose2sim_trc_mm": s["distance_to_pose2sim_trc_mm"]["mean"],
    }


def compare(a: np.ndarray, b: np.ndarray, T: int) -> dict:
    """Distances (mm) between two ``[T, J, 3]`` answers (metres)."""
    fa, fb = np.isfinite(a[..., 0]), np.isfinite(b[..., 0])
    both = fa & fb
    d = np.full(fa.shape, np.nan)
    d[both] = np.linalg.norm(a[both] - b[both], axis=1) * 1000.0
    near = np.zeros(T, bool)
    for s in seams(T):
        near[max(0, s - SEAM_RADIUS):min(T, s + SEAM_RADIUS)] = True

    def mx(mask):
        v = d[mask][np.isfinite(d[mask])]
        return float(v.max()) if v.size else None

    dist = np.array([min((s - 1 - t if t < s else t - s) for s in seams(T)) if seams(T) else T for t in range(T)])
    buckets = {"0-3": dist <= 3, "4-7": (dist >= 4) & (dist <= 7), "8-11": (dist >= 8) & (dist <= 11), "12+": dist >= 12}
    v = d[both]
    per_frame_max = np.nanmax(np.where(both, d, -np.inf), axis=1)
    worst = int(np.argmax(per_frame_max))
    return {
        "joint_frames_both": int(both.sum()),
        "only_session": int((fa & ~fb).sum()),
        "only_run": int((~fa & fb).sum()),
        "max_mm": float(v.max()),
        "p99_mm": float(np.percentile(v, 99)),
        "mean_mm": float(v.mean()),
        "median_mm": float(np.median(v)),
        "within_1mm_percent": float(100 * (v <= 1.0).mean()),
        "identical_joint_frames": int((v == 0.0).sum()),
        "max_mm_near_seams": mx(near),
        "max_mm_elsewhere": mx(~near),
        "max_mm_by_frames_to_nearest_seam": {k: mx(m) for k, m in buckets.items()},
        "worst_frame": worst,
        "frames_with_max_over_1mm": int((per_frame_max > 1.0).sum()),
        "frames_over_1mm": [int(t) for t in np.flatnonzero(per_frame_max > 1.0)],
        "per_frame_max_mm": [round(float(v), 3) if np.isfinite(v) else None for v in per_frame_max],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=paths.shared_dir() / "data" / "video" / "pose2sim-s00")
    ap.add_argument("--binary", type=Path, default=paths.REPO_ROOT / "target" / "release" / "upose3d")
    ap.add_argument("--models", type=Path, default=paths.REPO_ROOT / "models")
    ap.add_argument("--intra-threads", type=int, default=1,
                    help="ONNX Runtime intra-op threads of both `upose3d run` and the server (the server's default)")
    ap.add_argument("--configs", default="A,B,C")
    ap.add_argument("--no-jpeg-run", action="store_true", help="skip `upose3d run` on the JPEG folders")
    ap.add_argument("--no-intra-check", action="store_true",
                    help="skip the check of `upose3d run` A with another --intra-threads")
    ap.add_argument("--out", type=Path, default=paths.REPO_ROOT / "docs" / "benchmarks" / "session_s00.json")
    args = ap.parse_args()
    calib = args.data / "Calib_qualisys.toml"
    videos = args.data / video.TRIAL / "videos"
    configs = {k: CONFIGS[k] for k in args.configs.split(",")}
    report: dict = {
        "data": "Pose2Sim S00 balancing trial, 4 cameras, 100 frames, 60 fps (BSD-3-Clause)",
        "acceptance": "issue 19: the take fed frame by frame into a session with lag = half the window (24) "
                      "gives 3D within 1 mm of `upose3d run` on the whole take with the same options; "
                      "lag 0 reported beside it",
        "session_input": "multipart, one frame x 4 JPEG views (ffmpeg -q:v 2) per append, then one flush append without frames",
        "run_inputs": {"mp4": "upose3d run --input <s00>/videos (the mp4 files, decoded by ffmpeg to raw RGB)",
                       "jpeg": "upose3d run --input <jpeg folders> (the same JPEG files the session gets, one folder per camera)"},
        "distance": "per joint-frame both answered, mm (the rig is in metres)",
        "bone_length": "mean over the 8 limb bones of std/mean of the length over frames (eval_pose2sim_s00_video.py)",
        "seams": {"windows": TAKE_WINDOW_FRAMES, "overlap": TAKE_WINDOW_OVERLAP, "near": f"frames s-{SEAM_RADIUS} .. s+{SEAM_RADIUS - 1} of a seam s"},
        "intra_threads": args.intra_threads,
        "server": f"upose3d serve --pool-size 1 --intra-threads {args.intra_threads}, RAYON_NUM_THREADS=1",
        "machine": f"{os.cpu_count()} cores; cpus available to this run: {len(os.sched_getaffinity(0))}",
        "configs": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        jpeg_root = tmp / "jpeg"
        jpegs = [video.extract_jpegs(videos / v, jpeg_root / c, None) for v, c in zip(video.VIDEOS, video.CAMERAS)]
        T = len(jpegs[0])
        report["frames"] = T
        report["seams"]["at"] = seams(T)
        report["seams"]["take_windows"] = [{"start": s, "end": e, "kept": list(k)} for s, e, k in take_windows(T)]
        ref, ref_joints = video.pose2sim_reference(args.data, T)

        runs = {}
        for name, cfg in configs.items():
            for kind, inputs in (("mp4", videos), ("jpeg", jpeg_root)):
                if kind == "jpeg" and args.no_jpeg_run:
                    continue
                out, wall = run_take(args.binary, args.models, inputs, calib, tmp / f"run_{name}_{kind}", cfg, args.intra_threads)
                assert len(out["frames"]) == T, (name, kind, len(out["frames"]))
                runs[name, kind] = out
                print(f"run {name} {kind}: {wall:.1f} s", file=sys.stderr)
                report["configs"].setdefault(name, {"what": cfg["what"], "run_flags": run_flags(cfg), "run": {}, "sessions": []})
                report["configs"][name]["run"][kind] = {"wall_seconds": wall, "timing_s": out["timing_s"],
                                                        **figures(out["frames"], out["joints"], ref, ref_joints)}
            if ("A", "jpeg") in runs and name == "A" and ("A", "mp4") in runs:
                a = video.frames_array(runs["A", "mp4"]["frames"], runs["A", "mp4"]["joints"])
                b = video.frames_array(runs["A", "jpeg"]["frames"], runs["A", "jpeg"]["joints"])
                report["configs"]["A"]["run_jpeg_vs_run_mp4"] = compare(b, a, T)
                if not args.no_intra_check:
                    other = 2 if args.intra_threads != 2 else 1
                    out, _ = run_take(args.binary, args.models, videos, calib, tmp / "run_A_intra", cfg, other)
                    report["configs"]["A"][f"run_mp4_intra_threads_{other}_vs_{args.intra_threads}"] = compare(
                        video.frames_array(out["frames"], out["joints"]), a, T)

        proc, base, log, _ = start_server(args.binary, args.models, tmp / "data", rayon_threads=1,
                                          extra_args=("--pool-size", "1", "--intra-threads", str(args.intra_threads)))
        try:
            http = video.ready_with_s00_rig(base, calib)
            for name, cfg in configs.items():
                for spec in cfg["sessions"]:
                    options = session_options(cfg, spec["lag"], spec["history"])
                    started = time.perf_counter()
                    s = feed_session(http, jpegs, T, options)
                    wall = time.perf_counter() - started
                    print(f"session {name} lag {spec['lag']}: {wall:.1f} s", file=sys.stderr)
                    X = video.frames_array(s["frames"], s["joints"])
                    entry = {"options": options, "session": s["info"], "wall_seconds": wall, "latency": s["latency"],
                             "distinct_warnings": s["distinct_warnings"],
                             **figures(s["frames"], s["joints"], ref, ref_joints), "vs_run": {}}
                    for kind in ("mp4", "jpeg"):
                        if (name, kind) in runs:
                            run = runs[name, kind]
                            assert run["joints"] == s["joints"]
                            entry["vs_run"][kind] = compare(X, video.frames_array(run["frames"], run["joints"]), T)
                    report["configs"][name]["sessions"].append(entry)
        finally:
            stop_server(proc)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print_table(report)
    return 0


def fmt(v, spec=".2f"):
    return "-" if v is None else format(v, spec)


def print_table(report: dict) -> None:
    print(f"\nS00, {report['frames']} frames, seams at {report['seams']['at']} (distances in mm, session vs run)")
    head = (f"{'cfg':3} {'variant':22} {'run in':6} {'max':>7} {'p99':>7} {'mean':>7} {'seam max':>8} {'else max':>8} "
            f"{'only s/r':>9} {'reproj px':>9} {'bone s/m':>8} {'p50 ms':>7} {'p99 ms':>7}")
    print(head)
    print("-" * len(head))
    for name, c in report["configs"].items():
        for kind, r in c["run"].items():
            print(f"{name:3} {'upose3d run':22} {kind:6} {'':>7} {'':>7} {'':>7} {'':>8} {'':>8} {'':>9} "
                  f"{fmt(r['mean_reprojection_error_px']):>9} {fmt(r['mean_bone_length_std_over_mean'], '.4f'):>8}")
        for s in c["sessions"]:
            label = f"session lag {s['session']['lag']} hist {s['session']['history']}"
            lat = s["latency"]["append_ms"]
            for i, (kind, d) in enumerate(s["vs_run"].items()):
                tail = (f"{fmt(s['mean_reprojection_error_px']):>9} {fmt(s['mean_bone_length_std_over_mean'], '.4f'):>8} "
                        f"{lat['p50']:7.0f} {lat['p99']:7.0f}") if i == 0 else ""
                print(f"{name:3} {label:22} {kind:6} {d['max_mm']:7.3f} {d['p99_mm']:7.3f} {d['mean_mm']:7.3f} "
                      f"{fmt(d['max_mm_near_seams'], '.3f'):>8} {fmt(d['max_mm_elsewhere'], '.3f'):>8} "
                      f"{d['only_session']:>4}/{d['only_run']:<4} {tail}")
    if "run_jpeg_vs_run_mp4" in report["configs"].get("A", {}):
        d = report["configs"]["A"]["run_jpeg_vs_run_mp4"]
        print(f"A: upose3d run on the JPEGs vs on the mp4: max {d['max_mm']:.3f} p99 {d['p99_mm']:.3f} mean {d['mean_mm']:.3f} mm")
    for key, d in report["configs"].get("A", {}).items():
        if key.startswith("run_mp4_intra_threads_"):
            print(f"A: {key}: max {d['max_mm']:.3f} mean {d['mean_mm']:.3f} mm, identical joint-frames {d['identical_joint_frames']}/{d['joint_frames_both']}")
    for name, c in report["configs"].items():
        for s in c["sessions"]:
            for kind, d in s["vs_run"].items():
                over = d["frames_over_1mm"]
                if over:
                    which = f": {over}" if len(over) < 60 else ""
                    print(f"{name} lag {s['session']['lag']} vs run {kind}: {len(over)} frames over 1 mm{which}")


if __name__ == "__main__":
    sys.exit(main())
