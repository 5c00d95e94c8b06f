#!/usr/bin/env python3
"""The h36m-dev benchmark through the real server: MPJPE of each method on real
Stacked-Hourglass detections of Human3.6M (S1, S5, S6, S7, S8).

Usage (from the repository root; the release binary must be built)::

    .venv/bin/python training/scripts/eval_h36m.py --every 8
    .venv/bin/python training/scripts/eval_h36m.py --sequences 4 --methods dlt,mle

What it does:

* reads ``$UPOSE3D_SHARED/data/h36m-dev/h36m_dev_s1-s8.npz`` (default
  ``<repo>/../shared``; evaluation data only, never copied into the repository) and
  exits 0 with a message when it is absent;
* cuts each sequence into consecutive, non-overlapping 27-frame windows (10 fps; the
  tail shorter than 27 frames is dropped), numbers the windows of all sequences in
  file order and keeps every ``--every``-th (from ``--offset``), of the first
  ``--sequences`` sequences;
* undistorts the 2D keypoints itself with the H36M distortion model (radial k0..k2,
  H36M's tangential p0, p1: not OpenCV's), inverted by Newton iteration to 1e-9 px,
  and sends pinhole cameras in mm (``t = -R T``, 1000 x 1000 images);
* starts ``target/release/upose3d serve --models models`` (RAYON_NUM_THREADS=1,
  intra-op threads 1) unless ``--url`` is given, and POSTs ``/v1/triangulate`` one
  window at a time (4 views, the 12 limb joints under their canonical names, no
  scores), once per method: dlt, ransac, mle, upose3d, and mle / upose3d with
  ``options.acceleration_sd`` (mm per frame^2 at 10 fps) for each ``--acceleration-sd``;
* writes aggregates only to ``--out`` (default ``training/.cache/h36m_eval.json``,
  git-ignored), with the exact command and the windows covered, and prints a table.

Metric (how the project is judged on H36M): MPJPE in mm over the 12 limb joints and
every frame of every window, in the world frame (no alignment); a joint answered
``null`` counts as 1000 mm. Also reported per method: the null rate, the ratio of the
MPJPE to dlt's and to mle's (same windows), the MPJPE over answered joints only, and,
where the server returns a covariance C, the fraction of answered joints whose error
e = X - X_gt satisfies e^T C^-1 e <= 7.815 (chi-square, 3 dof, 95 %: 0.95 for
calibrated covariances); ms per frame is the client's wall time per request / 27
(and the server's ``timing_ms.total`` / 27).

Python standard library + numpy; single-threaded.
"""

from __future__ import annotations

import os

for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_k] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "training"))
from upose3d_train import paths  # noqa: E402
from upose3d_train.serving import Http, start_server, stop_server  # noqa: E402

DEFAULT_OUT = paths.cache_dir() / "h36m_eval.json"
WINDOW = 27
N_VIEWS = 4
IMAGE_SIZE = 1000
NULL_ERROR_MM = 1000.0
CHI2_3DOF_95 = 7.815
FAR_POINT_MM = 2000.0  # issue 16: no answered joint this far from the truth
UNDISTORT_TOL_PX = 1e-9

# The 12 limb joints: index in the file's MPII order -> the server's canonical name.
LIMBS = [
    (0, "right_ankle"),
    (1, "right_knee"),
    (2, "right_hip"),
    (3, "left_hip"),
    (4, "left_knee"),
    (5, "left_ankle"),
    (10, "right_wrist"),
    (11, "right_elbow"),
    (12, "right_shoulder"),
    (13, "left_shoulder"),
    (14, "left_elbow"),
    (15, "left_wrist"),
]
LIMB_INDEX = [i for i, _ in LIMBS]
JOINTS = [name for _, name in LIMBS]
MPII = [
    "right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle",
    "pelvis", "thorax", "upper_neck", "head_top", "right_wrist", "right_elbow",
    "right_shoulder", "left_shoulder", "left_elbow", "left_wrist",
]


# ---------------------------------------------------------------- H36M cameras


class H36mCam:
    """One H36M camera: ``X_cam = R (X - T)``, H36M distortion on normalized coords."""

    def __init__(self, data, subject: str, v: int):
        pre = f"{subject}_cam{v}_"
        self.name = f"cam{v}"
        self.R = np.asarray(data[pre + "R"], dtype=float)
        self.T = np.asarray(data[pre + "T"], dtype=float).reshape(3)
        self.f = np.asarray(data[pre + "f"], dtype=float).reshape(2)
        self.c = np.asarray(data[pre + "c"], dtype=float).reshape(2)
        self.k = np.asarray(data[pre + "k"], dtype=float).reshape(3)
        self.p = np.asarray(data[pre + "p"], dtype=float).reshape(2)

    def spec(self) -> dict:
        """The pinhole camera sent to the server (keypoints are undistorted first)."""
        K = [[self.f[0], 0.0, self.c[0]], [0.0, self.f[1], self.c[1]], [0.0, 0.0, 1.0]]
        return {
            "name": self.name,
            "width": IMAGE_SIZE,
            "height": IMAGE_SIZE,
            "K": K,
            "distortion": {"model": "none", "coefficients": []},
            "R": self.R.tolist(),
            "t": (-self.R @ self.T).tolist(),
            "units": "mm",
        }

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        x, y = xy[..., 0], xy[..., 1]
        k, p = self.k, self.p
        r2 = x * x + y * y
        radial = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3
        tan = p[0] * y + p[1] * x
        return np.stack([x * (radial + tan) + p[1] * r2, y * (radial + tan) + p[0] * r2], axis=-1)

    def project(self, X: np.ndarray, distort: bool = True) -> np.ndarray:
        """World points [..., 3] (mm) -> pixels [..., 2] (raw when ``distort``)."""
        xc = (X - self.T) @ self.R.T
        xy = xc[..., :2] / xc[..., 2:3]
        if distort:
            xy = self.distort_normalized(xy)
        return xy * self.f + self.c

    def undistort_pixels(self, uv: np.ndarray) -> tuple[np.ndarray, float]:
        """Raw pixels [..., 2] -> pinhole pixels, by Newton on the H36M model;
        also returns the largest residual |distort(x) - x_d| in pixels."""
        xd = (uv - self.c) / self.f
        x = xd.copy()
        k, p = self.k, self.p
        for _ in range(50):
            u, v = x[..., 0], x[..., 1]
            r2 = u * u + v * v
            radial = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3
            drad = 2 * (k[0] + 2 * k[1] * r2 + 3 * k[2] * r2**2)  # d radial / d(u or v) = drad * (u or v)
            tan = p[0] * v + p[1] * u
            res = np.stack([u * (radial + tan) + p[1] * r2, v * (radial + tan) + p[0] * r2], axis=-1) - xd
            # Jacobian of the distortion.
            j00 = radial + tan + u * (drad * u + p[1]) + 2 * p[1] * u
            j01 = u * (drad * v + p[0]) + 2 * p[1] * v
            j10 = v * (drad * u + p[1]) + 2 * p[0] * u
            j11 = radial + tan + v * (drad * v + p[0]) + 2 * p[0] * v
            det = j00 * j11 - j01 * j10
            dx = (j11 * res[..., 0] - j01 * res[..., 1]) / det
            dy = (-j10 * res[..., 0] + j00 * res[..., 1]) / det
            x = x - np.stack([dx, dy], axis=-1)
            if np.max(np.abs(res) * self.f) < UNDISTORT_TOL_PX * 1e-2:
                break
        if not np.all(np.isfinite(x)):
            raise RuntimeError("undistortion diverged")
        resid = float(np.max(np.abs(self.distort_normalized(x) - xd) * self.f))
        return x * self.f + self.c, resid


# ---------------------------------------------------------------- windows and requests


def select_windows(data, sequences: list[str], every: int, offset: int) -> list[tuple[str, int]]:
    """(sequence, first frame) of every ``every``-th window counted over all sequences."""
    out, g = [], 0
    for seq in sequences:
        n = data[seq + "/kp2d"].shape[0] // WINDOW
        for w in range(n):
            if g % every == offset:
                out.append((seq, w * WINDOW))
            g += 1
    return out


def build_request(cams: list[H36mCam], kp_undist: np.ndarray, options: dict, sigma_px: float | None = None) -> dict:
    """kp_undist: [WINDOW, 4, 12, 2] pinhole pixels; ``sigma_px``: one sigma sent for every keypoint."""
    frames = []
    for t in range(kp_undist.shape[0]):
        views = []
        for v, cam in enumerate(cams):
            pts = kp_undist[t, v]
            view = {
                "camera": cam.name,
                "keypoints": [[float(a), float(b)] if np.isfinite(a) and np.isfinite(b) else None for a, b in pts],
            }
            if sigma_px is not None:
                view["sigma"] = [[sigma_px, sigma_px] for _ in pts]
            views.append(view)
        frames.append({"views": views})
    return {"cameras": [c.spec() for c in cams], "joints": JOINTS, "frames": frames, "options": options}


def method_runs(methods: list[str], accel: list[float | str]) -> list[tuple[str, dict]]:
    runs = []
    for m in methods:
        if m.endswith("+bones"):
            # X+bones: X (which may itself be Y+accel) with options.bone_lengths = "fit".
            for name, options in method_runs([m.removesuffix("+bones")], accel):
                runs.append((f"{name}+bones", {**options, "bone_lengths": "fit"}))
        elif m.endswith("+accel"):
            base = m.removesuffix("+accel")
            for sd in accel:
                name = f"{base}_accel{sd}" if isinstance(sd, str) else f"{base}_accel{sd:g}"
                runs.append((name, {"method": base, "acceleration_sd": sd}))
        else:
            runs.append((m, {"method": m}))
    return runs


class Acc:
    """Per-method accumulators (aggregates only)."""

    def __init__(self):
        self.err_sum = 0.0  # nulls counted as NULL_ERROR_MM
        self.answered_err_sum = 0.0
        self.answered_err_max = 0.0
        self.answered_over_2m = 0  # the far-point failure: answered joints over FAR_POINT_MM off
        self.n = 0
        self.nulls = 0
        self.cov_n = 0
        self.cov_bad = 0  # answered with a covariance that is null or not positive definite
        self.chi2_in = 0
        self.mahal = []
        self.wall_ms = 0.0
        self.server_ms = 0.0
        self.stage_ms: dict[str, float] = {}
        self.frames = 0
        self.requests = 0
        self.per_joint_sum = np.zeros(len(JOINTS))
        self.per_joint_nulls = np.zeros(len(JOINTS), dtype=int)
        self.window_mpjpe = []
        self.errors = []
        self.warnings = {}
        # --dump: per answered joint with a covariance, its error, covariance and subject
        self.dump_e: list[np.ndarray] = []
        self.dump_c: list[np.ndarray] = []
        self.dump_subject: list[np.ndarray] = []

    def add(self, resp: dict, gt: np.ndarray, wall_ms: float, subject: int = -1):
        T = gt.shape[0]
        frames = resp["frames"]
        if len(frames) != T:
            raise RuntimeError(f"{len(frames)} frames answered for {T}")
        X = np.full((T, len(JOINTS), 3), np.nan)
        C = np.full((T, len(JOINTS), 3, 3), np.nan)
        for t, fr in enumerate(frames):
            covs = fr.get("covariance") or [None] * len(JOINTS)
            for j, p in enumerate(fr["keypoints3d"]):
                if p is not None:
                    X[t, j] = p
                c = covs[j]
                if c is not None:
                    C[t, j] = [[c[0], c[1], c[2]], [c[1], c[3], c[4]], [c[2], c[4], c[5]]]
        present = np.isfinite(X[..., 0])
        d = np.linalg.norm(X - gt, axis=-1)
        d_all = np.where(present, d, NULL_ERROR_MM)
        self.err_sum += float(d_all.sum())
        self.answered_err_sum += float(d[present].sum())
        if present.any():
            self.answered_err_max = max(self.answered_err_max, float(d[present].max()))
            self.answered_over_2m += int((d[present] > FAR_POINT_MM).sum())
        self.n += d_all.size
        self.nulls += int((~present).sum())
        self.per_joint_sum += d_all.sum(0)
        self.per_joint_nulls += (~present).sum(0)
        self.window_mpjpe.append(float(d_all.mean()))
        has_cov = present & np.isfinite(C[..., 0, 0])
        if has_cov.any():
            e = (X - gt)[has_cov]
            Cs = C[has_cov]
            self.dump_e.append(e)
            self.dump_c.append(Cs)
            self.dump_subject.append(np.full(len(e), subject, dtype=np.int8))
            for ei, Ci in zip(e, Cs):
                try:
                    L = np.linalg.cholesky(Ci)
                except np.linalg.LinAlgError:
                    self.cov_bad += 1
                    continue
                z = np.linalg.solve(L, ei)
                m2 = float(z @ z)
                self.cov_n += 1
                self.chi2_in += m2 <= CHI2_3DOF_95
                self.mahal.append(m2)
        self.cov_bad += int((present & ~np.isfinite(C[..., 0, 0])).sum())
        self.wall_ms += wall_ms
        timing = resp.get("timing_ms") or {}
        self.server_ms += float(timing.get("total", float("nan")))
        for stage, ms in timing.items():
            self.stage_ms[stage] = self.stage_ms.get(stage, 0.0) + float(ms)
        self.frames += T
        self.requests += 1
        for w in resp.get("warnings", []) or []:
            key = json.dumps(w, sort_keys=True)[:200]
            self.warnings[key] = self.warnings.get(key, 0) + 1

    def summary(self) -> dict:
        if self.n == 0:
            return {"requests": self.requests, "errors": self.errors[:10], "error_count": len(self.errors)}
        answered = self.n - self.nulls
        m = np.asarray(self.mahal)
        return {
            "requests": self.requests,
            "frames": self.frames,
            "joint_estimates": self.n,
            "mpjpe_mm": self.err_sum / self.n,
            "null_rate": self.nulls / self.n,
            "mpjpe_answered_mm": self.answered_err_sum / answered if answered else None,
            "answered_error_max_mm": self.answered_err_max,
            "answered_over_2m": self.answered_over_2m,
            "window_mpjpe_mm": {
                "median": float(np.median(self.window_mpjpe)),
                "p90": float(np.percentile(self.window_mpjpe, 90)),
                "max": float(np.max(self.window_mpjpe)),
            },
            "per_joint_mpjpe_mm": {n: float(s / (self.n / len(JOINTS))) for n, s in zip(JOINTS, self.per_joint_sum)},
            "per_joint_nulls": {n: int(c) for n, c in zip(JOINTS, self.per_joint_nulls)},
            "covariance": None if self.cov_n == 0 else {
                "answered_with_pd_covariance": self.cov_n,
                "answered_without_usable_covariance": self.cov_bad,
                "chi2_3dof_95_fraction": self.chi2_in / self.cov_n if self.cov_n else None,
                "mahalanobis2_median": float(np.median(m)) if m.size else None,
                "mahalanobis2_mean": float(m.mean()) if m.size else None,
            },
            "ms_per_frame_wall": self.wall_ms / self.frames,
            "ms_per_frame_server_total": self.server_ms / self.frames,
            "ms_per_frame_server_stage": {k: v / self.frames for k, v in sorted(self.stage_ms.items())},
            "error_count": len(self.errors),
            "errors": self.errors[:10],
            "warnings": self.warnings,
        }


# ---------------------------------------------------------------- main


def write_dump(path: Path, accs: dict) -> None:
    """Per method: errors ``<m>/e`` (N x 3 mm), covariances ``<m>/c`` (N x 3 x 3) and
    subjects ``<m>/subject`` of the answered joints with a covariance."""
    arrays = {}
    for label, acc in accs.items():
        if acc.dump_e:
            arrays[f"{label}/e"] = np.concatenate(acc.dump_e)
            arrays[f"{label}/c"] = np.concatenate(acc.dump_c)
            arrays[f"{label}/subject"] = np.concatenate(acc.dump_subject)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def git_rev() -> str | None:
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "src", "models"], cwd=REPO,
                               capture_output=True, text=True).stdout.strip()
        return rev + ("+dirty(src/models)" if dirty else "")
    except OSError:
        return None


def fmt(x, digits=1):
    return "—" if x is None else f"{x:.{digits}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="the npz (default $UPOSE3D_SHARED/data/h36m-dev/h36m_dev_s1-s8.npz)")
    ap.add_argument("--url", help="use a running server instead of starting one")
    ap.add_argument("--bin", type=Path, default=REPO / "target/release/upose3d")
    ap.add_argument("--models", type=Path, default=REPO / "models")
    ap.add_argument("--sigma-px", type=float, default=None,
                    help="send this sigma with every keypoint (default: none, as the benchmark is defined)")
    ap.add_argument("--sigma-scale", default=None,
                    help="options.sigma_scale for mle and upose3d: auto or a number (default: the server's)")
    ap.add_argument("--placement-sd", type=float, default=None,
                    help="options.placement_sd (mm) for mle and upose3d (default: the server's, 30 mm without scores)")
    ap.add_argument("--compiler-stride", type=int, default=None, help="the server's --compiler-stride")
    ap.add_argument("--methods", default="dlt,ransac,mle,upose3d,mle+accel,upose3d+accel",
                    help="comma-separated; X+accel runs X once per --acceleration-sd; X+bones adds options.bone_lengths \"fit\"")
    ap.add_argument("--acceleration-sd", default="auto",
                    help="comma-separated: auto (the prior from each clip) or mm per frame^2 (10 fps)")
    ap.add_argument("--every", type=int, default=1, help="keep every N-th window (counted over all sequences)")
    ap.add_argument("--offset", type=int, default=0, help="which of the N (0..N-1)")
    ap.add_argument("--sequences", type=int, default=None, help="only the first K sequences (file order)")
    ap.add_argument("--max-windows", type=int, default=None, help="stop after this many windows")
    ap.add_argument("--rayon-threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--dump", type=Path, default=None,
                    help="also write <DUMP>.npz: per method, every answered joint's error, covariance and subject "
                         "(for fitting the placement sd; stays in the git-ignored cache)")
    args = ap.parse_args()
    if not (0 <= args.offset < args.every):
        ap.error("--offset must be in 0..every-1")

    data_path = args.data or paths.h36m_dev_file()
    if not data_path.exists():
        print(f"h36m-dev not found at {data_path} (set UPOSE3D_SHARED or --data): skipped", file=sys.stderr)
        return 0
    command = shlex.join([os.path.relpath(sys.executable, Path.cwd()), os.path.relpath(__file__, Path.cwd()), *sys.argv[1:]])

    data = np.load(data_path)
    if [str(j) for j in data["joints"]] != MPII:
        raise SystemExit(f"unexpected joint order {list(data['joints'])}")
    sequences = [str(s) for s in data["sequences"]]
    if args.sequences is not None:
        sequences = sequences[: args.sequences]
    windows = select_windows(data, sequences, args.every, args.offset)
    if args.max_windows is not None:
        windows = windows[: args.max_windows]
    accel = [s.strip() if s.strip() == "auto" else float(s) for s in args.acceleration_sd.split(",") if s.strip()]
    runs = method_runs([m.strip() for m in args.methods.split(",") if m.strip()], accel)
    if args.sigma_scale is not None:
        value = args.sigma_scale if args.sigma_scale == "auto" else float(args.sigma_scale)
        for _, options in runs:
            if options["method"] in ("mle", "upose3d"):
                options["sigma_scale"] = value
    if args.placement_sd is not None:
        for _, options in runs:
            if options["method"] in ("mle", "upose3d"):
                options["placement_sd"] = args.placement_sd

    cams_by_subject = {}
    check = {"undistort_max_residual_px": 0.0, "gt_reprojection_median_px": {}, "undistorted_outside_image": 0,
             "keypoints_sent": 0, "nonfinite_detections": 0}

    proc, server_cmd, tmp = None, None, None
    if args.url:
        http = Http(args.url)
    else:
        os.environ["UPOSE3D_INTRA_THREADS"] = "1"  # start_server passes os.environ on
        tmp = tempfile.TemporaryDirectory(prefix="upose3d-h36m-")
        extra = ("--compiler-stride", str(args.compiler_stride)) if args.compiler_stride else ()
        proc, base, _log, server_cmd = start_server(args.bin, args.models, Path(tmp.name), args.rayon_threads,
                                                    extra_args=extra)
        http = Http(base)
    accs = {label: Acc() for label, _ in runs}
    started = time.time()
    try:
        deadline = time.time() + 120
        while http.call("GET", "/health/ready")[0] != 200:
            if time.time() > deadline:
                raise SystemExit("server not ready in 120 s")
            time.sleep(0.2)
        # Warm-up (not scored): one request per method on the first window.
        for wi, (seq, f0) in enumerate(windows):
            subject = seq.split("/")[0]
            if subject not in cams_by_subject:
                cams_by_subject[subject] = [H36mCam(data, subject, v) for v in range(N_VIEWS)]
            cams = cams_by_subject[subject]
            kp = np.asarray(data[seq + "/kp2d"][f0 : f0 + WINDOW], dtype=float)[:, :, LIMB_INDEX]  # T,4,12,2
            gt = np.asarray(data[seq + "/gt"][f0 : f0 + WINDOW], dtype=float)[:, LIMB_INDEX]  # T,12,3
            check["nonfinite_detections"] += int((~np.isfinite(kp)).any(-1).sum())
            und = np.empty_like(kp)
            for v, cam in enumerate(cams):
                und[:, v], resid = cam.undistort_pixels(kp[:, v])
                check["undistort_max_residual_px"] = max(check["undistort_max_residual_px"], resid)
                if resid > UNDISTORT_TOL_PX:
                    raise RuntimeError(f"undistortion residual {resid:g} px > {UNDISTORT_TOL_PX:g}")
            outside = (und < 0) | (und > IMAGE_SIZE)
            check["undistorted_outside_image"] += int(outside.any(-1).sum())
            check["keypoints_sent"] += int(np.prod(und.shape[:3]))
            if wi == 0 or subject not in check["gt_reprojection_median_px"]:
                e = np.concatenate([np.linalg.norm(cam.project(gt) - kp[:, v], axis=-1).ravel() for v, cam in enumerate(cams)])
                check["gt_reprojection_median_px"][subject] = float(np.median(e))
            if wi == 0:
                for _, options in runs:
                    http.call("POST", "/v1/triangulate", json.dumps(build_request(cams, und, options, args.sigma_px)).encode())
            for label, options in runs:
                body = json.dumps(build_request(cams, und, options, args.sigma_px)).encode()
                status, doc, _, ms = http.call("POST", "/v1/triangulate", body)
                if status != 200 or not isinstance(doc, dict):
                    accs[label].errors.append(f"{seq}@{f0}: HTTP {status}: {str(doc)[:300]}")
                    continue
                if doc.get("units") not in (None, "mm"):
                    raise SystemExit(f"answer in {doc.get('units')}, expected mm")
                accs[label].add(doc, gt, ms, int(subject[1:]))
            if (wi + 1) % 20 == 0 or wi + 1 == len(windows):
                el = time.time() - started
                line = ", ".join(f"{k} {a.err_sum / max(a.n, 1):.1f}" for k, a in accs.items())
                print(f"[{wi + 1}/{len(windows)} windows, {el:.0f} s] MPJPE mm: {line}", flush=True)
    finally:
        if proc is not None:
            stop_server(proc)
        if tmp is not None:
            tmp.cleanup()
    elapsed = time.time() - started

    results = {label: accs[label].summary() for label, _ in runs}
    if args.dump is not None:
        write_dump(args.dump, accs)
    for ref in ("dlt", "mle"):
        base = results.get(ref, {}).get("mpjpe_mm")
        for r in results.values():
            if base and r.get("mpjpe_mm") is not None:
                r[f"ratio_to_{ref}"] = r["mpjpe_mm"] / base
    seqs_covered = sorted({s for s, _ in windows})
    doc = {
        "command": command.replace(str(REPO) + "/", ""),
        "data": str(data_path).replace(str(REPO.parent / "shared") + "/", "../shared/"),
        "server": None if server_cmd is None else [str(c).replace(str(REPO) + "/", "") for c in server_cmd[:1]] + server_cmd[1:4]
                  + ["--models", os.path.relpath(args.models, REPO), "(RAYON_NUM_THREADS=%d, UPOSE3D_INTRA_THREADS=1)" % args.rayon_threads],
        "url": args.url,
        "git": git_rev(),
        "host": {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count()},
        "selection": {
            "window_frames": WINDOW,
            "every": args.every,
            "offset": args.offset,
            "sequences_limit": args.sequences,
            "max_windows": args.max_windows,
            "sequences_considered": len(sequences),
            "sequences_covered": len(seqs_covered),
            "windows": len(windows),
            "frames": len(windows) * WINDOW,
            "subjects": sorted({s.split("/")[0] for s in seqs_covered}),
        },
        "metric": {
            "joints": JOINTS,
            "null_counts_mm": NULL_ERROR_MM,
            "chi2_threshold_3dof_95": CHI2_3DOF_95,
            "views": N_VIEWS,
            "scores_sent": False,
            "sigma_sent_px": args.sigma_px,
            "cameras": "pinhole, mm, keypoints undistorted with the H36M model (Newton, 1e-9 px)",
        },
        "runs": {label: options for label, options in runs},
        "checks": check,
        "elapsed_s": elapsed,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")

    print(f"\n{len(windows)} windows x {WINDOW} frames = {len(windows) * WINDOW} frames, "
          f"{len(seqs_covered)} sequences, {elapsed:.0f} s; wrote {os.path.relpath(args.out, Path.cwd())}\n")
    print("| method | MPJPE mm | null % | answered MPJPE mm | / dlt | / mle | chi2 95 % in | ms/frame (wall) | ms/frame (server) | errors |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for label, r in results.items():
        if "mpjpe_mm" not in r:
            print(f"| {label} | — | — | — | — | — | — | — | — | {r.get('error_count')} |")
            continue
        cov = r.get("covariance") or {}
        chi = cov.get("chi2_3dof_95_fraction")
        print(f"| {label} | {fmt(r['mpjpe_mm'])} | {fmt(100 * r['null_rate'], 2)} | {fmt(r['mpjpe_answered_mm'])} | "
              f"{fmt(r.get('ratio_to_dlt'), 3)} | {fmt(r.get('ratio_to_mle'), 3)} | "
              f"{'—' if chi is None else fmt(100 * chi, 1)} | {fmt(r['ms_per_frame_wall'], 2)} | "
              f"{fmt(r['ms_per_frame_server_total'], 2)} | {r['error_count']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
