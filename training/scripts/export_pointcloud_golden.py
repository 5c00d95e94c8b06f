#!/usr/bin/env python3
"""Write tests/fixtures/pointcloud_golden.json: inputs and expected point clouds.

The cases live in ``upose3d_train.golden``; the Rust tests (src/triangulate/pointcloud.rs)
must reproduce ``expected`` to the file's ``tolerance``. Run from anywhere:

    .venv/bin/python training/scripts/export_pointcloud_golden.py [--output PATH]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from upose3d_train import golden, paths  # noqa: E402

DEFAULT_OUTPUT = paths.fixtures_dir() / "pointcloud_golden.json"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args()
    doc = golden.write_golden(args.output)
    size_kb = args.output.stat().st_size / 1024
    print(f"wrote {args.output} ({len(doc['cases'])} cases, {size_kb:.1f} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
