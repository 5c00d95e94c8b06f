#!/usr/bin/env python3
"""Several people, images in: Pose2Sim's multi-person take (4 cameras, 100 frames,
two participants, bystanders; BSD-3-Clause) through the Rust pipeline.

1. ``upose3d run --max-persons 4 --sync auto`` on the four mp4 files (one command):
   the offsets found, and per 3D person its frames, median reprojection error and
   bone-length stability (std / mean of thigh, shank, upper arm, forearm).
2. The same without ``--sync`` (offsets all zero), for comparison.
3. ``POST /v1/poses`` with ``options.max_persons = 4`` (multipart JPEG frames, in
   requests of each of ``--clips`` frames; ids start afresh in every request, so each
   answer's persons are matched to the run's participants by their 3D position).
4. One live-capture session (``POST /v1/sessions`` on the rig, the same options as
   3) fed the take's JPEG frames in appends of each of ``--sessions`` frames, then a
   ``flush`` append without frames: the session's ids are meant to be stable over
   the take, so besides "found" each participant's number of distinct session ids
   (identity switches: ideally 1) and the append latency are reported.

A participant is one of the run's tracks found in at least half of the frames. It
counts as visible in a frame when its 3D (the run's, the nearest frame it was found
in where it was not) projects at least half of its joints into two or more images;
"found" is the share of those frames with a 3D person for it.

Neither 3 nor 4 is synchronized (the frames are sent as they are, like 2's), while the
participants, their visibility and the 3D centres the answers are matched by come from
1 (``--sync auto``; the offsets found are in its ``sync``): 2 is the like-for-like
reference for 3 and 4.

Usage (after ``scripts/run.sh`` has built the release binary once):
    .venv/bin/python training/scripts/eval_pose2sim_multiperson.py [--clips ""] [--sessions ""]
(an empty list skips those passes) writes ``docs/benchmarks/pose2sim_multiperson.json``.
"""

from __future__ import annotations

import argparse
import json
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
from upose3d_train.serving import start_server  # noqa: E402
import eval_pose2sim_s00_video as s00v  # noqa: E402

CAMERAS = ["cam01", "cam02", "cam03", "cam04"]
IMAGE_SIZE = (1088, 1920)
MIN_TRACK_SHARE = 0.5


def person_arrays(frames: list[dict], joints: list[str], id_of) -> dict[int, np.ndarray]:
    """Per participant key, its 3D per frame (NaN where not found)."""
    out: dict[int, np.ndarray] = {}
    for t, frame in enumerate(frames):
        for person in frame["persons"]:
            key = id_of(t, person)
            if key is None:
                continue
            X = out.setdefault(key, np.full((len(frames), len(joints), 3), np.nan))
            for j, p in enumerate(person["keypoints3d"]):
                if p is not None:
                    X[t, j] = p
    return out


def reprojection(frames: list[dict], id_of) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for t, frame in enumerate(frames):
        for person in frame["persons"]:
            key = id_of(t, person)
            if key is not None:
                out.setdefault(key, []).extend(e for e in person["reprojection_error_px"] if e is not None)
    return out


def bones(X: np.ndarray, joints: list[str]) -> dict:
    report = {}
    for bone, (a, b) in s00v.BONES.items():
        L = np.linalg.norm(X[:, joints.index(a)] - X[:, joints.index(b)], axis=1)
        L = L[np.isfinite(L)]
        report[bone] = {"frames": int(L.size), "mean_mm": float(L.mean()) if L.size else None,
                        "std_over_mean": float(L.std() / L.mean()) if L.size else None}
    return report


def held(X: np.ndarray) -> np.ndarray:
    """Each frame's 3D, or the nearest frame's where it was not found."""
    found = np.where(np.isfinite(X[..., 0]).any(axis=1))[0]
    out = X.copy()
    for t in range(len(X)):
        if t not in found and found.size:
            out[t] = X[found[np.argmin(np.abs(found - t))]]
    return out


def project(camera: dict, points: np.ndarray) -> np.ndarray:
    """Pinhole projection (distortion ignored: a visibility test only)."""
    R = np.asarray(camera["R"], float) if "R" in camera else cv_rodrigues(np.asarray(camera["rvec"], float))
    t = np.asarray(camera["t"], float)
    K = np.asarray(camera["K"], float)
    Xc = points @ R.T + t
    uv = Xc @ K.T
    with np.errstate(invalid="ignore", divide="ignore"):
        px = uv[:, :2] / uv[:, 2:3]
    px[Xc[:, 2] <= 0] = np.nan
    return px


def cv_rodrigues(r: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(r)
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def visible_frames(X: np.ndarray, cameras: list[dict]) -> np.ndarray:
    H = held(X)
    seen = np.zeros(len(X), dtype=int)
    for camera in cameras:
        w, h = camera["width"], camera["height"]
        for t in range(len(X)):
            pts = H[t][np.isfinite(H[t][:, 0])]
            if not len(pts):
                continue
            px = project(camera, pts)
            inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
            seen[t] += int(inside.mean() >= 0.5)
    return seen >= 2


def participants_report(frames, joints, id_of, cameras, visible) -> dict:
    X = person_arrays(frames, joints, id_of)
    errors = reprojection(frames, id_of)
    out = {}
    for key, vis in visible.items():
        found = np.isfinite(X[key][..., 0]).any(axis=1) if key in X else np.zeros(len(frames), bool)
        e = errors.get(key, [])
        out[str(key)] = {
            "visible_frames": int(vis.sum()),
            "found_in_visible": int((found & vis).sum()),
            "found_percent": float(100 * (found & vis).sum() / max(vis.sum(), 1)),
            "median_reprojection_error_px": float(np.median(e)) if e else None,
            "mean_reprojection_error_px": float(np.mean(e)) if e else None,
            "bone_length_stability": bones(X[key], joints) if key in X else None,
        }
    return out


def poses_pass(http, jpegs, T, clip, joints, nearest, cameras, visible) -> dict:
    """The take through ``/v1/poses`` in requests of ``clip`` frames."""
    frames, timings, warnings = [], [], []
    for first in range(0, T, clip):
        rng = range(first, min(T, first + clip))
        metadata = {"rig": "demo", "options": POSES_OPTIONS,
                    "frames": [{"views": [{"camera": c} for c in CAMERAS]} for _ in rng]}
        parts = [(f"{i}:{c}", jpegs[v][t].read_bytes()) for i, t in enumerate(rng) for v, c in enumerate(CAMERAS)]
        body, ctype = s00v.multipart(metadata, parts)
        status, doc, _, ms = http.call("POST", "/v1/poses", body, ctype)
        assert status == 200, doc
        frames += doc["frames"]
        timings.append({"client_ms": ms, **doc["timing_ms"]})
        warnings += doc.get("warnings", [])
    return {
        "request": f"multipart, {clip} frames x 4 JPEG views per request, options.max_persons 4; ids start "
                   "afresh per request (no session), persons matched to the participants by 3D position "
                   "(frames as they come: no synchronization)",
        "requests": len(timings),
        "distinct_ids_per_request": [len({p["id"] for f in frames[i:i + clip] for p in f["persons"]})
                                     for i in range(0, T, clip)],
        "mean_timing_ms_per_request": {k: float(np.mean([t[k] for t in timings if k in t])) for k in timings[0]},
        "distinct_warnings": sorted(set(warnings))[:20],
        "participants": participants_report(frames, joints, nearest, cameras, visible),
    }


POSES_OPTIONS = {"method": "mle", "max_persons": 4}


def mask_digits(text: str) -> str:
    return re.sub(r"(?<!\w)\d+(\.\d+)?", "#", text)


def session_pass(http, jpegs, T, per_append, joints, nearest, cameras, visible) -> dict:
    """The take through one session, ``per_append`` frames per append, then a flush."""
    status, info, _, _ = http.call("POST", "/v1/sessions",
                                   json.dumps({"rig": "demo", "options": POSES_OPTIONS}).encode())
    assert status == 201, info
    sid = info["id"]
    answered: dict[int, dict] = {}
    appends, warnings, answer_joints = [], set(), None
    try:
        starts = list(range(0, T, per_append)) + [T]  # the last: the flush, no frames
        for first in starts:
            flush = first == T
            rng = range(first, min(T, first + per_append)) if not flush else range(0)
            doc, ms = s00v.session_append(http, sid, jpegs, CAMERAS, rng, first, flush)
            answer_joints = doc["joints"] or answer_joints
            for f in doc["frames"]:
                assert f["index"] not in answered, f"frame {f['index']} answered twice"
                answered[f["index"]] = f
            warnings.update(mask_digits(w) for w in doc.get("warnings", []))
            appends.append({"first": first, "frames": len(rng), "flush": flush, "client_ms": ms,
                            "answered": len(doc["frames"]), "pending": doc["pending"],
                            "timing_ms": doc["timing_ms"]})
    finally:
        http.call("DELETE", f"/v1/sessions/{sid}", ctype=None)
    assert sorted(answered) == list(range(T)), f"answered {len(answered)} of {T} frames"
    frames = [answered[t] for t in range(T)]
    joints = joints or answer_joints
    assert answer_joints == joints, "the session answered other joints than the run"
    timed = [a for a in appends if not a["flush"]]
    lat = np.asarray([a["client_ms"] for a in timed])
    server_keys = sorted({k for a in timed for k in a["timing_ms"]})
    participants = participants_report(frames, joints, nearest, cameras, visible)
    # Identities: which session ids were matched (by 3D position) to each participant, frame by frame.
    ids_of: dict[str, list[int | None]] = {pid: [None] * T for pid in participants}
    doubles: dict[str, list[int]] = {pid: [] for pid in participants}
    for t, frame in enumerate(frames):
        for person in frame["persons"]:
            key = nearest(t, person)
            if key is None:
                continue
            if ids_of[str(key)][t] is not None:
                doubles[str(key)].append(t)
            else:
                ids_of[str(key)][t] = person["id"]
    for pid, report in participants.items():
        seq = ids_of[pid]
        counts: dict[int, int] = {}
        for i in seq:
            if i is not None:
                counts[i] = counts.get(i, 0) + 1
        main = max(counts, key=counts.get) if counts else None
        vis = visible[int(pid)]
        switches, last = [], None
        for t, i in enumerate(seq):
            if i is not None and last is not None and i != last:
                switches.append({"frame": t, "from": last, "to": i})
            if i is not None:
                last = i
        report.update({
            "session_ids": len(counts),
            "frames_per_session_id": {str(k): v for k, v in sorted(counts.items())},
            "identity_switches": switches,
            "found_with_main_id_percent": float(100 * sum(1 for t in range(T) if vis[t] and seq[t] == main)
                                                / max(vis.sum(), 1)),
            "frames_with_two_persons_matched": doubles[pid],
            "id_per_frame": seq,
        })
    all_ids: dict[int, int] = {}
    for frame in frames:
        for person in frame["persons"]:
            all_ids[person["id"]] = all_ids.get(person["id"], 0) + 1
    return {
        "request": f"one session (rig, options {json.dumps(POSES_OPTIONS)}, lag {info['lag']}, history "
                   f"{info['history']} (at least 4 in a multi-person session)), multipart, {per_append} frame(s) "
                   "x 4 JPEG views per append, first_index given, then an append of no frames with flush; persons "
                   "matched to the participants by 3D position (frames as they come: no synchronization)",
        "info": {k: info[k] for k in ("method", "lag", "history", "max_buffered")},
        "appends": len(timed),
        "frames_answered_per_append": [a["answered"] for a in appends],
        "distinct_session_ids": len(all_ids),
        "frames_per_session_id": {str(k): v for k, v in sorted(all_ids.items())},
        "latency": {
            "append_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                          "mean": float(lat.mean()), "max": float(lat.max())},
            "per_frame_ms_mean": float(lat.sum() / T),
            "flush_ms": appends[-1]["client_ms"],
            "flush_answered": appends[-1]["answered"],
            "mean_server_timing_ms": {k: float(np.mean([a["timing_ms"].get(k, 0.0) for a in timed]))
                                      for k in server_keys},
        },
        "distinct_warnings": sorted(warnings)[:20],
        "participants": participants,
    }


def run_take(binary: Path, videos: Path, calib: Path, out: Path, extra: list[str]) -> tuple[dict, str, float]:
    cmd = [str(binary), "run", "--input", str(videos), "--calibration", str(calib), "--out", str(out),
           "--name", "take", "--method", "mle", "--formats", "json,trc", "--max-persons", "4", *extra]
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=paths.REPO_ROOT)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    lines = [portable(l, videos, out) for l in proc.stderr.replace("\r", "\n").splitlines()
             if l.strip() and "2D [" not in l]
    return json.loads((out / "take.json").read_text()), "\n".join(lines), wall


def portable(line: str, videos: Path, out: Path) -> str:
    """A log line without this machine's paths: ``<take>/videos`` and ``OUT``."""
    return line.replace(str(videos), "<take>/videos").replace(str(out), "OUT")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=paths.shared_dir() / "data" / "video" / "pose2sim-multiperson")
    ap.add_argument("--binary", type=Path, default=paths.REPO_ROOT / "target" / "release" / "upose3d")
    ap.add_argument("--models", type=Path, default=paths.REPO_ROOT / "models")
    ap.add_argument("--clips", default="25,45", help="frames per /v1/poses request, one pass each (45 frames of 4 views of 1088 x 1920 are under the 400 M pixel limit)")
    ap.add_argument("--sessions", default="1,25",
                    help="frames per session append, one session each (then a flush); empty: no session pass")
    ap.add_argument("--out", type=Path, default=paths.REPO_ROOT / "docs" / "benchmarks" / "pose2sim_multiperson.json")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="calibration for every pass (default the take's Calib.qca.txt; a .toml is read as Pose2Sim's, "
                         "e.g. the one `upose3d refine-rig --input <run>/take.json` wrote from this take)")
    ap.add_argument("--run-args", default="",
                    help="further `upose3d run` arguments for both takes, e.g. \"--acceleration-sd auto --bone-lengths fit\"")
    args = ap.parse_args()
    videos = args.data / "videos"
    calib = args.calibration or args.data / "calibration" / "Calib.qca.txt"
    calib_format, calib_type = ("pose2sim", "application/toml") if calib.suffix == ".toml" else ("qualisys", "text/xml")
    calib_shown = "<take>/calibration/Calib.qca.txt" if args.calibration is None else calib.name
    report: dict = {"data": "Pose2Sim multi-person demo, 4 cameras, 100 frames, 60 fps (BSD-3-Clause)",
                    "method": "mle", "definitions": __doc__.split("\n\n")[2].replace("\n", " ")}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        run_args = args.run_args.split()
        run, log, wall = run_take(args.binary, videos, calib, tmp / "sync", ["--sync", "auto", *run_args])
        plain, plain_log, plain_wall = run_take(args.binary, videos, calib, tmp / "plain", run_args)
        T, joints = len(run["frames"]), run["joints"]
        proc, base, _, _ = start_server(args.binary, args.models, tmp / "data", rayon_threads=2)
        try:
            http = s00v.ready_with_rig(base, calib, "demo", calib_format, calib_type, timeout=900)
            status, rig, _, _ = http.call("GET", "/v1/rigs/demo", ctype=None)
            cameras = rig["cameras"]
            # Participants: the synchronized run's long tracks.
            participants = [t["id"] for t in run["tracks"] if t["frames"] >= MIN_TRACK_SHARE * T]
            by_id = person_arrays(run["frames"], joints, lambda t, p: p["id"])
            visible = {pid: visible_frames(by_id[pid], cameras) for pid in participants}

            def run_id(t, person):
                return person["id"] if person["id"] in participants else None

            report["upose3d_run_sync_auto"] = {
                "command": f"upose3d run --input <take>/videos --calibration {calib_shown} "
                           "--method mle --max-persons 4 --sync auto" + "".join(f" {a}" for a in run_args),
                "wall_seconds": wall, "timing_s": run["timing_s"], "log": log.splitlines(),
                "sync": run.get("sync"),
                "tracks": run["tracks"],
                "participants": participants_report(run["frames"], joints, run_id, cameras, visible),
            }
            # The unsynchronized run's persons matched to the participants by 3D centre.
            centres = {pid: np.nanmedian(held(by_id[pid]), axis=1) for pid in participants}

            def nearest(t, person):
                pts = np.array([p for p in person["keypoints3d"] if p is not None], float)
                if not len(pts):
                    return None
                c = np.median(pts, axis=0)
                d = {pid: np.linalg.norm(c - centres[pid][t]) for pid in participants}
                best = min(d, key=d.get)
                return best if d[best] < 500.0 else None

            report["matching"] = "an answer's person is the participant whose median joint lies within 500 mm of its own median joint"
            report["upose3d_run_no_sync"] = {
                "wall_seconds": plain_wall, "log": plain_log.splitlines(), "tracks": plain["tracks"],
                "participants": participants_report(plain["frames"], joints, nearest, cameras, visible),
            }
            jpegs = [s00v.extract_jpegs(videos / f"{c}.mp4", tmp / "jpeg" / c, None) for c in CAMERAS]
            for clip in [int(c) for c in args.clips.split(",") if c.strip()]:
                report[f"v1_poses_clip{clip}"] = poses_pass(http, jpegs, T, clip, joints, nearest, cameras, visible)
            sessions = [int(c) for c in args.sessions.split(",") if c.strip()]
            if sessions:
                report["sessions"] = {f"append{n}": session_pass(http, jpegs, T, n, joints, nearest, cameras, visible)
                                      for n in sessions}
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    for key in [k for k in report if k.startswith(("upose3d_run", "v1_poses"))]:
        for pid, p in report[key]["participants"].items():
            b = p["bone_length_stability"] or {}
            worst = max((v["std_over_mean"] for v in b.values() if v["std_over_mean"] is not None), default=None)
            print(f"{key:24s} participant {pid}: found {p['found_in_visible']}/{p['visible_frames']} "
                  f"({p['found_percent']:.1f} %), median reprojection {p['median_reprojection_error_px']:.1f} px, "
                  f"worst bone std/mean {worst:.3f}")
    for name, sess in report.get("sessions", {}).items():
        lat = sess["latency"]["append_ms"]
        for pid, p in sess["participants"].items():
            b = p["bone_length_stability"] or {}
            worst = max((v["std_over_mean"] for v in b.values() if v["std_over_mean"] is not None), default=None)
            med = p["median_reprojection_error_px"]
            print(f"session {name:16s} participant {pid}: found {p['found_in_visible']}/{p['visible_frames']} "
                  f"({p['found_percent']:.1f} %), session ids {p['session_ids']} {p['frames_per_session_id']}, "
                  f"median reprojection {med if med is None else round(med, 1)} px, worst bone std/mean "
                  f"{worst if worst is None else round(worst, 3)}")
        print(f"session {name:16s} append p50 {lat['p50']:.0f} ms, p99 {lat['p99']:.0f} ms")
    print("offsets:", [(o["camera"], o["offset"], o.get("confidence")) for o in report["upose3d_run_sync_auto"]["sync"]["offsets"]])
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
