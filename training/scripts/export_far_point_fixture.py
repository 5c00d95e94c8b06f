"""Write the far-point regression fixture (`tests/fixtures/far_points/cases.json`).

Samples of the held-out synthetic benchmark (`make_bench_sets.py`, validation motions)
on which the solver once answered joints metres from the truth with a small
covariance (issue 16, "never a confident far-away point"): each case keeps the
sample's cameras, its 9 frames of 2D (keypoints, sigma/scores as the set has them),
the truth of the centre frame in mm, and where it came from.

Usage: .venv/bin/python training/scripts/export_far_point_fixture.py [--ids 44 132 176]
"""

import argparse
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SET = ROOT / "training/.cache/bench/synthetic_v1.json"
OUT = ROOT / "tests/fixtures/far_points/cases.json"
#: Samples with a joint over 2 m off at f79f66e with views discounted (upose3d, upose3d+temporal).
DEFAULT_IDS = (44, 132, 176)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", type=Path, default=SET)
    parser.add_argument("--ids", type=int, nargs="+", default=list(DEFAULT_IDS))
    args = parser.parse_args()
    bench = json.loads(args.set.read_text())
    by_id = {s["id"]: s for s in bench["samples"]}
    centre = bench["centre_frame"]
    cases = []
    for sample_id in args.ids:
        s = by_id[sample_id]
        cases.append({
            "id": sample_id,
            "source": s["source"],
            "file": s["file"],
            "start_frame": s["start_frame"],
            "stride": s["stride"],
            "cameras": s["cameras"],
            "frames": s["frames"],
            "truth_centre_mm": s["joints3d_mm"][centre],
        })
    fixture = {
        "generated_by": "training/scripts/export_far_point_fixture.py",
        "bench_generator": {k: bench["generator"][k] for k in ("script", "seed", "samples", "views", "clip_frames", "split")},
        "units": bench["units"],
        "joints": bench["joints"],
        "centre_frame": centre,
        "cases": cases,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(fixture, separators=(",", ":")))
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(cases)} cases)")


if __name__ == "__main__":
    main()
