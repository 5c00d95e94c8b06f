#!/usr/bin/env python3
"""Held-out synthetic benchmark of ``/v1/triangulate`` ("Model toolkit" acceptance).

The script

1. builds (once; again only with ``--regenerate``) a fixed-seed benchmark from the
   toolkit's **validation** split (``mocap.VALIDATION``: motions never trained on):
   ``--samples`` windows of ``--clip-frames`` frames, ``--views`` cameras, the 17 COCO
   joints, the toolkit's default rig and corruption mix (``synth.SynthConfig``: noise,
   occlusion, left/right swaps, truncation, gross outliers, bad views) and the input
   sigma the toolkit reports per keypoint. It is saved to
   ``training/.cache/bench/synthetic_v1.json`` (git-ignored): DESIGN.md camera objects
   in **mm** (the toolkit's metres x 1000), raw-pixel keypoints (null where not
   reported), sigma, ground-truth 3D in mm and the per-keypoint ``synth.Corruption``
   bits. Every run reads the file back, so reruns see identical input;
2. starts ``target/release/upose3d serve --port 0 --models <dir> --data-dir <tmp>``
   (``RAYON_NUM_THREADS=1``), parses its ``listening on http://ADDR`` log line and waits
   for ``GET /health/ready`` = 200; reads ``GET /v1/models`` for the compiler and its
   window T (``metadata.details.window``);
3. POSTs one ``/v1/triangulate`` per sample and method (``dlt``, ``ransac``, ``mle``,
   ``upose3d``): the T frames centred on the clip's centre frame (T = 1 without a
   compiler), for every method alike; only the **centre frame** is scored;
4. scores MPJPE, PA-MPJPE (similarity Procrustes per sample) and PCK@50mm over the
   joints that **every** method answered (the fair, common set), each method's own
   coverage and its errors over its own answers, the null counts, all of it per
   corruption type (a joint belongs to a type when any view's observation of it at the
   centre frame carries that bit; ``noise_only`` = no bit in any view), and the
   server-side ``timing_ms`` per request;
5. writes ``docs/benchmarks/synthetic_heldout.json`` (exact command, seeds, sha256 of
   the benchmark file and of the model files, server binary, git state) and prints
   Markdown tables and the acceptance ratios upose3d/dlt (<= 0.7) and upose3d/mle
   (<= 0.85) of the common-set MPJPE.

Run from the repository root (the binary must be built)::

    .venv/bin/python training/scripts/bench_synthetic.py                 # shipped models/
    .venv/bin/python training/scripts/bench_synthetic.py --models tests/fixtures/models \\
        --output training/.cache/bench/synthetic_heldout_fixture.json   # plumbing only

Held out: the benchmark uses validation-split motions only, drawn with
``DEFAULT_SEED``, not with the trainer's ``DataConfig.val_seed``, so its windows are
not the trainer's validation windows (those choose ``best.pt``), though the motions
are the same files.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def portable_paths(text: str) -> str:
    """Results name files relative to the repository (and `../shared`), temp dirs as `<tmp>`."""
    text = text.replace(str(REPO) + "/", "").replace(str(REPO.parent / "shared") + "/", "../shared/")
    return re.sub(r"/tmp/[A-Za-z0-9_.-]+", "<tmp>", text)
sys.path.insert(0, str(REPO / "training"))
from upose3d_train.serving import Http, start_server, stop_server  # noqa: E402

from upose3d_train import camera as cam_mod  # noqa: E402
from upose3d_train import mocap, paths, skeleton, synth  # noqa: E402

BENCH_FORMAT = "upose3d-synthetic-bench-v1"
DEFAULT_BENCH = paths.cache_dir() / "bench" / "synthetic_v1.json"
DEFAULT_OUTPUT = REPO / "docs" / "benchmarks" / "synthetic_heldout.json"
DEFAULT_SEED = 20251212
DEFAULT_SAMPLES = 300
DEFAULT_VIEWS = 4
#: Frames stored per sample (the toolkit's default window); a compiler window up to this fits.
DEFAULT_CLIP_FRAMES = 9
METHODS = ("dlt", "ransac", "mle", "upose3d")
JOINTS = skeleton.COCO_17
M_TO_MM = 1000.0
PCK_THRESHOLD_MM = 50.0
#: Acceptance: mean per-joint error of upose3d over these baselines at most this ratio.
ACCEPTANCE = {"dlt": 0.7, "mle": 0.85}
#: Corruption groups scored separately (Corruption bits), besides noise_only and all.
GROUPS = [c for c in synth.Corruption if c.value]


# ---------------------------------------------------------------- benchmark file


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _nullable(a: np.ndarray) -> list:
    """(..., 2) array -> nested lists with NaN rows as null."""
    if a.ndim == 1:
        return None if not np.all(np.isfinite(a)) else [float(x) for x in a]
    return [_nullable(x) for x in a]


def camera_mm(cam: cam_mod.Camera) -> dict:
    """The DESIGN.md camera object of a toolkit camera (metres) with the world in mm."""
    return cam_mod.camera_to_json(cam.with_(t=cam.t * M_TO_MM, units="mm"))


def generate(path: Path, seed: int, n_samples: int, n_views: int, clip_frames: int) -> None:
    cfg = synth.SynthConfig(window=clip_frames, joints=JOINTS)
    dataset = synth.SynthDataset(split=mocap.VALIDATION, config=cfg)
    files = dataset.files()
    rng = np.random.default_rng(seed)
    samples = []
    for i in range(n_samples):
        s = dataset.sample(rng, n_views)
        names = [c.name for c in s.cameras]
        frames = [
            {"views": [{"camera": names[v], "keypoints": _nullable(s.keypoints[t, v]), "sigma": _nullable(s.sigma[t, v])}
                       for v in range(n_views)]}
            for t in range(clip_frames)
        ]  # fmt: skip
        samples.append({
            "id": i,
            "source": s.source, "file": s.file, "start_frame": int(s.start_frame), "stride": int(s.stride),
            "mirrored": bool(s.subject.mirrored), "bad_view": s.bad_view,
            "cameras": [camera_mm(c) for c in s.cameras],
            "frames": frames,
            "joints3d_mm": (s.joints3d * M_TO_MM).tolist(),
            "labels": s.corruption.astype(int).tolist(),  # [T][V][J] Corruption bits
            "source_joint": s.source_joint.astype(int).tolist(),
            "corruption_summary": s.corruption_summary(),
        })  # fmt: skip
    doc = {
        "format": BENCH_FORMAT,
        "generator": {
            "script": "training/scripts/bench_synthetic.py",
            "seed": seed, "samples": n_samples, "views": n_views, "clip_frames": clip_frames,
            "split": mocap.VALIDATION,
            "validation_files": sorted(f"{src.name}/{p.name}" for src, p in files),
            "synth_config": dataclasses.asdict(cfg),
            "git_head": git(["rev-parse", "HEAD"]),
            "toolkit_has_uncommitted_changes": bool(git(["status", "--porcelain", "--", "training/upose3d_train"])),
        },  # fmt: skip
        "units": "mm",
        "joints": list(JOINTS),
        "centre_frame": clip_frames // 2,
        "corruption_bits": {c.name: int(c.value) for c in synth.Corruption},
        "samples": samples,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    os.replace(tmp, path)


def git(args: list[str]) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()


# ---------------------------------------------------------------- server


def wait_ready(http: Http, proc, seconds: float = 300) -> int | None:
    deadline = time.time() + seconds
    status = None
    while time.time() < deadline:
        try:
            status, _, _, _ = http.call("GET", "/health/ready")
        except OSError:
            status = None
        if status == 200 or proc.poll() is not None:
            return status
        time.sleep(0.2)
    return status


# ---------------------------------------------------------------- scoring helpers


def stats(x) -> dict:
    x = np.asarray(x, dtype=float).reshape(-1)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0, "mean": None, "median": None, "p90": None, "max": None}
    return {"n": int(x.size), "mean": float(x.mean()), "median": float(np.median(x)),
            "p90": float(np.percentile(x, 90)), "max": float(x.max())}  # fmt: skip


def procrustes_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-joint errors after the similarity transform (scale, rotation, translation)
    that best maps ``pred`` (N, 3) onto ``gt`` (N, 3) in least squares (Umeyama)."""
    mu_p, mu_g = pred.mean(0), gt.mean(0)
    p, g = pred - mu_p, gt - mu_g
    var_p = (p**2).sum()
    if var_p <= 0:
        return np.full(len(pred), np.nan)
    U, S, Vt = np.linalg.svd(g.T @ p)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    scale = float((S * np.diag(D)).sum() / var_p)
    aligned = scale * p @ R.T + mu_g
    return np.linalg.norm(aligned - gt, axis=1)


def group_masks(labels_centre: np.ndarray) -> dict[str, np.ndarray]:
    """(N, V, J) centre-frame labels -> {group: (N, J) bool}."""
    any_bits = np.bitwise_or.reduce(labels_centre, axis=1)  # (N, J)
    out = {"all": np.ones(any_bits.shape, dtype=bool), "noise_only": any_bits == 0}
    for c in GROUPS:
        out[c.name.lower()] = (any_bits & int(c.value)) != 0
    return out


#: chi-square quantiles with 3 degrees of freedom: median and 95 %.
CHI2_3_MEDIAN = 2.3660
CHI2_3_95 = 7.8147


def covariance_calibration(error: np.ndarray, cov: np.ndarray, answered: np.ndarray) -> dict:
    """How honest the returned 3D covariances are: e^T C^-1 e over the answered joints
    (chi-square with 3 dof if calibrated: median 2.366, 95 % below 7.815)."""
    has = answered & np.all(np.isfinite(cov.reshape(cov.shape[:-2] + (9,))), axis=-1)
    if not has.any():
        return {"joints_with_covariance": 0}
    e, c = error[has], cov[has]
    eig = np.linalg.eigvalsh(c)
    pd = eig[:, 0] > 0
    d2 = np.full(len(e), np.nan)
    d2[pd] = np.einsum("ni,ni->n", e[pd], np.linalg.solve(c[pd], e[pd][..., None])[..., 0])
    return {
        "joints_with_covariance": int(has.sum()),
        "not_positive_definite": int((~pd).sum()),
        "mahalanobis_sq_median": float(np.nanmedian(d2)) if pd.any() else None,
        "fraction_within_chi2_95": float(np.nanmean(d2[pd] <= CHI2_3_95)) if pd.any() else None,
        "largest_sd_mm_median": float(np.median(np.sqrt(np.maximum(eig[:, -1], 0)))),
        "expected_if_calibrated": {"mahalanobis_sq_median": CHI2_3_MEDIAN, "fraction_within_chi2_95": 0.95},
    }


def outside_image_count(samples: list[dict], frame: int) -> int:
    """Reported keypoints of one frame outside ``-0.5 <= u <= width - 0.5`` (or v)."""
    count = 0
    for s in samples:
        for cam, view in zip(s["cameras"], s["frames"][frame]["views"]):
            for k in view["keypoints"]:
                if k is not None and not (-0.5 <= k[0] <= cam["width"] - 0.5 and -0.5 <= k[1] <= cam["height"] - 0.5):
                    count += 1
    return count


def fmt(x, digits=1) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


# ---------------------------------------------------------------- main


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=Path("models"), help="models dir given to the server (default models)")
    p.add_argument("--bin", type=Path, default=REPO / "target" / "release" / "upose3d")
    p.add_argument("--bench", type=Path, default=DEFAULT_BENCH, help="benchmark file (generated if missing)")
    p.add_argument("--regenerate", action="store_true", help="rebuild the benchmark file even if it exists")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES)
    p.add_argument("--views", type=int, default=DEFAULT_VIEWS)
    p.add_argument("--clip-frames", type=int, default=DEFAULT_CLIP_FRAMES, help="frames stored per sample (odd)")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    p.add_argument("--rayon-threads", type=int, default=1, help="RAYON_NUM_THREADS of the server (default 1)")
    p.add_argument("--limit", type=int, help="score only the first N samples (development)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    argv_used = sys.argv[1:] if argv is None else argv
    command = shlex.join([".venv/bin/python", "training/scripts/bench_synthetic.py", *argv_used])
    if args.clip_frames < 1 or args.clip_frames % 2 == 0:
        raise SystemExit("--clip-frames must be a positive odd number")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]

    # ---- 1. benchmark file
    generated = False
    if args.regenerate or not args.bench.is_file():
        t0 = time.time()
        generate(args.bench, args.seed, args.samples, args.views, args.clip_frames)
        generated = True
        print(f"generated {args.bench} ({args.samples} samples, {time.time() - t0:.1f} s)", file=sys.stderr)
    bench_sha = sha256_file(args.bench)
    bench = json.loads(args.bench.read_text())
    if bench.get("format") != BENCH_FORMAT:
        raise SystemExit(f"{args.bench}: not a {BENCH_FORMAT} file (use --regenerate)")
    gen = bench["generator"]
    if not generated and (gen["seed"], gen["samples"], gen["views"], gen["clip_frames"]) != (
        args.seed, args.samples, args.views, args.clip_frames
    ):
        print(f"note: {args.bench} was generated with seed {gen['seed']}, {gen['samples']} samples, "
              f"{gen['views']} views, {gen['clip_frames']} frames; using it as it is (--regenerate to rebuild)",
              file=sys.stderr)  # fmt: skip
    samples = bench["samples"][: args.limit] if args.limit else bench["samples"]
    joints = bench["joints"]
    centre = bench["centre_frame"]
    clip_frames = gen["clip_frames"]
    N, J = len(samples), len(joints)
    V = len(samples[0]["cameras"])
    gt = np.array([s["joints3d_mm"][centre] for s in samples], dtype=float)  # (N, J, 3)
    labels = np.array([s["labels"][centre] for s in samples], dtype=np.int64)  # (N, V, J)
    kp_valid = np.array([[[k is not None for k in view["keypoints"]] for view in s["frames"][centre]["views"]]
                         for s in samples])  # (N, V, J)  # fmt: skip
    views_reported = kp_valid.sum(axis=1)  # (N, J)
    groups = group_masks(labels)

    # ---- 2. server
    if not args.bin.exists():
        raise SystemExit(f"{args.bin} missing: build it with `cargo build --release --bin upose3d`")
    bin_mtime = args.bin.stat().st_mtime
    src_newer = [str(p.relative_to(REPO)) for p in (REPO / "src").rglob("*.rs") if p.stat().st_mtime > bin_mtime]
    if src_newer:
        print(f"warning: {len(src_newer)} files under src/ are newer than {args.bin}", file=sys.stderr)
    tmp = tempfile.TemporaryDirectory(prefix="upose3d-bench-")
    proc, base, server_log, server_cmd = start_server(args.bin, args.models, Path(tmp.name), args.rayon_threads)
    http = Http(base)
    results: dict[str, dict] = {}
    errors: list[dict] = []
    anomalies: list[dict] = []
    warnings: dict[str, dict[str, int]] = {}
    X = {m: np.full((N, J, 3), np.nan) for m in methods}
    C = {m: np.full((N, J, 3, 3), np.nan) for m in methods}
    timing: dict[str, dict[str, list[float]]] = {m: {} for m in methods}
    wall: dict[str, list[float]] = {m: [] for m in methods}
    try:
        ready = wait_ready(http, proc)
        if ready != 200:
            raise RuntimeError(f"/health/ready answered {ready}:\n" + "\n".join(server_log))
        _, models_doc, _, _ = http.call("GET", "/v1/models")
        compilers = [m for m in models_doc.get("models", []) if m.get("metadata", {}).get("kind") == "compiler"]
        window = 1
        if compilers:
            window = int(compilers[0]["metadata"].get("details", {}).get("window") or 1)
        if window > clip_frames:
            raise SystemExit(f"compiler window {window} > the benchmark's {clip_frames} frames: "
                             f"--regenerate --clip-frames {window} --bench <new file>")  # fmt: skip
        lo, hi = centre - window // 2, centre + window // 2 + 1
        score_index = window // 2  # the clip's centre frame within the frames sent

        # ---- 3. requests
        for method in methods:
            started = time.time()
            failed = 0
            for n, s in enumerate(samples):
                frames = s["frames"][lo:hi]
                req = {"cameras": s["cameras"], "joints": joints, "frames": frames, "options": {"method": method}}
                body = json.dumps(req).encode()
                status, doc, headers, ms = http.call("POST", "/v1/triangulate", body)
                if status != 200 or not isinstance(doc, dict) or len(doc.get("frames", [])) != window:
                    failed += 1
                    if len([e for e in errors if e["method"] == method]) < 3:
                        path = args.bench.parent / "failed" / f"{method}-sample{s['id']}.request.json"
                        path.parent.mkdir(parents=True, exist_ok=True)
                        path.write_bytes(body)
                        errors.append({"method": method, "sample": s["id"], "status": status, "response": doc,
                                       "request_id": headers.get("x-request-id"), "request_file": str(path),
                                       "request_bytes": len(body)})  # fmt: skip
                    continue
                wall[method].append(ms)
                for w in doc.get("warnings") or []:
                    warnings.setdefault(method, {}).setdefault(str(w), 0)
                    warnings[method][str(w)] += 1
                for k, v in doc.get("timing_ms", {}).items():
                    timing[method].setdefault(k, []).append(float(v))
                if doc.get("units") != "mm" or doc.get("method") != method or doc.get("joints") != joints:
                    anomalies.append({"method": method, "sample": s["id"], "units": doc.get("units"),
                                      "method_echo": doc.get("method"), "joints_echo_matches": doc.get("joints") == joints})  # fmt: skip
                frame = doc["frames"][score_index]
                for j, p in enumerate(frame["keypoints3d"]):
                    if p is None:
                        continue
                    if len(p) != 3 or not all(np.isfinite(p)):
                        anomalies.append({"method": method, "sample": s["id"], "joint": joints[j], "keypoint3d": p})
                        continue
                    X[method][n, j] = p
                    cov = (frame.get("covariance") or [None] * J)[j]
                    if cov is not None and len(cov) == 6:
                        xx, xy, xz, yy, yz, zz = cov
                        C[method][n, j] = [[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]
                    if views_reported[n, j] < 2 and method != "upose3d":
                        anomalies.append({"method": method, "sample": s["id"], "joint": joints[j],
                                          "issue": "answered a joint with fewer than 2 reported views"})  # fmt: skip
            results[method] = {"requests": N, "failed_requests": failed, "seconds": time.time() - started}
            print(f"{method}: {N - failed}/{N} requests ok in {time.time() - started:.1f} s", file=sys.stderr)
        _, stats_doc, _, _ = http.call("GET", "/v1/stats")
    finally:
        stop_server(proc)
        tmp.cleanup()

    # ---- 4. scoring
    ok_methods = [m for m in methods if results[m]["failed_requests"] < N]
    answered = {m: np.isfinite(X[m][..., 0]) for m in ok_methods}
    common = np.ones((N, J), dtype=bool)
    for m in ok_methods:
        common &= answered[m]
    err = {m: np.linalg.norm(X[m] - gt, axis=-1) for m in ok_methods}
    pa = {m: np.full((N, J), np.nan) for m in ok_methods}
    for m in ok_methods:
        for n in range(N):
            sel = common[n]
            if sel.sum() >= 3:
                pa[m][n, sel] = procrustes_errors(X[m][n, sel], gt[n, sel])
    for m in ok_methods:
        per_group = {}
        for g, mask in groups.items():
            c = mask & common
            own = mask & answered[m]
            per_group[g] = {
                "joints": int(mask.sum()),
                "common_joints": int(c.sum()),
                "mpjpe_mm": stats(err[m][c]),
                "pa_mpjpe_mm": stats(pa[m][c]),
                "pck50": float((err[m][c] < PCK_THRESHOLD_MM).mean()) if c.any() else None,
                "null_joints": int((mask & ~answered[m]).sum()),
                "null_fraction": float((mask & ~answered[m]).sum() / mask.sum()) if mask.any() else None,
                "own_coverage": float(own.sum() / mask.sum()) if mask.any() else None,
                "own_mpjpe_mm": stats(err[m][own]),
                "covariance_calibration": covariance_calibration(X[m] - gt, C[m], own),
            }
        results[m].update({
            "null_joints": int((~answered[m]).sum()),
            "null_fraction": float((~answered[m]).mean()),
            "null_joints_with_2plus_views_reported": int((~answered[m] & (views_reported >= 2)).sum()),
            "answered_joints_with_under_2_views_reported": int((answered[m] & (views_reported < 2)).sum()),
            "own_coverage": float(answered[m].mean()),
            "mpjpe_mm": stats(err[m][common]),
            "pa_mpjpe_mm": stats(pa[m][common]),
            "pck50": float((err[m][common] < PCK_THRESHOLD_MM).mean()) if common.any() else None,
            "own_mpjpe_mm": stats(err[m][answered[m]]),
            "own_pck50": float((err[m][answered[m]] < PCK_THRESHOLD_MM).mean()) if answered[m].any() else None,
            "covariance_calibration": covariance_calibration(X[m] - gt, C[m], answered[m]),
            "per_joint_mpjpe_mm": {joints[j]: stats(err[m][:, j][common[:, j]])["mean"] for j in range(J)},
            "timing_ms": {k: stats(v) for k, v in timing[m].items()},
            "client_wall_ms": stats(wall[m]),
            "per_corruption": per_group,
        })  # fmt: skip
    ratios = {}
    if "upose3d" in ok_methods:
        u = results["upose3d"]["mpjpe_mm"]["mean"]
        for base_m, limit in ACCEPTANCE.items():
            if base_m in ok_methods and u is not None and results[base_m]["mpjpe_mm"]["mean"]:
                r = u / results[base_m]["mpjpe_mm"]["mean"]
                pair = answered["upose3d"] & answered[base_m]
                r_pair = float(err["upose3d"][pair].mean() / err[base_m][pair].mean()) if pair.any() else None
                ratios[f"upose3d/{base_m}"] = {
                    "ratio": r, "limit": limit, "pass": bool(r <= limit),
                    "set": "common set of all methods",
                    "ratio_on_pair_common_set": r_pair, "pair_common_joints": int(pair.sum()),
                }  # fmt: skip

    # ---- 5. report
    model_files = {}
    models_dir = args.models if args.models.is_absolute() else REPO / args.models
    for p in sorted(models_dir.iterdir()):
        if p.is_file() and (p.suffix == ".onnx" or p.name.endswith(".flow.json")):
            model_files[str(p.relative_to(REPO) if p.is_relative_to(REPO) else p)] = sha256_file(p)
    binary = {"path": str(args.bin.relative_to(REPO)) if args.bin.is_relative_to(REPO) else str(args.bin),
              "sha256": sha256_file(args.bin),
              "mtime_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(args.bin.stat().st_mtime)),
              "src_files_newer_than_binary": src_newer}  # fmt: skip
    input_stats = {
        "samples": N, "views": V, "joints": J, "scored_joints": N * J,
        "frames_per_request": window, "scored_frame": "clip centre (index %d of %d stored)" % (centre, clip_frames),
        "joints_with_under_2_views_reported": int((views_reported < 2).sum()),
        "common_joints": int(common.sum()),
        "joints_per_group": {g: int(m.sum()) for g, m in groups.items()},
        "samples_with_bad_view": int(sum(s["bad_view"] is not None for s in samples)),
        "keypoints_reported_outside_image": outside_image_count(samples, centre),
    }  # fmt: skip
    doc = {
        "command": command,
        "server_command": shlex.join(server_cmd),
        "server_env": {"RAYON_NUM_THREADS": str(args.rayon_threads)},
        "git_head": git(["rev-parse", "HEAD"]),
        "src_has_uncommitted_changes": bool(git(["status", "--porcelain", "--", "src"])),
        "server_binary": binary,
        "host": {"machine": platform.machine(), "cpus": os.cpu_count()},
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "benchmark": {
            "file": str(args.bench.relative_to(REPO)) if args.bench.is_relative_to(REPO) else str(args.bench),
            "sha256": bench_sha, "generated_this_run": generated,
            "seed": gen["seed"], "generator": {k: v for k, v in gen.items() if k != "validation_files"},
            "validation_files": len(gen["validation_files"]),
        },  # fmt: skip
        "input": input_stats,
        "scoring": {
            "common_set": "joints of the scored frame that every method answered (non-null); MPJPE, PA-MPJPE, PCK over it",
            "pa_mpjpe": "per sample, similarity Procrustes (Umeyama, scale + rotation + translation) on the common joints; samples with < 3 common joints skipped",
            "pck_threshold_mm": PCK_THRESHOLD_MM,
            "corruption_groups": "a joint is in a group when any view's observation of it at the scored frame carries the bit; noise_only: no bit in any view",
            "own": "own_* metrics: over the joints that method answered",
        },  # fmt: skip
        "acceptance_ratios": ratios,
        "models_dir": str(args.models),
        "model_files_sha256": model_files,
        "compiler": ({"name": compilers[0]["name"], "path": compilers[0].get("path"), "window": window,
                      "joint_names": compilers[0]["metadata"].get("joint_names"),
                      "version": compilers[0]["metadata"].get("version"),
                      "trained_on": compilers[0]["metadata"].get("trained_on")} if compilers else None),  # fmt: skip
        "errors": errors,
        "response_warnings": {m: dict(sorted(w.items(), key=lambda kv: -kv[1])[:20]) for m, w in warnings.items()},
        "anomalies": anomalies[:50],
        "anomaly_count": len(anomalies),
        "methods": results,
        "server_stats": stats_doc,
        "models": models_doc,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(portable_paths(json.dumps(doc, indent=1)) + "\n")
    # Raw predictions for later analysis (git-ignored cache, beside the benchmark file).
    pred_path = args.bench.parent / f"{args.output.stem}.predictions.npz"
    np.savez_compressed(pred_path, gt_mm=gt, labels=labels, views_reported=views_reported,
                        sample_ids=np.array([s["id"] for s in samples]), joints=np.array(joints),
                        **{f"X_{m}": X[m] for m in methods}, **{f"C_{m}": C[m] for m in methods})  # fmt: skip

    print(f"`{command}`\n")
    print(f"benchmark `{doc['benchmark']['file']}` sha256 {bench_sha[:16]}…, seed {gen['seed']}, {N} samples x {V} views, "
          f"{J} COCO joints, {window} frame(s) per request; compiler: "
          f"{doc['compiler']['name'] if doc['compiler'] else 'none'}; common set {int(common.sum())}/{N * J} joints\n")  # fmt: skip
    print("| method | MPJPE mm (mean / median) | PA-MPJPE mm | PCK@50mm | null joints | own coverage | own MPJPE mm | server ms (median total) |")
    print("|---|---|---|---|---|---|---|---|")
    for m in methods:
        r = results[m]
        if m not in ok_methods:
            print(f"| {m} | FAILED ({r['failed_requests']}/{N}) | | | | | | |")
            continue
        tot = r["timing_ms"].get("total", {}).get("median")
        print(f"| {m} | {fmt(r['mpjpe_mm']['mean'])} / {fmt(r['mpjpe_mm']['median'])} | {fmt(r['pa_mpjpe_mm']['mean'])} "
              f"| {fmt(100 * r['pck50'])} % | {r['null_joints']} ({fmt(100 * r['null_fraction'])} %) "
              f"| {fmt(100 * r['own_coverage'])} % | {fmt(r['own_mpjpe_mm']['mean'])} | {fmt(tot, 2)} |")  # fmt: skip
    if ok_methods:
        print("\nMPJPE mm (mean, common set) / null joints, per corruption type:\n")
        print("| group | joints | common | " + " | ".join(ok_methods) + " |")
        print("|---|---|---|" + "---|" * len(ok_methods))
        for g in groups:
            row = results[ok_methods[0]]["per_corruption"][g]
            cells = [f"{fmt(results[m]['per_corruption'][g]['mpjpe_mm']['mean'])} / {results[m]['per_corruption'][g]['null_joints']}"
                     for m in ok_methods]  # fmt: skip
            print(f"| {g} | {row['joints']} | {row['common_joints']} | " + " | ".join(cells) + " |")
    cal = [(m, results[m]["covariance_calibration"]) for m in ok_methods]
    cal = [(m, c) for m, c in cal if c.get("joints_with_covariance")]
    if cal:
        print("\nCovariance honesty (e^T C^-1 e over each method's own answers; calibrated: median 2.37, 95 % within):\n")
        print("| method | joints | not PD | median e^T C^-1 e | within chi2(3) 95 % | median largest sd mm |")
        print("|---|---|---|---|---|---|")
        for m, c in cal:
            print(f"| {m} | {c['joints_with_covariance']} | {c['not_positive_definite']} | {fmt(c['mahalanobis_sq_median'], 2)} "
                  f"| {fmt(100 * (c['fraction_within_chi2_95'] or np.nan))} % | {fmt(c['largest_sd_mm_median'])} |")
    if ratios:
        print("\nAcceptance (common-set mean per-joint error):\n")
        for k, r in ratios.items():
            print(f"- {k} = {r['ratio']:.3f} (limit {r['limit']}): {'PASS' if r['pass'] else 'FAIL'}"
                  f" (on the pair's own common set, {r['pair_common_joints']} joints: {fmt(r['ratio_on_pair_common_set'], 3)})")
    if errors:
        print("\nERRORS:")
        for e in errors:
            print(json.dumps(e)[:2000])
    if anomalies:
        print(f"\n{len(anomalies)} anomalies (first): " + json.dumps(anomalies[:3]))
    print(f"\nwrote {os.path.relpath(args.output, Path.cwd())} and {os.path.relpath(pred_path, Path.cwd())}")
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
