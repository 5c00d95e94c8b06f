#!/usr/bin/env python3
"""Synthetic rig trials: long takes of one random rig, for the camera health checks and rig refinement.

Writes, once (again only with ``--regenerate``), into ``training/.cache/bench/``
``rig_trials_v1_views{N}.json`` for N in ``--views`` (default 4 8): ``--trials``
samples (default 100), each ONE random rig of N cameras (the toolkit's
``synth.random_rig``, as the benchmark sets) watching ONE continuous motion of
``--frames`` consecutive frames (default 300) of a validation-split mocap file
(``mocap.VALIDATION``, never trained on). Seed per N: ``--seed`` + N.

Frames: a file is used only if it holds ``--frames`` frames at one rate; the start and
the stride come from the toolkit's ``synth.window_frames`` (a target rate among
``SynthConfig.target_fps``, the stride lowered until the take fits), so every take is
``--frames`` consecutive frames at one fixed rate (``fps`` per sample: 30 for the
Bandai files, 40 or 60 for CMU 131_03 at 120 Hz).

2D: the true projection plus isotropic Gaussian noise of one standard deviation per
trial, ``noise_px`` ~ U(2, 5) px (rounded to 3 decimals), and every reported sigma is
``[noise_px, noise_px]``; then the toolkit's gross errors at their default rates
(``synth._swaps``, ``synth._occlusions``, ``synth._outliers``, sized on the subject's
per-frame box, see ``body_box_size``; keypoints whose content lies outside the image or
behind the camera are not reported). Not applied: the bad
view, the truncation (principal-point shift), the toolkit's box-relative base noise and
its sigma model; gross errors do not show in sigma (flagged-outlier probability 0,
occlusion guess sigma gain 1). The cameras written are the TRUE cameras of the 2D.

Format ``upose3d-synthetic-bench-v1`` (see ``bench_synthetic.py``, read by
``src/eval/set.rs``): DESIGN.md cameras in mm, ``/v1/triangulate`` frames (raw pixels,
null where not reported, 3 decimals), ground-truth 3D in mm (0.1 mm) and the
``synth.Corruption`` bits per keypoint; extra per-sample keys (``noise_px``, ``fps``,
``stride``, ...) are ignored by the Rust reader. Usage, from the repository root:

    .venv/bin/python training/scripts/make_rig_trials.py
    .venv/bin/python training/scripts/make_rig_trials.py --views 3 --trials 2 --frames 20 --dir /tmp/x
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import bench_synthetic as bench  # noqa: E402

from upose3d_train import camera as cam_mod  # noqa: E402
from upose3d_train import mocap, skeleton, synth  # noqa: E402
from upose3d_train.synth import Corruption  # noqa: E402

DEFAULT_SEED = 20260214
DEFAULT_VIEWS = (4, 8)
DEFAULT_FRAMES = 300
DEFAULT_TRIALS = 100
NOISE_PX = (2.0, 5.0)
JOINTS = bench.JOINTS  # the 17 COCO joints of the benchmark
M_TO_MM = bench.M_TO_MM
PX_DIGITS = 3
MM_DIGITS = 1
#: The toolkit's corruption defaults with what a rig trial leaves out switched off and the
#: gross errors kept blind in sigma (sigma is the trial's noise sd everywhere). The base-noise
#: fields (noise_frac, ...) are unused: the noise is ``noise_px`` (see ``corrupt_px``).
CORRUPTION_OVERRIDES = {
    "bad_view_probability": 0.0,
    "truncation_probability": 0.0,
    "outlier_flagged_probability": 0.0,
    "occlusion_guess_sigma_gain": (1.0, 1.0),
}


def trials_path(directory: Path, views: int) -> Path:
    return directory / f"rig_trials_v1_views{views}.json"


def synth_config(frames: int) -> synth.SynthConfig:
    return synth.SynthConfig(window=frames, joints=JOINTS, corruption=synth.corruption_config(CORRUPTION_OVERRIDES))


@dataclass(frozen=True)
class Trial:
    cameras: list  # true cameras, metres
    joints3d: np.ndarray  # (T, J, 3) metres
    true_keypoints: np.ndarray  # (T, V, J, 2) raw pixels of the true projection (NaN behind)
    keypoints: np.ndarray  # (T, V, J, 2) reported, NaN where not reported
    labels: np.ndarray  # (T, V, J) Corruption bits
    noise_px: float
    subject: synth.SubjectAugmentation
    clip: mocap.MocapClip
    start_frame: int
    stride: int

    @property
    def fps(self) -> float:
        return self.clip.fps / self.stride


def body_box_size(uv: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(V,) the subject's box size per view: the median over frames of the largest side of
    that frame's box of usable true keypoints (``synth.view_box_size`` frame by frame). Over a
    long take ``synth.view_box_size`` would be the box of the whole path walked, which would
    blow up the occlusion radii and the outlier box that the toolkit sizes on it."""
    sizes = np.stack([synth.view_box_size(uv[t : t + 1], ok[t : t + 1]) for t in range(uv.shape[0])])  # (T, V)
    counts = ok.sum(axis=2)  # (T, V)
    out = np.ones(uv.shape[1])
    for v in range(uv.shape[1]):
        good = sizes[counts[:, v] >= 2, v]
        if good.size:
            out[v] = float(np.median(good))
    return out


def corrupt_px(rng, cameras, joints3d, names, noise_px: float, cfg: synth.CorruptionConfig):
    """``synth.corrupt`` without truncation shift and bad view, its base noise replaced by
    isotropic Gaussian noise of ``noise_px`` with that sigma: returns (truth, observed)."""
    truth, front = synth.project_views(cameras, joints3d)
    inside = np.stack([cam_mod.inside_image(c, truth[:, v]) for v, c in enumerate(cameras)], axis=1)
    box = body_box_size(truth, front & inside)
    n_joints = truth.shape[2]
    obs = synth._Observed(
        keypoints=truth + noise_px * rng.normal(size=truth.shape),
        sigma=np.full(truth.shape, noise_px),
        present=front.copy(),
        labels=np.where(front, int(Corruption.NONE), int(Corruption.BEHIND_CAMERA)).astype(synth.LABEL_DTYPE),
        source_joint=np.broadcast_to(np.arange(n_joints, dtype=np.int16), front.shape).copy(),
    )
    synth._swaps(rng, obs, names, cfg)
    content = obs.content_truth(truth)
    outside = np.stack([~cam_mod.inside_image(c, content[:, v]) for v, c in enumerate(cameras)], axis=1)
    obs.labels[obs.present & outside] |= synth.LABEL_DTYPE(int(Corruption.TRUNCATED))
    obs.present &= ~outside
    synth._occlusions(rng, obs, content, box, cfg)
    synth._outliers(rng, obs, content, box, cameras, cfg, names)
    return truth, obs


def eligible_clips(frames: int, mocap_root: Path | None = None) -> list[mocap.MocapClip]:
    """Validation clips holding ``frames`` consecutive frames at one rate."""
    clips = [mocap.load_clip(p, s) for s, p in mocap.split_files(mocap_root)[mocap.VALIDATION]]
    return [c for c in clips if c.num_frames >= frames]


def make_trial(rng: np.random.Generator, clips, n_views: int, cfg: synth.SynthConfig) -> Trial:
    """One trial: a clip (weighted by its frames, as ``SynthDataset.sample``), a take of
    ``cfg.window`` frames, marker offsets, subject augmentation, a rig and the 2D."""
    weights = np.array([c.num_frames for c in clips], dtype=float)
    clip = clips[int(rng.choice(len(clips), p=weights / weights.sum()))]
    start, stride = synth.window_frames(rng, clip.num_frames, clip.fps, cfg)
    joints3d = clip.canonical(slice(start, start + (cfg.window - 1) * stride + 1, stride),
                              skeleton.sample_marker_offsets(rng), cfg.joints)  # fmt: skip
    noise_px = round(float(rng.uniform(*NOISE_PX)), PX_DIGITS)
    subject, aug = synth.augment_subject(rng, joints3d, cfg.joints, cfg.subject)
    cameras = synth.random_rig(rng, subject, n_views, cfg.rig)
    truth, obs = corrupt_px(rng, cameras, subject, cfg.joints, noise_px, cfg.corruption)
    keypoints = np.where(obs.present[..., None], obs.keypoints, np.nan)
    return Trial(cameras, subject, truth, keypoints, obs.labels, noise_px, aug, clip, start, stride)


def _nullable_rows(a: np.ndarray, digits: int) -> list:
    """(T, V, J, 2) -> nested lists, rounded, NaN rows as null."""
    T, V, J, _ = a.shape
    r = np.round(a, digits)
    ok = np.isfinite(r).all(axis=-1).reshape(-1).tolist()
    flat = [p if k else None for p, k in zip(r.reshape(-1, 2).tolist(), ok)]
    return [[flat[(t * V + v) * J:(t * V + v + 1) * J] for v in range(V)] for t in range(T)]


def trial_json(i: int, trial: Trial) -> dict:
    names = [c.name for c in trial.cameras]
    kp = _nullable_rows(trial.keypoints, PX_DIGITS)
    sd = [trial.noise_px, trial.noise_px]
    frames = [
        {"views": [{"camera": names[v], "keypoints": kp[t][v], "sigma": [None if k is None else sd for k in kp[t][v]]}
                   for v in range(len(names))]}
        for t in range(len(kp))
    ]  # fmt: skip
    return {
        "id": i,
        "source": trial.clip.source.name, "file": trial.clip.path.name,
        "start_frame": int(trial.start_frame), "stride": int(trial.stride), "fps": round(float(trial.fps), 3),
        "mirrored": bool(trial.subject.mirrored),
        "noise_px": trial.noise_px,
        "cameras": [bench.camera_mm(c) for c in trial.cameras],
        "frames": frames,
        "joints3d_mm": np.round(trial.joints3d * M_TO_MM, MM_DIGITS).tolist(),
        "labels": trial.labels.astype(int).tolist(),  # [T][V][J] Corruption bits
        "reported": int(np.isfinite(trial.keypoints[..., 0]).sum()),
        "corruption_summary": {c.name: int(np.count_nonzero(trial.labels & int(c.value)))
                               for c in Corruption if c.value},
    }  # fmt: skip


def generate(path: Path, seed: int, n_trials: int, n_views: int, n_frames: int, mocap_root: Path | None = None) -> dict:
    """Writes one file; returns its generator summary."""
    cfg = synth_config(n_frames)
    clips = eligible_clips(n_frames, mocap_root)
    if not clips:
        raise SystemExit(f"no validation clip holds {n_frames} frames")
    rng = np.random.default_rng(seed)
    cc = cfg.corruption
    generator = {
        "script": "training/scripts/make_rig_trials.py",
        "seed": seed, "trials": n_trials, "views": n_views, "frames": n_frames,
        "split": mocap.VALIDATION,
        "clips": [{"file": f"{c.source.name}/{c.path.name}", "frames": c.num_frames, "fps": round(c.fps, 3)}
                  for c in clips],
        "frame_rate": "per sample (`fps`, `stride`): the take is consecutive frames at clip fps / stride, "
                      "stride from synth.window_frames (target_fps " + str(list(cfg.target_fps)) + ")",
        "noise_px_range": list(NOISE_PX),
        "noise": "isotropic Gaussian, one sd per trial (`noise_px`), the same for every keypoint; "
                 "sigma = [noise_px, noise_px] for every reported keypoint (gross errors included)",
        "corruptions": {
            "swaps": {"swap_probability_per_view": cc.swap_probability, "groups": list(synth.SWAP_GROUPS)},
            "occlusions": {"blobs_per_view_poisson_mean": cc.occlusion_blobs_per_view,
                           "radius_frac_of_box": list(cc.occlusion_radius_frac),
                           "drop_probability": cc.occlusion_drop_probability,
                           "guess_error_frac_of_radius": cc.occlusion_guess_error_frac},
            "outliers": {"rate_per_keypoint_uniform": list(cc.outlier_rate), "box_expand": cc.outlier_box_expand,
                         "anywhere_probability": cc.outlier_anywhere_probability, "flagged_in_sigma": False},
            "outside_image_or_behind_camera": "not reported (labels TRUNCATED / BEHIND_CAMERA)",
            "box": "per view, the median over frames of the subject's per-frame keypoint box (px)",
            "per": "rates are per trial as the toolkit's per sample; swaps and occlusion blobs hold for a "
                   "random span of the take",
        },
        "not_applied": ["bad view", "truncation (principal-point shift)", "camera perturbation",
                        "toolkit base noise and sigma model"],
        "cameras": "true cameras of the 2D (toolkit metres x 1000 = mm)",
        "rounding": {"pixels_decimals": PX_DIGITS, "joints3d_mm_decimals": MM_DIGITS},
        "corruption_overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in CORRUPTION_OVERRIDES.items()},
        "synth_config": dataclasses.asdict(cfg),
        "git_head": bench.git(["rev-parse", "HEAD"]),
        "toolkit_has_uncommitted_changes": bool(bench.git(["status", "--porcelain", "--", "training/upose3d_train"])),
    }  # fmt: skip
    header = {
        "format": bench.BENCH_FORMAT,
        "generator": generator,
        "units": "mm",
        "joints": list(JOINTS),
        "centre_frame": n_frames // 2,
        "corruption_bits": {c.name: int(c.value) for c in Corruption},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    dumps = lambda obj: json.dumps(obj, separators=(",", ":"), allow_nan=False)  # noqa: E731
    with open(tmp, "w") as f:
        f.write(dumps(header)[:-1] + ',"samples":[')
        for i in range(n_trials):
            f.write(("," if i else "") + dumps(trial_json(i, make_trial(rng, clips, n_views, cfg))))
        f.write("]}\n")
    os.replace(tmp, path)
    return generator


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dir", type=Path, default=bench.DEFAULT_BENCH.parent)
    p.add_argument("--views", type=int, nargs="+", default=list(DEFAULT_VIEWS))
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES)
    p.add_argument("--trials", type=int, default=DEFAULT_TRIALS)
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="base seed; a file of N views uses seed + N")
    p.add_argument("--regenerate", action="store_true")
    args = p.parse_args(argv)
    if args.frames < 1 or args.trials < 1:
        raise SystemExit("--frames and --trials must be positive")
    for views in args.views:
        path = trials_path(args.dir, views)
        if path.exists() and not args.regenerate:
            print(f"{path}: kept", file=sys.stderr)
            continue
        started = time.time()
        generate(path, args.seed + views, args.trials, views, args.frames)
        print(f"{path}: {args.trials} trials x {views} views x {args.frames} frames in {time.time() - started:.1f} s "
              f"({path.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
