"""Real vs synthetic 2D error structure: Stacked Hourglass on h36m-dev against ``synth.corrupt``.

An analysis of the gap between the synthetic corruption the compiler is trained on and
the errors of a real detector. Reads ``$UPOSE3D_SHARED/data/h36m-dev/h36m_dev_s1-s8.npz``
(S1, S5-S8; 4 views; see that folder's README), cuts every sequence into consecutive,
non-overlapping windows of ``--window`` frames (10 fps) and measures, on the 12 limb
joints (the joints the h36m benchmark scores), the error ``detection - projected GT``
in raw pixels:

- per joint: error quantiles 50 / 90 / 99 % (px), gross rates (> 30 px, > 60 px);
- left/right: per keypoint *side confusion* (closer to the mirror joint's GT than half
  its distance to its own, and > ``SWAP_MIN_PX`` off) and per view-frame *pair swaps*
  (crossed assignment of a left/right pair < half the straight one, GT sides
  > ``SWAP_MIN_PX`` apart);
- whole-view failures: view-frames with at least ``VIEW_FAIL_JOINTS`` of the 12 limb
  joints > 30 px (and > 60 px), with the rate expected if gross errors of the joints
  were independent (Poisson-binomial of the per-joint rates);
- temporal structure within windows, lags 1 and 4 (frames): the pooled correlation of
  the 2D error vectors ``sum e_t . e_t+k / sqrt(sum |e_t|^2 sum |e_t+k|^2)`` over all
  pairs, over inlier pairs (both <= 30 px), and over inlier pairs after removing each
  (subject, view, joint)'s mean error; persistence of gross errors and side confusions
  ``P(event at t+k | event at t)``;
- cross-view structure per joint and frame (all 4 views reported): the share of the
  error energy that one common 3D displacement explains (least squares through the
  projection Jacobians of the 4 cameras; independent isotropic errors give 3/8), its
  size in mm, the co-occurrence of gross errors across views (lift
  ``P(g_i, g_j) / P(g_i) P(g_j)``, ``P(>= 2 views gross | >= 1)``);
- joint-definition offsets: the common 3D displacement in a body frame (pelvis origin,
  x = right -> left hip, z = pelvis -> thorax, y = x cross z = forward), its mean per joint, the spread
  of window means around it, and the share of the inlier 2D error energy the per-joint
  mean offset alone explains;
- input sigma: the synthetic reported sigma against the true error (rank correlation,
  share of gross errors whose sigma is < 10 px); the benchmark sends none, so the server
  gives every real keypoint ``DEFAULT_SIGMA_PX`` = 5 px.

The synthetic side uses the toolkit's own corruption, ``synth.corrupt``, on the same
material: the H36M GT 3D windows (metres) in the subject's 4 H36M cameras
(``fit_corruption_h36m.h36m_camera``), with the corruption mix the shipped compiler was
trained with (``configs/compiler-t9.json`` ``data``; ``--config`` for another), and is
measured against its own true projections. Only the corruption differs from the real
side; the random rigs, fps and mocap of training are not part of the comparison.

Prints the tables; ``--out`` (default ``training/.cache/corruption_gap_h36m.json``,
git-ignored) gets the aggregates only. numpy only, single-threaded; run from ``training/``:

    OMP_NUM_THREADS=1 ../.venv/bin/python scripts/compare_corruption_h36m.py
"""

from __future__ import annotations

import os

for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import fit_corruption_h36m as fc  # noqa: E402
from upose3d_train import paths, synth  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_CONFIG = CONFIGS / "compiler-t9.json"
DEFAULT_OUT = paths.cache_dir() / "corruption_gap_h36m.json"

GROSS_PX = (30.0, 60.0)
SWAP_RATIO = 0.5
SWAP_MIN_PX = 15.0  # ~0.05 of the median H36M box (310 px), as fit_corruption_h36m
VIEW_FAIL_JOINTS = 7  # of the 12 limb joints: "most joints"
LAGS = (1, 2, 4, 8)
SIGMA_SMALL_PX = 10.0
SERVER_DEFAULT_SIGMA_PX = 5.0
JAC_STEP_MM = 1.0
LIMB_PARTS = ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")
SUBJECTS = (1, 5, 6, 7, 8)
H36M_WINDOW_FPS = 10.0  # the windows' frame rate (the per-0.1 s persistences of synth)


# --------------------------------------------------------------------------- data


def load_windows(path: Path, window: int, every: int):
    """Real windows: det, gt2d (N, T, 4, 16, 2) px; gt3d (N, T, 16, 3) mm; subject (N,)."""
    d = np.load(path)
    names = tuple(str(n) for n in d["joints"])
    cams = {(s, v): fc.camera_params(d, s, v) for s in SUBJECTS for v in range(4)}
    det, gt2, gt3, subj = [], [], [], []
    k = 0
    for seq in d["sequences"]:
        s = int(str(seq).split("/")[0][1:])
        kp = d[f"{seq}/kp2d"].astype(np.float64)
        X = d[f"{seq}/gt"].astype(np.float64)
        n_win = len(X) // window
        keep = [w for w in range(n_win) if (k + w) % every == 0]
        k += n_win
        if not keep:
            continue
        idx = (np.asarray(keep)[:, None] * window + np.arange(window)[None]).reshape(-1)
        Xs, kps = X[idx], kp[idx]
        proj = np.stack([fc.h36m_distort_project(Xs, **cams[(s, v)]) for v in range(4)], axis=1)
        det.append(kps.reshape(len(keep), window, 4, 16, 2))
        gt2.append(proj.reshape(len(keep), window, 4, 16, 2))
        gt3.append(Xs.reshape(len(keep), window, 16, 3))
        subj.append(np.full(len(keep), s))
    return np.concatenate(det), np.concatenate(gt2), np.concatenate(gt3), np.concatenate(subj), names, cams


def load_corruption(config: Path) -> synth.CorruptionConfig:
    data = json.loads(config.read_text())["data"]
    return synth.corruption_config(data.get("corruption") or {}, data.get("joint_noise_factor") or {})


def synthetic_windows(cfg: synth.CorruptionConfig, gt3, subj, cams, names, n: int, seed: int):
    """``synth.corrupt`` on ``n`` of the real GT windows in their H36M rigs:
    reported (NaN = not reported), truth, sigma, labels (N, T, 4, 16, ...), and the windows used."""
    rng = np.random.default_rng(seed)
    rigs = {s: [fc.h36m_camera(f"cam{v}", cams[(s, v)]) for v in range(4)] for s in SUBJECTS}
    pick = np.sort(rng.choice(len(gt3), size=min(n, len(gt3)), replace=False))
    rep, tru, sig, lab, box_ratio = [], [], [], [], []
    for w in pick:
        joints3d = gt3[w] / 1000.0
        _, truth, obs, _ = synth.corrupt(rng, rigs[int(subj[w])], joints3d, names, cfg, fps=H36M_WINDOW_FPS)
        rep.append(np.where(obs.present[..., None], obs.keypoints, np.nan))
        sig.append(np.where(obs.present[..., None], obs.sigma, np.nan))
        tru.append(truth)
        lab.append(obs.labels)
        # window box (what synth scales its noise by) over the mean per-frame box
        ext = np.nanmax(truth, axis=2) - np.nanmin(truth, axis=2)  # (T, V, 2)
        frame_box = np.max(ext, axis=-1).mean(axis=0)
        win_ext = np.nanmax(truth, axis=(0, 2)) - np.nanmin(truth, axis=(0, 2))
        box_ratio.append(np.max(win_ext, axis=-1) / frame_box)
    return np.stack(rep), np.stack(tru), np.stack(sig), np.stack(lab), pick, float(np.mean(box_ratio))


# --------------------------------------------------------------------------- geometry


def jacobians(gt3: np.ndarray, subj: np.ndarray, cams: dict) -> np.ndarray:
    """(N, T, V, J, 2, 3) d pixel / d world mm of the H36M projection at the GT points."""
    N, T, J, _ = gt3.shape
    out = np.zeros((N, T, 4, J, 2, 3))
    for s in np.unique(subj):
        m = subj == s
        X = gt3[m]
        for v in range(4):
            p = cams[(int(s), v)]
            for a in range(3):
                dX = np.zeros(3)
                dX[a] = JAC_STEP_MM
                out[m, :, v, :, :, a] = (fc.h36m_distort_project(X + dX, **p) - fc.h36m_distort_project(X - dX, **p)) / (2 * JAC_STEP_MM)
    return out


def body_frames(gt3: np.ndarray, names) -> np.ndarray:
    """(N, T, 3, 3) rows = body axes in world: x right->left hip, y forward = x cross z, z pelvis->thorax."""
    n = list(names)
    x = gt3[..., n.index("left_hip"), :] - gt3[..., n.index("right_hip"), :]
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    z = gt3[..., n.index("thorax"), :] - gt3[..., n.index("pelvis"), :]
    z -= np.sum(z * x, axis=-1, keepdims=True) * x
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(x, z)  # forward (left x up); the frame is left-handed, used for its components only
    return np.stack([x, y, z], axis=-2)


# --------------------------------------------------------------------------- statistics


def _q(x, q):
    x = x[np.isfinite(x)]
    return float(np.quantile(x, q)) if x.size else float("nan")


def poisson_binomial_tail(p: np.ndarray, k: int) -> float:
    """P(at least k successes) of independent Bernoulli(p_i)."""
    dist = np.zeros(len(p) + 1)
    dist[0] = 1.0
    for pi in p:
        dist[1:] = dist[1:] * (1 - pi) + dist[:-1] * pi
        dist[0] *= 1 - pi
    return float(dist[k:].sum())


def fit_persistent_ar(rho: dict) -> dict:
    """(c, phi) of rho(k) = c + (1 - c) phi^k (a window-constant share c plus an AR(1)), least squares on a grid."""
    ks = np.array(sorted(rho))
    vals = np.array([rho[k] for k in ks])
    if not np.all(np.isfinite(vals)):
        return {"c": float("nan"), "phi": float("nan"), "rms": float("nan")}
    best = None
    for c in np.linspace(0, 0.99, 100):
        for phi in np.linspace(0, 0.99, 100):
            err = float(np.sqrt(np.mean((c + (1 - c) * phi**ks - vals) ** 2)))
            if best is None or err < best[0]:
                best = (err, c, phi)
    return {"c": round(float(best[1]), 3), "phi": round(float(best[2]), 3), "rms": round(best[0], 4)}


def _vec_corr(a: np.ndarray, b: np.ndarray, ok: np.ndarray) -> float:
    a, b = a[ok], b[ok]
    if a.size == 0:
        return float("nan")
    return float(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))


def error_structure(det, gt2, gt3, subj, cams, names, sigma=None) -> dict:
    """All statistics of the module docstring for windows det/gt2 (N, T, V, J, 2)."""
    names = list(names)
    limb = [j for j, n in enumerate(names) if fc.part_of(n) in LIMB_PARTS]
    mirror = np.array([names.index(synth.skeleton.mirror_name(n)) for n in names])
    e_all = det - gt2
    rep_all = np.all(np.isfinite(det), axis=-1)
    r_all = np.where(rep_all, np.linalg.norm(np.nan_to_num(e_all), axis=-1), np.nan)
    rm_all = np.linalg.norm(det - gt2[..., mirror, :], axis=-1)
    with np.errstate(invalid="ignore"):
        conf_all = rep_all & (rm_all < SWAP_RATIO * r_all) & (r_all > SWAP_MIN_PX) & (mirror != np.arange(len(names)))
    e, r, rep, conf = e_all[..., limb, :], r_all[..., limb], rep_all[..., limb], conf_all[..., limb]
    e0 = np.where(rep[..., None], e, 0.0)
    out: dict = {"windows": int(det.shape[0]), "frames": int(det.shape[0] * det.shape[1]), "keypoints": int(rep.sum())}
    out["missing_rate"] = float(1 - rep.mean())

    # ---- marginals
    per_joint = {}
    for k, j in enumerate(limb):
        rj = r[..., k][rep[..., k]]
        per_joint[names[j]] = {
            "p50": _q(rj, 0.5), "p90": _q(rj, 0.9), "p99": _q(rj, 0.99),
            "gross30": float(np.mean(rj > GROSS_PX[0])), "gross60": float(np.mean(rj > GROSS_PX[1])),
            "side_confusion": float(conf[..., k][rep[..., k]].mean()),
        }  # fmt: skip
    out["per_joint"] = per_joint
    rr = r[rep]
    # where gross errors land: near another joint's GT (any of the 16, not the mirror)?
    g30 = rep & (r > GROSS_PX[0]) & ~conf
    d_other = np.linalg.norm(det[..., limb, None, :] - gt2[..., None, :, :], axis=-1)  # (N, T, V, L, 16)
    own = np.arange(len(names))[None, :] == np.asarray(limb)[:, None]
    mir = np.arange(len(names))[None, :] == mirror[limb][:, None]
    d_other = np.where((own | mir)[None, None, None], np.inf, d_other)
    with np.errstate(invalid="ignore"):
        near_other = d_other.min(-1) < SWAP_RATIO * r
    gross_mag = r[g30]
    box = np.maximum(np.max(np.nanmax(gt2, axis=-2) - np.nanmin(gt2, axis=-2), axis=-1), 1.0)  # (N, T, V) per frame
    out["gross_shape"] = {
        "p50_px": _q(gross_mag, 0.5), "p90_px": _q(gross_mag, 0.9),
        "near_other_joint": float(near_other[g30].mean()) if g30.any() else float("nan"),
        "over_box_p50": _q(gross_mag / np.broadcast_to(box[..., None], r.shape)[g30], 0.5),
    }  # fmt: skip
    out["limb"] = {
        "p50": _q(rr, 0.5), "p90": _q(rr, 0.9), "p99": _q(rr, 0.99), "p99.9": _q(rr, 0.999),
        "mean": float(rr.mean()),
        "gross30": float(np.mean(rr > GROSS_PX[0])), "gross60": float(np.mean(rr > GROSS_PX[1])),
        "side_confusion": float(conf[rep].mean()),
        "p99_over_p50": _q(rr, 0.99) / _q(rr, 0.5),
    }  # fmt: skip

    # ---- pair swaps per view-frame
    pairs = [(names.index("left_" + p), names.index("right_" + p)) for p in LIMB_PARTS]
    swapped, decid = [], []
    for L, R in pairs:
        straight = r_all[..., L] + r_all[..., R]
        crossed = rm_all[..., L] + rm_all[..., R]
        sep = np.linalg.norm(gt2[..., L, :] - gt2[..., R, :], axis=-1)
        d_ = (sep > SWAP_MIN_PX) & rep_all[..., L] & rep_all[..., R]
        with np.errstate(invalid="ignore"):
            swapped.append(d_ & (crossed < SWAP_RATIO * straight))
        decid.append(d_)
    swapped, decid = np.stack(swapped, -1), np.stack(decid, -1)  # (N, T, V, P)
    out["swap_view_frame_any"] = float(swapped.any(-1).mean())
    out["swap_per_pair"] = {p: float(swapped[..., k].sum() / max(decid[..., k].sum(), 1)) for k, p in enumerate(LIMB_PARTS)}

    # ---- whole-view failures
    vf = {}
    for g in GROSS_PX:
        gross = rep & (r > g)
        rate_j = np.array([gross[..., k].sum() / max(rep[..., k].sum(), 1) for k in range(len(limb))])
        cnt = gross.sum(-1)  # (N, T, V)
        vf[f">{int(g)}px"] = {
            "rate": float(np.mean(cnt >= VIEW_FAIL_JOINTS)),
            "independent_rate": poisson_binomial_tail(rate_j, VIEW_FAIL_JOINTS),
            "view_frames_with_>=3_gross": float(np.mean(cnt >= 3)),
            "independent_>=3": poisson_binomial_tail(rate_j, 3),
        }
    out["view_failure"] = vf

    # ---- temporal
    inl = rep & (r <= GROSS_PX[0])
    mean_e = np.zeros((len(SUBJECTS), 4, len(limb), 2))
    for si, s in enumerate(SUBJECTS):
        m = subj == s
        if m.any():
            w = inl[m][..., None]
            mean_e[si] = np.sum(np.where(w, e0[m], 0.0), axis=(0, 1)) / np.maximum(w.sum(axis=(0, 1)), 1)
    sidx = np.searchsorted(np.array(SUBJECTS), subj)
    ec = e0 - mean_e[sidx][:, None]
    gross = rep & (r > GROSS_PX[0])
    temporal = {}
    T = det.shape[1]
    for k in LAGS:
        if k >= T:
            continue
        a, b = slice(0, T - k), slice(k, T)
        both = rep[:, a] & rep[:, b]
        both_in = inl[:, a] & inl[:, b]
        temporal[f"lag{k}"] = {
            "corr_all": _vec_corr(e0[:, a], e0[:, b], both[..., None].repeat(2, -1)),
            "corr_inlier": _vec_corr(e0[:, a], e0[:, b], both_in[..., None].repeat(2, -1)),
            "corr_inlier_centered": _vec_corr(ec[:, a], ec[:, b], both_in[..., None].repeat(2, -1)),
            "gross_persistence": float((gross[:, a] & gross[:, b]).sum() / max(gross[:, a].sum(), 1)),
            "side_confusion_persistence": float((conf[:, a] & conf[:, b]).sum() / max(conf[:, a].sum(), 1)),
        }
    temporal["fit_inlier_centered"] = fit_persistent_ar({k: temporal[f"lag{k}"]["corr_inlier_centered"] for k in LAGS if k < T})
    temporal["gross_base_rate"] = float(gross[rep].mean())
    temporal["side_confusion_base_rate"] = float(conf[rep].mean())
    out["temporal"] = temporal

    # ---- cross-view: one 3D displacement per joint-frame
    Jac = jacobians(gt3, subj, cams)[..., limb, :, :]  # (N, T, V, L, 2, 3)
    Jm = np.moveaxis(Jac, 2, 3)  # (N, T, L, V, 2, 3)
    em = np.moveaxis(e0, 2, 3)  # (N, T, L, V, 2)
    allv = np.moveaxis(rep, 2, 3).all(-1)  # (N, T, L)
    allin = np.moveaxis(inl, 2, 3).all(-1)
    A = np.einsum("ntlvai,ntlvaj->ntlij", Jm, Jm)
    bvec = np.einsum("ntlvai,ntlva->ntli", Jm, em)
    A = A + 1e-9 * np.eye(3)
    delta = np.linalg.solve(A, bvec[..., None])[..., 0]  # (N, T, L, 3) mm
    pred = np.einsum("ntlvai,ntli->ntlva", Jm, delta)
    res2 = np.sum((em - pred) ** 2, axis=(-1, -2))
    tot2 = np.sum(em**2, axis=(-1, -2))
    g_view = np.moveaxis(gross, 2, 3)  # (N, T, L, V)
    n_g = g_view.sum(-1)
    lifts = []
    for i in range(4):
        for j in range(i + 1, 4):
            pi, pj = g_view[..., i][allv].mean(), g_view[..., j][allv].mean()
            pij = (g_view[..., i] & g_view[..., j])[allv].mean()
            lifts.append(pij / max(pi * pj, 1e-12))
    cross = {
        "explained_3d_inlier": float(1 - res2[allin].sum() / tot2[allin].sum()),
        "explained_3d_all": float(1 - res2[allv].sum() / tot2[allv].sum()),
        "explained_3d_independent_reference": 3.0 / 8.0,
        "common_offset_mm_median_inlier": _q(np.linalg.norm(delta, axis=-1)[allin], 0.5),
        "gross_views_hist": [float(np.mean(n_g[allv] == c)) for c in range(5)],
        "p_ge2_given_ge1": float(np.sum(n_g[allv] >= 2) / max(np.sum(n_g[allv] >= 1), 1)),
        "gross_lift_mean": float(np.mean(lifts)),
    }
    # temporal correlation of the 3D-shared part and of the view-specific remainder
    resid = em - pred
    for k in LAGS:
        if k >= T:
            continue
        a, b = slice(0, T - k), slice(k, T)
        okp = (allin[:, a] & allin[:, b])[..., None, None] & np.ones(em.shape[-2:], dtype=bool)
        cross[f"lag{k}_corr_shared"] = _vec_corr(pred[:, a], pred[:, b], okp)
        cross[f"lag{k}_corr_view_specific"] = _vec_corr(resid[:, a], resid[:, b], okp)
    cross["common_offset_mm_mean_all"] = float(np.nanmean(np.linalg.norm(delta, axis=-1)[allv]))
    # ---- joint-definition offsets in the body frame (inlier joint-frames)
    B = body_frames(gt3, names)  # (N, T, 3, 3)
    db = np.einsum("ntab,ntlb->ntla", B, delta)  # body-frame displacement
    offs, spread = {}, {}
    mean_b = np.zeros((len(limb), 3))
    for k, j in enumerate(limb):
        ok = allin[..., k]
        mean_b[k] = db[..., k, :][ok].mean(axis=0) if ok.any() else 0.0
        wsum = np.sum(np.where(ok[..., None], db[..., k, :], 0.0), axis=1)
        wcnt = ok.sum(axis=1)
        wm = wsum[wcnt >= 3] / wcnt[wcnt >= 3][:, None]
        per_subject = [db[..., k, :][ok & (subj == s)[:, None]].mean(axis=0).round(1).tolist() for s in SUBJECTS if (ok & (subj == s)[:, None]).any()]
        offs[names[j]] = {"mean_mm_xyz": mean_b[k].round(1).tolist(), "norm_mm": float(np.linalg.norm(mean_b[k])),
                          "per_subject_mm_xyz": per_subject}  # fmt: skip
        spread[names[j]] = (np.std(wm - mean_b[k], axis=0).round(1).tolist()) if len(wm) else None
    # 2D energy of the inliers explained by the fixed per-joint body-frame offset
    dw = np.einsum("ntab,la->ntlb", B, mean_b)  # world mm (B rows are axes: world = B^T body)
    pred_fixed = np.einsum("ntlvai,ntli->ntlva", Jm, dw)
    rf = np.sum((em - pred_fixed) ** 2, axis=(-1, -2))
    cross["explained_fixed_offset_inlier"] = float(1 - rf[allin].sum() / tot2[allin].sum())
    rem = em - pred_fixed  # inlier error without the fixed offset: how much of it is still 3D-shared?
    rsd = lambda x: float(1.4826 * np.median(np.abs(x - np.median(x)))) if x.size else float("nan")  # noqa: E731
    cross["robust_sd_px"] = {names[j]: {"raw": rsd(em[..., k, :, :][allin[..., k]].reshape(-1)),
                                        "without_fixed_offset": rsd(rem[..., k, :, :][allin[..., k]].reshape(-1))}
                             for k, j in enumerate(limb)}  # fmt: skip
    Ar = np.einsum("ntlvai,ntlva->ntli", Jm, rem)
    d_rem = np.linalg.solve(A, Ar[..., None])[..., 0]
    rr2 = np.sum((rem - np.einsum("ntlvai,ntli->ntlva", Jm, d_rem)) ** 2, axis=(-1, -2))
    cross["explained_3d_inlier_after_fixed"] = float(1 - rr2[allin].sum() / rf[allin].sum())
    cross["common_offset_mm_median_inlier_after_fixed"] = _q(np.linalg.norm(d_rem, axis=-1)[allin], 0.5)
    cross["common_offset_mm_mean_all_after_fixed"] = float(np.mean(np.linalg.norm(delta - dw, axis=-1)[allv]))
    # the same with each subject's offsets taken from the other subjects (leave one subject out)
    loso = np.full(allv.shape, np.nan)
    for s in np.unique(subj):
        m_s, m_o = subj == s, subj != s
        if not m_o.any():
            continue
        mean_o = np.stack([db[m_o][..., k, :][allin[m_o][..., k]].mean(axis=0) for k in range(len(limb))])
        dw_o = np.einsum("ntab,la->ntlb", B[m_s], mean_o)
        loso[m_s] = np.linalg.norm(delta[m_s] - dw_o, axis=-1)
    cross["common_offset_mm_mean_all_after_fixed_loso"] = float(np.nanmean(loso[allv]))
    # share of the (linearised least-squares) 3D error from joint-frames with at least one gross view
    dn = np.linalg.norm(delta, axis=-1)
    cross["share_of_3d_error_from_gross_joint_frames"] = float(dn[allv & (n_g >= 1)].sum() / dn[allv].sum())
    cross["joint_frames_with_gross_view"] = float(np.mean(n_g[allv] >= 1))
    cross["joint_offsets_body_frame"] = offs
    cross["window_offset_sd_mm_xyz"] = spread
    for part in ("shared", "view_specific"):
        cross[f"fit_{part}"] = fit_persistent_ar({k: cross[f"lag{k}_corr_{part}"] for k in LAGS if k < T})
    out["cross_view"] = cross

    # ---- input sigma
    if sigma is not None:
        s_ = np.mean(np.where(rep[..., None], sigma[..., limb, :], 1.0), axis=-1)[rep]
        e_ = r[rep]
        rank = lambda x: np.argsort(np.argsort(x)).astype(float)  # noqa: E731
        out["sigma"] = {
            "median_px": _q(s_, 0.5), "p10_px": _q(s_, 0.1), "p90_px": _q(s_, 0.9),
            "spearman_sigma_error": float(np.corrcoef(rank(s_), rank(e_))[0, 1]),
            "gross30_with_sigma_lt10": float(np.mean(s_[e_ > GROSS_PX[0]] < SIGMA_SMALL_PX)) if np.any(e_ > GROSS_PX[0]) else float("nan"),
            "median_error_over_sigma": _q(e_ / s_, 0.5),
        }  # fmt: skip
    else:
        out["sigma"] = {"median_px": SERVER_DEFAULT_SIGMA_PX, "p10_px": SERVER_DEFAULT_SIGMA_PX, "p90_px": SERVER_DEFAULT_SIGMA_PX,
                        "spearman_sigma_error": 0.0, "gross30_with_sigma_lt10": 1.0,
                        "median_error_over_sigma": _q(r[rep] / SERVER_DEFAULT_SIGMA_PX, 0.5)}  # fmt: skip
    return out


# --------------------------------------------------------------------------- report


def print_report(real: dict, syn: dict, names_limb) -> None:
    print(f"\nper joint (px): real | synthetic")
    print(f"{'joint':15s} {'p50':>6s} {'p90':>6s} {'p99':>6s} {'>30':>6s} {'>60':>6s} {'conf':>6s} | "
          f"{'p50':>6s} {'p90':>6s} {'p99':>6s} {'>30':>6s} {'>60':>6s} {'conf':>6s}")  # fmt: skip
    for n in names_limb:
        a, b = real["per_joint"][n], syn["per_joint"][n]
        f = lambda s: f"{s['p50']:6.1f} {s['p90']:6.1f} {s['p99']:6.1f} {s['gross30']:6.3f} {s['gross60']:6.3f} {s['side_confusion']:6.3f}"  # noqa: E731
        print(f"{n:15s} {f(a)} | {f(b)}")
    rows = [
        ("limb p50 px", lambda s: s["limb"]["p50"]),
        ("limb p90 px", lambda s: s["limb"]["p90"]),
        ("limb p99 px", lambda s: s["limb"]["p99"]),
        ("limb p99.9 px", lambda s: s["limb"]["p99.9"]),
        ("limb mean px", lambda s: s["limb"]["mean"]),
        ("p99/p50", lambda s: s["limb"]["p99_over_p50"]),
        ("gross > 30 px", lambda s: s["limb"]["gross30"]),
        ("gross > 60 px", lambda s: s["limb"]["gross60"]),
        ("missing (not reported)", lambda s: s["missing_rate"]),
        ("side confusion / kp", lambda s: s["limb"]["side_confusion"]),
        ("pair swap / view-frame", lambda s: s["swap_view_frame_any"]),
        *[(f"  swap {p}", (lambda p: lambda s: s["swap_per_pair"][p])(p)) for p in LIMB_PARTS],
        ("view fail (>=7/12 >30px)", lambda s: s["view_failure"][">30px"]["rate"]),
        ("  if independent", lambda s: s["view_failure"][">30px"]["independent_rate"]),
        ("view fail (>=7/12 >60px)", lambda s: s["view_failure"][">60px"]["rate"]),
        ("view >=3/12 >30px", lambda s: s["view_failure"][">30px"]["view_frames_with_>=3_gross"]),
        ("  if independent", lambda s: s["view_failure"][">30px"]["independent_>=3"]),
        *[
            row
            for k in LAGS
            for row in (
                (f"lag{k} corr all", (lambda k: lambda s: s["temporal"][f"lag{k}"]["corr_all"])(k)),
                (f"lag{k} corr inlier", (lambda k: lambda s: s["temporal"][f"lag{k}"]["corr_inlier"])(k)),
                (f"lag{k} corr inlier centred", (lambda k: lambda s: s["temporal"][f"lag{k}"]["corr_inlier_centered"])(k)),
                (f"lag{k} P(gross|gross)", (lambda k: lambda s: s["temporal"][f"lag{k}"]["gross_persistence"])(k)),
                (f"lag{k} P(conf|conf)", (lambda k: lambda s: s["temporal"][f"lag{k}"]["side_confusion_persistence"])(k)),
            )
        ],
        ("gross (>30, not swap) p50 px", lambda s: s["gross_shape"]["p50_px"]),
        ("gross p90 px", lambda s: s["gross_shape"]["p90_px"]),
        ("gross p50 / box", lambda s: s["gross_shape"]["over_box_p50"]),
        ("gross near another joint", lambda s: s["gross_shape"]["near_other_joint"]),
        ("fit c (persistent share)", lambda s: s["temporal"]["fit_inlier_centered"]["c"]),
        ("fit phi (AR per frame)", lambda s: s["temporal"]["fit_inlier_centered"]["phi"]),
        ("3D-shared share, inliers", lambda s: s["cross_view"]["explained_3d_inlier"]),
        ("3D-shared share, all", lambda s: s["cross_view"]["explained_3d_all"]),
        ("fixed joint offset share", lambda s: s["cross_view"]["explained_fixed_offset_inlier"]),
        ("  after fixed offset", lambda s: s["cross_view"]["explained_3d_inlier_after_fixed"]),
        ("common 3D offset mm p50", lambda s: s["cross_view"]["common_offset_mm_median_inlier"]),
        ("  after fixed offset", lambda s: s["cross_view"]["common_offset_mm_median_inlier_after_fixed"]),
        ("common 3D offset mean, all", lambda s: s["cross_view"]["common_offset_mm_mean_all"]),
        ("  after fixed offset", lambda s: s["cross_view"]["common_offset_mm_mean_all_after_fixed"]),
        ("  after fixed, leave-1-out", lambda s: s["cross_view"]["common_offset_mm_mean_all_after_fixed_loso"]),
        ("joint-frames w/ gross view", lambda s: s["cross_view"]["joint_frames_with_gross_view"]),
        ("  their share of 3D error", lambda s: s["cross_view"]["share_of_3d_error_from_gross_joint_frames"]),
        *[
            row
            for k in LAGS
            for row in (
                (f"lag{k} corr 3D-shared part", (lambda k: lambda s: s["cross_view"][f"lag{k}_corr_shared"])(k)),
                (f"lag{k} corr view-specific", (lambda k: lambda s: s["cross_view"][f"lag{k}_corr_view_specific"])(k)),
            )
        ],
        ("gross lift across views", lambda s: s["cross_view"]["gross_lift_mean"]),
        ("P(>=2 views gross|>=1)", lambda s: s["cross_view"]["p_ge2_given_ge1"]),
        ("input sigma p50 px", lambda s: s["sigma"]["median_px"]),
        ("sigma-error rank corr", lambda s: s["sigma"]["spearman_sigma_error"]),
        ("gross>30 w/ sigma<10px", lambda s: s["sigma"]["gross30_with_sigma_lt10"]),
        ("error/sigma p50", lambda s: s["sigma"]["median_error_over_sigma"]),
    ]
    print(f"\n{'statistic (12 limb joints)':28s} {'real':>9s} {'synthetic':>9s}")
    for label, get in rows:
        print(f"{label:28s} {get(real):9.4f} {get(syn):9.4f}")
    for label, key in (("inlier centred", None), ("3D-shared part", "fit_shared"), ("view-specific part", "fit_view_specific")):
        fr = real["temporal"]["fit_inlier_centered"] if key is None else real["cross_view"][key]
        fs = syn["temporal"]["fit_inlier_centered"] if key is None else syn["cross_view"][key]
        print(f"temporal fit rho(k) = c + (1-c) phi^k, {label:18s}: real {fr}  synthetic {fs}")
    print("\njoint-definition offsets (real, body frame mm: x lateral to the left, y forward, z up; "
          "mean | per-subject | sd of 9-frame window means):")  # fmt: skip
    for n in names_limb:
        o = real["cross_view"]["joint_offsets_body_frame"][n]
        print(f"  {n:15s} {o['mean_mm_xyz']} |{o['norm_mm']:5.1f}| subj {o['per_subject_mm_xyz']} sd {real['cross_view']['window_offset_sd_mm_xyz'][n]}")
    print("inlier robust sd per axis (px), raw -> without the fixed joint offset: real | synthetic")
    for n in names_limb:
        a, b = real["cross_view"]["robust_sd_px"][n], syn["cross_view"]["robust_sd_px"][n]
        print(f"  {n:15s} {a['raw']:5.2f} -> {a['without_fixed_offset']:5.2f} | {b['raw']:5.2f} -> {b['without_fixed_offset']:5.2f}")
    print("gross views per joint-frame (0..4) real", np.round(real["cross_view"]["gross_views_hist"], 5).tolist(),
          "synthetic", np.round(syn["cross_view"]["gross_views_hist"], 5).tolist())  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=paths.h36m_dev_file())
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="a TrainConfig JSON whose data.corruption is compared")
    ap.add_argument("--window", type=int, default=9, help="frames per window (10 fps)")
    ap.add_argument("--every", type=int, default=1, help="keep every N-th real window")
    ap.add_argument("--synth-windows", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if not args.data.exists():
        print(f"{args.data} not found; nothing to compare")
        return 0
    t0 = time.time()
    det, gt2, gt3, subj, names, cams = load_windows(args.data, args.window, args.every)
    limb_names = [n for n in names if fc.part_of(n) in LIMB_PARTS]
    print(f"real: {det.shape[0]} windows x {args.window} frames x 4 views ({time.time() - t0:.1f} s)")
    real = error_structure(det, gt2, gt3, subj, cams, names)
    print(f"real statistics done ({time.time() - t0:.1f} s)")
    cfg = load_corruption(args.config)
    rep, tru, sig, lab, pick, box_ratio = synthetic_windows(cfg, gt3, subj, cams, names, args.synth_windows, args.seed)
    print(f"synthetic: {len(pick)} windows through synth.corrupt ({args.config.name}); window box / frame box {box_ratio:.3f} "
          f"({time.time() - t0:.1f} s)")  # fmt: skip
    syn = error_structure(rep, tru, gt3[pick], subj[pick], cams, names, sig)
    syn["labels"] = {c.name: float(np.mean((lab & int(c)) != 0)) for c in synth.Corruption if c.value}
    syn["window_box_over_frame_box"] = box_ratio
    print_report(real, syn, limb_names)
    print("synthetic corruption labels (share of keypoints):", {k: round(v, 4) for k, v in syn["labels"].items()})
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        report = {"source": "h36m-dev S1,S5-S8 Stacked Hourglass vs synth.corrupt on the same GT windows and rigs; aggregates only",
                  "config": str(args.config.name), "window": args.window, "every": args.every, "synth_windows": len(pick),
                  "real": real, "synthetic": syn}  # fmt: skip
        args.out.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.out}")
    print(f"total {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
