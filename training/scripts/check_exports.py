#!/usr/bin/env python3
"""Independent check of the C3D and BVH exports against the result and skeleton JSON they came from.

Reads the files with third-party readers, never with this project's code: C3D with
py-c3d (``c3d.Reader``), BVH with bvhio (parsing, Euler angles and forward kinematics
through its joint hierarchy). Both pinned in ``training/requirements.txt``.

C3D (``--c3d``, needs ``--result``): POINT:LABELS (stripped) == the result's ``joints``
in order, POINT:RATE == ``frame_rate`` (1e-6 relative), POINT:UNITS == ``units``, one
frame per result frame (an empty POINT:UNITS passes for "unknown"); every non-null
keypoint at most ``--tol`` (Euclidean, in the file's units, default 1e-3) from the
stored point (world frame, unchanged); null keypoints invalid (residual -1) and non-null
ones valid; the residual is the reprojection error in pixels quantized with
|POINT:SCALE| = s (within s/2 of min(err, 255 s)); one analog channel per joint (labels
``<joint>_sd``-style, reported), one sample per frame, value = the largest standard
deviation of the joint's covariance (sqrt of the largest eigenvalue of the symmetric 3x3
from its upper triangle [cxx, cxy, cxz, cyy, cyz, czz]), 0 where the joint or its
covariance is null (1e-3 relative).

BVH (``--bvh``, needs ``--skeleton``, the skeleton fit JSON the writer produced):
Frame Time == 1/frame_rate (1e-6 absolute), one motion row per fitted frame, each row as
many values as the hierarchy has channels; for every frame and every entry of ``markers``
(BVH joint -> take joint) the FK world position of the BVH joint, mapped back to the world
frame (``axes`` "opensim": BVH (X, Y, Z) = world (y, z, x); "world": unchanged), within
the tolerance of the fitted ``keypoints3d`` (``--tol`` if given, else 1e-3 for "m" and
1e-2 for "mm"/"unknown": the BVH's 6-decimal degrees add up along chains); the distance
of every joint to its parent constant over the take (std <= 1e-6 mean + tol). Root
position channels ADD to the root's OFFSET (bvhio replaces it; the script shifts its FK by
the OFFSET, ``--root-position replace`` to not). Reported, not checked: the mean bone
lengths against the skeleton's ``bones`` where the names are BVH joints, and, with
``--result``, the distance from the fitted to the solved keypoints (mean, p95).

Prints one line per check (PASS/FAIL, what, the worst deviation, the tolerance) and
``info`` lines; exit status 0 when every check passes, 1 otherwise. Usage, from the
repository root:

    .venv/bin/python training/scripts/check_exports.py --result run.json --c3d run.c3d
    .venv/bin/python training/scripts/check_exports.py --result run.json --bvh run.bvh \\
        --skeleton run.skeleton.json --report /tmp/check.json

bvhio builds its keyframes in time quadratic in the frame count (about 1 s for 1,000
frames of a 20-joint chain, 8 s for 4,000) and computes in float32 (about 1e-7 relative).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

C3D_RATE_REL_TOL = 1e-6
ANALOG_REL_TOL = 1e-3
BVH_FRAME_TIME_TOL = 1e-6
BONE_STD_REL = 1e-6
DEFAULT_TOL = 1e-3
#: BVH tolerance when --tol is not given, per skeleton units (anything else: "mm").
BVH_DEFAULT_TOL = {"m": 1e-3, "mm": 1e-2}
#: World (x, y, z) from BVH (X, Y, Z), per skeleton ``axes``.
AXES_TO_WORLD = {"opensim": [2, 0, 1], "world": [0, 1, 2]}


@dataclass
class Check:
    name: str
    ok: bool
    worst: float | None = None
    tol: float | None = None
    n: int | None = None
    note: str = ""

    def line(self) -> str:
        worst = "-" if self.worst is None else f"{self.worst:.3g}"
        tol = "" if self.tol is None else f"  tol {self.tol:.3g}"
        n = "" if self.n is None else f"  n={self.n}"
        note = f"  ({self.note})" if self.note else ""
        return f"{'PASS' if self.ok else 'FAIL'}  {self.name:<46} worst {worst}{tol}{n}{note}"


@dataclass
class Report:
    checks: list[Check] = field(default_factory=list)
    info: dict = field(default_factory=dict)

    def check(self, name: str, ok: bool, **kw) -> Check:
        c = Check(name, bool(ok), **kw)
        self.checks.append(c)
        print(c.line(), flush=True)
        return c

    def note(self, key: str, value, text: str | None = None) -> None:
        self.info[key] = value
        print(f"info  {key:<46} {value if text is None else text}", flush=True)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def to_json(self) -> dict:
        return {"ok": self.ok, "checks": [asdict(c) for c in self.checks], "info": self.info}


def _vec(v, n: int) -> np.ndarray | None:
    """A JSON list of n finite numbers as an array, else None (null, short, NaN)."""
    if v is None or len(v) != n or any(x is None for x in v):
        return None
    a = np.asarray(v, dtype=float)
    return a if np.all(np.isfinite(a)) else None


def _per_joint(values, n_joints: int, width: int) -> list:
    values = values if values is not None else [None] * n_joints
    return [_vec(v, width) if v is not None else None for v in values] + [None] * (n_joints - len(values))


def _scalar(v) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else float(v)


def max_sd(cov6: np.ndarray) -> float:
    """sqrt of the largest eigenvalue of the symmetric 3x3 from [cxx, cxy, cxz, cyy, cyz, czz]."""
    xx, xy, xz, yy, yz, zz = cov6
    m = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    return math.sqrt(max(float(np.linalg.eigvalsh(m)[-1]), 0.0))


def _worst(values) -> float | None:
    return float(max(values)) if len(values) else None


# ---------------------------------------------------------------------------------------------- C3D


def read_c3d(path: Path) -> dict:
    """Everything the checks need from a C3D file, read with py-c3d."""
    import c3d

    with open(path, "rb") as fh, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = c3d.Reader(fh)

        def param(key):
            return r.get(key)

        units = param("POINT:UNITS")
        analog_labels = param("ANALOG:LABELS")
        frames = [(points, analog) for _, points, analog in r.read_frames()]
        return {
            "labels": [s.strip() for s in r.point_labels],
            "rate": float(r.point_rate),
            "units": None if units is None else units.string_value.strip(),
            "scale": float(r.point_scale),
            "frame_count": int(r.frame_count),
            "analog_used": int(r.analog_used),
            "analog_rate": float(r.analog_rate) if r.analog_used else 0.0,
            "analog_per_frame": int(r.analog_per_frame) if r.analog_used else 0,
            "analog_labels": [] if analog_labels is None else [s.strip() for s in analog_labels.string_array],
            "analog_scale": float(np.max(np.abs(r.get_analog_transform()[0]))) if r.analog_used else 0.0,
            "points": [p for p, _ in frames],
            "analog": [a for _, a in frames],
            "warnings": [str(w.message).split("\n")[0].strip() for w in caught],
        }


def check_c3d(report: Report, path: Path, result: dict, tol: float) -> None:
    try:
        c = read_c3d(path)
    except Exception as e:  # noqa: BLE001 -- a file the reader rejects is a failed check
        report.check("c3d readable (py-c3d)", False, note=f"{type(e).__name__}: {e}")
        return
    report.check("c3d reader warnings", not c["warnings"], n=len(c["warnings"]), note="; ".join(c["warnings"]))
    joints = list(result["joints"])
    n_joints = len(joints)
    frames = result["frames"]

    report.check("c3d POINT:LABELS == joints", c["labels"] == joints, n=len(c["labels"]),
                 note="" if c["labels"] == joints else f"{c['labels']} != {joints}")
    rate = float(result["frame_rate"])
    rel = abs(c["rate"] - rate) / abs(rate) if rate else math.inf
    report.check("c3d POINT:RATE == frame_rate", rel <= C3D_RATE_REL_TOL, worst=rel, tol=C3D_RATE_REL_TOL,
                 note=f"{c['rate']} vs {rate}, relative")
    # C3D has no word for unknown units: an empty POINT:UNITS stands for "unknown".
    units_ok = c["units"] == result["units"] or (result["units"] == "unknown" and c["units"] == "")
    report.check("c3d POINT:UNITS == units", units_ok, note=f"{c['units']!r} vs {result['units']!r}"
                 + (", empty accepted for unknown" if result["units"] == "unknown" else ""))
    n_read = len(c["points"])
    report.check("c3d frames == len(frames)", c["frame_count"] == len(frames) == n_read, n=len(frames),
                 note=f"header/parameters {c['frame_count']}, data blocks {n_read}")
    s = abs(c["scale"])
    report.note("c3d POINT:SCALE", c["scale"])

    dist, invalid_nonnull, valid_null, res_dev = [], 0, 0, []
    cap = 255.0 * s
    expected_sd, analog_rel, analog_shape_bad = [], [], 0
    analog_ok_layout = c["analog_used"] == n_joints and c["analog_per_frame"] == 1
    analog_abs = 1e-9 + (c["analog_scale"] / 2 if c["scale"] > 0 else 0.0)  # integer C3D: half a step
    worst_where, worst_d = None, 0.0
    for f in range(min(n_read, len(frames))):
        fr = frames[f] or {}
        kp = _per_joint(fr.get("keypoints3d"), n_joints, 3)
        cov = _per_joint(fr.get("covariance"), n_joints, 6)
        err = (fr.get("reprojection_error_px") or []) + [None] * n_joints
        pts = c["points"][f].astype(float)
        for j in range(min(n_joints, len(pts))):
            valid = pts[j, 3] >= 0
            if kp[j] is None:
                valid_null += bool(valid)
                continue
            if not valid:
                invalid_nonnull += 1
                continue
            d = float(np.linalg.norm(pts[j, :3] - kp[j]))
            if not dist or d > worst_d:
                worst_d, worst_where = d, (f, joints[j])
            dist.append(d)
            e = _scalar(err[j])
            if e is not None and s > 0:
                res_dev.append(abs(pts[j, 3] - min(e, cap)))
        if analog_ok_layout:
            a = np.asarray(c["analog"][f], dtype=float)
            if a.shape != (n_joints, 1):
                analog_shape_bad += 1
                continue
            for j in range(n_joints):
                want = max_sd(cov[j]) if kp[j] is not None and cov[j] is not None else 0.0
                expected_sd.append(want)
                analog_rel.append(max(abs(a[j, 0] - want) - analog_abs, 0.0) / max(abs(want), 1e-12))

    report.check("c3d non-null keypoints stored (|xyz - kp|)", bool(dist) and max(dist) <= tol, worst=_worst(dist),
                 tol=tol, n=len(dist), note="" if worst_where is None else f"worst at frame {worst_where[0]}, "
                 f"{worst_where[1]}")
    report.check("c3d null <=> residual -1", invalid_nonnull == 0 and valid_null == 0,
                 worst=float(invalid_nonnull + valid_null),
                 note=f"{invalid_nonnull} non-null stored invalid, {valid_null} null stored valid")
    res_tol = s / 2 + 1e-6
    report.check("c3d residual == reprojection error (quantized)", s > 0 and all(d <= res_tol for d in res_dev),
                 worst=_worst(res_dev), tol=res_tol, n=len(res_dev), note=f"px, step {s:g}, cap {cap:g}")

    report.note("c3d ANALOG:LABELS", c["analog_labels"], ", ".join(c["analog_labels"]) or "(none)")
    labels_ok = len(c["analog_labels"]) == n_joints and all(
        lab.lower().startswith(j.lower()) for lab, j in zip(c["analog_labels"], joints))
    report.check("c3d one analog channel per joint, <joint>_sd", labels_ok and c["analog_used"] == n_joints,
                 n=c["analog_used"], note=f"ANALOG:USED {c['analog_used']}, {len(c['analog_labels'])} labels")
    report.check("c3d one analog sample per frame", c["analog_per_frame"] == 1 and analog_shape_bad == 0,
                 note=f"ANALOG:RATE {c['analog_rate']}, POINT:RATE {c['rate']}")
    report.check("c3d analog == largest sd of covariance", analog_ok_layout and analog_shape_bad == 0
                 and bool(analog_rel) and max(analog_rel) <= ANALOG_REL_TOL, worst=_worst(analog_rel),
                 tol=ANALOG_REL_TOL, n=len(analog_rel), note="relative")


# ---------------------------------------------------------------------------------------------- BVH


def scan_bvh_motion(path: Path) -> dict:
    """The MOTION section as text: declared frame count, frame time, and the value count of each row.

    Done before bvhio reads the file: bvhio loops forever on a file with fewer rows than
    ``Frames:`` declares.
    """
    lines = path.read_text().splitlines()
    try:
        m = next(i for i, ln in enumerate(lines) if ln.strip() == "MOTION")
    except StopIteration:
        raise ValueError("no MOTION line") from None
    rest = [ln.split() for ln in lines[m + 1:] if ln.strip()]
    if len(rest) < 2 or rest[0][0] != "Frames:" or rest[1][:2] != ["Frame", "Time:"]:
        raise ValueError("MOTION must be followed by 'Frames: N' and 'Frame Time: T'")
    return {"frames": int(rest[0][1]), "frame_time": float(rest[1][2]), "row_sizes": [len(r) for r in rest[2:]]}


def bvh_world_positions(path: Path, root_position: str = "add") -> tuple[list[str], list[int], np.ndarray, float, dict]:
    """FK with bvhio: (joint names, parent indices, (F, J, 3) world positions in the BVH frame, frame time, info).

    bvhio's position channels REPLACE the joint's OFFSET; with ``root_position="add"``
    the root's OFFSET (its channelled components) is added to every joint.
    """
    import bvhio

    bvh = bvhio.readAsBvh(str(path))
    layout = bvh.Root.layout()
    bvh_parent = {}
    for joint, _, _ in layout:
        for child in joint.Children:
            bvh_parent[child.Name] = joint.Name
    shift = np.zeros(3)
    non_root_position = []
    for joint, _, _ in layout:
        chans = [ch for ch in joint.Channels if ch.endswith("position")]
        offset = np.array(joint.Offset, dtype=float)
        mask = np.array([f"{a}position" in chans for a in "XYZ"])
        if joint is bvh.Root:
            if root_position == "add":
                shift = np.where(mask, offset, 0.0)
        elif chans:
            non_root_position.append(joint.Name)

    root = bvhio.convertBvhToHierarchy(bvh.Root).loadRestPose(recursive=True)
    joints = [j for j, _, _ in root.layout()]
    names = [j.Name for j in joints]
    index = {n: i for i, n in enumerate(names)}
    parents = [index[bvh_parent[n]] if n in bvh_parent else -1 for n in names]
    n_frames = bvh.FrameCount
    pos = np.zeros((n_frames, len(joints), 3))
    for f in range(n_frames):
        root.loadPose(f, recursive=True)
        for k, j in enumerate(joints):
            pos[f, k] = tuple(j.PositionWorld)
    pos += shift
    info = {"root_offset_shift": shift.tolist(), "non_root_position_channels": non_root_position,
            "channels": {j.Name: list(j.Channels) for j, _, _ in layout}}
    return names, parents, pos, float(bvh.FrameTime), info


def check_bvh(report: Report, path: Path, skel: dict, result: dict | None, tol: float, root_position: str) -> None:
    fitted = skel["keypoints3d"]
    rate = float(skel["frame_rate"])
    try:
        motion = scan_bvh_motion(path)
        import bvhio

        channels = sum(len(j.Channels) for j, _, _ in bvhio.readAsBvh(str(path), loadKeyFrames=False).Root.layout())
    except Exception as e:  # noqa: BLE001
        report.check("bvh readable (bvhio)", False, note=f"{type(e).__name__}: {e}")
        return
    rows = motion["row_sizes"]
    bad_rows = [i for i, n in enumerate(rows) if n != channels]
    report.check("bvh motion rows == Frames:, one value a channel", len(rows) == motion["frames"] and not bad_rows,
                 n=len(rows), note=f"Frames: {motion['frames']}, {channels} channels, "
                 f"{len(bad_rows)} rows of another length")
    if len(rows) < motion["frames"] or bad_rows:
        return
    ft_dev = abs(motion["frame_time"] - 1.0 / rate)
    report.check("bvh Frame Time == 1/frame_rate", ft_dev <= BVH_FRAME_TIME_TOL, worst=ft_dev, tol=BVH_FRAME_TIME_TOL,
                 note=f"{motion['frame_time']} vs 1/{rate}")
    report.check("bvh frames == len(keypoints3d)", motion["frames"] == len(fitted), n=motion["frames"],
                 note=f"{len(fitted)} fitted frames")
    try:
        names, parents, pos_bvh, _, info = bvh_world_positions(path, root_position)
    except Exception as e:  # noqa: BLE001
        report.check("bvh forward kinematics (bvhio)", False, note=f"{type(e).__name__}: {e}")
        return
    report.note("bvh joints", len(names), f"{len(names)}: {', '.join(names)}")
    report.note("bvh root OFFSET added", info["root_offset_shift"])
    report.check("bvh position channels only on the root", not info["non_root_position_channels"],
                 note=", ".join(info["non_root_position_channels"]))
    axes = skel.get("axes")
    if axes not in AXES_TO_WORLD:
        report.check("bvh skeleton axes known", False, note=f"axes {axes!r}")
        return
    pos = pos_bvh[..., AXES_TO_WORLD[axes]]

    take = list(skel["joints"])
    index = {n: i for i, n in enumerate(names)}
    markers = skel.get("markers") or {}
    missing = [b for b in markers if b not in index] + [t for t in markers.values() if t not in take]
    report.check("bvh markers name BVH and take joints", not missing and bool(markers), n=len(markers),
                 note=("missing: " + ", ".join(missing)) if missing else "")
    dev, worst_where, worst_d, nulls = [], None, 0.0, 0
    for f in range(min(len(fitted), len(pos))):
        kp = _per_joint(fitted[f], len(take), 3)
        for b, t in markers.items():
            if b not in index or t not in take:
                continue
            want = kp[take.index(t)]
            if want is None:
                nulls += 1
                continue
            d = float(np.linalg.norm(pos[f, index[b]] - want))
            if not dev or d > worst_d:
                worst_d, worst_where = d, (f, b)
            dev.append(d)
    report.check("bvh FK markers == fitted keypoints3d", bool(dev) and max(dev) <= tol, worst=_worst(dev), tol=tol,
                 n=len(dev), note=(f"{skel.get('units')}, axes {axes}, {nulls} null skipped"
                                   + ("" if worst_where is None else f", worst at frame {worst_where[0]}, "
                                      f"{worst_where[1]}")))

    lengths, bone_std = {}, {}
    for k, p in enumerate(parents):
        if p >= 0:
            d = np.linalg.norm(pos[:, k] - pos[:, p], axis=-1)
            lengths[names[k]] = float(d.mean())
            bone_std[names[k]] = (float(d.std()), BONE_STD_REL * float(d.mean()) + tol)
    over = [n for n, (sd, allowed) in bone_std.items() if sd > allowed]
    worst_bone = max(bone_std, key=lambda n: bone_std[n][0]) if bone_std else None
    report.check("bvh bone lengths constant (std)", bool(bone_std) and not over,
                 worst=None if worst_bone is None else bone_std[worst_bone][0], tol=tol, n=len(bone_std),
                 note=("" if worst_bone is None else f"worst {worst_bone}, tol + 1e-6 mean")
                 + (f", over: {', '.join(over)}" if over else ""))
    bones = skel.get("bones") or {}
    shared = [b for b in bones if b in lengths]
    if shared:
        diffs = {b: abs(lengths[b] - float(bones[b])) for b in shared}
        b = max(diffs, key=diffs.get)
        report.note("bvh mean bone length vs skeleton bones", diffs[b],
                    f"worst |diff| {diffs[b]:.3g} ({b}), {len(shared)} of {len(bones)} bones named as BVH joints")
    elif bones:
        report.note("bvh mean bone length vs skeleton bones", None,
                    f"none of the {len(bones)} bones is named as a BVH joint")

    if result is not None:
        rj = {n: i for i, n in enumerate(result["joints"])}
        d = []
        for f in range(min(len(fitted), len(result["frames"]))):
            kp = _per_joint(fitted[f], len(take), 3)
            solved = _per_joint((result["frames"][f] or {}).get("keypoints3d"), len(result["joints"]), 3)
            for i, t in enumerate(take):
                if t in rj and kp[i] is not None and solved[rj[t]] is not None:
                    d.append(float(np.linalg.norm(kp[i] - solved[rj[t]])))
        stats = {"mean": float(np.mean(d)), "p95": float(np.percentile(d, 95)), "n": len(d)} if d else None
        report.note("fitted vs solved keypoints", stats,
                    "no pairs" if stats is None else
                    f"mean {stats['mean']:.4g}  p95 {stats['p95']:.4g}  n={stats['n']} ({skel.get('units')})")


# ---------------------------------------------------------------------------------------------- main


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--result", type=Path, help="the result JSON of `upose3d run`")
    p.add_argument("--c3d", type=Path, help="C3D export to check (needs --result)")
    p.add_argument("--bvh", type=Path, help="BVH export to check (needs --skeleton)")
    p.add_argument("--skeleton", type=Path, help="the skeleton fit JSON written with the BVH")
    p.add_argument("--tol", type=float, default=None,
                   help=f"position tolerance in the file's units (default {DEFAULT_TOL} for the C3D; "
                   "for the BVH 1e-3 in m, 1e-2 otherwise)")
    p.add_argument("--root-position", choices=("add", "replace"), default="add",
                   help="BVH root position channels add to the root OFFSET (default) or replace it")
    p.add_argument("--report", type=Path, help="write the checks as JSON here")
    args = p.parse_args(argv)
    if args.c3d and not args.result:
        p.error("--c3d needs --result")
    if args.bvh and not args.skeleton:
        p.error("--bvh needs --skeleton")
    if not args.c3d and not args.bvh:
        p.error("nothing to check: give --c3d and/or --bvh")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    report = Report()
    result = json.loads(args.result.read_text()) if args.result else None
    if args.c3d:
        check_c3d(report, args.c3d, result, DEFAULT_TOL if args.tol is None else args.tol)
    if args.bvh:
        skel = json.loads(args.skeleton.read_text())
        tol = BVH_DEFAULT_TOL.get(skel.get("units"), 1e-2) if args.tol is None else args.tol
        check_bvh(report, args.bvh, skel, result, tol, args.root_position)
    failed = sum(not c.ok for c in report.checks)
    print(f"{'OK' if report.ok else 'FAILED'}: {len(report.checks) - failed} of {len(report.checks)} checks passed")
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps({**report.to_json(), "inputs": {
            k: None if getattr(args, k) is None else str(getattr(args, k))
            for k in ("result", "c3d", "bvh", "skeleton")}}, indent=2) + "\n")
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
