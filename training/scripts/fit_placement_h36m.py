#!/usr/bin/env python3
"""Fit the server's default ``placement_sd`` on h36m-dev: the standard deviation of
the 3D error that every view of a joint shares, which no reprojection residual shows.

Input: the dump of ``eval_h36m.py --placement-sd 0 --dump training/.cache/h36m_dump_p0.npz``
(every answered joint's error and the server's own covariance, per method and subject).
For each candidate ``s`` the covariance is ``C + s² I``; the coverage is the fraction of
joints with ``eᵀ (C + s² I)⁻¹ e <= 7.815`` (chi-square, 3 dof, 95 %).

The fit: the smallest ``s`` on the grid whose ``mle`` coverage on the fitting subjects
(S1, S5, S6) reaches 0.95. The check: the coverage of every method at that ``s`` on
the held-out subjects (S7, S8) and on all five. Aggregates only are written (``--out``,
default ``docs/benchmarks/placement_h36m.json``) and printed. Usage::

    .venv/bin/python training/scripts/fit_placement_h36m.py
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
CHI2_3DOF_95 = 7.815
FIT_SUBJECTS = (1, 5, 6)
CHECK_SUBJECTS = (7, 8)
GRID_MM = tuple(float(s) for s in range(0, 61, 5))
TARGET = 0.95
REFERENCE_METHOD = "mle"


def coverage(e: np.ndarray, c: np.ndarray, sd: float) -> float:
    """Fraction of errors inside the 95 % ellipsoid of ``c + sd² I``."""
    if len(e) == 0:
        return float("nan")
    cov = c + (sd * sd) * np.eye(3)
    m2 = np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0])
    return float(np.mean(m2 <= CHI2_3DOF_95))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dump", type=Path, default=REPO / "training/.cache/h36m_dump_p0.npz")
    ap.add_argument("--out", type=Path, default=REPO / "docs/benchmarks/placement_h36m.json")
    args = ap.parse_args(argv)
    if not args.dump.is_file():
        print(f"{args.dump}: missing (run eval_h36m.py --placement-sd 0 --dump ...)", file=sys.stderr)
        return 1
    dump = np.load(args.dump)
    methods = sorted({k.split("/")[0] for k in dump.files})
    if REFERENCE_METHOD not in methods:
        print(f"the dump has no {REFERENCE_METHOD}", file=sys.stderr)
        return 1

    def subset(method: str, subjects) -> tuple[np.ndarray, np.ndarray]:
        keep = np.isin(dump[f"{method}/subject"], subjects)
        return dump[f"{method}/e"][keep], dump[f"{method}/c"][keep]

    grid = {m: {f"{s:g}": {"fit": coverage(*subset(m, FIT_SUBJECTS), s),
                           "check": coverage(*subset(m, CHECK_SUBJECTS), s)} for s in GRID_MM} for m in methods}
    fitted = next((s for s in GRID_MM if grid[REFERENCE_METHOD][f"{s:g}"]["fit"] >= TARGET), None)
    every = FIT_SUBJECTS + CHECK_SUBJECTS
    at_fit = None if fitted is None else {
        m: {"fit_subjects": grid[m][f"{fitted:g}"]["fit"], "check_subjects": grid[m][f"{fitted:g}"]["check"],
            "all_subjects": coverage(*subset(m, every), fitted),
            "without_placement_all": coverage(*subset(m, every), 0.0),
            "joints": int(np.isin(dump[f"{m}/subject"], every).sum())}
        for m in methods}
    report = {
        "what": "95 % ellipsoid coverage on h36m-dev with placement_sd s added to the server's covariance (C + s^2 I)",
        "dump": "eval_h36m.py --every 3 --methods mle,upose3d,mle+accel,upose3d+accel --placement-sd 0 --dump",
        "fit": f"smallest s (mm) on the grid with {REFERENCE_METHOD} coverage >= {TARGET} on S{FIT_SUBJECTS}",
        "fit_subjects": list(FIT_SUBJECTS), "check_subjects": list(CHECK_SUBJECTS),
        "fitted_placement_sd_mm": fitted, "at_fitted": at_fit, "grid": grid,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"fitted placement_sd: {fitted} mm")
    print("| method | " + " | ".join(f"s={s:g}" for s in GRID_MM) + " |")
    for m in methods:
        print(f"| {m} fit | " + " | ".join(f"{grid[m][f'{s:g}']['fit']:.3f}" for s in GRID_MM) + " |")
        print(f"| {m} check | " + " | ".join(f"{grid[m][f'{s:g}']['check']:.3f}" for s in GRID_MM) + " |")
    if at_fit:
        for m, r in at_fit.items():
            print(f"{m}: S1/5/6 {r['fit_subjects']:.3f}, S7/8 {r['check_subjects']:.3f}, all {r['all_subjects']:.3f} "
                  f"(without: {r['without_placement_all']:.3f}), {r['joints']} joints")
    return 0


if __name__ == "__main__":
    sys.exit(main())
