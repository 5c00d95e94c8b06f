#!/usr/bin/env python3
"""Calibrate the BlazePose landmark sigma on multi-view consistency (Pose2Sim S00).

The sigma model (docs/blazepose.md section 4; the Rust server implements the same):

    Σ_cal = (scale² Σ_crop + floor² I) · max(visibility, 0.05)^(−2·visibility_exponent)   crop px²
    Σ_img = (size/256)² R Σ_cal Rᵀ,   sigma = sqrt(diag(Σ_img))                          image px

with Σ_crop the heatmap-window covariance of ``convert_blazepose.heatmap_covariance``
(kernel 7; 784·I where the heatmap does not refine the point).

What the script does:

1. Runs the reference pipeline of ``convert_blazepose.py`` in **static mode** (the
   detector on every frame, no tracking) on all 100 frames of the 4 S00 cameras
   (videos decoded once each with ffmpeg, rgb24 through a pipe), onnxruntime CPU.
2. Points: every (frame, landmark) with visibility >= 0.5 in at least 3 views. Each
   point is triangulated from **all** views that returned a pose (pose_flag >= 0.5,
   any visibility: the server's default ``score_threshold`` is 0), by weighted least
   squares (Gauss-Newton on the distorted projection, weights 1/sigma², started at a
   weighted DLT of the undistorted pixels). Robust step: while more than 2 views are
   used and the worst used view's standardized residual norm |z| exceeds 5, that view
   is dropped and the point re-solved.
3. Residuals r = observed − projected, per view and axis, standardized as
   z = r / (sigma·sqrt(λ)): λ = 1 − h for a used view (h the diagonal of the weighted
   hat matrix, per axis), λ = 1 + h̃ for a dropped view (h̃ = J C Jᵀ / sigma², C the
   solution's covariance: the variance of a prediction residual).
4. Fit (scale, floor, visibility_exponent) by maximising the bivariate Student-t
   likelihood (3 degrees of freedom, per-axis scale sigma·sqrt(λ): the server's MLE
   density) over every residual of the fit frames (0-49), h recomputed for each trial
   parameter; alternated with re-triangulation until the parameters settle.
   Validation: frames 50-99, triangulated with the fitted parameters.
5. Scores the uncalibrated heatmap sigma (scale 1, floor 0, exponent 0), the fitted
   three-parameter model, a two-parameter model (exponent 0) and a floor-only model
   (scale 0: sigma proportional to the ROI size, no heatmap), with all four cameras
   and with cam_03 excluded (its calibration disagrees with the other three: the
   report's ``camera_consistency``), per split, camera, joint group and visibility.
6. Simulation check: the observations are replaced by the model's own prediction plus
   Student-t(3) noise of the fitted sigma, and the whole procedure is rerun. This
   gives the z statistics to expect in this design when the model is exactly right
   (the leverage-corrected residual of a 3- or 4-view least-squares fit is a mix of
   several views' t errors, so it is not exactly t3: median |z| comes out ~0.83, not
   0.765) and shows how well the parameters are recovered.
7. Writes docs/benchmarks/blazepose_sigma.json (everything) and
   models/blazepose-landmark-full.sigma.json (the chosen fit: ``--choose``).

Run from the repository root (2 to 3 minutes on 2 cores, deterministic)::

    .venv-convert/bin/python training/scripts/calibrate_blazepose_sigma.py
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shlex
import subprocess
import sys
import time
import tomllib
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "training"))
sys.path.insert(0, str(REPO / "training" / "scripts"))

import convert_blazepose as cb  # noqa: E402
from upose3d_train.camera import Camera, _opencv_distort, rodrigues_to_matrix, undistort_pixels  # noqa: E402
from upose3d_train.evaluate import weighted_dlt  # noqa: E402

SHARED = Path(os.environ.get("UPOSE3D_SHARED") or REPO.parent / "shared")
DEFAULT_DATA = SHARED / "data" / "video" / "pose2sim-s00"
TRIAL = "S00_P00_T01_BalancingTrial"
CAMERAS = ["cam_01", "cam_02", "cam_03", "cam_04"]
VIDEOS = ["cam01.mp4", "cam02.mp4", "cam03.mp4", "cam04.mp4"]
FIT_FRAMES = range(0, 50)
VALIDATION_FRAMES = range(50, 100)

DOF = 3.0
#: Student-t(3) quantities of |t| (univariate: the marginal of the bivariate t per axis).
T3_MEDIAN_ABS = 0.7648923284
T3_FRAC_BELOW = {"1": 0.6089977810, "2": 0.8607468380}
GAUSS_MEDIAN_ABS = 0.6744897502
GAUSS_FRAC_BELOW = {"1": 0.6826894921, "2": 0.9544997361}
MIN_VISIBILITY = 0.5
MIN_VISIBLE_VIEWS = 3
DROP_Z = 5.0
MIN_VIEWS = 2
GN_ITERATIONS = 30
#: Gauss-Newton stops once every step is below this (world units, metres here).
STEP_TOL = 1e-9
ALTERNATIONS = 40
#: Alternation stops once no parameter moves by more than this (absolute).
PARAM_TOL = 1e-4
JOINT_GROUPS = {"face": range(0, 11), "arms": range(11, 23), "legs": range(23, 33)}
VIS_BINS = [0.0, 0.5, 0.9, 0.99, 0.999, 1.0 + 1e-12]


def log(msg: str) -> None:
    print(msg, flush=True)


# ---------------------------------------------------------------- data


def read_cameras(toml_path: Path) -> list[Camera]:
    doc = tomllib.loads(toml_path.read_text())
    cams = []
    for name in CAMERAS:
        t = next(v for k, v in doc.items() if isinstance(v, dict) and v.get("name") == name)
        if t.get("fisheye"):
            raise ValueError(f"{name}: fisheye not handled")
        cams.append(
            Camera(
                name=name,
                width=int(t["size"][0]),
                height=int(t["size"][1]),
                K=t["matrix"],
                R=rodrigues_to_matrix(t["rotation"]),
                t=t["translation"],
                distortion_model="opencv",
                distortion_coefficients=np.asarray(t["distortions"], dtype=np.float64),
                units="m",
            )
        )
    return cams


def video_frames(video: Path):
    """Yields every frame of ``video`` as RGB uint8 [H, W, 3], decoding it once."""
    probe = subprocess.run(
        ["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries", "stream=width,height",
         "-of", "json", str(video)],
        check=True, capture_output=True, text=True,
    )
    st = json.loads(probe.stdout)["streams"][0]
    w, h = int(st["width"]), int(st["height"])
    proc = subprocess.Popen(
        ["ffmpeg", "-v", "error", "-i", str(video), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
        stdout=subprocess.PIPE,
    )
    n = w * h * 3
    try:
        while True:
            buf = proc.stdout.read(n)
            if len(buf) < n:
                break
            yield np.frombuffer(buf, np.uint8).reshape(h, w, 3)
    finally:
        proc.stdout.close()
        if proc.wait() != 0:
            raise RuntimeError(f"ffmpeg failed on {video}")


def decode_videos(trial: Path, det_path: Path, lm_path: Path) -> dict:
    """Static-mode reference pipeline on every frame of the 4 videos.

    Returns arrays [V, T, ...]: ok (pose found), pixels [33, 2], visibility, refined,
    cov_crop [33, 2, 2], roi [5], det_score, pose_flag; plus image sizes."""
    det, lm = cb.OnnxModel(det_path), cb.OnnxModel(lm_path)
    anchors = cb.ssd_anchors()
    per_view = []
    for video in VIDEOS:
        t0 = time.time()
        rows = []
        for frame in video_frames(trial / "videos" / video):
            d = cb.detect_pose(frame, det.run, anchors)
            if d is None:
                rows.append(None)
                continue
            r = cb.landmarks_in_roi(frame, d["roi"], lm.run)
            r["roi"] = d["roi"]
            r["det_score"] = d["score"]
            r["size_hw"] = frame.shape[:2]
            rows.append(r)
        log(f"  {video}: {len(rows)} frames, {sum(r is not None for r in rows)} detections, {time.time() - t0:.1f} s")
        per_view.append(rows)
    T = len(per_view[0])
    if any(len(rows) != T for rows in per_view):
        raise RuntimeError("videos have different frame counts")
    V = len(per_view)
    out = {
        "ok": np.zeros((V, T), bool),
        "pose_flag": np.full((V, T), np.nan),
        "det_score": np.full((V, T), np.nan),
        "pixels": np.full((V, T, 33, 2), np.nan),
        "visibility": np.zeros((V, T, 33)),
        "refined": np.zeros((V, T, 33), bool),
        "cov_crop": np.full((V, T, 33, 2, 2), np.nan),
        "roi": np.full((V, T, 5), np.nan),
    }
    for v, rows in enumerate(per_view):
        for t, r in enumerate(rows):
            if r is None:
                continue
            out["det_score"][v, t] = r["det_score"]
            out["pose_flag"][v, t] = r["pose_flag"]
            out["roi"][v, t] = r["roi"]
            if r["pose_flag"] < 0.5:
                continue
            out["ok"][v, t] = True
            out["pixels"][v, t] = r["pixels"]
            out["visibility"][v, t] = r["visibility"]
            out["refined"][v, t] = r["refined"]
            out["cov_crop"][v, t] = r["cov_crop"]
    out["image_size_hw"] = np.array([rows[0]["size_hw"] for rows in per_view if rows[0] is not None])
    return out


# ---------------------------------------------------------------- sigma model


class Points:
    """The (frame, landmark) points and, per view, what the sigma model needs."""

    def __init__(self, dec: dict, cams: list[Camera], frames, views: list[int]):
        V = len(cams)
        vis = dec["visibility"]
        ok = dec["ok"]
        frames = np.asarray(list(frames))
        view_mask = np.zeros(V, bool)
        view_mask[views] = True
        avail = ok[:, frames, None] & view_mask[:, None, None] & np.ones((1, 1, 33), bool)  # [V, F, 33]
        avail &= np.all(np.isfinite(dec["pixels"][:, frames]), axis=-1)
        visible = avail & (vis[:, frames] >= MIN_VISIBILITY)
        sel = visible.sum(axis=0) >= MIN_VISIBLE_VIEWS  # [F, 33]
        fi, ji = np.nonzero(sel)
        self.frame = frames[fi]
        self.joint = ji
        self.avail = avail[:, fi, ji].T  # [P, V]
        t = self.frame
        self.uv = np.transpose(dec["pixels"][:, t, ji], (1, 0, 2))  # [P, V, 2]
        self.vis = dec["visibility"][:, t, ji].T  # [P, V]
        self.refined = dec["refined"][:, t, ji].T
        cov = np.transpose(dec["cov_crop"][:, t, ji], (1, 0, 2, 3))  # [P, V, 2, 2]
        roi = np.transpose(dec["roi"][:, t], (1, 0, 2))  # [P, V, 5]
        rot = roi[..., 4]
        c, s = np.cos(rot), np.sin(rot)
        R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # [P, V, 2, 2]
        rc = R @ np.nan_to_num(cov) @ np.swapaxes(R, -1, -2)
        self.hdiag = np.stack([rc[..., 0, 0], rc[..., 1, 1]], -1)  # rotated Σ_crop diagonal, crop px²
        self.a2 = (np.nan_to_num(roi[..., 2]) / 256.0) ** 2  # (size/256)²
        self.cams = cams
        self.uv = np.where(self.avail[..., None], self.uv, 0.0)
        und = np.zeros_like(self.uv)
        for v, cam in enumerate(cams):
            und[:, v], _ = undistort_pixels(cam, self.uv[:, v])
        self.uv_und = und

    def __len__(self) -> int:
        return len(self.frame)

    def sigma(self, params) -> np.ndarray:
        """Per-axis sigma [P, V, 2] in image px."""
        scale, floor, expo = params
        f = np.maximum(self.vis, cb.SIGMA_VISIBILITY_FLOOR) ** (-2.0 * expo)
        var = self.a2[..., None] * f[..., None] * (scale**2 * self.hdiag + floor**2)
        return np.where(self.avail[..., None], np.sqrt(np.maximum(var, 1e-12)), 1.0)


def project_jac(cam: Camera, X: np.ndarray):
    """Distorted pixels [P, 2] of world points [P, 3] and d(uv)/dX [P, 2, 3]."""
    pc = X @ cam.R.T + cam.t
    z = pc[:, 2]
    x, y = pc[:, 0] / z, pc[:, 1] / z
    xy = np.stack([x, y], -1)
    xd, jd = _opencv_distort(xy, cam.distortion_coefficients, with_jacobian=True)
    K = cam.K
    uv = np.stack([K[0, 0] * xd[:, 0] + K[0, 1] * xd[:, 1] + K[0, 2], K[1, 1] * xd[:, 1] + K[1, 2]], -1)
    dproj = np.zeros((len(X), 2, 3))
    dproj[:, 0, 0] = 1.0 / z
    dproj[:, 0, 2] = -x / z
    dproj[:, 1, 1] = 1.0 / z
    dproj[:, 1, 2] = -y / z
    Kp = K[:2, :2]
    J = Kp @ jd @ dproj @ cam.R
    return uv, J


def residuals(cams: list[Camera], uv: np.ndarray, X: np.ndarray):
    """r = observed − projected [P, V, 2] and d(projected)/dX [P, V, 2, 3]."""
    r = np.zeros(uv.shape)
    J = np.zeros(uv.shape + (3,))
    for v, cam in enumerate(cams):
        proj, Jv = project_jac(cam, X)
        r[:, v] = uv[:, v] - proj
        J[:, v] = Jv
    # A point behind a camera projects to NaN; such a view is never an available one.
    return np.nan_to_num(r), np.nan_to_num(J)


def leverage(J: np.ndarray, sigma: np.ndarray, used: np.ndarray):
    """λ [P, V, 2]: 1 − h for used views, 1 + h̃ for the others, and C [P, 3, 3]."""
    w = np.where(used[..., None], 1.0 / sigma**2, 0.0)  # [P, V, 2]
    A = np.einsum("pva,pvai,pvaj->pij", w, J, J)
    C = np.linalg.inv(A)
    q = np.einsum("pvai,pij,pvaj->pva", J, C, J) / sigma**2  # J C Jᵀ / sigma²
    lam = np.where(used[..., None], 1.0 - q, 1.0 + q)
    return np.maximum(lam, 1e-9), C


def solve(cams, uv, X, sigma, used) -> np.ndarray:
    """Gauss-Newton on the sum over used views of |r / sigma|², halving a step that raises it."""
    w = np.where(used[..., None], 1.0 / sigma**2, 0.0)

    def cost(Xc):
        r, _ = residuals(cams, uv, Xc)
        c = np.einsum("pva,pva->p", w, r**2)
        return np.where(np.isfinite(c), c, np.inf)

    c0 = cost(X)
    for _ in range(GN_ITERATIONS):
        r, J = residuals(cams, uv, X)
        A = np.einsum("pva,pvai,pvaj->pij", w, J, J)
        b = np.einsum("pva,pvai,pva->pi", w, J, r)
        step = np.linalg.solve(A, b[..., None])[..., 0]
        active = np.max(np.abs(step), axis=1) > STEP_TOL
        if not active.any():
            break
        t = np.ones(len(X))
        for _ in range(20):
            cn = cost(X + t[:, None] * step)
            bad = active & ~(cn <= c0 * (1.0 + 1e-12))
            if not bad.any():
                break
            t[bad] *= 0.5
        keep = active & (cn <= c0 * (1.0 + 1e-12))
        X = np.where(keep[:, None], X + t[:, None] * step, X)
        c0 = np.where(keep, cn, c0)
    return X


def triangulate(pts: Points, params) -> dict:
    """Robust weighted least squares with the sigma of ``params``; residual arrays."""
    sigma = pts.sigma(params)
    used = pts.avail.copy()
    X0, ok = weighted_dlt(pts.cams, np.transpose(pts.uv_und, (1, 0, 2)), np.transpose(sigma, (1, 0, 2)), used.T)
    if not ok.all():
        raise RuntimeError(f"{(~ok).sum()} points have no DLT solution")
    X = solve(pts.cams, pts.uv, X0, sigma, used)
    for _ in range(len(pts.cams) - MIN_VIEWS):
        r, J = residuals(pts.cams, pts.uv, X)
        lam, _ = leverage(J, sigma, used)
        zn = np.sqrt(np.sum((r / (sigma * np.sqrt(lam))) ** 2, axis=-1))
        zn = np.where(used, zn, -np.inf)
        worst = np.argmax(zn, axis=1)
        drop = (zn[np.arange(len(pts)), worst] > DROP_Z) & (used.sum(axis=1) > MIN_VIEWS)
        if not drop.any():
            break
        used[np.nonzero(drop)[0], worst[drop]] = False
        X[drop] = solve(pts.cams, pts.uv[drop], X[drop], sigma[drop], used[drop])
    r, J = residuals(pts.cams, pts.uv, X)
    return {"X": X, "r": r, "J": J, "used": used}


def neg_log_likelihood(pts: Points, tri: dict, params) -> float:
    """Bivariate Student-t(3), per-axis scale sigma·sqrt(λ), over every available view."""
    sigma = pts.sigma(params)
    lam, _ = leverage(tri["J"], sigma, tri["used"])
    s = sigma * np.sqrt(lam)
    z2 = np.sum((tri["r"] / s) ** 2, axis=-1)
    nll = np.log(2 * np.pi) + np.log(s).sum(axis=-1) + 0.5 * (DOF + 2.0) * np.log1p(z2 / DOF)
    return float(nll[pts.avail].sum())


#: The models compared: the parameters fitted (scale, floor, exponent) and the start.
#: ``floor_only`` ignores the heatmap (sigma proportional to the ROI size).
MODELS = {
    "uncalibrated": {"free": (False, False, False), "start": (1.0, 0.0, 0.0)},
    "floor_only": {"free": (False, True, False), "start": (0.0, 1.0, 0.0)},
    "two_parameter": {"free": (True, True, False), "start": (1.0, 1.0, 0.0)},
    "three_parameter": {"free": (True, True, True), "start": (1.0, 1.0, 0.5)},
}
PARAM_BOUNDS = [(0.0, 20.0), (0.0, 50.0), (0.0, 3.0)]


def fit_params(pts: Points, start, free=(True, True, True)) -> tuple[tuple, list]:
    """Alternate: triangulate with the current parameters, then maximise the likelihood
    over the ``free`` ones (L-BFGS-B) with that triangulation held fixed."""
    from scipy.optimize import minimize

    params = tuple(float(p) for p in start)
    idx = [i for i, f in enumerate(free) if f]
    history = []
    for it in range(ALTERNATIONS):
        tri = triangulate(pts, params)

        def unpack(th, base=params):
            p = list(base)
            for i, v in zip(idx, th):
                p[i] = float(v)
            return tuple(p)

        def f(th):
            return neg_log_likelihood(pts, tri, unpack(th)) / pts.avail.sum()

        res = minimize(f, [params[i] for i in idx], method="L-BFGS-B", bounds=[PARAM_BOUNDS[i] for i in idx],
                       options={"ftol": 1e-12, "gtol": 1e-9})
        new = unpack(res.x)
        history.append({"iteration": it, "params": list(new), "mean_nll_per_view": float(res.fun),
                        "dropped_views": int((pts.avail & ~tri["used"]).sum())})
        log(f"    alternation {it}: scale {new[0]:.4f} floor {new[1]:.4f} exponent {new[2]:.4f} "
            f"nll/view {res.fun:.5f}")
        change = max(abs(a - b) for a, b in zip(new, params))
        params = new
        if change < PARAM_TOL:
            break
    return params, history


# ---------------------------------------------------------------- scores


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic) if a.size > 2 else float("nan")


def z_stats(z: np.ndarray) -> dict:
    az = np.abs(z)
    return {
        "median_abs_z": float(np.median(az)) if az.size else None,
        "frac_abs_z_below_1": float(np.mean(az < 1)) if az.size else None,
        "frac_abs_z_below_2": float(np.mean(az < 2)) if az.size else None,
    }


def summarize(sel: np.ndarray, z, r, rl, sig) -> dict:
    """Pooled over axes: ``sel`` [P, V] views to include."""
    zz, rr, rrl, ss = z[sel].ravel(), r[sel].ravel(), rl[sel].ravel(), sig[sel].ravel()
    out = {"views": int(sel.sum()), "residuals": int(zz.size)}
    out.update(z_stats(zz))
    if zz.size:
        out["median_abs_r_px"] = float(np.median(np.abs(rr)))
        out["median_sigma_px"] = float(np.median(ss))
        out["spearman_sigma_vs_abs_r"] = spearman(ss, np.abs(rr))
        out["spearman_sigma_vs_abs_r_leverage_corrected"] = spearman(ss, np.abs(rrl))
    return out


def reliability(sel, sig, rl, bins: int = 5) -> list[dict]:
    ss, rrl = sig[sel].ravel(), np.abs(rl[sel].ravel())
    if ss.size < bins:
        return []
    edges = np.quantile(ss, np.linspace(0, 1, bins + 1))
    idx = np.clip(np.searchsorted(edges, ss, side="right") - 1, 0, bins - 1)
    rows = []
    for b in range(bins):
        m = idx == b
        pred = float(np.median(ss[m]))
        obs = float(np.median(rrl[m]) / T3_MEDIAN_ABS)
        rows.append({"bin": b, "residuals": int(m.sum()), "sigma_range_px": [float(edges[b]), float(edges[b + 1])],
                     "median_predicted_sigma_px": pred, "observed_scale_px": obs,
                     "observed_over_predicted": obs / pred})
    return rows


def evaluate(pts: Points, params, cam_names: list[str]) -> dict:
    tri = triangulate(pts, params)
    sigma = pts.sigma(params)
    lam, _ = leverage(tri["J"], sigma, tri["used"])
    r = tri["r"]
    rl = r / np.sqrt(lam)
    z = rl / sigma
    avail, used = pts.avail, tri["used"]
    out = {"points": len(pts), "nll_per_view": neg_log_likelihood(pts, tri, params) / avail.sum(),
           "dropped_views": int((avail & ~used).sum())}
    out["all_views"] = summarize(avail, z, r, rl, sigma)
    out["used_views"] = summarize(used, z, r, rl, sigma)
    out["reliability"] = reliability(avail, sigma, rl)
    out["per_camera"] = {}
    for v, name in enumerate(cam_names):
        sel = avail & (np.arange(avail.shape[1]) == v)[None, :]
        if not sel.any():
            continue
        d = summarize(sel, z, r, rl, sigma)
        d["dropped_views"] = int((sel & ~used).sum())
        d["median_r_px"] = [float(np.median(r[sel][:, 0])), float(np.median(r[sel][:, 1]))]
        d["median_norm_r_px"] = float(np.median(np.linalg.norm(r[sel], axis=-1)))
        su = sel & used
        d["median_norm_r_px_used"] = float(np.median(np.linalg.norm(r[su], axis=-1))) if su.any() else None
        d["reliability"] = reliability(sel, sigma, rl)
        out["per_camera"][name] = d
    out["per_joint_group"] = {}
    for g, js in JOINT_GROUPS.items():
        sel = avail & np.isin(pts.joint, list(js))[:, None]
        d = summarize(sel, z, r, rl, sigma)
        d["reliability"] = reliability(sel, sigma, rl)
        out["per_joint_group"][g] = d
    out["per_visibility"] = []
    for lo, hi in zip(VIS_BINS[:-1], VIS_BINS[1:]):
        sel = avail & (pts.vis >= lo) & (pts.vis < hi)
        d = {"visibility": [lo, min(hi, 1.0)]}
        d.update(summarize(sel, z, r, rl, sigma))
        d["observed_scale_px"] = float(np.median(np.abs(rl[sel])) / T3_MEDIAN_ABS) if sel.any() else None
        out["per_visibility"].append(d)
    sel = avail & ~pts.refined
    out["unrefined_views"] = int(sel.sum())
    return out


# ---------------------------------------------------------------- diagnostics


def camera_consistency(dec: dict, cams: list[Camera], params) -> dict:
    """For each camera c, over all 100 frames: (a) triangulate from the other three and
    score their own residuals (how consistent the rig is without c); (b) project those
    points into c and take c's residual (c's prediction error, visibility >= 0.5)."""
    out = {}
    for c in range(len(cams)):
        others = [v for v in range(len(cams)) if v != c]
        pts = Points(dec, cams, range(dec["ok"].shape[1]), others)
        tri = triangulate(pts, params)
        used = tri["used"] & pts.avail
        n = np.linalg.norm(tri["r"], axis=-1)
        t, j = pts.frame, pts.joint
        seen = dec["ok"][c, t] & (dec["visibility"][c, t, j] >= MIN_VISIBILITY)
        proj, _ = project_jac(cams[c], tri["X"])
        r = (dec["pixels"][c, t, j] - proj)[seen]
        out[f"without_{cams[c].name}"] = {
            "points": len(pts),
            "median_norm_r_px_used_views": float(np.median(n[used])),
            "median_norm_r_px_per_camera": {cams[v].name: float(np.median(n[used[:, v], v])) for v in others},
            "dropped_views": int((pts.avail & ~tri["used"]).sum()),
            f"{cams[c].name}_predicted": {
                "views": int(seen.sum()),
                "median_r_px": [float(np.median(r[:, 0])), float(np.median(r[:, 1]))],
                "median_norm_r_px": float(np.median(np.linalg.norm(r, axis=1))),
            },
        }
    return out


def simulated(pts: Points, params, seed: int) -> Points:
    """A copy of ``pts`` whose observations are the projections of its own triangulation
    plus bivariate Student-t(3) noise of the model's sigma (same views, visibility, ROIs)."""
    tri = triangulate(pts, params)
    sigma = pts.sigma(params)
    rng = np.random.default_rng(seed)
    g = rng.standard_normal(sigma.shape)
    w = np.sqrt(rng.chisquare(DOF, sigma.shape[:2]) / DOF)[..., None]
    sim = Points.__new__(Points)
    sim.__dict__.update(pts.__dict__)
    uv = np.zeros_like(pts.uv)
    und = np.zeros_like(pts.uv)
    for v, cam in enumerate(pts.cams):
        proj, _ = project_jac(cam, tri["X"])
        uv[:, v] = np.where(pts.avail[:, v, None], proj + g[:, v] / w[:, v] * sigma[:, v], 0.0)
        und[:, v], _ = undistort_pixels(cam, uv[:, v])
    sim.uv, sim.uv_und = uv, und
    return sim


def simulation_check(fit_pts: Points, val_pts: Points, params, start) -> dict:
    """What this procedure gives when the model is exactly true: the z statistics to
    expect in this design, and the parameters it recovers."""
    sim_fit = simulated(fit_pts, params, seed=1)
    sim_val = simulated(val_pts, params, seed=2)
    log("  simulation check: refit on simulated residuals")
    recovered, _ = fit_params(sim_fit, start)
    ref = {}
    for split, sp in (("fit", sim_fit), ("validation", sim_val)):
        ev = evaluate(sp, params, CAMERAS)
        ref[split] = {k: ev["all_views"][k] for k in ("residuals", "median_abs_z", "frac_abs_z_below_1",
                                                        "frac_abs_z_below_2", "spearman_sigma_vs_abs_r")}
        ref[split]["dropped_views"] = ev["dropped_views"]
        ref[split]["median_sigma_px"] = ev["all_views"]["median_sigma_px"]
    ev_rec = evaluate(sim_val, recovered, CAMERAS)
    return {
        "what": "observations replaced by the projections of the triangulated points plus bivariate Student-t(3) "
                "noise with the fitted sigma (seeds 1 and 2); same triangulation, standardization and fit",
        "true_params": list(params),
        "recovered_params": list(recovered),
        "median_sigma_px_true_vs_recovered": [ref["validation"]["median_sigma_px"],
                                              ev_rec["all_views"]["median_sigma_px"]],
        "expected_z_statistics": ref,
    }


def print_summary(report: dict) -> None:
    rows = []
    for cfg, res in report["configs"].items():
        for tag in MODELS:
            p = res[tag]["params"]
            for split in ("fit", "validation"):
                a = res[tag][split]["all_views"]
                rows.append(f"| {cfg} | {tag} | {p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f} | {split} | {a['residuals']} "
                            f"| {a['median_abs_z']:.3f} | {a['frac_abs_z_below_1']:.3f} "
                            f"| {a['frac_abs_z_below_2']:.3f} "
                            f"| {a['spearman_sigma_vs_abs_r']:.3f} | {res[tag][split]['nll_per_view']:.4f} |")
    log("\n| cameras | model | scale, floor, exponent | split | residuals | median abs z | abs z < 1 | abs z < 2 "
        "| Spearman | NLL/view |")
    log("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        log(r)
    sim = report.get("simulation_check")
    if sim:
        e = sim["expected_z_statistics"]["validation"]
        log(f"\nsimulation (model exactly true, {report['chosen']}): median |z| {e['median_abs_z']:.3f}, "
            f"|z|<1 {e['frac_abs_z_below_1']:.3f}, |z|<2 {e['frac_abs_z_below_2']:.3f}; params "
            f"{np.round(sim['true_params'], 3).tolist()} recovered as {np.round(sim['recovered_params'], 3).tolist()}")


# ---------------------------------------------------------------- main


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def short(ev: dict) -> dict:
    a = ev["all_views"]
    return {k: a[k] for k in ("residuals", "median_abs_z", "frac_abs_z_below_1", "frac_abs_z_below_2",
                              "spearman_sigma_vs_abs_r")} | {"nll_per_view": ev["nll_per_view"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--detector", type=Path, default=REPO / "models" / cb.DETECTOR_OUT)
    ap.add_argument("--landmark", type=Path, default=REPO / "models" / cb.LANDMARK_OUT)
    ap.add_argument("--cache", type=Path, default=None,
                    help="npz of the decoded landmarks: written if missing, read if present")
    ap.add_argument("--choose", choices=["all_cameras", "without_cam_03"], default="without_cam_03",
                    help="which fit goes to the sigma file")
    ap.add_argument("--output", type=Path, default=REPO / "docs" / "benchmarks" / "blazepose_sigma.json")
    ap.add_argument("--sigma-file", type=Path, default=REPO / "models" / "blazepose-landmark-full.sigma.json")
    args = ap.parse_args()
    t_start = time.time()
    exe = os.path.relpath(sys.executable, Path.cwd())
    command = shlex.join([exe, os.path.relpath(__file__, Path.cwd()), *sys.argv[1:]])

    trial = args.data / TRIAL
    cams = read_cameras(args.data / "Calib_qualisys.toml")
    if args.cache and args.cache.is_file():
        dec = dict(np.load(args.cache))
        log(f"decoded landmarks read from {args.cache}")
    else:
        log("reference pipeline (static mode) on every frame:")
        dec = decode_videos(trial, args.detector, args.landmark)
        if args.cache:
            args.cache.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(args.cache, **dec)
    t_decode = time.time() - t_start
    V, T = dec["ok"].shape
    if T != 100:
        raise RuntimeError(f"expected 100 frames, got {T}")

    if MODELS["uncalibrated"]["start"] != tuple(cb.UNCALIBRATED_SIGMA.values()):
        raise RuntimeError("MODELS['uncalibrated'] differs from convert_blazepose.UNCALIBRATED_SIGMA")
    configs = {"all_cameras": [0, 1, 2, 3], "without_cam_03": [0, 1, 3]}
    models = {}
    for cfg, views in configs.items():
        names = [CAMERAS[v] for v in views]
        fit_pts = Points(dec, cams, FIT_FRAMES, views)
        val_pts = Points(dec, cams, VALIDATION_FRAMES, views)
        log(f"{cfg}: {len(fit_pts)} fit points, {len(val_pts)} validation points")
        res = {"cameras": names, "fit_points": len(fit_pts), "validation_points": len(val_pts)}
        for tag, m in MODELS.items():
            if not any(m["free"]):
                res[tag] = {"params": list(m["start"])}
                continue
            log(f"  fit {tag}")
            p, hist = fit_params(fit_pts, m["start"], m["free"])
            res[tag] = {"params": list(p), "history": hist}
        for tag in MODELS:
            p = res[tag]["params"]
            res[tag]["fit"] = evaluate(fit_pts, p, CAMERAS)
            res[tag]["validation"] = evaluate(val_pts, p, CAMERAS)
            log(f"  {tag} {np.round(p, 4).tolist()}: fit {short(res[tag]['fit'])}")
            log(f"  {'':{len(tag)}} validation {short(res[tag]['validation'])}")
        models[cfg] = res
    chosen = models[args.choose]["three_parameter"]
    scale, floor, expo = chosen["params"]
    log("camera consistency (each camera left out in turn, all frames):")
    consistency = camera_consistency(dec, cams, models["all_cameras"]["three_parameter"]["params"])
    for k, v in consistency.items():
        pred = next(x for key, x in v.items() if key.endswith("_predicted"))
        log(f"  {k}: median |r| of the other views {v['median_norm_r_px_used_views']:.2f} px; left-out camera "
            f"predicted: median r {np.round(pred['median_r_px'], 1).tolist()} px, "
            f"median |r| {pred['median_norm_r_px']:.1f} px")
    c3 = consistency["without_cam_03"]
    others = [v["median_norm_r_px_used_views"] for k, v in consistency.items() if k != "without_cam_03"]
    rationale = (
        f"cam_03 predicted from the other three cameras: median residual "
        f"{np.round(c3['cam_03_predicted']['median_r_px'], 1).tolist()} px, median |r| "
        f"{c3['cam_03_predicted']['median_norm_r_px']:.1f} px; cam_01, cam_02, cam_04 are the most consistent "
        f"triple (median |r| {c3['median_norm_r_px_used_views']:.1f} px against {min(others):.1f} to "
        f"{max(others):.1f} px when another camera is left out). Fitted floor with all cameras "
        f"{models['all_cameras']['three_parameter']['params'][1]:.2f} crop px, without cam_03 "
        f"{models['without_cam_03']['three_parameter']['params'][1]:.2f}; median sigma "
        f"{models['all_cameras']['three_parameter']['validation']['all_views']['median_sigma_px']:.1f} px vs "
        f"{models['without_cam_03']['three_parameter']['validation']['all_views']['median_sigma_px']:.1f} px "
        f"(validation)."
    )
    log("  " + rationale)
    views = configs[args.choose]
    sim = simulation_check(Points(dec, cams, FIT_FRAMES, views), Points(dec, cams, VALIDATION_FRAMES, views),
                           chosen["params"], MODELS["three_parameter"]["start"])

    onnx_version = __import__("onnxruntime").__version__
    report = {
        "command": command,
        "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "host": {"machine": platform.machine(), "python": platform.python_version(), "onnxruntime": onnx_version,
                 "cpus": os.cpu_count()},
        "models": {p.name: sha256(p) for p in (args.detector, args.landmark)},
        "data": f"Pose2Sim S00 {TRIAL} (BSD-3-Clause), videos/cam01..cam04.mp4, 100 frames each, "
                "Calib_qualisys.toml",
        "pipeline": "static mode: detector on every frame (convert_blazepose.detect_pose + landmarks_in_roi), "
                    "heatmap kernel 7, onnxruntime CPU",
        "sigma_model": "Σ_cal = (scale² Σ_crop + floor² I) · max(vis, 0.05)^(−2·exponent); "
                       "Σ_img = (size/256)² R Σ_cal Rᵀ; sigma = sqrt(diag Σ_img)",
        "params_order": ["scale", "floor_crop_px", "visibility_exponent"],
        "selection": f"(frame, landmark) with visibility >= {MIN_VISIBILITY} in >= {MIN_VISIBLE_VIEWS} views; "
                     "triangulated from all views with a pose (pose_flag >= 0.5)",
        "triangulation": f"weighted least squares, Gauss-Newton on the distorted projection from a weighted DLT; "
                         f"drop the worst view while its leverage-corrected |z| (2D norm) > {DROP_Z} and more than "
                         f"{MIN_VIEWS} views are used",
        "standardization": "z = r / (sigma sqrt(lambda)); lambda = 1 - h (used view, h: weighted hat-matrix "
                           "diagonal per axis), 1 + J C J^T / sigma^2 (dropped view)",
        "likelihood": "bivariate Student-t, 3 dof, per-axis scale sigma sqrt(lambda), all available views",
        "split": {"fit_frames": [FIT_FRAMES.start, FIT_FRAMES.stop - 1],
                  "validation_frames": [VALIDATION_FRAMES.start, VALIDATION_FRAMES.stop - 1]},
        "expected": {"student_t3": {"median_abs_z": T3_MEDIAN_ABS, "frac_abs_z_below_1": T3_FRAC_BELOW["1"],
                                    "frac_abs_z_below_2": T3_FRAC_BELOW["2"]},
                     "gaussian": {"median_abs_z": GAUSS_MEDIAN_ABS, "frac_abs_z_below_1": GAUSS_FRAC_BELOW["1"],
                                  "frac_abs_z_below_2": GAUSS_FRAC_BELOW["2"]}},
        "decode": {
            "views_with_pose": {CAMERAS[v]: int(dec["ok"][v].sum()) for v in range(V)},
            "refined_fraction": float(dec["refined"][dec["ok"]].mean()),
            "roi_size_px": {"min": float(np.nanmin(dec["roi"][..., 2])), "max": float(np.nanmax(dec["roi"][..., 2]))},
        },
        "chosen": args.choose,
        "cam_03": rationale,
        "chosen_params": {"scale": scale, "floor_crop_px": floor, "visibility_exponent": expo},
        "configs": models,
        "camera_consistency": consistency,
        "simulation_check": sim,
        "seconds": {"decode": t_decode, "total": time.time() - t_start},
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=1) + "\n")
    val = chosen["validation"]
    sigma_doc = {
        "format": "upose3d-sigma-calibration/1",
        "model": cb.LANDMARK_OUT,
        "heatmap_kernel": cb.HEATMAP_REFINEMENT["kernel_size"],
        "unrefined_sigma_crop_px": cb.unrefined_sigma_crop_px(),
        "scale": scale,
        "floor_crop_px": floor,
        "visibility_floor": cb.SIGMA_VISIBILITY_FLOOR,
        "visibility_exponent": expo,
        "density": "student-t, 3 degrees of freedom",
        "fitted_on": f"Pose2Sim S00 balancing trial, frames {FIT_FRAMES.start}-{FIT_FRAMES.stop - 1}, cameras "
                     f"{', '.join(models[args.choose]['cameras'])}; static mode (detector every frame)",
        "command": command,
        "validation": {
            "frames": f"{VALIDATION_FRAMES.start}-{VALIDATION_FRAMES.stop - 1}",
            "residuals": val["all_views"]["residuals"],
            "median_abs_z": val["all_views"]["median_abs_z"],
            "frac_abs_z_below_1": val["all_views"]["frac_abs_z_below_1"],
            "frac_abs_z_below_2": val["all_views"]["frac_abs_z_below_2"],
            "student_t3_expects": {"median_abs_z": T3_MEDIAN_ABS, "frac_abs_z_below_1": T3_FRAC_BELOW["1"],
                                   "frac_abs_z_below_2": T3_FRAC_BELOW["2"]},
            "spearman_sigma_vs_abs_r": val["all_views"]["spearman_sigma_vs_abs_r"],
            "simulation_with_this_model_expects": {
                k: sim["expected_z_statistics"]["validation"][k]
                for k in ("median_abs_z", "frac_abs_z_below_1", "frac_abs_z_below_2")
            },
            "report": os.path.relpath(args.output, REPO),
        },
    }
    args.sigma_file.write_text(json.dumps(sigma_doc, indent=2) + "\n")
    print_summary(report)
    log(f"wrote {args.output} and {args.sigma_file} ({time.time() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
