"""Keypoint metrics of the 2D estimator: COCO OKS-based AP/AR and PCK, in numpy.

Owns the definitions (no pycocotools), for top-down evaluation where every person
box gives exactly one prediction, so detections and annotations pair one to one:

- **OKS** (COCO): for an annotation with labelled keypoints (v > 0), area ``a`` and
  per-keypoint constant ``k_i`` (``COCO_SIGMAS``, by joint name):
  ``OKS = mean_i exp(-d_i^2 / (2 a (2 k_i)^2))`` over the labelled keypoints that have a
  constant (``d_i`` = distance in image pixels). Annotations without labelled
  keypoints are ignored (COCO's ``num_keypoints == 0`` rule).
- **AP** at an OKS threshold t: predictions sorted by score (descending, stable); a
  prediction is a true positive when its OKS >= t; precision made monotone and read at
  the 101 recall points 0, 0.01, ..., 1 (COCO's interpolation; 0 beyond the largest
  recall). ``AP`` = mean over t in 0.50:0.05:0.95, ``AP50``, ``AP75``; ``AR`` = mean
  over t of the recall reached.
- **score** of a prediction (as in RLE): ``mean_i (1 - sigma_i)`` with sigma the
  head's normalized (crop-fraction) sigma averaged over x and y.
- **PCK@alpha**: the fraction of labelled keypoints whose error is at most
  ``alpha * max(bbox width, bbox height)`` of the annotation's box (image pixels);
  reported for alpha = 0.05 and 0.1.
"""

from __future__ import annotations

import numpy as np

#: COCO keypoint OKS constants (cocoapi ``kpt_oks_sigmas``), by joint name.
COCO_SIGMAS = {
    "nose": 0.026, "left_eye": 0.025, "right_eye": 0.025, "left_ear": 0.035, "right_ear": 0.035,
    "left_shoulder": 0.079, "right_shoulder": 0.079, "left_elbow": 0.072, "right_elbow": 0.072,
    "left_wrist": 0.062, "right_wrist": 0.062, "left_hip": 0.107, "right_hip": 0.107,
    "left_knee": 0.087, "right_knee": 0.087, "left_ankle": 0.089, "right_ankle": 0.089,
}  # fmt: skip
OKS_THRESHOLDS = np.round(np.arange(0.5, 0.951, 0.05), 2)
RECALL_POINTS = np.linspace(0.0, 1.0, 101)
PCK_ALPHAS = (0.05, 0.1)


def oks(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray, area: np.ndarray, joint_names) -> np.ndarray:
    """OKS per annotation (N,) from predictions and labels (N, J, 2), ``visible`` (N, J); NaN when none labelled."""
    k = np.array([COCO_SIGMAS.get(n, np.nan) for n in joint_names])
    use = np.asarray(visible, bool) & np.isfinite(k)[None]
    d2 = ((np.asarray(pred, float) - np.asarray(gt, float)) ** 2).sum(axis=-1)
    e = d2 / ((2 * np.nan_to_num(k)) ** 2)[None] / (np.asarray(area, float)[:, None] + np.spacing(1)) / 2
    count = use.sum(axis=1)
    total = np.where(use, np.exp(-e), 0.0).sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def average_precision(oks_values: np.ndarray, scores: np.ndarray, threshold: float) -> tuple[float, float]:
    """(AP, recall) at one OKS threshold; NaN OKS (no labelled keypoints) are ignored."""
    oks_values, scores = np.asarray(oks_values, float), np.asarray(scores, float)
    keep = np.isfinite(oks_values)
    oks_values, scores = oks_values[keep], scores[keep]
    if oks_values.size == 0:
        return float("nan"), float("nan")
    order = np.argsort(-scores, kind="mergesort")
    tp = (oks_values[order] >= threshold).astype(float)
    tp_sum, fp_sum = np.cumsum(tp), np.cumsum(1.0 - tp)
    recall = tp_sum / oks_values.size
    precision = tp_sum / (tp_sum + fp_sum)
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # monotone from the right
    index = np.searchsorted(recall, RECALL_POINTS, side="left")
    q = np.where(index < precision.size, precision[np.minimum(index, precision.size - 1)], 0.0)
    return float(q.mean()), float(recall[-1])


def coco_ap(oks_values: np.ndarray, scores: np.ndarray) -> dict[str, float]:
    per = {float(t): average_precision(oks_values, scores, t) for t in OKS_THRESHOLDS}
    return {
        "ap": float(np.mean([ap for ap, _ in per.values()])),
        "ap50": per[0.5][0],
        "ap75": per[0.75][0],
        "ar": float(np.mean([r for _, r in per.values()])),
    }


def pck(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray, bbox: np.ndarray, alpha: float) -> float:
    """PCK@alpha of the box's longer side over all labelled keypoints."""
    visible = np.asarray(visible, bool)
    ref = np.asarray(bbox, float)[:, 2:4].max(axis=1)
    err = np.linalg.norm(np.asarray(pred, float) - np.asarray(gt, float), axis=-1)
    hits = err <= alpha * ref[:, None]
    return float(hits[visible].mean()) if visible.any() else float("nan")


def scores_from_sigma(sigma_normalized: np.ndarray) -> np.ndarray:
    """RLE's prediction score: mean over joints of 1 - sigma (normalized, averaged over axes)."""
    return (1.0 - np.asarray(sigma_normalized, float).mean(axis=-1)).mean(axis=-1)


def keypoint_metrics(pred: np.ndarray, sigma_normalized: np.ndarray, gt: np.ndarray, visible: np.ndarray,
                     bbox: np.ndarray, area: np.ndarray, joint_names) -> dict[str, float]:  # fmt: skip
    """AP/AR (OKS), PCK@0.05/0.1 and the mean error (px) of N people."""
    o = oks(pred, gt, visible, area, joint_names)
    out = coco_ap(o, scores_from_sigma(sigma_normalized))
    for alpha in PCK_ALPHAS:
        out[f"pck@{alpha:g}"] = pck(pred, gt, visible, bbox, alpha)
    err = np.linalg.norm(np.asarray(pred, float) - np.asarray(gt, float), axis=-1)
    visible = np.asarray(visible, bool)
    out["mean_error_px"] = float(err[visible].mean()) if visible.any() else float("nan")
    out["mean_oks"] = float(np.nanmean(o)) if np.isfinite(o).any() else float("nan")
    out["people"] = int(np.isfinite(o).sum())
    return out
