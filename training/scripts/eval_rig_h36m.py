#!/usr/bin/env python3
"""Rig health and refinement on h36m-dev: ``upose3d refine-rig`` on each subject's
real Stacked-Hourglass detections, and the MPJPE of ``mle`` with the original and
the refined cameras.

Usage (from the repository root; the release binary must be built)::

    .venv/bin/python training/scripts/eval_rig_h36m.py            # every 30th window
    .venv/bin/python training/scripts/eval_rig_h36m.py --every 15 --subjects S1,S5

What it does, per subject (S1, S5, S6, S7, S8; a subject's 4 cameras are one rig,
calibrated by H36M, so the expectation is: no camera flagged, and refining the rig
changes the MPJPE by well under 1 %):

* selects windows as ``eval_h36m.py`` does (consecutive non-overlapping 27-frame
  windows, every ``--every``-th counted over the subject's sequences in file order,
  from ``--offset``), undistorts the 2D with the H36M model and builds pinhole
  cameras in mm, all with ``eval_h36m``'s functions;
* writes ONE ``/v1/triangulate`` request with every selected frame (4 views, the 12
  limb joints, no scores; sigma as in the h36m benchmark: none sent unless
  ``--sigma-px``, so the server's default keypoint sigma applies) and the calibration
  ``{"cameras": [...]}``, and runs ``upose3d refine-rig`` on them twice:
  ``--cameras flagged`` (the product's default) and ``--cameras all``;
* starts ``upose3d serve`` once (after the refinements: one CPU-heavy process at a
  time), POSTs the subject's windows one at a time with method ``mle`` (per frame, no
  temporal prior) with the original cameras, the ``all``-refined cameras and, when
  that run changed the rig, the ``flagged``-refined ones, and scores them with
  ``eval_h36m.Acc`` (MPJPE over the 12 limb joints, nulls as 1000 mm);
* records the ``warnings`` of the solves with the original cameras: of one window
  (the first), of every window, and of one request with all the selected frames;
* writes aggregates only to ``--out`` (default ``docs/benchmarks/rig_health_h36m.json``)
  and prints a table.

Python standard library + numpy; single-threaded.
"""

from __future__ import annotations

import os

for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_k] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_h36m as H  # noqa: E402
from upose3d_train import paths  # noqa: E402
from upose3d_train.serving import Http, start_server, stop_server  # noqa: E402

REPO = H.REPO
DEFAULT_OUT = REPO / "docs/benchmarks/rig_health_h36m.json"
SUBJECTS = ["S1", "S5", "S6", "S7", "S8"]
HEALTH_KEYS = ("camera", "observations", "verdict", "systematic_px", "ratio", "sigma_px", "noise_scale",
               "chi2", "spread_px", "mean_offset_px", "pose_error", "pattern")
CAMERA_IN_WARNING = re.compile(r"camera (\S+) looks (\w+)")


def subject_windows(data, sequences: list[str], subject: str, every: int, offset: int):
    seqs = [s for s in sequences if s.split("/")[0] == subject]
    return H.select_windows(data, seqs, every, offset)


def load_window(data, cams: list[H.H36mCam], seq: str, f0: int):
    """(undistorted 2D [27, 4, 12, 2], GT [27, 12, 3], largest undistortion residual px)."""
    kp = np.asarray(data[seq + "/kp2d"][f0 : f0 + H.WINDOW], dtype=float)[:, :, H.LIMB_INDEX]
    gt = np.asarray(data[seq + "/gt"][f0 : f0 + H.WINDOW], dtype=float)[:, H.LIMB_INDEX]
    und = np.empty_like(kp)
    worst = 0.0
    for v, cam in enumerate(cams):
        und[:, v], resid = cam.undistort_pixels(kp[:, v])
        worst = max(worst, resid)
        if resid > H.UNDISTORT_TOL_PX:
            raise RuntimeError(f"undistortion residual {resid:g} px > {H.UNDISTORT_TOL_PX:g}")
    return und, gt, worst


def run_refine(binary: Path, request: Path, calibration: Path, mode: str, work: Path, env: dict) -> dict:
    out = work / f"refined_{mode}.json"
    report = work / f"report_{mode}.json"
    cmd = [str(binary), "refine-rig", "--input", str(request), "--calibration", str(calibration), "--format", "json",
           "--out", str(out), "--cameras", mode, "--report", str(report)]
    started = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    elapsed = time.time() - started
    res = {"mode": mode, "rc": proc.returncode, "seconds": elapsed, "stderr": proc.stderr.strip(),
           "out_written": out.exists()}
    if proc.returncode != 0:
        return res
    if not report.exists():
        res["error"] = "no report written"
        return res
    res["report"] = json.loads(report.read_text())
    if out.exists():
        res["out_cameras"] = json.loads(out.read_text()).get("cameras")
    return res


def health_summary(items: list[dict]) -> list[dict]:
    return [{k: h.get(k) for k in HEALTH_KEYS if k in h} for h in items]


def refine_summary(res: dict) -> dict:
    out = {k: res[k] for k in ("mode", "rc", "seconds", "out_written")}
    if "report" not in res:
        out["error"] = res.get("error") or res["stderr"][-2000:]
        return out
    r = res["report"]
    out.update({
        "applied": r.get("applied"),
        "reason": r.get("reason"),
        "frames": r.get("frames"),
        "observations": r.get("observations"),
        "health_before": health_summary(r.get("health_before", [])),
        "health_after": health_summary(r.get("health_after", [])),
        "changes": r.get("changes"),
        "robust_cost_before": r.get("robust_cost_before"),
        "robust_cost_after": r.get("robust_cost_after"),
        "reprojection_px_before": r.get("reprojection_px_before"),
        "reprojection_px_after": r.get("reprojection_px_after"),
    })
    return out


def cameras_in_warnings(warnings) -> dict:
    found = {}
    for w in warnings or []:
        text = w if isinstance(w, str) else json.dumps(w)
        for cam, verdict in CAMERA_IN_WARNING.findall(text):
            found[cam] = verdict
    return found


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="the npz (default $UPOSE3D_SHARED/data/h36m-dev/h36m_dev_s1-s8.npz)")
    ap.add_argument("--bin", type=Path, default=REPO / "target/release/upose3d")
    ap.add_argument("--models", type=Path, default=REPO / "models")
    ap.add_argument("--subjects", default=",".join(SUBJECTS))
    ap.add_argument("--every", type=int, default=30,
                    help="keep every N-th window of each subject (30: 405-594 frames a subject)")
    ap.add_argument("--offset", type=int, default=0)
    ap.add_argument("--sigma-px", type=float, default=None,
                    help="send this sigma with every keypoint (default: none, as the h36m benchmark)")
    ap.add_argument("--rayon-threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    if not (0 <= args.offset < args.every):
        ap.error("--offset must be in 0..every-1")

    data_path = args.data or paths.h36m_dev_file()
    if not data_path.exists():
        print(f"h36m-dev not found at {data_path} (set UPOSE3D_SHARED or --data): skipped", file=sys.stderr)
        return 0
    command = shlex.join([os.path.relpath(sys.executable, Path.cwd()), os.path.relpath(__file__, Path.cwd()), *sys.argv[1:]])
    data = np.load(data_path)
    if [str(j) for j in data["joints"]] != H.MPII:
        raise SystemExit(f"unexpected joint order {list(data['joints'])}")
    sequences = [str(s) for s in data["sequences"]]
    subjects = [s.strip() for s in args.subjects.split(",") if s.strip()]
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.rayon_threads), UPOSE3D_INTRA_THREADS="1")
    started = time.time()
    options = {"method": "mle"}

    tmp = tempfile.TemporaryDirectory(prefix="upose3d-righ36m-")
    work_root = Path(tmp.name)
    subj: dict[str, dict] = {}
    try:
        # 1-2. One request per subject, refine-rig flagged and all.
        for subject in subjects:
            cams = [H.H36mCam(data, subject, v) for v in range(H.N_VIEWS)]
            windows = subject_windows(data, sequences, subject, args.every, args.offset)
            loaded = [load_window(data, cams, seq, f0) for seq, f0 in windows]
            und_all = np.concatenate([u for u, _, _ in loaded])
            work = work_root / subject
            work.mkdir()
            request = work / "request.json"
            request.write_text(json.dumps(H.build_request(cams, und_all, options, args.sigma_px)))
            calibration = work / "cameras.json"
            calibration.write_text(json.dumps({"cameras": [c.spec() for c in cams]}))
            runs = {}
            for mode in ("flagged", "all"):
                res = run_refine(args.bin, request, calibration, mode, work, env)
                runs[mode] = res
                status = "ok" if "report" in res else f"FAILED rc={res['rc']}"
                print(f"[{subject}] refine-rig --cameras {mode}: {status}, {res['seconds']:.1f} s", flush=True)
                if res["stderr"]:
                    print("\n".join("    " + line for line in res["stderr"].splitlines()), flush=True)
            bias = {}
            for v, cam in enumerate(cams):  # raw detections - GT projected with the original calibration
                r = np.concatenate([
                    (np.asarray(data[seq + "/kp2d"][f0 : f0 + H.WINDOW], dtype=float)[:, v][:, H.LIMB_INDEX]
                     - cam.project(gt)).reshape(-1, 2) for (seq, f0), (_, gt, _) in zip(windows, loaded)])
                r = r[np.isfinite(r).all(1)]
                bias[cam.name] = {"median_px": np.median(r, 0).round(2).tolist(), "mean_px": r.mean(0).round(2).tolist()}
            subj[subject] = {
                "detector_minus_gt_projection_px": bias,
                "cams": cams, "windows": windows, "loaded": loaded, "und_all": und_all, "runs": runs,
                "undistort_max_residual_px": max(r for _, _, r in loaded),
            }

        # 3-4. The server: MPJPE with the original and refined cameras, warnings.
        proc, base, _log, server_cmd = start_server(args.bin, args.models, work_root / "server", args.rayon_threads)
        http = Http(base, timeout=600)
        try:
            deadline = time.time() + 120
            while http.call("GET", "/health/ready")[0] != 200:
                if time.time() > deadline:
                    raise SystemExit("server not ready in 120 s")
                time.sleep(0.2)
            for subject in subjects:
                s = subj[subject]
                original = [c.spec() for c in s["cams"]]
                rigs = {"original": original}
                for mode in ("all", "flagged"):
                    rep = s["runs"][mode].get("report")
                    if rep and rep.get("applied"):
                        rigs[f"refined_{mode}"] = rep["cameras"]
                s["rigs_scored"] = list(rigs)
                accs = {label: H.Acc() for label in rigs}
                first_window_warnings = None
                warned_windows = 0
                for wi, (und, gt, _) in enumerate(s["loaded"]):
                    for label, cameras in rigs.items():
                        req = H.build_request(s["cams"], und, options, args.sigma_px)
                        req["cameras"] = cameras
                        if wi == 0:  # warm-up, not scored
                            http.call("POST", "/v1/triangulate", json.dumps(req).encode())
                        status, doc, _, ms = http.call("POST", "/v1/triangulate", json.dumps(req).encode())
                        if status != 200 or not isinstance(doc, dict):
                            seq, f0 = s["windows"][wi]
                            accs[label].errors.append(f"{seq}@{f0}: HTTP {status}: {str(doc)[:300]}")
                            continue
                        accs[label].add(doc, gt, ms)
                        if label == "original":
                            warned_windows += bool(cameras_in_warnings(doc.get("warnings")))
                            if wi == 0:
                                first_window_warnings = doc.get("warnings") or []
                s["acc"] = {label: a.summary() for label, a in accs.items()}
                s["windows_with_camera_warnings"] = warned_windows
                s["first_window_warnings"] = first_window_warnings
                # All the selected frames in one request (the health check reads at most 3000 points).
                req = H.build_request(s["cams"], s["und_all"], options, args.sigma_px)
                status, doc, _, _ = http.call("POST", "/v1/triangulate", json.dumps(req).encode())
                s["all_frames_warnings"] = (doc.get("warnings") or []) if status == 200 and isinstance(doc, dict) \
                    else f"HTTP {status}: {str(doc)[:300]}"
                line = ", ".join(f"{k} {v.get('mpjpe_mm', float('nan')):.2f}" for k, v in s["acc"].items())
                print(f"[{subject}] {len(s['windows'])} windows, MPJPE mm: {line}", flush=True)
        finally:
            stop_server(proc)
    finally:
        tmp.cleanup()
    elapsed = time.time() - started

    # Summary.
    per_subject = {}
    for subject in subjects:
        s = subj[subject]
        seqs = sorted({q for q, _ in s["windows"]})
        mp = {label: r.get("mpjpe_mm") for label, r in s["acc"].items()}
        rel = {label: (100.0 * (v - mp["original"]) / mp["original"] if v is not None and mp["original"] else None)
               for label, v in mp.items() if label != "original"}
        first_w = s["first_window_warnings"]
        all_w = s["all_frames_warnings"]
        per_subject[subject] = {
            "windows": len(s["windows"]),
            "frames": len(s["windows"]) * H.WINDOW,
            "sequences": len(seqs),
            "actions": len({q.split("/")[1].split(" ")[0] for q in seqs}),
            "undistort_max_residual_px": s["undistort_max_residual_px"],
            "detector_minus_gt_projection_px": s["detector_minus_gt_projection_px"],
            "refine_flagged": refine_summary(s["runs"]["flagged"]),
            "refine_all": refine_summary(s["runs"]["all"]),
            "mpjpe_mm": mp,
            "mpjpe_relative_change_percent": rel,
            "null_rate": {label: r.get("null_rate") for label, r in s["acc"].items()},
            "errors": {label: r.get("error_count") for label, r in s["acc"].items()},
            "warnings": {
                "first_window": first_w,
                "first_window_cameras": cameras_in_warnings(first_w) if isinstance(first_w, list) else None,
                "windows_with_camera_warnings": s["windows_with_camera_warnings"],
                "all_frames_request": all_w,
                "all_frames_request_cameras": cameras_in_warnings(all_w) if isinstance(all_w, list) else None,
            },
        }
    # Pooled over subjects (frames-weighted).
    pooled = {}
    for label in ("original", "refined_all"):
        vals = [(per_subject[s]["mpjpe_mm"].get(label), per_subject[s]["frames"]) for s in subjects]
        if all(v is not None for v, _ in vals):
            pooled[label] = sum(v * n for v, n in vals) / sum(n for _, n in vals)
    if len(pooled) == 2:
        pooled["relative_change_percent"] = 100.0 * (pooled["refined_all"] - pooled["original"]) / pooled["original"]
    flagged_any = {s: [h["camera"] for h in per_subject[s]["refine_flagged"].get("health_before", [])
                       if h.get("verdict") in ("off", "suspect")] for s in subjects}
    doc = {
        "command": command.replace(str(REPO) + "/", ""),
        "data": str(data_path).replace(str(REPO.parent / "shared") + "/", "../shared/"),
        "server": [os.path.relpath(args.bin, REPO), "serve", "--models", os.path.relpath(args.models, REPO),
                   f"(RAYON_NUM_THREADS={args.rayon_threads}, UPOSE3D_INTRA_THREADS=1)"],
        "refine_rig": f"{os.path.relpath(args.bin, REPO)} refine-rig --input REQ.json --calibration CAMS.json "
                      "--format json --out OUT.json --cameras flagged|all --report REPORT.json",
        "git": H.git_rev(),
        "host": {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count()},
        "selection": {"window_frames": H.WINDOW, "every": args.every, "offset": args.offset,
                      "counted_over": "each subject's sequences in file order", "subjects": subjects},
        "metric": {"method": "mle (per frame, no temporal prior)", "joints": H.JOINTS,
                   "null_counts_mm": H.NULL_ERROR_MM, "views": H.N_VIEWS, "scores_sent": False,
                   "sigma_sent_px": args.sigma_px,
                   "sigma_note": "none sent (the h36m benchmark's default): the server's default keypoint sigma",
                   "cameras": "pinhole, mm, keypoints undistorted with the H36M model (Newton, 1e-9 px)"},
        "expectations": {"no_camera_flagged": not any(flagged_any.values()),
                         "max_abs_mpjpe_change_percent_all": max(
                             (abs(per_subject[s]["mpjpe_relative_change_percent"].get("refined_all") or 0.0)
                              for s in subjects), default=None)},
        "flagged_cameras": flagged_any,
        "pooled_mpjpe_mm": pooled,
        "elapsed_s": elapsed,
        "subjects": per_subject,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")

    print(f"\n{elapsed:.0f} s; wrote {os.path.relpath(args.out, Path.cwd())}\n")
    print("| subject | frames (seq) | detection - GT proj. u px (median, per cam) | verdicts (flagged run, before) | max ratio | noise scale | flagged: applied | "
          "all: rotation deg per cam | all: position mm per cam | reproj px before→after (all) | MPJPE orig mm | "
          "MPJPE all-refined mm | change % | warnings (1 window / all windows / all-frames req) |")
    print("|" + "---|" * 14)
    for subject in subjects:
        p = per_subject[subject]
        rf, ra = p["refine_flagged"], p["refine_all"]
        hb = rf.get("health_before") or ra.get("health_before") or []
        verdicts = " ".join(f"{h['camera']}:{h['verdict']}" for h in hb) or f"ERROR rc={rf['rc']}"
        worst = max(hb, key=lambda h: h.get("ratio") or 0.0) if hb else None
        ratio = f"{worst['ratio']:.2f} ({worst['camera']})" if worst else "—"
        noise = f"{min(h['noise_scale'] for h in hb):.2f}–{max(h['noise_scale'] for h in hb):.2f}" if hb else "—"
        ch = ra.get("changes") or []
        rot = " ".join(H.fmt(c.get("rotation_deg"), 3) for c in ch) or "—"
        pos = " ".join(H.fmt(c.get("position"), 1) for c in ch) or "—"
        reproj = (f"{ra['reprojection_px_before']:.2f}→{ra['reprojection_px_after']:.2f}"
                  if ra.get("reprojection_px_before") is not None else "—")
        if not ra.get("applied"):
            reproj += f" (not applied: {ra.get('reason') or ra.get('error', '')[:80]})"
        mp = p["mpjpe_mm"]
        rel = p["mpjpe_relative_change_percent"].get("refined_all")
        w = p["warnings"]
        short = lambda found: " ".join(f"{c}:{v}" for c, v in found.items()) if found else "none"  # noqa: E731
        warn = (f"{short(w['first_window_cameras'])} / {w['windows_with_camera_warnings']} of {p['windows']} / "
                f"{short(w['all_frames_request_cameras'])}")
        bias_u = " ".join(f"{b['median_px'][0]:+.1f}" for b in p["detector_minus_gt_projection_px"].values())
        print(f"| {subject} | {p['frames']} ({p['sequences']}) | {bias_u} | {verdicts} | {ratio} | {noise} | "
              f"{rf.get('applied', 'ERROR')} | {rot} | {pos} | {reproj} | {H.fmt(mp.get('original'), 2)} | "
              f"{H.fmt(mp.get('refined_all'), 2)} | {H.fmt(rel, 2)} | {warn} |")
        if "refined_flagged" in mp:
            print(f"|   (flagged-refined) | | | | | | | | | | | {H.fmt(mp['refined_flagged'], 2)} | "
                  f"{H.fmt(p['mpjpe_relative_change_percent'].get('refined_flagged'), 2)} | |")
    if len(pooled) == 3:
        print(f"\npooled MPJPE: original {pooled['original']:.2f} mm, all-refined {pooled['refined_all']:.2f} mm, "
              f"{pooled['relative_change_percent']:+.2f} %")
    print(f"no camera flagged: {doc['expectations']['no_camera_flagged']}; "
          f"largest |MPJPE change| (all): {H.fmt(doc['expectations']['max_abs_mpjpe_change_percent_all'], 2)} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
