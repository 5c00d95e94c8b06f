#!/usr/bin/env python3
"""Side-by-side comparison with aniposelib on the held-out synthetic benchmark.

One run scores aniposelib (PyPI, ``training/requirements-anipose.txt``, own venv
``.venv-anipose``) and the upose3d server's ``/v1/triangulate`` methods on the **same
2D input**: the benchmark file of ``bench_synthetic.py``
(``training/.cache/bench/synthetic_v1.json``, built by its ``generate()`` when
missing). Its loading, generation, server start-up and scoring helpers are imported
from ``bench_synthetic``, not copied.

What each method sees (per benchmark sample = one clip of T stored frames, T = 9):

- server methods (``dlt``, ``ransac``, ``mle``, ``upose3d``): exactly what
  ``bench_synthetic.py`` sends: the W frames centred on the clip's centre frame, W =
  the compiler's window from ``GET /v1/models`` (1 for the shipped T=1 compiler), the
  DESIGN.md camera objects, raw pixels with nulls and the per-keypoint sigma. Only the
  centre frame is scored. One extra timing pass (``upose3d``, all T frames in one
  request) gives the server's cost per frame on the same frames aniposelib processes;
  its centre-frame answer is checked against the W-frame request's.
- aniposelib: the **whole clip** (all T frames, so its temporal terms have several
  consecutive frames), same raw pixels (null -> NaN), same cameras converted to
  ``Camera``/``FisheyeCamera`` (see ``anipose_group``), no sigma except in the
  ``scored`` variant. It is scored on the same centre frame.

aniposelib paths (each timed with ``time.perf_counter`` around the call, single thread):

- ``triangulate`` (plain DLT on ``cv2.undistortPoints``-undistorted points);
- ``triangulate_ransac`` (its defaults: ``min_cams=2``; it tries every subset of >= 2
  views per point and keeps the lowest mean reprojection error, stopping early below
  0.5 px and answering nothing above 200 px: it has no inlier-threshold argument). It
  is called as its body, ``triangulate_possible``, on the points at least one view
  reports: aniposelib 0.8.0 raises on a point no view sees (``possible_seen``);
- ``triangulate_possible(threshold=15)``: the same search through its one threshold
  argument set to our ransac's 15 px (an early-exit threshold: the all-views solution is
  tried first and kept when its mean reprojection error is below 15 px);
- ``optim_points`` started from the ``triangulate_ransac`` result, with temporal
  smoothing and limb-length terms: ``optim`` = what the ``anipose triangulate`` CLI
  does (all 2D points, anipose's DEFAULT_CONFIG: scale_smooth 2, scale_length 2,
  scale_length_weak 1, reproj_error_threshold 5 px, n_deriv_smooth 3, no scores);
  ``optim_picked`` = the same on the views the ransac picked (what
  ``CameraGroup.triangulate_optim(init_ransac=True)`` does); ``optim_libdefaults`` =
  ``optim_points``'s own keyword defaults (4, 2, 0.5, 15 px, 1); ``optim_scored`` /
  ``optim_picked_scored`` = ``optim`` / ``optim_picked`` with ``scores`` =
  median(sigma) / sigma per keypoint. Limbs: the COCO-17
  skeleton's 19 bone pairs, the 17 rigid ones as ``constraints`` and the two
  ear-shoulder pairs as ``constraints_weak``;
- ``optim_1frame`` / ``optim_scored_1frame`` / ``optim_picked_1frame``: the same on
  the centre frame alone (the information the server's T=1 methods get): no temporal term,
  limb lengths free, so only the robust reprojection term acts.

Everything runs single-threaded: OMP/MKL/OpenBLAS/NUMBA threads = 1, XLA single-thread
flags and ``cv2.setNumThreads(1)`` are set before the imports; the server gets
``RAYON_NUM_THREADS=1``. aniposelib's JIT (jax, numba) is warmed up on the first sample
before anything is timed.

Run from the repository root::

    .venv-anipose/bin/python training/scripts/bench_aniposelib.py              # all samples
    .venv-anipose/bin/python training/scripts/bench_aniposelib.py --samples 20 # quick check

writes ``docs/benchmarks/aniposelib_comparison.json`` and prints Markdown tables.
"""

from __future__ import annotations

import os

# Single thread everywhere, before numpy / scipy / numba / jax / cv2 are imported.
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
}
for _k, _v in THREAD_ENV.items():
    os.environ[_k] = _v

import argparse  # noqa: E402
import importlib.metadata  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_synthetic as bs  # noqa: E402  (also puts training/ on sys.path)

from upose3d_train import camera as cam_mod  # noqa: E402
from upose3d_train.serving import Http, start_server  # noqa: E402

try:
    import cv2  # noqa: E402
    from aniposelib.cameras import Camera, CameraGroup, FisheyeCamera  # noqa: E402
except ImportError as e:  # pragma: no cover - environment problem
    raise SystemExit(f"{e}: run with .venv-anipose/bin/python (see training/requirements-anipose.txt)")

cv2.setNumThreads(1)
try:  # numba warns about its object-mode fallback on aniposelib's jit'ed methods
    from numba.core.errors import NumbaWarning

    warnings.simplefilter("ignore", NumbaWarning)
except ImportError:  # pragma: no cover
    pass

REPO = bs.REPO
DEFAULT_OUTPUT = REPO / "docs" / "benchmarks" / "aniposelib_comparison.json"
SERVER_METHODS = ("dlt", "ransac", "mle", "upose3d", "mle_temporal", "upose3d_temporal")
#: Server methods that get the whole stored clip with the acceleration prior
#: (`options.acceleration_sd`, mm per frame^2; `upose3d eval`'s default, the per-axis RMS
#: acceleration of the validation motions on a draw apart from this set, rounded).
TEMPORAL_METHODS = {"mle_temporal": "mle", "upose3d_temporal": "upose3d"}
ACCELERATION_SD_MM = 3.0
PROJECTION_TOL_PX = 1e-6

#: The COCO-17 skeleton (pycocotools' 19 pairs), by name.
COCO_SKELETON = [
    ("left_ankle", "left_knee"), ("left_knee", "left_hip"), ("right_ankle", "right_knee"),
    ("right_knee", "right_hip"), ("left_hip", "right_hip"), ("left_shoulder", "left_hip"),
    ("right_shoulder", "right_hip"), ("left_shoulder", "right_shoulder"), ("left_shoulder", "left_elbow"),
    ("right_shoulder", "right_elbow"), ("left_elbow", "left_wrist"), ("right_elbow", "right_wrist"),
    ("left_eye", "right_eye"), ("nose", "left_eye"), ("nose", "right_eye"), ("left_eye", "left_ear"),
    ("right_eye", "right_ear"), ("left_ear", "left_shoulder"), ("right_ear", "right_shoulder"),
]  # fmt: skip
#: Pairs of the skeleton that are not one rigid bone: aniposelib's weak constraints.
WEAK_PAIRS = {("left_ear", "left_shoulder"), ("right_ear", "right_shoulder")}

#: anipose's DEFAULT_CONFIG['triangulation'] (anipose/anipose.py; docs "Anipose Configuration File Parameters").
ANIPOSE_CLI = {"scale_smooth": 2, "scale_length": 2, "scale_length_weak": 1,
               "reproj_error_threshold": 5, "n_deriv_smooth": 3}  # fmt: skip
#: CameraGroup.optim_points' own keyword defaults (aniposelib 0.8.0).
OPTIM_LIB_DEFAULTS = {"scale_smooth": 4, "scale_length": 2, "scale_length_weak": 0.5,
                      "reproj_error_threshold": 15, "n_deriv_smooth": 1}  # fmt: skip
#: anipose/aniposelib skip the optimisation with fewer finite 3D init points than this.
MIN_INIT_POINTS = 20

#: aniposelib methods: key -> description; "optim*" also need the ransac result.
ANI_METHODS = {
    "ani.dlt": "CameraGroup.triangulate(undistort=True)",
    "ani.ransac": "CameraGroup.triangulate_ransac() (defaults: min_cams=2; early exit 0.5 px, reject > 200 px), "
                  "called as its body triangulate_possible(points[:, seen, None]) on the points seen by >= 1 view",
    "ani.ransac_t15": "CameraGroup.triangulate_possible(points[:, seen, None], min_cams=2, threshold=15) (early-exit threshold 15 px)",
    "ani.optim": "triangulate_ransac, then optim_points on all 2D points, anipose CLI defaults (the `anipose triangulate` path)",
    "ani.optim_picked": "triangulate_ransac, then optim_points on the ransac-picked 2D points (= triangulate_optim(init_ransac=True)), anipose CLI defaults",
    "ani.optim_libdefaults": "triangulate_ransac, then optim_points on all 2D points with optim_points' keyword defaults",
    "ani.optim_scored": "as ani.optim with scores = median(sigma) / sigma per keypoint",
    "ani.optim_picked_scored": "as ani.optim_picked with scores = median(sigma) / sigma per keypoint",
    "ani.optim_1frame": "as ani.optim on the centre frame alone (T = 1: no temporal term, limb lengths free, so only the robust reprojection term acts)",
    "ani.optim_scored_1frame": "as ani.optim_scored on the centre frame alone",
    "ani.optim_picked_1frame": "as ani.optim_picked on the centre frame alone",
}  # fmt: skip
OPTIM_VARIANTS = {
    "ani.optim": {"points": "all", "params": ANIPOSE_CLI, "scores": False},
    "ani.optim_picked": {"points": "picked", "params": ANIPOSE_CLI, "scores": False},
    "ani.optim_libdefaults": {"points": "all", "params": OPTIM_LIB_DEFAULTS, "scores": False},
    "ani.optim_scored": {"points": "all", "params": ANIPOSE_CLI, "scores": True},
    "ani.optim_picked_scored": {"points": "picked", "params": ANIPOSE_CLI, "scores": True},
}
#: Single-frame variants (the information the server's T=1 methods get): the centre
#: frame's ransac result and 2D only. n_deriv_smooth = 1 because aniposelib sizes its
#: Jacobian with T - n_deriv_smooth rows per joint (negative for T = 1 and 3); with one
#: frame there is no temporal residual at all. anipose's 20-point guard is not applied.
SINGLE_FRAME_VARIANTS = {
    "ani.optim_1frame": {"points": "all", "params": {**ANIPOSE_CLI, "n_deriv_smooth": 1}, "scores": False},
    "ani.optim_scored_1frame": {"points": "all", "params": {**ANIPOSE_CLI, "n_deriv_smooth": 1}, "scores": True},
    "ani.optim_picked_1frame": {"points": "picked", "params": {**ANIPOSE_CLI, "n_deriv_smooth": 1}, "scores": False},
}
#: The pipeline the product claim is tested against, and ours.
ANI_BEST_PATH = "ani.optim"
OURS = "srv.upose3d"
#: Our paths the claim is checked for: per frame (T = the compiler's window) and over the clip.
OURS_CLAIMED = (OURS, "srv.upose3d_temporal", "srv.mle_temporal")


# ---------------------------------------------------------------- cameras


def anipose_group(cameras_json: list[dict]) -> tuple[CameraGroup, list[np.ndarray]]:
    """A CameraGroup of the DESIGN.md cameras, and each camera's K (with skew).

    aniposelib goes through OpenCV (``cv2.projectPoints``/``undistortPoints`` and the
    ``cv2.fisheye`` ones), which take ``rvec``/``tvec`` world->camera as ours
    (``x_cam = R X + t``; rvec = Rodrigues(R)), the same [k1, k2, p1, p2, k3] and
    fisheye [k1..k4], and the same pixel-centre convention, but ignore K's skew
    ``K[0, 1]``. Skew acts after distortion (``u = fx x_d + s y_d + cx``), so it is
    removed exactly by the shear ``u' = u - s (v - cy) / fy`` of every 2D point handed
    to aniposelib, with K' = K without skew (``shear_points``)."""
    cams, Ks = [], []
    for obj in cameras_json:
        cam = cam_mod.camera_from_json(obj)
        K = cam.K.copy()
        K0 = K.copy()
        K0[0, 1] = 0.0
        rvec = cv2.Rodrigues(cam.R)[0].ravel()
        if cam.distortion_model == "fisheye":
            cls, dist = FisheyeCamera, cam.distortion_coefficients.copy()
        elif cam.distortion_model == "opencv":
            if cam.distortion_coefficients.size > 5 and np.any(cam.distortion_coefficients[5:]):
                raise SystemExit("rational OpenCV distortion (k4..k6) is not in aniposelib's Camera")
            cls, dist = Camera, np.zeros(5)
            dist[: min(5, cam.distortion_coefficients.size)] = cam.distortion_coefficients[:5]
        else:
            cls, dist = Camera, np.zeros(5)
        cams.append(cls(matrix=K0, dist=dist, size=(cam.width, cam.height), rvec=rvec, tvec=cam.t.copy(), name=cam.name))
        Ks.append(K)
    return CameraGroup(cams), Ks


def shear_points(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Raw pixels (..., 2) -> the skew-free pixels aniposelib's K' expects."""
    out = p.copy()
    out[..., 0] = p[..., 0] - K[0, 1] * (p[..., 1] - K[1, 2]) / K[1, 1]
    return out


def unshear_points(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    out = p.copy()
    out[..., 0] = p[..., 0] + K[0, 1] * (p[..., 1] - K[1, 2]) / K[1, 1]
    return out


def check_cameras(samples: list[dict]) -> dict:
    """Assert that aniposelib projects every ground-truth point where we do (< 1e-6 px)
    and that its extrinsic matrix is our [R | t]; also measure how far its
    ``cv2.undistortPoints`` (5 fixed iterations by default) is from our undistortion
    on the benchmark's reported keypoints (a diagnostic: that is aniposelib's own)."""
    worst_proj, worst_rt, n_proj = 0.0, 0.0, 0
    und_err = {"none": [], "opencv": [], "fisheye": []}
    for s in samples:
        group, Ks = anipose_group(s["cameras"])
        X = np.asarray(s["joints3d_mm"], dtype=float).reshape(-1, 3)
        for v, (obj, acam, K) in enumerate(zip(s["cameras"], group.cameras, Ks)):
            cam = cam_mod.camera_from_json(obj)
            ours, in_front = cam_mod.project(cam, X)
            theirs = unshear_points(acam.project(X).reshape(-1, 2), K)
            if in_front.any():
                worst_proj = max(worst_proj, float(np.abs(theirs - ours)[in_front].max()))
                n_proj += int(in_front.sum())
            M = acam.get_extrinsics_mat()
            worst_rt = max(worst_rt, float(np.abs(M[:3, :3] - cam.R).max()), float(np.abs(M[:3, 3] - cam.t).max()))
            uv = np.array([k for f in s["frames"] for k in f["views"][v]["keypoints"] if k is not None], dtype=float)
            if len(uv):
                ours_und, converged = cam_mod.undistort_pixels(cam, uv)
                xy_ours = cam_mod.pixels_to_normalized(cam.K, ours_und)
                xy_theirs = acam.undistort_points(shear_points(uv, K).copy()).reshape(-1, 2)
                e = np.linalg.norm((xy_theirs - xy_ours) * cam.K[0, 0], axis=1)[converged]
                und_err[cam.distortion_model].extend(e.tolist())
    if not worst_proj < PROJECTION_TOL_PX:
        raise AssertionError(f"aniposelib projection differs from ours by {worst_proj:.3g} px (limit {PROJECTION_TOL_PX})")
    if not worst_rt < 1e-9:
        raise AssertionError(f"aniposelib extrinsics differ from [R | t] by {worst_rt:.3g}")
    return {
        "projection_max_abs_diff_px": worst_proj,
        "projection_points_checked": n_proj,
        "projection_tolerance_px": PROJECTION_TOL_PX,
        "extrinsics_max_abs_diff": worst_rt,
        "undistortion_vs_ours_px_at_fx": {m: {**bs.stats(e), "over_0.1px": int((np.asarray(e) > 0.1).sum()),
                                                "over_1px": int((np.asarray(e) > 1).sum())} for m, e in und_err.items()},
        "undistortion_note": "reported keypoints our Newton undistortion converges on; aniposelib's cv2.undistortPoints runs its "
                             "default 5 fixed-point iterations (affects its triangulate/ransac; optim_points reprojects with distortion)",
        "skew_handling": "2D points sheared u' = u - s (v - cy) / fy before aniposelib, K without skew (exact)",
    }


# ---------------------------------------------------------------- aniposelib


def clip_arrays(s: dict, joints: list[str], Ks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(V, T, J, 2) sheared raw pixels with NaN for null, and (V, T, J) sigma (geometric mean, NaN)."""
    T, V, J = len(s["frames"]), len(s["cameras"]), len(joints)
    P = np.full((V, T, J, 2), np.nan)
    S = np.full((V, T, J), np.nan)
    for t, f in enumerate(s["frames"]):
        for v, view in enumerate(f["views"]):
            sig = view.get("sigma") or [None] * J
            for j, k in enumerate(view["keypoints"]):
                if k is not None:
                    P[v, t, j] = k
                    if sig[j] is not None:
                        S[v, t, j] = float(np.sqrt(sig[j][0] * sig[j][1]))
    for v, K in enumerate(Ks):
        P[v] = shear_points(P[v], K)
    return P, S


def sigma_scores(P: np.ndarray, S: np.ndarray) -> np.ndarray:
    """aniposelib multiplies each reprojection residual by its score before the robust
    loss: median(sigma) / sigma makes the residuals whitened, rescaled to the clip's
    typical sigma (so reproj_error_threshold keeps its pixel meaning)."""
    have = np.isfinite(P[..., 0])
    ok = have & np.isfinite(S) & (S > 0)
    scores = np.ones(S.shape)
    if ok.any():
        scores[ok] = np.median(S[ok]) / S[ok]
    scores[~have] = 0.0
    return scores


def possible_seen(group: CameraGroup, flat: np.ndarray, **kw):
    """``triangulate_possible`` on the points seen by at least one view.

    aniposelib 0.8.0 raises "Need at least one array to stack" on a point no view
    reports (it triangulates an empty camera subset); for a point seen by one view it
    answers NaN. Leaving the unseen points out (and answering NaN for them) keeps its
    answer on every other point exactly as it is."""
    V, N = flat.shape[:2]
    seen = np.isfinite(flat[..., 0]).any(axis=0)
    out = np.full((N, 3), np.nan)
    p2ds = np.full((V, N, 2), np.nan)
    if seen.any():
        x, _picked, p2, _err = group.triangulate_possible(flat[:, seen, None, :].copy(), **kw)
        out[seen] = x
        p2ds[:, seen] = p2
    return out, p2ds, int((~seen).sum())


def run_anipose(s: dict, joints: list[str], centre: int, constraints, constraints_weak) -> tuple[dict, dict, dict]:
    """All aniposelib paths on one clip: ({method: (T, J, 3)}, {method: seconds}, info)."""
    group, Ks = anipose_group(s["cameras"])
    P, S = clip_arrays(s, joints, Ks)
    V, T, J, _ = P.shape
    flat = P.reshape(V, T * J, 2)
    out, sec, info = {}, {}, {}

    t0 = time.perf_counter()
    x = group.triangulate(flat.copy(), undistort=True)
    sec["ani.dlt"] = time.perf_counter() - t0
    out["ani.dlt"] = np.asarray(x).reshape(T, J, 3)

    t0 = time.perf_counter()
    # = group.triangulate_ransac(flat, undistort=True), which is triangulate_possible(min_cams=2) with its threshold 0.5
    x_r, p2ds, info["unseen_points"] = possible_seen(group, flat, undistort=True, min_cams=2)
    sec["ani.ransac"] = time.perf_counter() - t0
    x_r = np.asarray(x_r).reshape(T, J, 3)
    out["ani.ransac"] = x_r

    t0 = time.perf_counter()
    x_t, *_ = possible_seen(group, flat, undistort=True, min_cams=2, threshold=15)
    sec["ani.ransac_t15"] = time.perf_counter() - t0
    out["ani.ransac_t15"] = np.asarray(x_t).reshape(T, J, 3)

    n_init = int(np.isfinite(x_r[..., 0]).sum())
    info["ransac_finite_points"] = n_init
    scores = sigma_scores(P, S)
    for key, var in OPTIM_VARIANTS.items():
        pts = P if var["points"] == "all" else np.asarray(p2ds).reshape(P.shape)
        t0 = time.perf_counter()
        if n_init < MIN_INIT_POINTS:  # anipose's guard: keep the init
            x_o = x_r.copy()
            info.setdefault("optim_skipped", []).append(key)
        else:
            x_o = group.optim_points(pts.copy(), x_r.copy(), constraints=constraints, constraints_weak=constraints_weak,
                                     scores=scores if var["scores"] else None, **var["params"])  # fmt: skip
        sec[key] = time.perf_counter() - t0
        out[key] = np.asarray(x_o).reshape(T, J, 3)
    # Single frame: ransac is per point, so its centre-frame slice is what it gives on that frame alone.
    c = slice(centre, centre + 1)
    for key, var in SINGLE_FRAME_VARIANTS.items():
        x0 = x_r[c].copy()
        pts = P if var["points"] == "all" else np.asarray(p2ds).reshape(P.shape)
        t0 = time.perf_counter()
        if np.isfinite(x0[..., 0]).any():
            with warnings.catch_warnings():  # "mean of empty slice": no frame differences with T = 1
                warnings.simplefilter("ignore", RuntimeWarning)
                x_o = group.optim_points(pts[:, c].copy(), x0, constraints=constraints, constraints_weak=constraints_weak,
                                         scores=scores[:, c].copy() if var["scores"] else None, **var["params"])  # fmt: skip
        else:
            x_o = x0
        sec[key] = time.perf_counter() - t0
        full = np.full((T, J, 3), np.nan)
        full[centre] = np.asarray(x_o).reshape(J, 3)
        out[key] = full
    return out, sec, info


# ---------------------------------------------------------------- server


def run_server(args, samples, joints, centre, clip_frames):
    """bench_synthetic's request loop: per sample and method the window centred on the
    clip centre; plus the all-T-frames upose3d timing pass."""
    N, J = len(samples), len(joints)
    X = {f"srv.{m}": np.full((N, J, 3), np.nan) for m in SERVER_METHODS}
    timing = {f"srv.{m}": [] for m in SERVER_METHODS}
    client = {f"srv.{m}": [] for m in SERVER_METHODS}
    failed = {f"srv.{m}": 0 for m in SERVER_METHODS}
    clip = {"timing_total_ms": [], "client_ms": [], "failed": 0, "centre_max_abs_diff_mm": 0.0, "centre_null_mismatch": 0}
    tmp = tempfile.TemporaryDirectory(prefix="upose3d-anibench-")
    proc, base, server_log, server_cmd = start_server(args.bin, args.models, Path(tmp.name), args.rayon_threads)
    http = Http(base)
    try:
        ready = bs.wait_ready(http, proc)
        if ready != 200:
            raise RuntimeError(f"/health/ready answered {ready}:\n" + "\n".join(server_log))
        _, models_doc, _, _ = http.call("GET", "/v1/models")
        compilers = [m for m in models_doc.get("models", []) if m.get("metadata", {}).get("kind") == "compiler"]
        window = int(compilers[0]["metadata"].get("details", {}).get("window") or 1) if compilers else 1
        if window > clip_frames:
            raise SystemExit(f"compiler window {window} > the benchmark's {clip_frames} frames")
        lo, hi = centre - window // 2, centre + window // 2 + 1
        score_index = window // 2
        # Warm-up (not scored, not timed): one request per method.
        def request(s: dict, m: str) -> tuple[bytes, int]:
            if m in TEMPORAL_METHODS:
                options = {"method": TEMPORAL_METHODS[m], "acceleration_sd": ACCELERATION_SD_MM}
                return json.dumps({"cameras": s["cameras"], "joints": joints, "frames": s["frames"],
                                   "options": options}).encode(), centre  # fmt: skip
            return json.dumps({"cameras": s["cameras"], "joints": joints, "frames": s["frames"][lo:hi],
                               "options": {"method": m}}).encode(), score_index  # fmt: skip

        for m in SERVER_METHODS:
            http.call("POST", "/v1/triangulate", request(samples[0], m)[0])
        for m in SERVER_METHODS:
            key = f"srv.{m}"
            frames_sent = clip_frames if m in TEMPORAL_METHODS else window
            for n, s in enumerate(samples):
                body, scored = request(s, m)
                status, doc, _, ms = http.call("POST", "/v1/triangulate", body)
                if status != 200 or not isinstance(doc, dict) or len(doc.get("frames", [])) != frames_sent:
                    failed[key] += 1
                    continue
                client[key].append(ms)
                timing[key].append(float(doc.get("timing_ms", {}).get("total", np.nan)))
                for j, p in enumerate(doc["frames"][scored]["keypoints3d"]):
                    if p is not None and len(p) == 3 and all(np.isfinite(p)):
                        X[key][n, j] = p
        # Same-work timing: upose3d on all T frames of the clip in one request.
        for n, s in enumerate(samples):
            body = json.dumps({"cameras": s["cameras"], "joints": joints, "frames": s["frames"],
                               "options": {"method": "upose3d"}}).encode()  # fmt: skip
            status, doc, _, ms = http.call("POST", "/v1/triangulate", body)
            if status != 200 or not isinstance(doc, dict) or len(doc.get("frames", [])) != clip_frames:
                clip["failed"] += 1
                continue
            clip["client_ms"].append(ms)
            clip["timing_total_ms"].append(float(doc.get("timing_ms", {}).get("total", np.nan)))
            for j, p in enumerate(doc["frames"][centre]["keypoints3d"]):
                a = X["srv.upose3d"][n, j]
                if (p is None) != (not np.isfinite(a[0])):
                    clip["centre_null_mismatch"] += 1
                elif p is not None:
                    clip["centre_max_abs_diff_mm"] = max(clip["centre_max_abs_diff_mm"], float(np.abs(np.array(p) - a).max()))
        _, stats_doc, _, _ = http.call("GET", "/v1/stats")
    finally:
        bs.stop_server(proc)
        tmp.cleanup()
    meta = {"server_command": bs.portable_paths(shlex.join(server_cmd)), "window": window,
            "frames_per_request": window, "compiler": compilers[0]["name"] if compilers else None,
            "failed_requests": failed, "server_stats": stats_doc}  # fmt: skip
    return X, timing, client, clip, meta


# ---------------------------------------------------------------- scoring


def score(methods: list[str], X: dict, gt: np.ndarray, groups: dict) -> tuple[dict, np.ndarray]:
    N, J = gt.shape[:2]
    answered = {m: np.isfinite(X[m][..., 0]) for m in methods}
    common = np.ones((N, J), dtype=bool)
    for m in methods:
        common &= answered[m]
    err = {m: np.linalg.norm(X[m] - gt, axis=-1) for m in methods}
    out = {}
    for m in methods:
        pa = np.full((N, J), np.nan)
        for n in range(N):
            sel = common[n]
            if sel.sum() >= 3:
                pa[n, sel] = bs.procrustes_errors(X[m][n, sel], gt[n, sel])
        per_group = {}
        for g, mask in groups.items():
            c = mask & common
            own = mask & answered[m]
            per_group[g] = {
                "joints": int(mask.sum()), "common_joints": int(c.sum()),
                "mpjpe_mm": bs.stats(err[m][c]), "pa_mpjpe_mm": bs.stats(pa[c]),
                "pck50": float((err[m][c] < bs.PCK_THRESHOLD_MM).mean()) if c.any() else None,
                "own_coverage": float(own.sum() / mask.sum()) if mask.any() else None,
                "own_mpjpe_mm": bs.stats(err[m][own]),
            }  # fmt: skip
        out[m] = {
            "mpjpe_mm": bs.stats(err[m][common]),
            "pa_mpjpe_mm": bs.stats(pa[common]),
            "pck50": float((err[m][common] < bs.PCK_THRESHOLD_MM).mean()) if common.any() else None,
            "own_coverage": float(answered[m].mean()),
            "null_joints": int((~answered[m]).sum()),
            "own_mpjpe_mm": bs.stats(err[m][answered[m]]),
            "own_pck50": float((err[m][answered[m]] < bs.PCK_THRESHOLD_MM).mean()) if answered[m].any() else None,
            "per_corruption": per_group,
        }
    return out, common


def timing_summary(per_call_s: list[float], frames_per_call: int) -> dict:
    a = np.asarray(per_call_s, dtype=float)
    return {
        "calls": int(a.size), "frames_per_call": frames_per_call,
        "total_s": float(a.sum()), "per_call_ms": bs.stats(a * 1e3),
        "per_frame_ms_mean": float(a.sum() * 1e3 / (a.size * frames_per_call)) if a.size else None,
        "per_frame_ms_median": float(np.median(a) * 1e3 / frames_per_call) if a.size else None,
    }  # fmt: skip


def versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("aniposelib", "numpy", "scipy", "opencv-contrib-python", "numba", "llvmlite", "jax", "jaxlib", "toml", "pandas"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    out["cv2.__version__"] = cv2.__version__
    return out


# ---------------------------------------------------------------- main


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--samples", type=int, help="score the first N benchmark samples (default: all)")
    p.add_argument("--bench", type=Path, default=bs.DEFAULT_BENCH, help="benchmark file (generated by bench_synthetic if missing)")
    p.add_argument("--models", type=Path, default=Path("models"))
    p.add_argument("--bin", type=Path, default=REPO / "target" / "release" / "upose3d")
    p.add_argument("--rayon-threads", type=int, default=1)
    p.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    argv_used = sys.argv[1:] if argv is None else argv
    command = shlex.join([".venv-anipose/bin/python", "training/scripts/bench_aniposelib.py", *argv_used])
    load_start = os.getloadavg()
    started = time.time()

    # ---- benchmark file (bench_synthetic's)
    generated = False
    if not args.bench.is_file():
        bs.generate(args.bench, bs.DEFAULT_SEED, bs.DEFAULT_SAMPLES, bs.DEFAULT_VIEWS, bs.DEFAULT_CLIP_FRAMES)
        generated = True
    bench_sha = bs.sha256_file(args.bench)
    bench = json.loads(args.bench.read_text())
    if bench.get("format") != bs.BENCH_FORMAT:
        raise SystemExit(f"{args.bench}: not a {bs.BENCH_FORMAT} file")
    gen = bench["generator"]
    samples = bench["samples"][: args.samples] if args.samples else bench["samples"]
    joints = bench["joints"]
    centre = bench["centre_frame"]
    clip_frames = gen["clip_frames"]
    N, J, V = len(samples), len(joints), len(samples[0]["cameras"])
    gt = np.array([s["joints3d_mm"][centre] for s in samples], dtype=float)
    labels = np.array([s["labels"][centre] for s in samples], dtype=np.int64)
    groups = bs.group_masks(labels)
    views_reported = np.array([[[k is not None for k in view["keypoints"]] for view in s["frames"][centre]["views"]]
                               for s in samples]).sum(axis=1)  # fmt: skip
    print(f"{N} samples x {V} views x {J} joints, {clip_frames} frames per clip (centre {centre})", file=sys.stderr)

    # ---- cameras: aniposelib's projection must match ours
    camera_check = check_cameras(samples)
    print(f"camera check: max projection difference {camera_check['projection_max_abs_diff_px']:.2e} px "
          f"over {camera_check['projection_points_checked']} points", file=sys.stderr)  # fmt: skip

    # ---- server
    if not args.bin.exists():
        raise SystemExit(f"{args.bin} missing")
    Xs, srv_timing, srv_client, clip_pass, srv_meta = run_server(args, samples, joints, centre, clip_frames)
    print(f"server done ({time.time() - started:.0f} s); failed {srv_meta['failed_requests']}", file=sys.stderr)

    # ---- aniposelib
    index = {n: i for i, n in enumerate(joints)}
    constraints = [[index[a], index[b]] for a, b in COCO_SKELETON if (a, b) not in WEAK_PAIRS]
    constraints_weak = [[index[a], index[b]] for a, b in COCO_SKELETON if (a, b) in WEAK_PAIRS]
    t0 = time.perf_counter()
    run_anipose(samples[0], joints, centre, constraints, constraints_weak)  # JIT warm-up, discarded
    warmup_s = time.perf_counter() - t0
    Xa = {m: np.full((N, J, 3), np.nan) for m in ANI_METHODS}
    sec = {m: [] for m in ANI_METHODS}
    failures, skipped, unseen = [], {}, 0
    ani_started = time.time()
    for n, s in enumerate(samples):
        try:
            out, t, info = run_anipose(s, joints, centre, constraints, constraints_weak)
        except Exception as e:  # noqa: BLE001 - recorded, reported
            failures.append({"sample": s["id"], "error": f"{type(e).__name__}: {e}"[:500]})
            continue
        for m in ANI_METHODS:
            Xa[m][n] = out[m][centre]
            sec[m].append(t[m])
        unseen += info["unseen_points"]
        for k in info.get("optim_skipped", []):
            skipped[k] = skipped.get(k, 0) + 1
        if (n + 1) % 10 == 0 or n + 1 == N:
            el = time.time() - ani_started
            print(f"aniposelib {n + 1}/{N} ({el:.0f} s, ~{el / (n + 1) * (N - n - 1):.0f} s left)", file=sys.stderr)

    # ---- scoring (common set over every method)
    X = {**Xs, **Xa}
    methods = list(Xs) + list(Xa)
    results, common = score(methods, X, gt, groups)
    for m in Xs:
        sent = clip_frames if m.removeprefix("srv.") in TEMPORAL_METHODS else srv_meta["window"]
        results[m]["timing"] = {
            "frames_per_request": sent,
            "server_total_ms": bs.stats(srv_timing[m]),
            "client_round_trip_ms": bs.stats(srv_client[m]),
            "server_total_s": float(np.nansum(srv_timing[m]) / 1e3),
            "client_total_s": float(np.sum(srv_client[m]) / 1e3),
            "per_frame_ms_mean_server": float(np.nanmean(srv_timing[m]) / sent) if srv_timing[m] else None,
            "per_frame_ms_mean_client": float(np.mean(srv_client[m]) / sent) if srv_client[m] else None,
            "per_frame_ms_median_server": float(np.nanmedian(srv_timing[m]) / sent) if srv_timing[m] else None,
        }  # fmt: skip
        if m.removeprefix("srv.") in TEMPORAL_METHODS:
            results[m]["description"] = (f"{TEMPORAL_METHODS[m.removeprefix('srv.')]} over all {clip_frames} frames in one request, "
                                         f"acceleration_sd {ACCELERATION_SD_MM} mm/frame^2; centre frame scored")  # fmt: skip
        results[m]["failed_requests"] = srv_meta["failed_requests"][m]
    for m in Xa:
        frames = 1 if m in SINGLE_FRAME_VARIANTS else clip_frames
        call = timing_summary(sec[m], frames)
        results[m]["timing"] = {"call": call, "frames_per_call": frames}
        if m in OPTIM_VARIANTS:
            pipe = [a + b for a, b in zip(sec["ani.ransac"], sec[m])]
            results[m]["timing"]["pipeline_ransac_plus_optim"] = timing_summary(pipe, clip_frames)
        elif m in SINGLE_FRAME_VARIANTS:  # ransac's cost on one frame: its clip time / T (it is per point)
            pipe = [a / clip_frames + b for a, b in zip(sec["ani.ransac"], sec[m])]
            results[m]["timing"]["pipeline_ransac_plus_optim"] = timing_summary(pipe, 1)
        results[m]["description"] = ANI_METHODS[m]
    clip_summary = {
        "frames_per_request": clip_frames, "failed": clip_pass["failed"],
        "server_total_ms": bs.stats(clip_pass["timing_total_ms"]), "client_round_trip_ms": bs.stats(clip_pass["client_ms"]),
        "per_frame_ms_mean_server": float(np.nanmean(clip_pass["timing_total_ms"]) / clip_frames) if clip_pass["timing_total_ms"] else None,
        "per_frame_ms_mean_client": float(np.mean(clip_pass["client_ms"]) / clip_frames) if clip_pass["client_ms"] else None,
        "centre_frame_max_abs_diff_mm_vs_window_request": clip_pass["centre_max_abs_diff_mm"],
        "centre_frame_null_mismatches_vs_window_request": clip_pass["centre_null_mismatch"],
    }  # fmt: skip

    def per_frame(m: str, which: str = "server") -> float | None:
        r = results[m]["timing"]
        if m.startswith("srv."):
            return r[f"per_frame_ms_mean_{which}"]
        return r.get("pipeline_ransac_plus_optim", r["call"])["per_frame_ms_mean"]

    # The best aniposelib path by common-set MPJPE, chosen after the fact (in its favour).
    ani_ranked = sorted(Xa, key=lambda m: results[m]["mpjpe_mm"]["mean"] if results[m]["mpjpe_mm"]["mean"] is not None else np.inf)
    best_ani = ani_ranked[0]
    claim = {}
    for ours, ref in [(o, r) for o in OURS_CLAIMED for r in dict.fromkeys([ANI_BEST_PATH, best_ani])]:
        u, a = results[ours], results[ref]
        claim.setdefault(ours, {})[ref] = {
            "mpjpe_mean_ratio_ours_over_theirs": u["mpjpe_mm"]["mean"] / a["mpjpe_mm"]["mean"],
            "mpjpe_median_ratio_ours_over_theirs": u["mpjpe_mm"]["median"] / a["mpjpe_mm"]["median"],
            "pa_mpjpe_mean_ratio": u["pa_mpjpe_mm"]["mean"] / a["pa_mpjpe_mm"]["mean"],
            "pck50_ours_minus_theirs": u["pck50"] - a["pck50"],
            "more_accurate_mean": bool(u["mpjpe_mm"]["mean"] < a["mpjpe_mm"]["mean"]),
            "more_accurate_median": bool(u["mpjpe_mm"]["median"] < a["mpjpe_mm"]["median"]),
            "time_per_frame_ratio_ours_over_theirs": {
                "server_timing_ms_window_requests": per_frame(ours, "server") / per_frame(ref),
                "client_round_trip_window_requests": per_frame(ours, "client") / per_frame(ref),
                "server_timing_ms_whole_clip_requests": (clip_summary["per_frame_ms_mean_server"] or np.nan) / per_frame(ref),
            },
            "theirs_time_per_frame_ms": per_frame(ref),
        }  # fmt: skip

    load_end = os.getloadavg()
    binary = {"path": str(args.bin.relative_to(REPO)) if args.bin.is_relative_to(REPO) else str(args.bin),
              "sha256": bs.sha256_file(args.bin),
              "mtime_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(args.bin.stat().st_mtime))}  # fmt: skip
    doc = {
        "command": command,
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "wall_s": time.time() - started,
        "git_head": bs.git(["rev-parse", "HEAD"]),
        "host": {"machine": platform.machine(), "cpus": os.cpu_count(), "loadavg_start": load_start, "loadavg_end": load_end,
                 "note": "shared 2-core machine (another user's builds may run concurrently): timings are noisy"},  # fmt: skip
        "versions": versions(),
        "threads": {**THREAD_ENV, "cv2.setNumThreads": 1, "server RAYON_NUM_THREADS": str(args.rayon_threads)},
        "server": {**srv_meta, "binary": binary},
        "benchmark": {"file": bs.portable_paths(str(args.bench)), "sha256": bench_sha, "generated_this_run": generated,
                      "seed": gen["seed"], "samples_in_file": len(bench["samples"]), "samples_scored": N,
                      "views": V, "joints": J, "clip_frames": clip_frames, "centre_frame": centre},  # fmt: skip
        "inputs_seen": {
            "server": f"per sample and method one /v1/triangulate with the {srv_meta['window']} frame(s) centred on clip frame {centre} "
                      "(as bench_synthetic.py): DESIGN.md cameras, raw pixels with nulls, sigma; the frame at the clip centre is scored",
            "server_clip_timing_pass": f"upose3d with all {clip_frames} frames in one request (timing; centre frame compared with the scored answer)",
            "aniposelib": f"all {clip_frames} frames of the clip at once (CxTxJx2, null -> NaN), the same raw pixels sheared for skew, "
                          "the same cameras; sigma only as scores in ani.optim_scored*; the clip's centre frame is scored; "
                          "ani.optim*_1frame: the centre frame only",
        },  # fmt: skip
        "choices": {
            "aniposelib_methods": ANI_METHODS,
            "optim_variants": {k: {"points": v["points"], "params": v["params"], "scores": v["scores"]}
                               for k, v in {**OPTIM_VARIANTS, **SINGLE_FRAME_VARIANTS}.items()},
            "single_frame_variants": "ani.optim*_1frame see only the centre frame (as the server's T=1 methods): the clip's ransac "
                                     "result sliced at the centre frame as init (ransac is per point, so identical to running it on "
                                     "that frame); pipeline time = ransac clip time / T + the optim call",
            "constraints": [[a, b] for a, b in COCO_SKELETON if (a, b) not in WEAK_PAIRS],
            "constraints_weak": [[a, b] for a, b in COCO_SKELETON if (a, b) in WEAK_PAIRS],
            "scores": "ani.optim_scored: median(sigma) / sigma with sigma = sqrt(sigma_u sigma_v), median over the clip's reported keypoints; "
                      "1 where sigma is missing; the other variants pass no scores (the anipose CLI passes none either)",
            "optim_guard": f"as anipose: optim_points skipped (ransac result kept) when fewer than {MIN_INIT_POINTS} finite init points",
            "ransac_threshold_15": "triangulate_ransac has no threshold argument; triangulate_possible's threshold (early exit on mean "
                                   "reprojection error) set to 15 px is the closest thing, reported as ani.ransac_t15",
            "optim_output": "optim_points answers every joint (single-view and unseen joints included, after interpolation); no ncams mask is applied",
            "timing": "time.perf_counter around each aniposelib call, per clip; per frame = clip time / T; warm-up on sample 0 excluded; "
                      "server: timing_ms.total per request and client round trip, one warm-up request per method excluded",
            "reference_pipeline": f"{ANI_BEST_PATH}: triangulate_ransac + optim_points as `anipose triangulate` runs it",
        },  # fmt: skip
        "camera_check": camera_check,
        "scoring": {
            "common_set": "centre-frame joints answered (finite) by every method listed; MPJPE, PA-MPJPE, PCK over it",
            "common_joints": int(common.sum()), "scored_joints": N * J,
            "pa_mpjpe": "per sample similarity Procrustes on the common joints (bench_synthetic.procrustes_errors)",
            "pck_threshold_mm": bs.PCK_THRESHOLD_MM,
            "corruption_groups": "bench_synthetic.group_masks: any view's bit at the centre frame; noise_only = none",
            "joints_with_under_2_views_reported": int((views_reported < 2).sum()),
        },  # fmt: skip
        "aniposelib_warmup_s": warmup_s,
        "aniposelib_failures": failures,
        "aniposelib_optim_skipped": skipped,
        "aniposelib_unseen_points_left_out_of_ransac": unseen,
        "methods": results,
        "server_upose3d_whole_clip_requests": clip_summary,
        "best_aniposelib_by_mpjpe": best_ani,
        "aniposelib_ranked_by_mpjpe": ani_ranked,
        "claim_check": claim,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(bs.portable_paths(json.dumps(doc, indent=1)) + "\n")
    pred_path = args.bench.parent / f"{args.output.stem}.predictions.npz"
    np.savez_compressed(pred_path, gt_mm=gt, labels=labels, sample_ids=np.array([s["id"] for s in samples]),
                        joints=np.array(joints), **{f"X_{m}": X[m] for m in methods})  # fmt: skip

    # ---- report
    fmt = bs.fmt
    print(f"`{command}`\n")
    print(f"benchmark sha256 {bench_sha[:16]}…, {N} samples x {V} views, {J} joints; common set {int(common.sum())}/{N * J} joints; "
          f"server window {srv_meta['window']} frame(s), aniposelib {clip_frames} frames per clip\n")  # fmt: skip
    print("| method | MPJPE mm (mean / median) | PA-MPJPE mm | PCK@50 | own coverage | own MPJPE mm | ms / frame |")
    print("|---|---|---|---|---|---|---|")
    for m in methods:
        r = results[m]
        if m.startswith("srv."):
            t = f"{fmt(per_frame(m, 'server'), 2)} server / {fmt(per_frame(m, 'client'), 2)} client"
        elif m in OPTIM_VARIANTS or m in SINGLE_FRAME_VARIANTS:
            t = f"{fmt(r['timing']['call']['per_frame_ms_mean'], 1)} optim, {fmt(per_frame(m), 1)} with ransac"
        else:
            t = fmt(r["timing"]["call"]["per_frame_ms_mean"], 2)
        print(f"| {m} | {fmt(r['mpjpe_mm']['mean'])} / {fmt(r['mpjpe_mm']['median'])} | {fmt(r['pa_mpjpe_mm']['mean'])} "
              f"| {fmt(100 * r['pck50'])} % | {fmt(100 * r['own_coverage'])} % | {fmt(r['own_mpjpe_mm']['mean'])} | {t} |")  # fmt: skip
    print(f"\nupose3d with all {clip_frames} frames per request: {fmt(clip_summary['per_frame_ms_mean_server'], 2)} ms/frame server, "
          f"{fmt(clip_summary['per_frame_ms_mean_client'], 2)} client; centre frame vs scored answer: max diff "
          f"{clip_summary['centre_frame_max_abs_diff_mm_vs_window_request']:.3g} mm, "
          f"{clip_summary['centre_frame_null_mismatches_vs_window_request']} null mismatches\n")  # fmt: skip
    print("MPJPE mm (mean, common set) per corruption type:\n")
    print("| group | joints | common | " + " | ".join(methods) + " |")
    print("|---|---|---|" + "---|" * len(methods))
    for g in groups:
        row = results[methods[0]]["per_corruption"][g]
        print(f"| {g} | {row['joints']} | {row['common_joints']} | "
              + " | ".join(fmt(results[m]["per_corruption"][g]["mpjpe_mm"]["mean"]) for m in methods) + " |")  # fmt: skip
    print()
    for ours, ref, c in [(o, r, c) for o, by_ref in claim.items() for r, c in by_ref.items()]:
        tr = c["time_per_frame_ratio_ours_over_theirs"]
        print(f"- {ours} vs {ref}: MPJPE mean ratio {c['mpjpe_mean_ratio_ours_over_theirs']:.3f}, median ratio "
              f"{c['mpjpe_median_ratio_ours_over_theirs']:.3f}, PCK {100 * c['pck50_ours_minus_theirs']:+.1f} pt; "
              f"time per frame ours/theirs {tr['server_timing_ms_window_requests']:.4f} (server timing), "
              f"{tr['client_round_trip_window_requests']:.4f} (client round trip), "
              f"{tr['server_timing_ms_whole_clip_requests']:.4f} (server, whole-clip requests)")  # fmt: skip
    if failures:
        print(f"\n{len(failures)} aniposelib failures (first): {json.dumps(failures[:3])}")
    print(f"\nwrote {os.path.relpath(args.output, Path.cwd())} and {os.path.relpath(pred_path, Path.cwd())}")
    return 1 if failures or any(srv_meta["failed_requests"].values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
