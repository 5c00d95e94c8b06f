#!/usr/bin/env python3
"""Does the pose compiler move real detections towards the truth? 2D errors of the
compiler's refined keypoints (mu') against its input detections, on the h36m-dev
Stacked-Hourglass detections of Human3.6M (S1, S5, S6, S7, S8).

Usage (from the repository root)::

    .venv/bin/python training/scripts/eval_compiler_2d_h36m.py --every 24
    .venv/bin/python training/scripts/eval_compiler_2d_h36m.py --checkpoint training/runs/compiler-t9/best.pt \\
        --every 48 --max-windows 20 --input-sigma-px 5

What it does (a diagnostic of the compiler alone, in PyTorch; no server):

* selects 27-frame windows exactly as ``eval_h36m.py`` does (``select_windows``,
  every ``--every``-th from ``--offset``) and undistorts the detections with its H36M
  camera model (``H36mCam``), so the compiler sees pinhole cameras in mm, as the
  server does in the h36m benchmark;
* gives every keypoint the same input sigma, ``--input-sigma-px`` (default 5 px per
  axis: the server's ``DEFAULT_SIGMA_PX`` when no scores are sent, as in the benchmark);
* maps the 12 limb joints to the compiler's joints by name; its other joints (nose,
  eyes, ears) are missing (mask 0), as in the server (``src/compiler/mod.rs``);
* covers each 27-frame window with compiler windows of T frames laid out like the
  server's ``window_plan`` with stride T (T = 9: frames 0-8, 9-17, 18-26; every output
  frame used), builds the point clouds (``upose3d_train.pointcloud``, the server's
  contract) with each of the 4 cameras as reference view, and maps mu', sigma' back
  to undistorted pixels (``mu_px = mu' * scale + centre``);
* the truth: the GT 3D joints projected with the same pinhole cameras (checked
  against the undistorted detections: median error per subject below
  ``GT_CHECK_MAX_PX``, else it stops).

Reported, over keypoints whose input detection is valid (inside the image after
undistortion): per joint and overall, the median / mean error of the input and of
mu' (px, undistorted), and the fraction of keypoints where mu' is closer to the
truth than the input (and the fraction within ``GROSS_PX``); the same restricted to
gross input errors (> ``GROSS_PX``), to middling ones and to small ones
(< ``SMALL_PX``). Calibration of sigma', with ``z = (mu' - gt) / sigma'`` per axis:

* the fraction of ``|z| <= 1.96`` (0.95 if sigma' were a Gaussian standard deviation);
* the fraction of z inside the central 95 % interval (per axis) and inside the 95 %
  highest-density region (2-D) of the density the server actually evaluates,
  ``p(z) ∝ G(z) Q(z)`` (docs/flow.md: learned RealNVP G times the Laplace Q),
  integrated numerically on a grid (``learned_density``): 0.95 each when calibrated.
  The RLE loss is unchanged when sigma grows and G shrinks by the same factor, and Q
  favours a large sigma, so sigma' alone can be far from the spread it means; the
  table also gives sigma' times the learned density's standard deviation.

Keypoints the compiler answers without a valid input are counted apart. Aggregates
only go to ``--out`` (default ``training/.cache/compiler_2d_h36m.json``).

Single-threaded (torch and BLAS threads 1).
"""

from __future__ import annotations

import os

for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_k] = "1"

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import shlex  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

SCRIPTS_DIR = Path(__file__).resolve().parent
sys.path.insert(0, str(SCRIPTS_DIR.parent))  # training/: the upose3d_train package
sys.path.insert(0, str(SCRIPTS_DIR))  # eval_h36m

import eval_h36m as h36m  # noqa: E402
from upose3d_train import compiler as comp  # noqa: E402
from upose3d_train import paths  # noqa: E402
from upose3d_train.camera import Camera  # noqa: E402
from upose3d_train.pointcloud import build_point_clouds  # noqa: E402
from upose3d_train.train import model_from_checkpoint  # noqa: E402

DEFAULT_CHECKPOINT = paths.TRAINING_DIR / "runs" / "compiler-t9" / "best.pt"
DEFAULT_OUT = paths.cache_dir() / "compiler_2d_h36m.json"
#: Input errors above this are "gross", below SMALL_PX "small" (undistorted px).
GROSS_PX = 30.0
SMALL_PX = 10.0
#: Two-sided 95 % interval of a standard normal, per axis.
Z95 = 1.96
#: The GT projection must agree with the detections to this median (px) per subject.
GT_CHECK_MAX_PX = 15.0
#: Grid of the learned residual density: points per axis, first half-width (z units),
#: zoom steps, and the half-width of a zoomed grid in density standard deviations.
DENSITY_GRID = 401
DENSITY_START_HALF_WIDTH = 30.0
DENSITY_ZOOMS = 4
DENSITY_HALF_WIDTH_STDS = 12.0
#: A zoomed grid spans at least this many cells of the previous one (mass in one cell).
DENSITY_MIN_CELLS = 8


# ---------------------------------------------------------------- geometry


def pinhole_camera(cam: h36m.H36mCam) -> Camera:
    """The pinhole camera (mm) that ``eval_h36m`` sends the server for ``cam``."""
    spec = cam.spec()
    return Camera(name=spec["name"], width=spec["width"], height=spec["height"], K=np.asarray(spec["K"]),
                  R=np.asarray(spec["R"]), t=np.asarray(spec["t"]), units="mm")  # fmt: skip


def window_plan(frames: int, window: int) -> tuple[list[int], list[tuple[int, int]]]:
    """The server's ``window_plan`` with stride = window, for ``frames >= window``:
    window starts, and per frame (window index, position in it) where it is most central."""
    last = frames - window
    starts = list(range(0, last + 1, window))
    if starts[-1] != last:
        starts.append(last)
    half = window // 2
    source = []
    for t in range(frames):
        w = min((i for i, s in enumerate(starts) if s <= t < s + window), key=lambda i: abs(t - starts[i] - half))
        source.append((w, t - starts[w]))
    return starts, source


# ---------------------------------------------------------------- one window


def refine_window(model, cameras: list[Camera], kp_und: np.ndarray, sigma_px: float, joint_map: list[int | None]):
    """Compiler answers for one 27-frame window.

    ``kp_und``: (27, V, 12, 2) undistorted pixels (NaN for missing). Returns, in the
    request's 12 joints, ``mu``, ``sigma`` (27, V, 12, 2) undistorted pixels and
    ``valid`` (27, V, 12): the input keypoint was valid for the point clouds.
    """
    n_frames, n_views, n_req, _ = kp_und.shape
    T, J = model.cfg.window, model.cfg.num_joints
    starts, source = window_plan(n_frames, T)
    mapped = [(c, k) for c, k in enumerate(joint_map) if k is not None]
    clouds = []
    for s in starts:
        kp = np.full((T, n_views, J, 2), np.nan)
        for c, k in mapped:
            kp[:, :, c] = kp_und[s : s + T, :, k]
        sig = np.where(np.isfinite(kp), sigma_px, np.nan)
        clouds.append(build_point_clouds(cameras, kp, sig))
    points = torch.from_numpy(np.concatenate([c.points for c in clouds]).astype(np.float32))
    mask = torch.from_numpy(np.concatenate([c.mask for c in clouds]).astype(np.float32))
    with torch.no_grad():
        mu_n, sigma_n = model(points, mask)
    mu_n = mu_n.numpy().astype(np.float64).reshape(len(starts), n_views, T, J, 2)
    sigma_n = sigma_n.numpy().astype(np.float64).reshape(len(starts), n_views, T, J, 2)
    mu = np.full((n_frames, n_views, n_req, 2), np.nan)
    sigma = np.full_like(mu, np.nan)
    valid = np.zeros((n_frames, n_views, n_req), dtype=bool)
    for t, (w, pos) in enumerate(source):
        cl = clouds[w]
        for c, k in mapped:
            mu[t, :, k] = mu_n[w, :, pos, c] * cl.scale[:, None] + cl.centre
            sigma[t, :, k] = sigma_n[w, :, pos, c] * cl.scale[:, None]
            valid[t, :, k] = cl.valid[pos, :, c]
    return mu, sigma, valid


# ---------------------------------------------------------------- statistics


def learned_density(flow) -> dict:
    """The compiler's residual density of the normalized residual z = (x - mu') / sigma':
    ``p(z) ∝ G(z) Q(z)`` (docs/flow.md), on grids that zoom in on its mass.

    Returns per-axis std and central 95 % interval, the log-density (normalized) level
    of the 2-D 95 % highest-density region, the grid mass at the edge, and
    ``log_p(z)`` for arbitrary points.
    """

    def log_unnormalized(z: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            log_g = flow.log_prob(torch.from_numpy(z).double()).numpy()
        return log_g - (np.log(2.0 * comp.LAPLACE_SCALE) + np.abs(z) / comp.LAPLACE_SCALE).sum(-1)

    flow = copy.deepcopy(flow).double()
    half = DENSITY_START_HALF_WIDTH
    for _ in range(DENSITY_ZOOMS):
        g = np.linspace(-half, half, DENSITY_GRID)
        step = g[1] - g[0]
        lp = log_unnormalized(np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2))
        top = lp.max()
        p = np.exp(lp - top)
        P = (p / p.sum()).reshape(DENSITY_GRID, DENSITY_GRID)
        marginals = [P.sum(1), P.sum(0)]
        std = [float(np.sqrt((m * g * g).sum() - (m * g).sum() ** 2)) for m in marginals]
        target = max(DENSITY_HALF_WIDTH_STDS * max(std), DENSITY_MIN_CELLS * step)
        if target > 0.75 * half:
            break
        half = target
    log_mass = float(np.log(p.sum()) + top + 2 * np.log(step))  # of the unnormalized density
    order = np.sort(P.ravel())[::-1]
    level = order[np.searchsorted(np.cumsum(order), 0.95)]
    intervals = []
    for m in marginals:
        c = np.cumsum(m)
        edges = g + step / 2  # c[i]: the mass up to the upper edge of cell i
        intervals.append([float(np.interp(0.025, c, edges)), float(np.interp(0.975, c, edges))])
    edge = float(P[0].sum() + P[-1].sum() + P[1:-1, 0].sum() + P[1:-1, -1].sum())
    return {
        "grid_half_width": float(half),
        "grid_points_per_axis": DENSITY_GRID,
        "edge_mass": edge,
        "std": std,
        "interval95": intervals,
        "hpd95_log_density": float(np.log(level) - 2 * np.log(step)),
        "log_p": lambda z: log_unnormalized(z) - log_mass,
    }


def error_stats(
    e_in: np.ndarray, e_out: np.ndarray, z: np.ndarray, sigma: np.ndarray, density: dict, log_p: np.ndarray
) -> dict:
    """Input / mu' errors (N,) px, per-axis normalized residuals z (N, 2), sigma' (N, 2)
    px, and the normalized log-density of the learned residual density at z (N,)."""
    n = int(e_in.size)
    if n == 0:
        return {"n": 0}
    az = np.abs(z)
    lo, hi = np.asarray(density["interval95"]).T
    std = np.asarray(density["std"])
    return {
        "n": n,
        "input_median_px": float(np.median(e_in)),
        "input_mean_px": float(e_in.mean()),
        "input_p90_px": float(np.percentile(e_in, 90)),
        "refined_median_px": float(np.median(e_out)),
        "refined_mean_px": float(e_out.mean()),
        "refined_p90_px": float(np.percentile(e_out, 90)),
        "refined_closer_fraction": float(np.mean(e_out < e_in)),
        "refined_below_gross_fraction": float(np.mean(e_out <= GROSS_PX)),
        "input_below_gross_fraction": float(np.mean(e_in <= GROSS_PX)),
        "sigma_median_px": float(np.median(sigma)),
        "sigma_effective_median_px": float(np.median(sigma * std)),
        "z_within_1.96_fraction": float(np.mean(az <= Z95)),
        "z_abs_median": float(np.median(az)),
        "z_effective_abs_median": float(np.median(az / std)),
        "density_axis_interval95_fraction": float(np.mean((z >= lo) & (z <= hi))),
        "density_hpd95_fraction": float(np.mean(log_p >= density["hpd95_log_density"])),
    }


def fmt(x, digits=1):
    return "—" if x is None else f"{x:.{digits}f}"


def pct(x):
    return fmt(100 * x)


def table_row(name: str, s: dict) -> str:
    if not s.get("n"):
        return f"| {name} | 0 |" + " — |" * 9
    return (f"| {name} | {s['n']} | {fmt(s['input_median_px'])} / {fmt(s['input_mean_px'])} | "
            f"{fmt(s['refined_median_px'])} / {fmt(s['refined_mean_px'])} | {pct(s['refined_closer_fraction'])} | "
            f"{pct(s['input_below_gross_fraction'])} → {pct(s['refined_below_gross_fraction'])} | "
            f"{pct(s['z_within_1.96_fraction'])} | {pct(s['density_axis_interval95_fraction'])} | "
            f"{pct(s['density_hpd95_fraction'])} | "
            f"{fmt(s['sigma_median_px'])} / {fmt(s['sigma_effective_median_px'])} |")  # fmt: skip


TABLE_HEAD = (
    "| subset | n | input px median / mean | mu' px median / mean | mu' closer % | ≤30 px % input → mu' "
    "| \\|z\\| ≤ 1.96 % (axis) | learned 95 % interval % (axis) | learned 95 % HPD % (2-D) "
    "| sigma' px median / × density std |\n|---|---|---|---|---|---|---|---|---|---|"
)


# ---------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    ap.add_argument("--data", type=Path, default=None,
                    help="the npz (default $UPOSE3D_SHARED/data/h36m-dev/h36m_dev_s1-s8.npz)")
    ap.add_argument("--input-sigma-px", type=float, default=5.0, help="sigma of every input keypoint (px per axis)")
    ap.add_argument("--every", type=int, default=24,
                    help="keep every N-th 27-frame window (counted over all sequences)")
    ap.add_argument("--offset", type=int, default=0, help="which of the N (0..N-1)")
    ap.add_argument("--sequences", type=int, default=None, help="only the first K sequences (file order)")
    ap.add_argument("--max-windows", type=int, default=None, help="stop after this many windows")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    if not (0 <= args.offset < args.every):
        ap.error("--offset must be in 0..every-1")
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)

    data_path = args.data or paths.h36m_dev_file()
    if not data_path.exists():
        print(f"h36m-dev not found at {data_path} (set UPOSE3D_SHARED or --data): skipped", file=sys.stderr)
        return 0
    command = shlex.join([os.path.relpath(sys.executable, Path.cwd()), os.path.relpath(__file__, Path.cwd()),
                          *sys.argv[1:]])
    model, cfg, state = model_from_checkpoint(args.checkpoint)
    joint_map = [h36m.JOINTS.index(n) if n in h36m.JOINTS else None for n in model.cfg.joint_names]
    missing = [n for n in h36m.JOINTS if n not in model.cfg.joint_names]
    if missing:
        raise SystemExit(f"the compiler lacks joints {missing}")
    if model.cfg.window > h36m.WINDOW:
        raise SystemExit(f"compiler window {model.cfg.window} > {h36m.WINDOW} frames")

    data = np.load(data_path)
    if [str(j) for j in data["joints"]] != h36m.MPII:
        raise SystemExit(f"unexpected joint order {list(data['joints'])}")
    sequences = [str(s) for s in data["sequences"]]
    if args.sequences is not None:
        sequences = sequences[: args.sequences]
    windows = h36m.select_windows(data, sequences, args.every, args.offset)
    if args.max_windows is not None:
        windows = windows[: args.max_windows]

    cams_by_subject: dict[str, tuple[list, list[Camera]]] = {}
    gt_check: dict[str, list[float]] = {}
    # Per keypoint (window, frame, view, joint), flattened at the end.
    e_in_all, e_out_all, z_all, sigma_all, valid_all, joint_all = [], [], [], [], [], []
    started = time.time()
    for wi, (seq, f0) in enumerate(windows):
        subject = seq.split("/")[0]
        if subject not in cams_by_subject:
            h_cams = [h36m.H36mCam(data, subject, v) for v in range(h36m.N_VIEWS)]
            cams_by_subject[subject] = (h_cams, [pinhole_camera(c) for c in h_cams])
        h_cams, cameras = cams_by_subject[subject]
        kp = np.asarray(data[seq + "/kp2d"][f0 : f0 + h36m.WINDOW], dtype=float)[:, :, h36m.LIMB_INDEX]  # T,4,12,2
        gt3d = np.asarray(data[seq + "/gt"][f0 : f0 + h36m.WINDOW], dtype=float)[:, h36m.LIMB_INDEX]  # T,12,3
        und = np.empty_like(kp)
        for v, cam in enumerate(h_cams):
            und[:, v], resid = cam.undistort_pixels(kp[:, v])
            if resid > h36m.UNDISTORT_TOL_PX:
                raise RuntimeError(f"undistortion residual {resid:g} px > {h36m.UNDISTORT_TOL_PX:g}")
        gt_px = np.stack([cam.project(gt3d, distort=False) for cam in h_cams], axis=1)  # T,4,12,2 (pinhole)
        mu, sigma, valid = refine_window(model, cameras, und, args.input_sigma_px, joint_map)
        e_in = np.linalg.norm(und - gt_px, axis=-1)
        gt_check.setdefault(subject, []).extend(e_in[valid].tolist())
        e_in_all.append(e_in)
        e_out_all.append(np.linalg.norm(mu - gt_px, axis=-1))
        with np.errstate(invalid="ignore", divide="ignore"):
            z_all.append((mu - gt_px) / sigma)
        sigma_all.append(sigma)
        valid_all.append(valid)
        joint_all.append(np.broadcast_to(np.arange(len(h36m.JOINTS)), valid.shape))
        if (wi + 1) % 25 == 0 or wi + 1 == len(windows):
            print(f"[{wi + 1}/{len(windows)} windows, {time.time() - started:.0f} s]", flush=True)
    elapsed = time.time() - started

    gt_median = {s: float(np.median(v)) for s, v in gt_check.items()}
    bad = {s: m for s, m in gt_median.items() if not m <= GT_CHECK_MAX_PX}
    if bad:
        raise SystemExit(f"GT projection disagrees with the detections (median px per subject): {bad}")

    e_in = np.concatenate([a.ravel() for a in e_in_all])
    e_out = np.concatenate([a.ravel() for a in e_out_all])
    z = np.concatenate([a.reshape(-1, 2) for a in z_all])
    sigma = np.concatenate([a.reshape(-1, 2) for a in sigma_all])
    valid = np.concatenate([a.ravel() for a in valid_all])
    joint = np.concatenate([a.ravel() for a in joint_all])
    answered = np.all(np.isfinite(z), axis=-1) & np.isfinite(e_out)
    if not answered.all():
        raise RuntimeError(f"{int((~answered).sum())} non-finite compiler answers")
    use = valid

    density = learned_density(model.flow)
    log_p = density["log_p"](z)

    def subset(sel: np.ndarray) -> dict:
        return error_stats(e_in[sel], e_out[sel], z[sel], sigma[sel], density, log_p[sel])

    per_joint = {name: subset(use & (joint == j)) for j, name in enumerate(h36m.JOINTS)}
    overall = {
        "all": subset(use),
        f"gross (input > {GROSS_PX:g} px)": subset(use & (e_in > GROSS_PX)),
        f"mid ({SMALL_PX:g}-{GROSS_PX:g} px)": subset(use & (e_in >= SMALL_PX) & (e_in <= GROSS_PX)),
        f"small (input < {SMALL_PX:g} px)": subset(use & (e_in < SMALL_PX)),
    }
    no_input = ~valid
    refined_without_input = None if not no_input.any() else {
        "n": int(no_input.sum()),
        "refined_median_px": float(np.median(e_out[no_input])),
        "refined_mean_px": float(e_out[no_input].mean()),
        "density_hpd95_fraction": float(np.mean(log_p[no_input] >= density["hpd95_log_density"])),
    }  # fmt: skip

    seqs_covered = sorted({s for s, _ in windows})
    doc = {
        "command": command,
        "checkpoint": os.path.relpath(args.checkpoint.resolve(), paths.REPO_ROOT),
        "checkpoint_step": state.get("step"),
        "checkpoint_best": state.get("best"),
        "model": {"window": model.cfg.window, "joints": list(model.cfg.joint_names),
                  "unmapped_joints_masked": [n for n, k in zip(model.cfg.joint_names, joint_map) if k is None]},
        "input_sigma_px": args.input_sigma_px,
        "selection": {
            "window_frames": h36m.WINDOW, "every": args.every, "offset": args.offset,
            "sequences_limit": args.sequences, "max_windows": args.max_windows,
            "windows": len(windows), "frames": len(windows) * h36m.WINDOW,
            "sequences_covered": len(seqs_covered), "subjects": sorted({s.split("/")[0] for s in seqs_covered}),
            "compiler_windows_per_window": len(window_plan(h36m.WINDOW, model.cfg.window)[0]),
            "reference_views": h36m.N_VIEWS,
        },
        "checks": {"gt_projection_median_px_by_subject": gt_median, "keypoints": int(valid.size),
                   "keypoints_without_valid_input": int(no_input.sum())},
        "thresholds_px": {"gross": GROSS_PX, "small": SMALL_PX},
        "calibration": {
            "z": "(mu' - gt) / sigma' per axis",
            "z_within_1.96_fraction": "per-axis |z| <= 1.96 (0.95 if sigma' were a Gaussian std)",
            "density_axis_interval95_fraction": "per-axis z inside the central 95 % interval of the learned "
                                                "density p(z) ∝ G(z) Q(z) (0.95 if calibrated)",
            "density_hpd95_fraction": "z inside the 95 % highest-density region of p(z) (0.95 if calibrated)",
            "sigma_effective_median_px": "sigma' times the learned density's per-axis std",
            "learned_density": {k: v for k, v in density.items() if k != "log_p"},
        },
        "elapsed_s": elapsed,
        "overall": overall,
        "per_joint": per_joint,
        "refined_without_valid_input": refined_without_input,
    }  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")

    print(f"\n{len(windows)} windows x {h36m.WINDOW} frames x {h36m.N_VIEWS} views, checkpoint "
          f"{doc['checkpoint']} (step {doc['checkpoint_step']}, T={model.cfg.window}), input sigma "
          f"{args.input_sigma_px:g} px, {elapsed:.0f} s; wrote {os.path.relpath(args.out, Path.cwd())}")
    print("GT projection vs detections, median px: " + ", ".join(f"{s} {m:.1f}" for s, m in gt_median.items()))
    print("Learned residual density p(z) ∝ G(z) Q(z): per-axis std "
          + ", ".join(f"{v:.3f}" for v in density["std"]) + ", central 95 % intervals "
          + ", ".join(f"[{a:.3f}, {b:.3f}]" for a, b in density["interval95"]) + " (a Gaussian sigma: 1, ±1.96)")
    print("\nPer joint (valid inputs):\n" + TABLE_HEAD)
    for name, s in per_joint.items():
        print(table_row(name, s))
    print("\nOverall:\n" + TABLE_HEAD)
    for name, s in overall.items():
        print(table_row(name, s))
    if refined_without_input:
        r = refined_without_input
        print(f"\nWithout a valid input ({r['n']} keypoints): mu' median {r['refined_median_px']:.1f} px, "
              f"mean {r['refined_mean_px']:.1f} px, in the learned 95 % HPD {pct(r['density_hpd95_fraction'])} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
