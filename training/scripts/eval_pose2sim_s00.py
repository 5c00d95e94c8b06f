#!/usr/bin/env python3
"""Triangulate the Pose2Sim S00 balancing trial through the server and score it.

Acceptance check of "Camera geometry" (a real Pose2Sim calibration, registered as a
rig, must triangulate real OpenPose detections with small reprojection errors) and
part of "MLE". The script

1. starts ``upose3d serve`` (or uses ``--url``) and registers the rig with
   ``PUT /v1/rigs/s00?format=pose2sim`` (body: ``Calib_qualisys.toml``);
2. reads the OpenPose BODY_25B detections of every frame of the 4 cameras
   (``pose-associated/``: one person per frame, chosen by Pose2Sim's person
   association; ``pose/`` holds every detected person and is only summarised);
3. POSTs ``/v1/triangulate`` with ``"rig": "s00"`` for each method, ``--batch`` frames
   per request, and checks every request answers 200 with one output per frame;
4. scores each method: reprojection error (the server's, over the views it used, and
   ours, over every valid view, per camera), null joints, distance to Pose2Sim's own
   triangulation (``pose-3d/*.trc``, a pseudo-reference), bone-length stability and the
   server-side ``timing_ms``;
5. writes ``docs/benchmarks/pose2sim_s00_triangulate.json`` (the exact command first)
   and prints Markdown tables.

Beside the plain ``dlt``, ``ransac`` and ``mle`` it runs ``VARIANTS`` (skip them with
``--no-variants``): RANSAC at 30 px, DLT at score 0.3 (Pose2Sim's threshold), ``mle``
with each density, and DLT/MLE on the same calibration imported from ``Calib.qca.txt``
(``?format=qualisys``, in mm: answers must not depend on units). For every ``mle`` run
it checks the answer against the server's own objective: the share of joints returned
bit-identical to the DLT start, and how much a local descent from the answer still
lowers the negative log-likelihood (a converged MLE leaves ~0).

Data: ../shared/data/video/pose2sim-s00 (Pose2Sim demo, BSD-3-Clause). Run from the
repository root (the binary must be built: ``cargo build --release --bin upose3d``)::

    .venv/bin/python training/scripts/eval_pose2sim_s00.py

Python 3.11 standard library + numpy only.

Conventions checked by the script rather than assumed (all reported in the JSON):

* Camera names: the TOML's ``name`` fields are ``cam_01`` .. ``cam_04``; the detection
  folders are ``cam01_json`` .. ``cam04_json``. They are paired by number, and the
  pairing is checked against every other permutation by a local DLT (the chosen one
  must have the smallest reprojection error).
* Frames: detection files are numbered 0000..0099, the TRC's ``Frame#`` 1..100
  (``OrigDataStartFrame`` 0), so TRC frame ``n`` is detection frame ``n - 1``; the
  offsets -2..2 are scored too.
* Axes: Pose2Sim writes the TRC Y-up with ``zup2yup`` (TRC (X, Y, Z) = world (Y, Z, X)),
  so world = (TRC Z, TRC X, TRC Y); every axis permutation is scored too.
* Units: the TRC says ``m``; the rig is in metres (Pose2Sim calibrations are); the
  server answers in the rig's units. Distances are reported in mm.
* Image size: cam01 and cam02 videos are 1080 px wide where the calibration says 1088
  (encoder cropping, origin kept); keypoints are video pixels and are sent unchanged.
"""

from __future__ import annotations

import argparse
import itertools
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
sys.path.insert(0, str(REPO / "training"))
from upose3d_train.serving import Http, start_server, stop_server  # noqa: E402


def portable_paths(text: str) -> str:
    """Results name files relative to the repository (and `../shared`), temp dirs as `<tmp>`."""
    text = text.replace(str(REPO) + "/", "").replace(str(REPO.parent / "shared") + "/", "../shared/")
    return re.sub(r"/tmp/[A-Za-z0-9_.-]+", "<tmp>", text)
DEFAULT_DATA = REPO.parent / "shared" / "data" / "video" / "pose2sim-s00"
TRIAL = "S00_P00_T01_BalancingTrial"
DEFAULT_OUTPUT = REPO / "docs" / "benchmarks" / "pose2sim_s00_triangulate.json"
RIG_ID = "s00"

# OpenPose BODY_25B keypoint order (OpenPose's experimental body_25b model, the order
# Pose2Sim's skeletons.py BODY_25B uses: the trial's Config.toml CUSTOM example
# "reproduces the BODY_25B skeleton" with the same ids) -> canonical name
# (DESIGN.md: COCO-17 + BlazePose-33 names + pelvis, spine, thorax, neck, upper_neck,
# head, head_top). None = no canonical name: not sent.
#   17 "UpperNeck" (Pose2Sim calls it "Neck")  -> upper_neck
#   18 "HeadTop"   (Pose2Sim calls it "Head")  -> head_top
#   19/22 big toe  -> left/right_foot_index (BlazePose's toe-tip landmark)
#   20/23 small toe -> no canonical name (BlazePose has none): dropped
BODY_25B = [
    ("Nose", "nose"),
    ("LEye", "left_eye"),
    ("REye", "right_eye"),
    ("LEar", "left_ear"),
    ("REar", "right_ear"),
    ("LShoulder", "left_shoulder"),
    ("RShoulder", "right_shoulder"),
    ("LElbow", "left_elbow"),
    ("RElbow", "right_elbow"),
    ("LWrist", "left_wrist"),
    ("RWrist", "right_wrist"),
    ("LHip", "left_hip"),
    ("RHip", "right_hip"),
    ("LKnee", "left_knee"),
    ("RKnee", "right_knee"),
    ("LAnkle", "left_ankle"),
    ("RAnkle", "right_ankle"),
    ("UpperNeck", "upper_neck"),
    ("HeadTop", "head_top"),
    ("LBigToe", "left_foot_index"),
    ("LSmallToe", None),
    ("LHeel", "left_heel"),
    ("RBigToe", "right_foot_index"),
    ("RSmallToe", None),
    ("RHeel", "right_heel"),
]
SENT = [(i, canon) for i, (_, canon) in enumerate(BODY_25B) if canon is not None]
JOINTS = [canon for _, canon in SENT]

# Pose2Sim TRC marker names (BODY_25B skeleton) -> canonical name.
TRC_MARKERS = {
    "Nose": "nose",
    "LShoulder": "left_shoulder",
    "RShoulder": "right_shoulder",
    "LElbow": "left_elbow",
    "RElbow": "right_elbow",
    "LWrist": "left_wrist",
    "RWrist": "right_wrist",
    "LHip": "left_hip",
    "RHip": "right_hip",
    "LKnee": "left_knee",
    "RKnee": "right_knee",
    "LAnkle": "left_ankle",
    "RAnkle": "right_ankle",
    "Neck": "upper_neck",  # BODY_25B keypoint 17 (UpperNeck)
    "Head": "head_top",  # BODY_25B keypoint 18 (HeadTop)
    "LBigToe": "left_foot_index",
    "LHeel": "left_heel",
    "RBigToe": "right_foot_index",
    "RHeel": "right_heel",
    # LSmallToe, RSmallToe: not sent (no canonical name)
}

BONES = {
    "left_thigh": ("left_hip", "left_knee"),
    "right_thigh": ("right_hip", "right_knee"),
    "left_shank": ("left_knee", "left_ankle"),
    "right_shank": ("right_knee", "right_ankle"),
    "left_upper_arm": ("left_shoulder", "left_elbow"),
    "right_upper_arm": ("right_shoulder", "right_elbow"),
    "left_forearm": ("left_elbow", "left_wrist"),
    "right_forearm": ("right_elbow", "right_wrist"),
}

# Extra runs beside the plain methods: (label, options). RANSAC's default inlier
# threshold is 15 px, below this trial's per-view disagreement; Pose2Sim itself drops
# keypoints under likelihood 0.3.
VARIANTS = [
    ("ransac_thr30px", {"method": "ransac", "ransac_threshold_px": 30.0}),
    ("dlt_score0.3", {"method": "dlt", "score_threshold": 0.3}),
    ("mle_student", {"method": "mle", "density": "student"}),
    ("mle_laplace", {"method": "mle", "density": "laplace"}),
    ("mle_gaussian", {"method": "mle", "density": "gaussian"}),
    # The same calibration in mm (Calib.qca.txt): results must not depend on units.
    ("dlt_mm_rig", {"method": "dlt", "rig": "s00-qca"}),
    ("mle_mm_rig", {"method": "mle", "rig": "s00-qca"}),
]
# Objective of each `mle` run for the optimality check (None: the server's default,
# found as the explicit run that gives bit-identical output).
MLE_RUNS = {
    "mle": ("dlt", None),
    "mle_student": ("dlt", "student"),
    "mle_laplace": ("dlt", "laplace"),
    "mle_gaussian": ("dlt", "gaussian"),
    "mle_mm_rig": ("dlt_mm_rig", None),
}

# The server's image-branch objective for score-only keypoints, to check that `mle`
# answers a (local) optimum: sigma = SCORE_SIGMA_PX / max(score, MIN_SCORE_FOR_SIGMA)
# (src/triangulate/mle.rs), y = residual / sigma, and per view, up to constants
# (src/density/residual.rs): laplace  sum_axes (sqrt(y^2 + d^2) - d) / b, b = 1/sqrt(2),
# d = 0.1; student  (nu + 2) / 2 * log(1 + |y|^2 / nu), nu = 3; gaussian  |y|^2 / 2.
SCORE_SIGMA_PX = 3.0
MIN_SCORE_FOR_SIGMA = 0.05
LAPLACE_B = 1.0 / np.sqrt(2.0)
LAPLACE_SMOOTHING = 0.1
STUDENT_DOF = 3.0

# world = TRC[:, PERM]: TRC (X, Y, Z) = world (Y, Z, X)  =>  world = (Z, X, Y).
POSE2SIM_TRC_TO_WORLD = (2, 0, 1)
# TRC frame n <-> detection frame n - 1.
POSE2SIM_TRC_OFFSET = 1


# ---------------------------------------------------------------- data loading


def camera_number(name: str) -> int:
    digits = re.findall(r"\d+", name)
    if not digits:
        raise ValueError(f"no camera number in {name!r}")
    return int(digits[-1])


def read_detections(folder: Path) -> tuple[list[str], np.ndarray, dict]:
    """BODY_25B detections: camera folder names and an array [V, T, 25, 3] (u, v, c);
    a frame without a person is all zero."""
    cams = sorted(
        (p for p in folder.iterdir() if p.is_dir() and p.name.endswith("_json")),
        key=lambda p: camera_number(p.name),
    )
    arrays, notes = [], {}
    for cam in cams:
        files = sorted(cam.glob("*.json"), key=lambda p: camera_number(p.stem))
        numbers = [camera_number(p.stem) for p in files]
        if numbers != list(range(numbers[0], numbers[0] + len(numbers))):
            raise ValueError(f"{cam}: frame numbers are not consecutive")
        frames, people_counts, empty = [], [], []
        for path in files:
            doc = json.loads(path.read_text())
            people = [p for p in doc.get("people", []) if p.get("pose_keypoints_2d")]
            people_counts.append(len(doc.get("people", [])))
            if not people:
                empty.append(camera_number(path.stem))
                frames.append(np.zeros((25, 3)))
                continue
            kp = np.asarray(people[0]["pose_keypoints_2d"], dtype=float)
            if kp.size != 75:
                raise ValueError(f"{path}: {kp.size} values, BODY_25B has 75")
            frames.append(kp.reshape(25, 3))
        arrays.append(np.stack(frames))
        notes[cam.name] = {
            "files": len(files),
            "first_frame": numbers[0],
            "people_per_file": sorted(set(people_counts)),
            "frames_without_person": empty,
        }
    return [c.name.removesuffix("_json") for c in cams], np.stack(arrays), notes


def summarize_pose_folder(pose_dir: Path, associated: np.ndarray, cams: list[str]) -> dict:
    """pose/ (every person OpenPose found): people per frame, and whether each
    associated person is one of them unchanged."""
    out = {}
    for v, cam in enumerate(cams):
        files = sorted((pose_dir / f"{cam}_json").glob("*.json"), key=lambda p: camera_number(p.stem))
        counts, matched = [], 0
        for t, path in enumerate(files):
            people = json.loads(path.read_text()).get("people", [])
            counts.append(len(people))
            for p in people:
                kp = np.asarray(p.get("pose_keypoints_2d", []), dtype=float)
                if kp.size == 75 and np.allclose(kp.reshape(25, 3), associated[v, t], atol=1e-3):
                    matched += 1
                    break
        out[cam] = {
            "people_per_frame_min": min(counts),
            "people_per_frame_max": max(counts),
            "associated_person_found_unchanged_in_pose": matched,
            "frames": len(files),
        }
    return out


def read_trc(path: Path) -> dict:
    """A TRC file: units, frame numbers, marker names and positions [T, M, 3]."""
    lines = path.read_text().splitlines()
    header_keys = lines[1].split("\t")
    header_vals = lines[2].split("\t")
    header = dict(zip(header_keys, header_vals))
    names_row = lines[3].split("\t")
    markers = [n.strip() for n in names_row[2:] if n.strip()]
    frames, data = [], []
    for line in lines[5:]:
        if not line.strip():
            continue
        cells = line.split("\t")
        frames.append(int(float(cells[0])))
        values = [float(c) if c.strip() else np.nan for c in cells[2 : 2 + 3 * len(markers)]]
        values += [np.nan] * (3 * len(markers) - len(values))
        data.append(values)
    return {
        "units": header.get("Units", "").strip(),
        "header": header,
        "frames": np.asarray(frames),
        "markers": markers,
        "xyz": np.asarray(data).reshape(len(frames), len(markers), 3),
    }


# ---------------------------------------------------------------- geometry


def rodrigues(r: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


class Cam:
    """A camera of the rig as the server returned it (GET /v1/rigs/{id})."""

    def __init__(self, spec: dict):
        self.name = spec["name"]
        self.width, self.height = spec["width"], spec["height"]
        self.K = np.asarray(spec["K"], dtype=float)
        if spec.get("R") is not None:
            self.R = np.asarray(spec["R"], dtype=float)
        else:
            self.R = rodrigues(np.asarray(spec["rvec"], dtype=float))
        self.t = np.asarray(spec["t"], dtype=float)
        dist = spec.get("distortion") or {"model": "none", "coefficients": []}
        self.model = dist.get("model", "none")
        self.coeffs = list(dist.get("coefficients", []))
        self.units = spec.get("units")

    def project(self, X: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> raw (distorted) pixels [..., 2]; NaN behind."""
        xc = X @ self.R.T + self.t
        z = xc[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            x = np.where(z > 0, xc[..., 0] / z, np.nan)
            y = np.where(z > 0, xc[..., 1] / z, np.nan)
        if self.model == "opencv":
            c = self.coeffs + [0.0] * (8 - len(self.coeffs))
            k1, k2, p1, p2, k3, k4, k5, k6 = c[:8]
            r2 = x * x + y * y
            radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        elif self.model == "none":
            xd, yd = x, y
        else:
            raise ValueError(f"distortion model {self.model!r} not handled by this script")
        K = self.K
        return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)

    def P(self) -> np.ndarray:
        return self.K @ np.hstack([self.R, self.t[:, None]])


def local_dlt_error(cams: list[Cam], kp: np.ndarray, min_score: float = 0.3) -> float:
    """Mean reprojection error (px) of a plain, unweighted, undistorted DLT of every
    joint seen by >= 2 views with score >= min_score. kp: [V, T, J, 3] in camera order."""
    P = np.stack([c.P() for c in cams])  # V,3,4
    V, T, J, _ = kp.shape
    pts = kp.transpose(1, 2, 0, 3).reshape(T * J, V, 3)
    valid = pts[..., 2] >= min_score
    keep = valid.sum(1) >= 2
    pts, valid = pts[keep], valid[keep]
    rows = np.concatenate(
        [
            pts[..., 0:1] * P[None, :, 2, :] - P[None, :, 0, :],
            pts[..., 1:2] * P[None, :, 2, :] - P[None, :, 1, :],
        ],
        axis=1,
    )  # N, 2V, 4
    w = np.concatenate([valid, valid], axis=1)[..., None].astype(float)
    _, _, vt = np.linalg.svd(rows * w)
    Xh = vt[:, -1, :]
    X = Xh[:, :3] / Xh[:, 3:4]
    errs = []
    for v, cam in enumerate(cams):
        uv = cam.project(X)
        e = np.linalg.norm(uv - pts[:, v, :2], axis=1)
        errs.append(e[valid[:, v]])
    e = np.concatenate(errs)
    e = e[np.isfinite(e)]
    return float(np.median(e)) if e.size else float("inf")


# ---------------------------------------------------------------- HTTP


def wait_ready(http: Http, seconds: float = 60) -> int:
    deadline = time.time() + seconds
    status = None
    while time.time() < deadline:
        status, _, _, _ = http.call("GET", "/health/ready")
        if status == 200:
            return status
        time.sleep(0.2)
    return status


# ---------------------------------------------------------------- requests


def view_payload(cam_name: str, frame_kp: np.ndarray) -> dict:
    """One view of one frame: keypoints (null where confidence is 0) and scores."""
    keypoints, scores = [], []
    for i, _ in SENT:
        u, v, c = frame_kp[i]
        if c > 0:
            keypoints.append([float(u), float(v)])
            scores.append(float(c))
        else:
            keypoints.append(None)
            scores.append(None)
    return {"camera": cam_name, "keypoints": keypoints, "scores": scores}


def build_request(method: str, frames: range, kp: np.ndarray, rig_names: list[str]) -> dict:
    return {
        "rig": RIG_ID,
        "joints": JOINTS,
        "frames": [
            {"views": [view_payload(rig_names[v], kp[v, t]) for v in range(len(rig_names))]}
            for t in frames
        ],
        "options": {"method": method},
    }


# ---------------------------------------------------------------- scoring


def stats(x) -> dict:
    x = np.asarray([v for v in x if v is not None and np.isfinite(v)], dtype=float)
    if x.size == 0:
        return {"n": 0, "mean": None, "median": None, "p90": None, "max": None}
    return {
        "n": int(x.size),
        "mean": float(x.mean()),
        "median": float(np.median(x)),
        "p90": float(np.percentile(x, 90)),
        "max": float(x.max()),
    }


def bone_stability(X: np.ndarray, joints: list[str], scale: float) -> dict:
    """std/mean of each bone's length over the frames where both ends exist."""
    out = {}
    for bone, (a, b) in BONES.items():
        if a not in joints or b not in joints:
            continue
        L = np.linalg.norm(X[:, joints.index(a)] - X[:, joints.index(b)], axis=1) * scale
        L = L[np.isfinite(L)]
        out[bone] = {
            "frames": int(L.size),
            "mean_mm": float(L.mean()) if L.size else None,
            "std_mm": float(L.std()) if L.size else None,
            "cv": float(L.std() / L.mean()) if L.size else None,
        }
    return out


def trc_in_detection_frames(trc: dict, T: int, offset: int, perm) -> np.ndarray:
    """TRC positions reordered to [T, len(JOINTS), 3] in world axes (NaN where none)."""
    out = np.full((T, len(JOINTS), 3), np.nan)
    cols = {TRC_MARKERS[m]: i for i, m in enumerate(trc["markers"]) if m in TRC_MARKERS}
    for row, frame in enumerate(trc["frames"]):
        t = int(frame) - offset
        if 0 <= t < T:
            for j, name in enumerate(JOINTS):
                if name in cols:
                    out[t, j] = trc["xyz"][row, cols[name]][list(perm)]
    return out


def score_method(method, responses, kp, cams, trc_world, scale_mm, trc_alt) -> dict:
    T = kp.shape[1]
    J = len(JOINTS)
    X = np.full((T, J, 3), np.nan)
    server_err = np.full((T, J), np.nan)
    used = [[[] for _ in range(J)] for _ in range(T)]
    discounted = [[[] for _ in range(J)] for _ in range(T)]
    cov_count = 0
    t0 = 0
    for resp in responses:
        for frame in resp["frames"]:
            for j in range(J):
                p = frame["keypoints3d"][j]
                if p is not None:
                    X[t0, j] = p
                e = frame["reprojection_error_px"][j]
                if e is not None:
                    server_err[t0, j] = e
                used[t0][j] = frame["views_used"][j]
                if frame.get("views_discounted"):
                    discounted[t0][j] = frame["views_discounted"][j]
                cov = frame.get("covariance")
                if cov and cov[j] is not None:
                    cov_count += 1
            t0 += 1
    # Into the main rig's units (a variant may run on the mm rig).
    X *= {"m": 1000.0, "cm": 10.0, "mm": 1.0}[responses[0]["units"]] / scale_mm
    present = np.isfinite(X[..., 0])
    names = [c.name for c in cams]

    # Our reprojection errors, per camera, over every valid view of the joint.
    per_cam_all, per_cam_used, all_views = {}, {}, []
    err_used_sum = np.zeros((T, J))
    err_used_n = np.zeros((T, J))
    for v, cam in enumerate(cams):
        uv = cam.project(X)  # T, J, 2
        obs = kp[v][:, [i for i, _ in SENT], :]  # T, J, 3
        valid = (obs[..., 2] > 0) & present
        e = np.linalg.norm(uv - obs[..., :2], axis=-1)
        in_used = np.array([[cam.name in used[t][j] for j in range(J)] for t in range(T)])
        all_views.append(e[valid])
        per_cam_all[cam.name] = stats(e[valid])
        per_cam_used[cam.name] = stats(e[valid & in_used])
        m = valid & in_used & np.isfinite(e)
        err_used_sum[m] += e[m]
        err_used_n[m] += 1
        per_cam_all[cam.name]["over_20px"] = int((e[valid] > 20).sum())
        per_cam_all[cam.name]["views_used_count"] = int(in_used.sum())
        per_cam_all[cam.name]["valid_detections"] = int(valid.sum())
    with np.errstate(invalid="ignore"):
        ours_used_mean = np.where(err_used_n > 0, err_used_sum / np.maximum(err_used_n, 1), np.nan)
    both = np.isfinite(ours_used_mean) & np.isfinite(server_err)
    consistency = float(np.max(np.abs(ours_used_mean[both] - server_err[both]))) if both.any() else None

    # Distance to Pose2Sim's TRC.
    d = np.linalg.norm(X - trc_world, axis=-1) * scale_mm  # T, J
    per_joint = {}
    for j, name in enumerate(JOINTS):
        per_joint[name] = {
            "null_fraction": float(1 - present[:, j].mean()),
            "server_reprojection_px": stats(server_err[:, j])["mean"],
            "distance_to_pose2sim_mm": stats(d[:, j]),
        }
    shared = np.isfinite(d)
    alt = {}
    for label, ref in trc_alt.items():
        dd = np.linalg.norm(X - ref, axis=-1) * scale_mm
        alt[label] = stats(dd[np.isfinite(dd)])["mean"]

    views_used_hist = {}
    for t in range(T):
        for j in range(J):
            if present[t, j]:
                k = str(len(used[t][j]))
                views_used_hist[k] = views_used_hist.get(k, 0) + 1
    discounted_count = {n: sum(n in discounted[t][j] for t in range(T) for j in range(J)) for n in names}

    timings = [r["timing_ms"] for r in responses]
    frames_per = [len(r["frames"]) for r in responses]
    per_frame_total = sum(t["total"] for t in timings) / sum(frames_per)
    solver_key = method
    per_frame_solver = sum(t.get(solver_key, float("nan")) for t in timings) / sum(frames_per)
    return {
        "frames_answered": int(t0),
        "joints_answered": int(present.sum()),
        "null_fraction": float(1 - present.mean()),
        "server_reprojection_error_px": stats(server_err[present]),
        "reprojection_error_px_all_valid_views": stats(np.concatenate(all_views)),
        "reprojection_per_camera_all_valid_views": per_cam_all,
        "reprojection_per_camera_views_used": per_cam_used,
        "check_server_vs_local_reprojection_max_abs_px": consistency,
        "distance_to_pose2sim_mm": stats(d[shared]),
        "distance_to_pose2sim_mm_other_trc": alt,
        "per_joint": per_joint,
        "bone_length_stability": bone_stability(X, JOINTS, scale_mm),
        "views_used_histogram": dict(sorted(views_used_hist.items())),
        "views_discounted_count": discounted_count if any(discounted_count.values()) else {},
        "covariances_returned": cov_count,
        "timing_ms_per_frame": {"total": per_frame_total, solver_key: per_frame_solver},
        "timing_ms_per_request": timings,
        "units": responses[0]["units"],
        "warnings": [w for r in responses for w in r.get("warnings", [])],
    }, X


def neg_log_likelihood(cams_obs, P: np.ndarray, density: str) -> float:
    total = 0.0
    for cam, obs, sigma in cams_obs:
        y = (cam.project(P) - obs) / sigma
        if density == "gaussian":
            total += 0.5 * float((y**2).sum())
        elif density == "laplace":
            total += float(((np.sqrt(y**2 + LAPLACE_SMOOTHING**2) - LAPLACE_SMOOTHING) / LAPLACE_B).sum())
        elif density == "student":
            total += 0.5 * (STUDENT_DOF + 2) * float(np.log1p((y**2).sum() / STUDENT_DOF))
        else:
            raise ValueError(density)
    return total


def local_descent(f, P0: np.ndarray, step: float = 0.01, h: float = 1e-7, iters: int = 2000) -> np.ndarray:
    """Normalized-gradient descent with step adaptation; only accepts decreases."""
    P, fP = P0.copy(), f(P0)
    for _ in range(iters):
        g = np.array([(f(P + e * h) - f(P - e * h)) / (2 * h) for e in np.eye(3)])
        n = np.linalg.norm(g)
        if not np.isfinite(n) or n == 0:
            break
        Pn = P - step * g / n
        fn = f(Pn)
        if fn < fP:
            P, fP, step = Pn, fn, step * 1.2
        else:
            step *= 0.5
        if step < 1e-8:
            break
    return P


def mle_optimality(X_mle, X_dlt, kp, cams, density: str, scale_mm: float, sample: int = 40, seed: int = 0) -> dict:
    """Does `mle` answer an optimum of its own objective? Fraction of joints returned
    bit-identical to the DLT init, and, on a sample, how much a local descent from the
    server's point still lowers the objective (nats) and how far it moves (mm)."""
    idx = [i for i, _ in SENT]
    both = np.isfinite(X_mle[..., 0]) & np.isfinite(X_dlt[..., 0])
    identical = both & np.all(X_mle == X_dlt, axis=-1)
    rng = np.random.default_rng(seed)
    cand = np.argwhere(both)
    pick = cand[rng.choice(len(cand), min(sample, len(cand)), replace=False)]
    gains, moves, gains_identical = [], [], []
    for t, j in pick:
        cams_obs = []
        for v, cam in enumerate(cams):
            u, w, c = kp[v, t, idx[j]]
            if c > 0:
                cams_obs.append((cam, np.array([u, w]), SCORE_SIGMA_PX / max(c, MIN_SCORE_FOR_SIGMA)))
        f = lambda P: neg_log_likelihood(cams_obs, P, density)  # noqa: E731
        P0 = X_mle[t, j]
        P = local_descent(f, P0)
        gains.append(f(P0) - f(P))
        moves.append(float(np.linalg.norm(P - P0)) * scale_mm)
        if identical[t, j]:
            gains_identical.append(gains[-1])
    return {
        "objective": density,
        "joints_compared": int(both.sum()),
        "identical_to_dlt": int(identical.sum()),
        "identical_to_dlt_fraction": float(identical.sum() / max(1, both.sum())),
        "sample": len(pick),
        "descent_gain_nats": stats(gains),
        "descent_gain_nats_where_identical": stats(gains_identical),
        "descent_move_mm": stats(moves),
        "sample_fraction_gain_over_0.1_nats": float(np.mean(np.asarray(gains) > 0.1)) if gains else None,
    }


def rig_vs_toml(cams: list, toml_text: str) -> dict:
    """The server's cameras against the TOML read by hand (rvec -> R by Rodrigues)."""
    import tomllib

    doc = tomllib.loads(toml_text)
    worst = {"K": 0.0, "R": 0.0, "t": 0.0, "distortion": 0.0}
    names = []
    for key, table in doc.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        name = table.get("name", key)
        names.append(name)
        cam = next(c for c in cams if c.name == name)
        worst["K"] = max(worst["K"], float(np.abs(cam.K - np.asarray(table["matrix"])).max()))
        worst["R"] = max(worst["R"], float(np.abs(cam.R - rodrigues(np.asarray(table["rotation"]))).max()))
        worst["t"] = max(worst["t"], float(np.abs(cam.t - np.asarray(table["translation"])).max()))
        d = np.asarray(table["distortions"], dtype=float)
        worst["distortion"] = max(worst["distortion"], float(np.abs(np.asarray(cam.coeffs[: d.size]) - d).max()))
    return {"toml_cameras": names, "max_abs_diff": worst,
            "sizes": {c.name: [c.width, c.height] for c in cams}}


# ---------------------------------------------------------------- main


def fmt(x, digits=1):
    return "—" if x is None else f"{x:.{digits}f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="use a running server instead of starting one")
    parser.add_argument("--bin", type=Path, default=REPO / "target/release/upose3d")
    parser.add_argument("--models", type=Path, default=REPO / "tests/fixtures/models")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--detections", default="pose-associated", help="pose-associated or pose")
    parser.add_argument("--trc", default=f"{TRIAL}_0-100.trc", help="file in pose-3d/ used as reference")
    parser.add_argument("--methods", default="dlt,ransac,mle")
    parser.add_argument("--no-variants", action="store_true", help="skip the extra runs (VARIANTS)")
    parser.add_argument("--batch", type=int, default=50, help="frames per request")
    parser.add_argument("--rayon-threads", type=int, default=1, help="RAYON_NUM_THREADS of a started server")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args()

    exe = os.path.relpath(sys.executable, Path.cwd()) if sys.executable else "python3"
    command = shlex.join([exe, os.path.relpath(__file__, Path.cwd()), *sys.argv[1:]])
    trial = args.data / TRIAL
    calib_path = args.data / "Calib_qualisys.toml"

    det_names, kp, det_notes = read_detections(trial / args.detections)
    V, T = kp.shape[:2]
    pose_summary = summarize_pose_folder(trial / "pose", kp, det_names) if args.detections != "pose" else None

    proc, log, server_cmd = None, [], None
    tmp = tempfile.TemporaryDirectory(prefix="upose3d-s00-")
    try:
        if args.url:
            base = args.url
        else:
            proc, base, log, server_cmd = start_server(args.bin, args.models, Path(tmp.name), args.rayon_threads)
        http = Http(base)
        ready = wait_ready(http)

        status, rig, _, _ = http.call(
            "PUT", f"/v1/rigs/{RIG_ID}?format=pose2sim", calib_path.read_bytes(), "application/toml"
        )
        if status not in (200, 201):
            print(f"PUT /v1/rigs/{RIG_ID}?format=pose2sim -> {status}: {json.dumps(rig)}", file=sys.stderr)
            return 1
        put_status = status
        status, rig_get, _, _ = http.call("GET", f"/v1/rigs/{RIG_ID}")
        cams = [Cam(c) for c in rig_get["cameras"]]
        rig_names = [c.name for c in cams]

        # Pair detection folders with rig cameras by number; check every permutation.
        by_number = {camera_number(n): i for i, n in enumerate(rig_names)}
        order = [by_number[camera_number(n)] for n in det_names]  # det v -> rig index
        kp_rig = np.zeros_like(kp)
        for v, r in enumerate(order):
            kp_rig[r] = kp[v]
        perm_errors = {}
        for perm in itertools.permutations(range(V)):
            sub = np.zeros_like(kp)
            for v, r in enumerate(perm):
                sub[r] = kp[v]
            label = ",".join(f"{det_names[v]}->{rig_names[r]}" for v, r in enumerate(perm))
            perm_errors[label] = local_dlt_error(cams, sub)
        chosen = ",".join(f"{det_names[v]}->{rig_names[r]}" for v, r in enumerate(order))
        best = min(perm_errors, key=perm_errors.get)
        ranked = sorted(perm_errors.items(), key=lambda kv: kv[1])
        mapping = {
            "detections_to_rig": {det_names[v]: rig_names[r] for v, r in enumerate(order)},
            "chosen_median_reprojection_px_local_dlt": perm_errors[chosen],
            "best_permutation": best,
            "chosen_is_best": best == chosen,
            "next_best": ranked[1] if ranked[0][0] == chosen else ranked[0],
        }
        kp = kp_rig  # from here on: camera order of the rig

        # The rig as the server read it, against the TOML by hand, and the same
        # calibration imported from Calib.qca.txt (?format=qualisys: mm) as a second rig.
        rig_checks = {"pose2sim_toml": rig_vs_toml(cams, calib_path.read_text())}
        qca = args.data / "Calib.qca.txt"
        qca_ok = False
        if qca.exists():
            st, qdoc, _, _ = http.call(
                "PUT", f"/v1/rigs/{RIG_ID}-qca?format=qualisys", qca.read_bytes(), "application/xml"
            )
            entry = {"rig": f"{RIG_ID}-qca", "put_status": st}
            if st in (200, 201):
                qcams = [Cam(c) for c in http.call("GET", f"/v1/rigs/{RIG_ID}-qca")[1]["cameras"]]
                qscale = {"m": 1000.0, "cm": 10.0, "mm": 1.0}.get(qcams[0].units or "")  # -> mm
                tscale = {"m": 1000.0, "cm": 10.0, "mm": 1.0}.get(cams[0].units or "")
                entry["units"] = qcams[0].units
                entry["names"] = [c.name for c in qcams]
                if [c.name for c in qcams] == rig_names and qscale and tscale:
                    qca_ok = True
                    entry["max_abs_diff_vs_toml"] = {
                        "K": max(float(np.abs(a.K - b.K).max()) for a, b in zip(qcams, cams)),
                        "R": max(float(np.abs(a.R - b.R).max()) for a, b in zip(qcams, cams)),
                        "t_mm": max(float(np.abs(a.t * qscale - b.t * tscale).max()) for a, b in zip(qcams, cams)),
                        "distortion": max(float(np.abs(np.asarray(a.coeffs[:4]) - np.asarray(b.coeffs[:4])).max())
                                          for a, b in zip(qcams, cams)),
                    }
                else:
                    entry["note"] = "camera names or units differ; not compared"
            else:
                entry["response"] = qdoc
            rig_checks["qualisys_qca"] = entry

        units = cams[0].units or "unknown"
        scale_mm = {"m": 1000.0, "cm": 10.0, "mm": 1.0}.get(units)
        trc = read_trc(trial / "pose-3d" / args.trc)
        trc_scale = {"m": 1000.0, "cm": 10.0, "mm": 1.0}[trc["units"]]
        if scale_mm is None:
            raise SystemExit(f"rig units {units!r}: cannot compare to the TRC")
        trc_factor = trc_scale / scale_mm  # TRC -> rig units

        runs = [(m.strip(), {"method": m.strip()}) for m in args.methods.split(",") if m.strip()]
        if not args.no_variants:
            runs += [(l, o) for l, o in VARIANTS if qca_ok or "rig" not in o]
        results, errors, X_by_method = {}, [], {}
        for label, options in runs:
            method = options["method"]
            responses, ok = [], True
            for start in range(0, T, args.batch):
                frames = range(start, min(T, start + args.batch))
                req = build_request(method, frames, kp, rig_names)
                req["options"] = {k: v for k, v in options.items() if k != "rig"}
                req["rig"] = options.get("rig", RIG_ID)
                body = json.dumps(req).encode()
                status, doc, headers, wall = http.call("POST", "/v1/triangulate", body, "application/json")
                good = status == 200 and isinstance(doc, dict) and len(doc.get("frames", [])) == len(frames)
                if not good:
                    ok = False
                    errors.append({
                        "run": label,
                        "options": options,
                        "frames": [frames.start, frames.stop],
                        "status": status,
                        "response": doc,
                        "request_id": headers.get("x-request-id"),
                        "request_bytes": len(body),
                    })
                    break
                doc["_client_wall_ms"] = wall
                responses.append(doc)
            if not ok:
                results[label] = {"frames_answered": sum(len(r["frames"]) for r in responses), "failed": True}
                continue
            # TRC in world axes, rig units; the documented alignment, and alternatives.
            ref = trc_in_detection_frames(trc, T, POSE2SIM_TRC_OFFSET, POSE2SIM_TRC_TO_WORLD) * trc_factor
            alt = {}
            for name in sorted(os.listdir(trial / "pose-3d")):
                if name.endswith(".trc") and name != args.trc:
                    other = read_trc(trial / "pose-3d" / name)
                    f = {"m": 1000.0, "cm": 10.0, "mm": 1.0}[other["units"]] / scale_mm
                    alt[name] = trc_in_detection_frames(other, T, POSE2SIM_TRC_OFFSET, POSE2SIM_TRC_TO_WORLD) * f
            res, X = score_method(method, responses, kp, cams, ref, scale_mm, alt)
            res["client_wall_ms_per_request"] = [r["_client_wall_ms"] for r in responses]
            res["requests"] = len(responses)
            res["options"] = options
            results[label] = res
            X_by_method[label] = X

        # Does `mle` answer the optimum of its own objective?
        mle_check = {}
        default_density = None
        if "mle" in X_by_method:
            for d in ("student", "laplace", "gaussian"):
                other = X_by_method.get(f"mle_{d}")
                if other is not None and np.array_equal(other, X_by_method["mle"], equal_nan=True):
                    default_density = d
        for label, (init, density) in MLE_RUNS.items():
            density = density or default_density
            if label in X_by_method and init in X_by_method and density:
                mle_check[label] = mle_optimality(X_by_method[label], X_by_method[init], kp, cams, density, scale_mm)

        if "dlt_mm_rig" in X_by_method and "dlt" in X_by_method:
            dq = np.linalg.norm(X_by_method["dlt_mm_rig"] - X_by_method["dlt"], axis=-1) * scale_mm
            rig_checks["qualisys_qca"]["dlt_max_distance_to_toml_rig_mm"] = float(np.nanmax(dq))
        if "mle_mm_rig" in X_by_method and "mle" in X_by_method:
            dq = np.linalg.norm(X_by_method["mle_mm_rig"] - X_by_method["mle"], axis=-1) * scale_mm
            rig_checks["qualisys_qca"]["mle_distance_to_toml_rig_mm"] = stats(dq[np.isfinite(dq)])

        # Alignment checks (on the first method that answered): frame offset, axes.
        alignment = {}
        if X_by_method:
            m0 = next(iter(X_by_method))
            X = X_by_method[m0]
            off = {}
            for o in range(-2, 4):
                ref = trc_in_detection_frames(trc, T, o, POSE2SIM_TRC_TO_WORLD) * trc_factor
                dd = np.linalg.norm(X - ref, axis=-1) * scale_mm
                off[str(o)] = float(np.nanmean(dd)) if np.isfinite(dd).any() else None
            axes = {}
            for perm in itertools.permutations(range(3)):
                ref = trc_in_detection_frames(trc, T, POSE2SIM_TRC_OFFSET, perm) * trc_factor
                dd = np.linalg.norm(X - ref, axis=-1) * scale_mm
                axes["world=TRC[" + ",".join("XYZ"[p] for p in perm) + "]"] = float(np.nanmean(dd))
            alignment = {
                "method": m0,
                "trc_frame_minus_detection_frame": POSE2SIM_TRC_OFFSET,
                "mean_distance_mm_by_offset": off,
                "world_from_trc_axes": "world=TRC[Z,X,Y]",
                "mean_distance_mm_by_axes": axes,
            }
            ref = trc_in_detection_frames(trc, T, POSE2SIM_TRC_OFFSET, POSE2SIM_TRC_TO_WORLD) * trc_factor
            alignment["pose2sim_trc_bone_length_stability"] = bone_stability(ref, JOINTS, scale_mm)
            # Pose2Sim's TRC reprojected into our detections, as a yardstick.
            per_cam = {}
            for v, cam in enumerate(cams):
                obs = kp[v][:, [i for i, _ in SENT], :]
                e = np.linalg.norm(cam.project(ref) - obs[..., :2], axis=-1)
                per_cam[cam.name] = stats(e[(obs[..., 2] > 0) & np.isfinite(e)])
            alignment["pose2sim_trc_reprojection_px_per_camera"] = per_cam

        _, models_doc, _, _ = http.call("GET", "/v1/models")
    finally:
        if proc is not None:
            stop_server(proc)
        tmp.cleanup()

    zero_conf = {rig_names[r]: int((kp[r][:, [i for i, _ in SENT], 2] == 0).sum()) for r in range(V)}
    git = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    src_diff = subprocess.run(["git", "diff", "HEAD", "--", "src"], cwd=REPO, capture_output=True).stdout
    dirty = bool(src_diff.strip())
    binary = None
    if not args.url and args.bin.exists():
        import hashlib

        binary = {
            "path": os.path.relpath(args.bin, REPO),
            "sha256": hashlib.sha256(args.bin.read_bytes()).hexdigest(),
            "mtime_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(args.bin.stat().st_mtime)),
        }
    doc = {
        "command": command,
        "server_command": shlex.join(server_cmd) if server_cmd else None,
        "server_url": args.url,
        "rayon_num_threads": None if args.url else args.rayon_threads,
        "git_head": git,
        "src_has_uncommitted_changes": dirty,
        "src_diff_sha256": __import__("hashlib").sha256(src_diff).hexdigest() if dirty else None,
        "server_binary": binary,
        "host": {"machine": platform.machine(), "cpus": os.cpu_count()},
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "data": {
            "folder": str(args.data),
            "calibration": str(calib_path),
            "detections": str(trial / args.detections),
            "reference_trc": str(trial / "pose-3d" / args.trc),
            "licence": "BSD-3-Clause (Pose2Sim demo)",
            "frames": int(T),
            "cameras": rig_names,
            "detection_folders": det_notes,
            "pose_folder_summary": pose_summary,
            "zero_confidence_keypoints_sent_as_null": zero_conf,
            "joints_sent": JOINTS,
            "body25b_to_canonical": {name: canon for name, canon in BODY_25B},
            "trc_marker_to_canonical": TRC_MARKERS,
            "trc_units": trc["units"],
        },
        "rig": {"put_status": put_status, "ready_status": ready, "cameras": rig_get["cameras"]},
        "camera_mapping": mapping,
        "alignment": alignment,
        "batch_frames": args.batch,
        "errors": errors,
        "rig_checks": rig_checks,
        "mle_default_density": default_density,
        "mle_optimality": mle_check,
        "methods": results,
        "models": models_doc,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(portable_paths(json.dumps(doc, indent=1)) + "\n")

    # ---------------- Markdown
    print(f"`{command}`\n")
    print(f"rig `{RIG_ID}`: PUT -> {put_status}, cameras {rig_names}, units {units}; "
          f"mapping {mapping['detections_to_rig']} (best of 24 permutations: {mapping['chosen_is_best']})\n")
    print("| method | frames | null joints | reproj px (server, used views) | reproj px (all valid views) "
          "| to Pose2Sim mm (mean / median) | ms/frame (server total) |")
    print("|---|---|---|---|---|---|---|")
    for m, r in results.items():
        if r.get("failed"):
            print(f"| {m} | FAILED ({r['frames_answered']}) | | | | | |")
            continue
        print(f"| {m} | {r['frames_answered']}/{T} | {100 * r['null_fraction']:.1f} % "
              f"| {fmt(r['server_reprojection_error_px']['mean'], 2)} "
              f"| {fmt(r['reprojection_error_px_all_valid_views']['mean'], 2)} "
              f"| {fmt(r['distance_to_pose2sim_mm']['mean'])} / {fmt(r['distance_to_pose2sim_mm']['median'])} "
              f"| {fmt(r['timing_ms_per_frame']['total'], 3)} |")
    ok = [m for m, r in results.items() if not r.get("failed")]
    if ok:
        print("\nPer camera, mean reprojection px over every valid detection (all valid views):\n")
        print("| method | " + " | ".join(rig_names) + " |")
        print("|---|" + "---|" * len(rig_names))
        for m in ok:
            pc = results[m]["reprojection_per_camera_all_valid_views"]
            print(f"| {m} | " + " | ".join(fmt(pc[c]["mean"], 2) for c in rig_names) + " |")
        if alignment:
            pc = alignment["pose2sim_trc_reprojection_px_per_camera"]
            print("| Pose2Sim TRC | " + " | ".join(fmt(pc[c]["mean"], 2) for c in rig_names) + " |")
        print("\nPer joint, mean distance to Pose2Sim (mm):\n")
        print("| joint | " + " | ".join(ok) + " |")
        print("|---|" + "---|" * len(ok))
        for j in JOINTS:
            print(f"| {j} | " + " | ".join(
                fmt(results[m]["per_joint"][j]["distance_to_pose2sim_mm"]["mean"]) for m in ok) + " |")
        print("\nBone length std/mean (%):\n")
        print("| bone | " + " | ".join(ok) + " | Pose2Sim TRC |")
        print("|---|" + "---|" * (len(ok) + 1))
        for b in BONES:
            ref_cv = alignment.get("pose2sim_trc_bone_length_stability", {}).get(b, {}).get("cv")
            print(f"| {b} | " + " | ".join(
                fmt(100 * results[m]["bone_length_stability"][b]["cv"], 2) for m in ok)
                + f" | {fmt(None if ref_cv is None else 100 * ref_cv, 2)} |")
    if mle_check:
        print("\n`mle` vs its own objective (a local descent from the server's answer, on a sample):\n")
        print(f"(the server's default density, found by comparison: {default_density})\n")
        print("| run | objective | joints returned = DLT init | median nats still to gain "
              "| median move (mm) | sample gaining > 0.1 nats |")
        print("|---|---|---|---|---|---|")
        for label, c in mle_check.items():
            share = 100 * c["identical_to_dlt_fraction"]
            print(f"| {label} | {c['objective']} | {c['identical_to_dlt']}/{c['joints_compared']} ({share:.0f} %) "
                  f"| {fmt(c['descent_gain_nats']['median'], 2)} | {fmt(c['descent_move_mm']['median'], 1)} "
                  f"| {fmt(100 * c['sample_fraction_gain_over_0.1_nats'], 0)} % |")
    if errors:
        print("\nERRORS:")
        for e in errors:
            print(json.dumps(e)[:2000])
    print(f"\nwrote {os.path.relpath(args.output, Path.cwd())}")
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
