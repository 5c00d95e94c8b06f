#!/usr/bin/env python3
"""The held-out synthetic sets of ``upose3d eval`` (issue "Evaluation and benchmark harness").

Writes, once (again only with ``--regenerate``), into ``training/.cache/bench/``:

- ``synthetic_v1.json``: the main set (300 samples, 4 views, 9 frames), exactly as
  ``bench_synthetic.py`` builds it (same function, seed and sizes), so both read the
  same input;
- ``scaling_v1_views{N}.json`` for N in ``--views`` (default 2 3 4 6 8 12 16):
  ``--scaling-samples`` samples each, the same validation motions and corruption mix,
  a seed per N (``DEFAULT_SEED + N``) so each view count is its own fixed draw;
- ``calibration_v1.json``: a separate draw of the main set's kind (seed
  ``DEFAULT_SEED + CALIBRATION_SEED_OFFSET``), on which the compiler's fusion file is
  fitted (``upose3d eval --set ... --compiler-covariance-scale K``), never scored.

Every file is ``upose3d-synthetic-bench-v1`` (see ``bench_synthetic.py``): DESIGN.md
cameras in mm, raw-pixel keypoints with sigma, ground-truth 3D in mm and the
per-keypoint corruption bits. Usage, from the repository root:

    .venv/bin/python training/scripts/make_bench_sets.py
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import bench_synthetic as bench  # noqa: E402

DEFAULT_SCALING_VIEWS = (2, 3, 4, 6, 8, 12, 16)
DEFAULT_SCALING_SAMPLES = 100
CALIBRATION_SEED_OFFSET = 7919
CALIBRATION_NAME = "calibration_v1.json"


def scaling_path(directory: Path, views: int) -> Path:
    return directory / f"scaling_v1_views{views}.json"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dir", type=Path, default=bench.DEFAULT_BENCH.parent)
    p.add_argument("--views", type=int, nargs="+", default=list(DEFAULT_SCALING_VIEWS))
    p.add_argument("--scaling-samples", type=int, default=DEFAULT_SCALING_SAMPLES)
    p.add_argument("--regenerate", action="store_true")
    args = p.parse_args(argv)
    jobs = [(args.dir / bench.DEFAULT_BENCH.name, bench.DEFAULT_SEED, bench.DEFAULT_SAMPLES, bench.DEFAULT_VIEWS)]
    calibration = (args.dir / CALIBRATION_NAME, bench.DEFAULT_SEED + CALIBRATION_SEED_OFFSET, bench.DEFAULT_SAMPLES, bench.DEFAULT_VIEWS)
    jobs.append(calibration)
    jobs += [(scaling_path(args.dir, n), bench.DEFAULT_SEED + n, args.scaling_samples, n) for n in args.views]
    for path, seed, samples, views in jobs:
        if path.exists() and not args.regenerate:
            print(f"{path}: kept", file=sys.stderr)
            continue
        started = time.time()
        bench.generate(path, seed, samples, views, bench.DEFAULT_CLIP_FRAMES)
        print(f"{path}: {samples} samples x {views} views in {time.time() - started:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
