#!/usr/bin/env python3
"""Fit a compiler's fusion calibration (``<model>.fusion.json``, docs/ARCHITECTURE.md).

The compiler's refined keypoints and the image keypoints they came from are not
independent evidence, so the fused covariance is multiplied by a factor: K for
``upose3d`` (per frame), KT for ``upose3d+temporal`` (trajectories). For each factor of
``--grid`` this runs ``upose3d eval`` on the calibration set (``make_bench_sets.py``:
``calibration_v1.json``, a draw disjoint from the scored benchmark) with
``--compiler-covariance-scale g --compiler-temporal-covariance-scale g`` and reads the
share of true joints inside their 95 % ellipsoid (chi-square, 3 dof) per path; each path
gets the smallest factor whose share reaches ``--target``. The file records the whole
table and the command. Usage, from the repository root:

    .venv/bin/python training/scripts/fit_fusion.py --models models --model compiler-coco17-t9 \\
        --describe "compiler-coco17-t9 at step N of training/runs/<run>"
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FORMAT = "upose3d-compiler-fusion-v1"
DEFAULT_GRID = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0)
DEFAULT_SET = REPO / "training/.cache/bench/calibration_v1.json"
PATHS = {"upose3d": "covariance_scale", "upose3d+temporal": "temporal_covariance_scale"}


def label(factor: float) -> str:
    return f"K={factor:g}"


def coverage_at(binary: Path, models: Path, calibration: Path, factor: float, sigma_scale: float) -> dict[str, float]:
    """Share within the 95 % ellipsoid per path at one factor, from ``upose3d eval``."""
    with tempfile.TemporaryDirectory() as out:
        command = [
            str(binary), "eval", "--set", str(calibration), "--scaling-dir", "none",
            "--methods", ",".join(PATHS), "--models", str(models), "--out", out, "--no-charts",
            "--aniposelib", "none", "--load", "none",
            "--compiler-sigma-scale", f"{sigma_scale:g}",
            "--compiler-covariance-scale", f"{factor:g}", "--compiler-temporal-covariance-scale", f"{factor:g}",
        ]  # fmt: skip
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL, cwd=REPO)
        report = json.loads((Path(out) / "eval.json").read_text())
    found = {m["method"]: m["covariance_calibration"]["fraction_within_chi2_95"] for m in report["main"]["methods"]}
    return {path: float(found[path]) for path in PATHS}


def smallest_reaching(table: dict[float, float], target: float) -> float | None:
    """The smallest factor of ``{factor: share}`` whose share reaches ``target``."""
    return next((factor for factor, share in sorted(table.items()) if share >= target), None)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=Path, default=REPO / "models")
    ap.add_argument("--model", default="compiler-coco17-t9", help="the compiler's file name without .onnx")
    ap.add_argument("--bin", type=Path, default=REPO / "target/release/upose3d")
    ap.add_argument("--set", type=Path, default=DEFAULT_SET)
    ap.add_argument("--grid", type=float, nargs="+", default=list(DEFAULT_GRID))
    ap.add_argument("--target", type=float, default=0.95)
    ap.add_argument("--sigma-scale", type=float, default=1.0, help="compiler_sigma_scale written (and used while fitting)")
    ap.add_argument("--describe", required=True, help="which weights these are (written as fitted_on.model)")
    ap.add_argument("--dry-run", action="store_true", help="print the file instead of writing it")
    args = ap.parse_args()
    if not args.set.is_file():
        sys.exit(f"fit_fusion: no calibration set {args.set} (make it: .venv/bin/python training/scripts/make_bench_sets.py)")
    tables: dict[str, dict[float, float]] = {path: {} for path in PATHS}
    for factor in sorted(set(args.grid)):
        shares = coverage_at(args.bin, args.models, args.set, factor, args.sigma_scale)
        for path, share in shares.items():
            tables[path][factor] = round(share, 4)
        print(f"K={factor:g}: " + ", ".join(f"{p} {s:.3f}" for p, s in shares.items()), flush=True)
    chosen = {}
    for path, key in PATHS.items():
        factor = smallest_reaching(tables[path], args.target)
        if factor is None:
            sys.exit(f"fit_fusion: no factor of {sorted(args.grid)} reaches {args.target} for {path}: {tables[path]}")
        chosen[key] = factor
    fusion = {
        "format": FORMAT,
        "compiler_sigma_scale": args.sigma_scale,
        **chosen,
        "fitted_on": {
            "set": f"{args.set.relative_to(REPO) if args.set.is_relative_to(REPO) else args.set}: make_bench_sets.py's calibration draw, disjoint from the scored benchmark",
            "command": "training/scripts/fit_fusion.py: upose3d eval --set <set> --scaling-dir none --methods upose3d,upose3d+temporal "
                       "--compiler-covariance-scale K --compiler-temporal-covariance-scale K for K in the grid (trajectories with acceleration_sd auto)",
            "criterion": f"the smallest K on the grid whose 95 % ellipsoids hold {args.target:g} of the true joints (chi-square, 3 dof), per path",
            "fraction_within_chi2_95": {path: {label(f): share for f, share in table.items()} for path, table in tables.items()},
            "why_two_factors": "the trajectory prior adds temporal evidence on top of what the compiler already drew from the same frames",
            "model": args.describe,
        },
    }  # fmt: skip
    text = json.dumps(fusion, indent=2) + "\n"
    if args.dry_run:
        print(text)
        return 0
    path = args.models / f"{args.model}.fusion.json"
    path.write_text(text)
    print(f"wrote {path}: K {chosen['covariance_scale']:g}, KT {chosen['temporal_covariance_scale']:g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
