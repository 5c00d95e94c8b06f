"""Fit the synthetic 2D corruption to a real detector: Stacked Hourglass on Human3.6M.

Reads ``$UPOSE3D_SHARED/data/h36m-dev/h36m_dev_s1-s8.npz`` (default ``<repo>/../shared``) (S1, S5-S8; 2D detections of 4
cameras with GT 3D; see that folder's README), projects the GT 3D into each camera with
the H36M distortion model and measures the detector's 2D errors against it:

- per joint: error median / p90 / p99 in px and as a fraction of the view's box size
  (largest side of the GT 2D box of the 16 joints, the ``synth.view_box_size``
  definition for a window of one frame), robust per-axis sd (1.4826 MAD, pooled x/y),
  systematic bias, and the heavy-tail shape (p90/median, p99/median against a 2D
  Gaussian's 1.82 and 2.58);
- left/right swaps: a joint is *side-confused* when its detection is within half of
  its distance to its own GT of the opposite-side GT joint (and at least
  ``SWAP_MIN_FRAC`` of the box from its own); a *pair* (e.g. both wrists) is swapped
  when the crossed assignment costs less than half the straight one, on pairs whose
  GT sides are ``DECIDABLE_FRAC`` of the box apart; per view, the set of swapped
  pairs is classified as one of ``synth.SWAP_GROUPS`` (exact match) or "other";
- gross errors: error > ``GROSS_FRAC`` of the box and not side-confused, per joint;
- whole-view failures: at least ``VIEW_FAIL_JOINTS`` of the 16 joints gross.

Then derives a fitted ``CorruptionConfig`` (per-part noise factors, noise level range,
view gain spread, swap probability, outlier rate, bad-view probability), generates
synthetic samples with it on the H36M rigs and GT poses (4 views, window 1) through
``synth.corrupt`` and measures the same statistics on their true vs reported
keypoints. Writes the aggregate report to ``configs/h36m-sh-error-stats.json`` and the
overrides to ``configs/corruption-h36m-sh.json`` (a partial ``TrainConfig``: its
``data.corruption`` / ``data.joint_noise_factor``; ``train.py --overlay`` merges it
into any preset). Only aggregates are written: no H36M data goes into the repo.

Uses every frame of the file (already every 5th frame of the videos) unless
``--stride``. numpy only; run from ``training/``:

    OMP_NUM_THREADS=1 ../.venv/bin/python scripts/fit_corruption_h36m.py
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from upose3d_train import paths, synth  # noqa: E402
from upose3d_train.camera import Camera  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
STATS_OUT = CONFIGS / "h36m-sh-error-stats.json"
PRESET_OUT = CONFIGS / "corruption-h36m-sh.json"

GROSS_FRAC = 0.25  # of the box
SWAP_RATIO = 0.5  # closer to the opposite side's GT than this times its own
SWAP_MIN_FRAC = 0.05  # a side confusion needs at least this error (box fraction)
DECIDABLE_FRAC = 0.05  # a pair's GT sides this far apart (box fraction) to judge a swap
VIEW_FAIL_JOINTS = 8  # of 16 gross = whole-view failure
QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9, 0.95)
#: Radial error quantiles / median of an isotropic 2D Gaussian (Rayleigh).
RAYLEIGH_MEDIAN = np.sqrt(2 * np.log(2))
GAUSS_P90_OVER_MEDIAN = float(np.sqrt(2 * np.log(10)) / RAYLEIGH_MEDIAN)
GAUSS_P99_OVER_MEDIAN = float(np.sqrt(2 * np.log(100)) / RAYLEIGH_MEDIAN)
LIMB_PARTS = ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")
PAIR_NAMES = LIMB_PARTS


# --------------------------------------------------------------------------- data


def h36m_distort_project(X: np.ndarray, R, T, f, c, k, p) -> np.ndarray:
    """GT world points (mm) -> raw pixels with the H36M distortion (README)."""
    Xc = (X - T) @ R.T
    x = Xc[..., :2] / Xc[..., 2:3]
    r2 = (x**2).sum(-1)
    radial = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3
    tan = p[0] * x[..., 1] + p[1] * x[..., 0]
    xd = x * (radial + tan)[..., None] + np.stack([p[1] * r2, p[0] * r2], -1)
    return f * xd + c


def pinhole_project(X, R, T, f, c) -> np.ndarray:
    Xc = (X - T) @ R.T
    return f * Xc[..., :2] / Xc[..., 2:3] + c


def camera_params(d, subject: int, view: int) -> dict:
    return {key: d[f"S{subject}_cam{view}_{key}"] for key in ("R", "T", "f", "c", "k", "p")}


def load_h36m(path: Path, stride: int):
    """Detections, GT pixels (F, 4, 16, 2), GT 3D mm (F, 16, 3), subject per frame, names."""
    d = np.load(path)
    names = tuple(str(n) for n in d["joints"])
    dets, gts, gts_nd, g3, subjects = [], [], [], [], []
    for seq in d["sequences"]:
        subject = int(str(seq).split("/")[0][1:])
        kp = d[f"{seq}/kp2d"][::stride].astype(np.float64)
        X = d[f"{seq}/gt"][::stride].astype(np.float64)
        proj = [h36m_distort_project(X, **camera_params(d, subject, v)) for v in range(4)]
        proj_nd = [pinhole_project(X, *(camera_params(d, subject, v)[k] for k in "RTfc")) for v in range(4)]
        dets.append(kp)
        gts.append(np.stack(proj, axis=1))
        gts_nd.append(np.stack(proj_nd, axis=1))
        g3.append(X)
        subjects.append(np.full(len(X), subject))
    cams = {(s, v): camera_params(d, s, v) for s in (1, 5, 6, 7, 8) for v in range(4)}
    return (np.concatenate(dets), np.concatenate(gts), np.concatenate(gts_nd), np.concatenate(g3),
            np.concatenate(subjects), names, cams)  # fmt: skip


def part_of(name: str) -> str:
    for side in ("left_", "right_"):
        name = name.removeprefix(side)
    return name


# --------------------------------------------------------------------------- statistics


def box_size(gt: np.ndarray) -> np.ndarray:
    """(F, V) largest side of the GT 2D box of all joints."""
    return np.maximum(np.max(gt.max(axis=2) - gt.min(axis=2), axis=-1), 1.0)


def _q(x: np.ndarray, q) -> float:
    return float(np.quantile(x, q)) if x.size else float("nan")


def _robust_sd(residual: np.ndarray) -> float:
    r = residual.reshape(-1)
    return float(1.4826 * np.median(np.abs(r - np.median(r)))) if r.size else float("nan")


def error_stats(det: np.ndarray, gt: np.ndarray, names) -> dict:
    """Statistics of detections ``det`` vs truth ``gt`` (F, V, J, 2); NaN = not reported."""
    names = list(names)
    J = len(names)
    box = box_size(gt)  # (F, V)
    reported = np.all(np.isfinite(det), axis=-1)
    err = np.linalg.norm(det - gt, axis=-1)  # NaN where missing
    frac = err / box[..., None]
    mirror = np.array([names.index(synth.skeleton.mirror_name(n)) for n in names])
    err_mirror = np.linalg.norm(det - gt[:, :, mirror], axis=-1)
    gt_sep = np.linalg.norm(gt - gt[:, :, mirror], axis=-1) / box[..., None]
    with np.errstate(invalid="ignore"):
        confused = (err_mirror < SWAP_RATIO * err) & (frac > SWAP_MIN_FRAC) & (mirror != np.arange(J))
        gross = reported & (frac > GROSS_FRAC) & ~confused
        inlier = reported & (frac <= GROSS_FRAC) & ~confused
    per_joint = {}
    for j, n in enumerate(names):
        r = reported[..., j]
        e, u = err[..., j][r], frac[..., j][r]
        ok = inlier[..., j]
        res = ((det - gt) / box[..., None, None])[..., j, :][ok]
        med = _q(u, 0.5)
        per_joint[n] = {
            "reported_rate": float(r.mean()),
            "median_px": _q(e, 0.5), "p90_px": _q(e, 0.9), "p99_px": _q(e, 0.99),
            "median_frac": med, "p90_frac": _q(u, 0.9), "p99_frac": _q(u, 0.99),
            "robust_sd_frac": _robust_sd(res),
            "robust_sd_px": _robust_sd((det - gt)[..., j, :][ok]),
            "bias_frac": [float(np.median(res[:, 0])), float(np.median(res[:, 1]))] if res.size else [None, None],
            "p90_over_median": _q(u, 0.9) / med, "p99_over_median": _q(u, 0.99) / med,
            "inlier_p90_over_median": _q(frac[..., j][ok], 0.9) / _q(frac[..., j][ok], 0.5),
            "side_confusion_rate": float(confused[..., j][r].mean()) if mirror[j] != j else None,
            "gross_rate": float(gross[..., j][r].mean()),
        }  # fmt: skip
    # pair swaps per view
    pair_idx = [(names.index("left_" + p), names.index("right_" + p)) for p in PAIR_NAMES]
    swapped = np.zeros(box.shape + (len(pair_idx),), dtype=bool)
    decidable = np.zeros_like(swapped)
    for k, (L, Rj) in enumerate(pair_idx):
        straight = err[..., L] + err[..., Rj]
        crossed = err_mirror[..., L] + err_mirror[..., Rj]
        decidable[..., k] = (gt_sep[..., L] > DECIDABLE_FRAC) & reported[..., L] & reported[..., Rj]
        with np.errstate(invalid="ignore"):
            swapped[..., k] = decidable[..., k] & (crossed < SWAP_RATIO * straight)
    groups = {g: {p for p in PAIR_NAMES if b is None or p in b} for g, b in synth.ALL_SWAP_GROUPS.items()}
    order = sorted(groups, key=lambda g: len(groups[g]))
    pattern = np.full(box.shape, "", dtype=object)
    for idx in np.argwhere(swapped.any(-1)):
        s = {PAIR_NAMES[k] for k in np.flatnonzero(swapped[tuple(idx)])}
        dset = {PAIR_NAMES[k] for k in np.flatnonzero(decidable[tuple(idx)])}
        pattern[tuple(idx)] = next((g for g in order if s == groups[g] & dset), "other")
    n_views = box.size
    swap_groups = {g: float(np.sum(pattern == g) / n_views) for g in [*synth.ALL_SWAP_GROUPS, "other"]}
    swap_groups["any"] = float(swapped.any(-1).mean())
    pair_rates = {p: float(swapped[..., k].sum() / max(decidable[..., k].sum(), 1)) for k, p in enumerate(PAIR_NAMES)}
    n_gross = gross.sum(-1)
    failed = n_gross >= VIEW_FAIL_JOINTS
    limb = [j for j, n in enumerate(names) if part_of(n) in LIMB_PARTS]
    u_limb_in = frac[..., limb][inlier[..., limb]]
    with np.errstate(invalid="ignore"):
        import warnings

        with warnings.catch_warnings():  # views with no inlier limb joint: NaN, left out below
            warnings.simplefilter("ignore", RuntimeWarning)
            view_level = np.nanmedian(np.where(inlier[..., limb], frac[..., limb], np.nan), axis=-1)  # (F, V)
    logl = np.log(view_level)
    okf = np.all(np.isfinite(logl), axis=1)
    within = float(np.mean(np.std(logl[okf], axis=1, ddof=1)))
    limb_all = frac[..., limb][reported[..., limb]]
    return {
        "frames": int(box.shape[0]), "views": int(box.shape[1]), "keypoints": int(reported.sum()),
        "box_px": {"median": _q(box, 0.5), "p10": _q(box, 0.1), "p90": _q(box, 0.9)},
        "per_joint": per_joint,
        "limb": {
            "median_frac": _q(limb_all, 0.5), "p90_frac": _q(limb_all, 0.9), "p99_frac": _q(limb_all, 0.99),
            "p90_over_median": _q(limb_all, 0.9) / _q(limb_all, 0.5),
            "p99_over_median": _q(limb_all, 0.99) / _q(limb_all, 0.5),
            "inlier_quantiles_frac": {str(q): _q(u_limb_in, q) for q in QUANTILES},
            "inlier_p90_over_median": _q(u_limb_in, 0.9) / _q(u_limb_in, 0.5),
            "gross_rate": float(gross[..., limb][reported[..., limb]].mean()),
            "side_confusion_rate": float(confused[..., limb][reported[..., limb]].mean()),
            "missing_rate": float(1.0 - reported[..., limb].mean()),
            "view_level_log_sd": float(np.std(logl[np.isfinite(logl)])),
            "view_level_within_frame_log_sd": within,
        },
        "gaussian_reference": {"p90_over_median": GAUSS_P90_OVER_MEDIAN, "p99_over_median": GAUSS_P99_OVER_MEDIAN},
        "swap_rate_per_view": swap_groups,
        "swap_rate_per_pair": pair_rates,
        "view_failure_rate": float(failed.mean()),
        "view_gross_joints_mean": float(n_gross.mean()),
    }  # fmt: skip


# --------------------------------------------------------------------------- fit


def fit_noise_level(target_q: dict, within_sd: float, total_sd: float, factors: np.ndarray, guess: dict, seed: int = 0):
    """(noise_frac, view_noise_log_sd) whose Monte-Carlo inlier error quantiles of the limb
    joints (box fractions) match ``target_q`` and whose per-view level spread (total and
    within a frame) matches; ``factors`` are the limb joints' fitted noise factors and
    ``guess`` the occlusion-guess share/scale the full pipeline adds."""
    rng = np.random.default_rng(seed)
    F, V, J = 3000, 4, len(factors)
    U = rng.uniform(size=(F, 1, 1, 1))
    Zv = rng.normal(size=(F, V, 1, 1))
    A = rng.normal(size=(F, V, J, 2)) * synth.CorruptionConfig.anisotropy_log_sd
    Z = rng.normal(size=(F, V, J, 2))
    occ = rng.random((F, V, J, 1)) < guess["rate"]
    occ_err = rng.normal(size=(F, V, J, 2)) * rng.uniform(*guess["sd_frac"], (F, V, J, 1))
    qs = np.array(QUANTILES)
    tq = np.log(np.array([target_q[str(q)] for q in QUANTILES]))
    best = None
    for lo in np.geomspace(0.001, 0.02, 19):
        for hi in np.geomspace(0.004, 0.08, 19):
            if hi <= lo * 1.05:
                continue
            for vsd in (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4):
                level = np.exp(np.log(lo) + U * np.log(hi / lo) + vsd * Zv + A) * factors[None, None, :, None]
                r = level * Z + np.where(occ, occ_err, 0.0)
                u = np.linalg.norm(r, axis=-1)
                ok = u <= GROSS_FRAC
                sq = np.log(np.quantile(u[ok], qs))
                vl = np.log(np.nanmedian(np.where(ok, u, np.nan), axis=-1))
                w_sd = float(np.mean(np.std(vl, axis=1, ddof=1)))
                t_sd = float(np.std(vl))
                loss = float(np.sum((sq - tq) ** 2) + (w_sd - within_sd) ** 2 + (t_sd - total_sd) ** 2)
                if best is None or loss < best[0]:
                    best = (loss, float(lo), float(hi), vsd, sq, w_sd, t_sd)
    loss, lo, hi, vsd, sq, w_sd, t_sd = best
    return {"noise_frac": [lo, hi], "view_noise_log_sd": vsd, "loss": loss,
            "fit_quantiles": dict(zip(map(str, QUANTILES), np.exp(sq).tolist())),
            "fit_within_sd": w_sd, "fit_total_sd": t_sd}  # fmt: skip


# --------------------------------------------------------------------------- synthetic


def h36m_camera(name: str, p: dict) -> Camera:
    """The H36M camera in metres; distortion as OpenCV's (first order for the tangential)."""
    K = np.array([[p["f"][0], 0, p["c"][0]], [0, p["f"][1], p["c"][1]], [0, 0, 1.0]])
    R = np.asarray(p["R"], dtype=float)
    t = -R @ (np.asarray(p["T"], dtype=float) / 1000.0)
    k, pp = p["k"], p["p"]
    coeffs = np.array([k[0], k[1], pp[0] / 2, pp[1] / 2, k[2]])
    return Camera(name, 1000, 1000, K, R, t, "opencv", coeffs, units="m")


def synthetic(cfg: synth.CorruptionConfig, g3, subjects, cams, names, n: int, seed: int):
    """``n`` windows of one frame: H36M pose and rig, corrupted; (reported, true, labels)."""
    rng = np.random.default_rng(seed)
    rigs = {s: [h36m_camera(f"cam{v}", cams[(s, v)]) for v in range(4)] for s in (1, 5, 6, 7, 8)}
    frames = rng.choice(len(g3), size=n, replace=False)
    rep, tru, lab = [], [], []
    for f in frames:
        joints3d = g3[f][None] / 1000.0
        cameras, truth, obs, _ = synth.corrupt(rng, rigs[int(subjects[f])], joints3d, names, cfg)
        rep.append(np.where(obs.present[..., None], obs.keypoints, np.nan)[0])
        tru.append(truth[0])
        lab.append(obs.labels[0])
    return np.stack(rep), np.stack(tru), np.stack(lab)


def label_rate(labels: np.ndarray, flag: synth.Corruption) -> float:
    return float(np.mean((labels & int(flag)) != 0))


# --------------------------------------------------------------------------- report


def print_joint_table(title: str, real: dict, syn: dict | None = None) -> None:
    print(f"\n{title}")
    head = f"{'joint':16s} {'med px':>7s} {'p90 px':>7s} {'med fr':>7s} {'p90 fr':>7s} {'rsd fr':>7s} {'p90/md':>6s} {'gross':>6s} {'sideconf':>8s}"
    if syn:
        head += f" | {'syn med':>7s} {'syn p90':>7s} {'syn p90/md':>10s} {'syn gross':>9s} {'syn conf':>8s}"
    print(head)
    for n, s in real["per_joint"].items():
        conf = s["side_confusion_rate"]
        line = (f"{n:16s} {s['median_px']:7.1f} {s['p90_px']:7.1f} {s['median_frac']:7.4f} {s['p90_frac']:7.4f} "
                f"{s['robust_sd_frac']:7.4f} {s['p90_over_median']:6.2f} {s['gross_rate']:6.3f} "
                f"{'' if conf is None else f'{conf:.3f}':>8s}")  # fmt: skip
        if syn:
            t = syn["per_joint"][n]
            c2 = t["side_confusion_rate"]
            line += (f" | {t['median_frac']:7.4f} {t['p90_frac']:7.4f} {t['p90_over_median']:10.2f} "
                     f"{t['gross_rate']:9.3f} {'' if c2 is None else f'{c2:.3f}':>8s}")  # fmt: skip
        print(line)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=paths.h36m_dev_file())
    ap.add_argument("--stride", type=int, default=1, help="use every N-th frame of the file")
    ap.add_argument("--synth-samples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)

    det, gt, gt_nd, g3, subjects, names, cams = load_h36m(args.data, args.stride)
    proj_check = {
        "median_px_h36m_distortion": float(np.median(np.linalg.norm(det - gt, axis=-1))),
        "median_px_pinhole": float(np.median(np.linalg.norm(det - gt_nd, axis=-1))),
        "median_signed_px_xy": np.median((det - gt).reshape(-1, 2), axis=0).tolist(),
    }
    print(f"frames {len(det)} (stride {args.stride}); projection check: {proj_check}")
    real = error_stats(det, gt, names)
    print_joint_table("h36m Stacked Hourglass vs GT (box fractions; gross > %.2f box, not side-confused)" % GROSS_FRAC, real)
    print("swap rate per view:", {k: round(v, 4) for k, v in real["swap_rate_per_view"].items()})
    print("swap rate per pair:", {k: round(v, 4) for k, v in real["swap_rate_per_pair"].items()})
    print(f"view failure rate {real['view_failure_rate']:.4f}; limb: "
          + json.dumps({k: v for k, v in real["limb"].items() if not isinstance(v, dict)}))  # fmt: skip

    # ---- fit
    seed_cfg = synth.CorruptionConfig()
    limb_names = [n for n in names if part_of(n) in LIMB_PARTS]
    med = {p: np.mean([real["per_joint"][s + "_" + p]["robust_sd_frac"] for s in ("left", "right")]) for p in LIMB_PARTS}
    seed_mean = np.mean([synth.JOINT_NOISE_FACTOR[p] for p in LIMB_PARTS])
    scale = seed_mean / np.mean(list(med.values()))
    factors = {p: round(float(med[p] * scale), 3) for p in LIMB_PARTS}
    print("\nfitted part noise factors (mean over limb parts kept at the seed's %.3f):" % seed_mean, factors)
    # occlusion guesses: the error scale whose gross errors alone give the gross rate of the
    # parts with the fewest (shoulders, hips); the rest of the gross errors become outliers
    quiet = [n for n in names if part_of(n) in ("shoulder", "hip")]
    real_quiet = float(np.mean([real["per_joint"][n]["gross_rate"] for n in quiet]))
    occ_search = {}
    for frac_ in (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5):
        probe = dataclasses.replace(seed_cfg, swap_probability=0.0, outlier_rate=(0.0, 0.0), bad_view_probability=0.0,
                                    truncation_probability=0.0, occlusion_guess_error_frac=frac_,
                                    joint_noise_factor=tuple(factors.items()))  # fmt: skip
        st = error_stats(*synthetic(probe, g3, subjects, cams, names, 400, args.seed + 1)[:2], names)
        occ_search[frac_] = {p: float(np.mean([st["per_joint"][s + "_" + p]["gross_rate"] for s in ("left", "right")])) for p in LIMB_PARTS}
    quiet_rate = {f_: float(np.mean([v[p] for p in ("shoulder", "hip")])) for f_, v in occ_search.items()}
    occ_frac = min(quiet_rate, key=lambda f_: abs(quiet_rate[f_] - real_quiet))
    print(f"occlusion guess error frac {occ_frac} (shoulder/hip gross real {real_quiet:.4f}, occlusion-only {quiet_rate})")
    probe = dataclasses.replace(seed_cfg, swap_probability=0.0, outlier_rate=(0.0, 0.0), bad_view_probability=0.0,
                                truncation_probability=0.0, occlusion_guess_error_frac=occ_frac)  # fmt: skip
    _, _, lab = synthetic(probe, g3, subjects, cams, names, 400, args.seed + 1)
    guess = {"rate": label_rate(lab, synth.Corruption.OCCLUDED_GUESSED),
             "sd_frac": [occ_frac * r for r in seed_cfg.occlusion_radius_frac]}  # fmt: skip
    fl = np.array([factors[part_of(n)] for n in limb_names])
    noise = fit_noise_level(real["limb"]["inlier_quantiles_frac"], real["limb"]["view_level_within_frame_log_sd"],
                            real["limb"]["view_level_log_sd"], fl, guess, args.seed)  # fmt: skip
    print("fitted noise level:", {k: v for k, v in noise.items() if k != "fit_quantiles"})
    # outliers per part: the gross rate occlusion does not explain, relative to the limb mean
    excess = {p: max(np.mean([real["per_joint"][s + "_" + p]["gross_rate"] for s in ("left", "right")]) - occ_search[occ_frac][p], 0.0)
              for p in LIMB_PARTS}  # fmt: skip
    mean_excess = np.mean(list(excess.values()))
    out_factor = {p: round(float(v / mean_excess), 3) for p, v in excess.items()}
    # swap groups: the measured per-view rates of each pattern (mixed patterns left out)
    swr = real["swap_rate_per_view"]
    total = sum(swr[g] for g in synth.ALL_SWAP_GROUPS)
    swap_w = {g: round(swr[g] / total, 4) for g in synth.ALL_SWAP_GROUPS if swr[g] > 0}

    base = dataclasses.replace(seed_cfg, noise_frac=tuple(noise["noise_frac"]), view_noise_log_sd=noise["view_noise_log_sd"],
                               occlusion_guess_error_frac=occ_frac, joint_noise_factor=tuple(factors.items()),
                               swap_group_weights=tuple(swap_w.items()), outlier_joint_factor=tuple(out_factor.items()))  # fmt: skip
    n_fit = max(args.synth_samples, 500)
    zero = dataclasses.replace(base, swap_probability=0.0, outlier_rate=(0.0, 0.0), bad_view_probability=0.0)
    s0 = error_stats(*synthetic(zero, g3, subjects, cams, names, n_fit, args.seed + 2)[:2], names)
    # one probe per mechanism (each moves the others' statistics too: bad views add gross errors)
    s_swap, s_out, s_bad = (
        error_stats(*synthetic(dataclasses.replace(zero, **change), g3, subjects, cams, names, n_fit, args.seed + 3 + i)[:2], names)
        for i, change in enumerate(({"swap_probability": 0.5}, {"outlier_rate": (0.0, 0.1)}, {"bad_view_probability": 0.5}))
    )  # fmt: skip

    def solve(real_v, v0, v1, x1, lo=0.0):
        slope = (v1 - v0) / x1
        return max(lo, (real_v - v0) / slope) if slope > 0 else lo

    swap_p = solve(swr["any"], s0["swap_rate_per_view"]["any"], s_swap["swap_rate_per_view"]["any"], 0.5)
    bad_p = solve(real["view_failure_rate"], s0["view_failure_rate"], s_bad["view_failure_rate"], 0.5)
    bad_gross = (s_bad["limb"]["gross_rate"] - s0["limb"]["gross_rate"]) * bad_p / 0.5  # gross the bad views add
    out_mean = solve(real["limb"]["gross_rate"] - bad_gross, s0["limb"]["gross_rate"], s_out["limb"]["gross_rate"], 0.05)
    fitted = {
        "noise_frac": [round(x, 5) for x in noise["noise_frac"]],
        "view_noise_log_sd": noise["view_noise_log_sd"],
        "occlusion_guess_error_frac": occ_frac,
        "swap_probability": round(float(swap_p), 4),
        "swap_group_weights": swap_w,
        "outlier_rate": [0.0, round(float(2 * out_mean), 4)],
        "outlier_joint_factor": out_factor,
        "bad_view_probability": round(float(min(bad_p, 1.0)), 4),
    }
    print("fitted corruption overrides:", fitted, "joint_noise_factor:", factors)

    # ---- verify
    final = synth.corruption_config(fitted, factors)
    rep, tru, lab = synthetic(final, g3, subjects, cams, names, args.synth_samples, args.seed + 4)
    syn = error_stats(rep, tru, names)
    syn["labels"] = {c.name: label_rate(lab, c) for c in synth.Corruption if c.value}
    seed_rep, seed_tru, _ = synthetic(seed_cfg, g3, subjects, cams, names, args.synth_samples, args.seed + 4)
    seed_syn = error_stats(seed_rep, seed_tru, names)
    print_joint_table(f"real vs synthetic (fitted, {args.synth_samples} samples x 4 views, H36M rigs and poses)", real, syn)
    rows = [
        ("limb median frac", lambda s: s["limb"]["median_frac"]),
        ("limb p90 frac", lambda s: s["limb"]["p90_frac"]),
        ("limb p99 frac", lambda s: s["limb"]["p99_frac"]),
        ("limb p90/median", lambda s: s["limb"]["p90_over_median"]),
        ("limb p99/median", lambda s: s["limb"]["p99_over_median"]),
        ("limb inlier p90/median", lambda s: s["limb"]["inlier_p90_over_median"]),
        ("limb gross rate", lambda s: s["limb"]["gross_rate"]),
        ("limb side confusion", lambda s: s["limb"]["side_confusion_rate"]),
        ("limb missing rate", lambda s: s["limb"]["missing_rate"]),
        ("view level log sd", lambda s: s["limb"]["view_level_log_sd"]),
        ("  within frame", lambda s: s["limb"]["view_level_within_frame_log_sd"]),
        ("view failure rate", lambda s: s["view_failure_rate"]),
        *[(f"swap/view {g}", (lambda g: lambda s: s["swap_rate_per_view"][g])(g)) for g in [*synth.ALL_SWAP_GROUPS, "other", "any"]],
    ]  # fmt: skip
    print(f"\n{'statistic':26s} {'real':>9s} {'fitted':>9s} {'seed cfg':>9s}")
    comparison = {}
    for label, get in rows:
        comparison[label.strip()] = {"real": get(real), "synthetic_fitted": get(syn), "synthetic_seed": get(seed_syn)}
        print(f"{label:26s} {get(real):9.4f} {get(syn):9.4f} {get(seed_syn):9.4f}")

    report = {
        "source": "h36m-dev (S1,S5-S8, Stacked Hourglass fine-tuned on H36M), aggregates only",
        "frames_used": f"every {args.stride} frame(s) of the file (10 fps)",
        "definitions": {
            "box": "largest side of the GT 2D box of the 16 joints, per frame and view",
            "gross": f"error > {GROSS_FRAC} box and not side-confused",
            "side_confused": f"detection closer than {SWAP_RATIO} x own-GT distance to the opposite GT and error > {SWAP_MIN_FRAC} box",
            "pair_swap": f"crossed assignment < {SWAP_RATIO} x straight, GT sides > {DECIDABLE_FRAC} box apart",
            "swap_group": "set of swapped pairs of a view equal to a synth.SWAP_GROUPS group restricted to decidable pairs, else 'other'",
            "view_failure": f">= {VIEW_FAIL_JOINTS} of 16 joints gross",
            "robust_sd_frac": "1.4826 MAD of the per-axis residual (box fraction) of inliers",
        },
        "projection_check": proj_check,
        "real": real,
        "fit": {"joint_noise_factor": factors, "noise": noise, "occlusion_guess": guess, "occlusion_search_gross": occ_search,
                "corruption": fitted},
        "synthetic_fitted": syn,
        "synthetic_seed": seed_syn,
        "synthetic_setup": f"{args.synth_samples} samples, window 1, the 4 H36M cameras of the frame's subject, GT poses",
        "comparison": comparison,
    }
    if not args.no_write:
        STATS_OUT.write_text(json.dumps(report, indent=1) + "\n")
        preset = {"data": {"corruption": fitted, "joint_noise_factor": factors}}
        PRESET_OUT.write_text(json.dumps(preset, indent=2) + "\n")
        print(f"\nwrote {STATS_OUT} and {PRESET_OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
