#!/usr/bin/env python3
"""Synthetic multi-person benchmark for the multi-person ``/v1/triangulate`` (association + tracking).

Writes ``--out`` (default ``training/.cache/bench/multiperson_v1.json``, git-ignored), format
``upose3d-multiperson-bench-v1``: ``--clips`` clips (default 40: as many with 2, 3, 4 and 5
actors), ``--frames`` frames each (default 60) at ``--fps`` (30), ``--views`` cameras
(default 4), the 17 COCO joints of the single-person bench (``bench_synthetic.JOINTS``), mm.
With ``--fixture`` it writes instead the Rust tests' ``tests/fixtures/multiperson/three_actors.json``
(1 clip, 3 actors, 16 frames, 4 views, pixels rounded to 0.01 and sigma to 0.001).

Per clip:

1. **Actors.** K different validation-split motions (``mocap.VALIDATION``, never trained
   on), a window of ``--frames`` frames at ``--fps`` chosen by the toolkit's
   ``synth.window_frames`` (stride = round(file rate / fps); only files holding the whole
   window at exactly that rate are used), the toolkit's marker offsets and subject
   augmentation (mirror, body scale; ``synth.augment_subject``). Each motion's own travel is
   removed (the pelvis is pinned, frame by frame, on the vertical axis) and the actor is
   turned to face along, and moved on, an imposed straight path at 0.5-1.5 m/s.
2. **Close passes.** Actors come in pairs (with an odd K the last one joins a random earlier
   actor): the second of a pair passes the first (opposite heading) or crosses its path
   (45-135 degrees), their pelvis centres 0.3-0.7 m apart at the closest approach, which
   falls at 35-65 % of the clip. Layouts where any two pelvis paths come closer than 0.3 m,
   or leave the capture disc, are drawn again. ``min_pelvis_distance_mm`` is the smallest
   3D distance of two actors' pelvis (``skeleton`` joint ``pelvis``, not one of the 17) over
   the clip.
3. **Rig.** ``synth.random_rig`` around all actors' joints together, with landscape images
   only and the whole volume framed at 50-90 % of the image height (``RIG``), drawn again
   until every actor has at least 15 of its 17 joints inside every image in 80 % of the
   frames, and a bystander fits (6.).
4. **2D.** Each actor's 2D is the toolkit's corruption with its default config
   (``synth.CorruptionConfig()``: base noise and the reported sigma, swaps, occlusion blobs,
   outliers, a bad view), the image-border truncation (``truncation_probability``) off
   because the cameras are shared by every actor, and sized on the actor's per-frame box
   (``make_rig_trials.body_box_size``), not on the box of its whole walk.
5. **Occlusion between persons**, per view and frame, from the true projections: a joint
   (true position in front of the camera and inside the image) is hidden when it is farther
   from the camera than another person's median joint depth and falls inside that person's
   image silhouette (capsules around head, torso and limb segments, radius a few % of the
   occluder's box, ``SILHOUETTE``). A hidden keypoint is dropped (null), or with probability
   0.3 replaced by the nearer person's reported keypoint of its nearest joint (sigma kept:
   the detector does not know). ``occluded_keypoints`` counts the hidden actor joints.
6. **Bystander.** One more person, a held-out motion pinned in place, standing between
   one random camera and the actors (1 m from it at least, 0.5 m nearer to it than every
   actor's pelvis), with at least 11 joints inside that image in every frame and none
   inside any other image (checked by projection; drawn again, then the next view, then a
   new rig, then new motions and paths); corrupted like an actor, listed only in
   ``bystander_view``, owner -1. It also occludes the actors behind it.
7. **Listing.** A person with fewer than 5 reported joints in a view is not listed there
   (no detection); the persons of every view of every frame are shuffled independently.
   ``owners[f][v][i]`` is the actor index (0..K-1, -1: bystander) of
   ``frames[f].views[v].persons[i]``. Every view is present in every frame.

Keypoints are raw (distorted) pixels; cameras are ``bench_synthetic.camera_mm`` objects;
ground truth ``joints3d_mm`` is actor-major ``[actor][frame][joint][xyz]``. The set rounds
pixels to 0.001, sigma to 0.0001 and mm to 0.1 (the fixture: 0.01, 0.001, 0.1). Per-clip
provenance (files, windows) and statistics are in ``generator``. Usage, from the repository
root::

    .venv/bin/python training/scripts/make_multiperson_set.py
    .venv/bin/python training/scripts/make_multiperson_set.py --fixture
    .venv/bin/python training/scripts/make_multiperson_set.py --clips 2 --frames 12 --out /tmp/x.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import bench_synthetic as bench  # noqa: E402
import make_rig_trials as trials  # noqa: E402

from upose3d_train import camera as cam_mod  # noqa: E402
from upose3d_train import mocap, paths, skeleton, synth  # noqa: E402
from upose3d_train.synth import Corruption  # noqa: E402

FORMAT = "upose3d-multiperson-bench-v1"
SCRIPT = "training/scripts/make_multiperson_set.py"
DEFAULT_OUT = paths.cache_dir() / "bench" / "multiperson_v1.json"
DEFAULT_SEED = 20260307
DEFAULT_CLIPS = 40
#: Actors per clip, cycled over the clips (clip i has ACTOR_COUNTS[i % 4] actors).
ACTOR_COUNTS = (2, 3, 4, 5)
DEFAULT_FRAMES = 60
DEFAULT_VIEWS = 4
DEFAULT_FPS = 30.0

FIXTURE_OUT = bench.REPO / "tests" / "fixtures" / "multiperson" / "three_actors.json"
FIXTURE = {"clips": 1, "actors": 3, "frames": 16, "views": 4}

JOINTS = bench.JOINTS  # the 17 COCO joints
PELVIS = "pelvis"
#: Joints computed per actor: the 17 written, then the pelvis (paths and distances only).
NAMES = (*JOINTS, PELVIS)
PELVIS_INDEX = len(JOINTS)
M_TO_MM = bench.M_TO_MM

#: Decimals written: (pixels, sigma, mm) of the full set and of the Rust fixture.
SET_DIGITS = (3, 4, 1)
FIXTURE_DIGITS = (2, 3, 1)

# ---- paths
SPEED_M_S = (0.5, 1.5)
CLOSEST_APPROACH_M = (0.3, 0.7)
#: Closest approach of a pair at this fraction of the clip's duration.
MEET_TIME_FRAC = (0.35, 0.65)
#: A pair passes (opposite headings, this sd in degrees) with this probability, else crosses.
PASS_PROBABILITY = 0.5
PASS_HEADING_SD_DEG = 10.0
CROSS_ANGLE_DEG = (45.0, 135.0)
#: Where a free actor is at its meeting time: uniform in this disc around the volume centre.
MEET_DISC_RADIUS_M = 1.0
#: Every pelvis stays in this disc; no two pelvis paths closer than MIN_SEPARATION_M.
VOLUME_RADIUS_M = 3.0
MIN_SEPARATION_M = CLOSEST_APPROACH_M[0]
LAYOUT_TRIES = 1000
#: Mirror and body scale as the toolkit draws them; yaw and position come from the path.
SUBJECT = dataclasses.replace(synth.SubjectConfig(), position_m=0.0)

# ---- rig
RIG = dataclasses.replace(synth.RigConfig(), aspect_ratios=(16 / 9, 4 / 3), subject_height_frac=(0.5, 0.9))
RIG_TRIES = 500
#: An actor is "in" an image in a frame with at least this many joints inside it ...
IN_IMAGE_JOINTS = 15
#: ... and must be in every image in at least this fraction of the frames.
MIN_IN_IMAGE_FRAC = 0.8

# ---- corruption
#: The cameras are shared by every person: no per-person principal-point shift.
CORRUPTION_OVERRIDES = {"truncation_probability": 0.0}
#: Persons with fewer reported joints in a view are not listed in it.
MIN_LISTED_JOINTS = 5

# ---- occlusion between persons: capsules (joint a, joint b, radius as a fraction of the box)
HEAD_RADIUS_FRAC = 0.045
NECK_RADIUS_FRAC = 0.03
TORSO_RADIUS_FRAC = 0.05
ARM_RADIUS_FRAC = 0.03
LEG_RADIUS_FRAC = 0.04
SILHOUETTE = (
    ("left_ear", "right_ear", HEAD_RADIUS_FRAC), ("left_eye", "left_ear", HEAD_RADIUS_FRAC),
    ("right_eye", "right_ear", HEAD_RADIUS_FRAC), ("nose", "left_eye", HEAD_RADIUS_FRAC),
    ("nose", "right_eye", HEAD_RADIUS_FRAC),
    ("nose", "left_shoulder", NECK_RADIUS_FRAC), ("nose", "right_shoulder", NECK_RADIUS_FRAC),
    ("left_shoulder", "right_shoulder", TORSO_RADIUS_FRAC), ("left_hip", "right_hip", TORSO_RADIUS_FRAC),
    ("left_shoulder", "left_hip", TORSO_RADIUS_FRAC), ("right_shoulder", "right_hip", TORSO_RADIUS_FRAC),
    ("left_shoulder", "right_hip", TORSO_RADIUS_FRAC), ("right_shoulder", "left_hip", TORSO_RADIUS_FRAC),
    *((f"{s}_shoulder", f"{s}_elbow", ARM_RADIUS_FRAC) for s in skeleton.SIDES),
    *((f"{s}_elbow", f"{s}_wrist", ARM_RADIUS_FRAC) for s in skeleton.SIDES),
    *((f"{s}_hip", f"{s}_knee", LEG_RADIUS_FRAC) for s in skeleton.SIDES),
    *((f"{s}_knee", f"{s}_ankle", LEG_RADIUS_FRAC) for s in skeleton.SIDES),
)  # fmt: skip
#: A hidden keypoint is replaced by the occluder's nearest keypoint with this probability, else dropped.
OCCLUSION_SWAP_PROBABILITY = 0.3

# ---- bystander
BYSTANDER = -1  # its owner index
#: Horizontal distance to its camera: uniform from this to (nearest actor pelvis - clearance).
BYSTANDER_MIN_DISTANCE_M = 1.0
BYSTANDER_CLEARANCE_M = 0.5
#: Horizontal direction within this fraction of the half field of view of its camera.
BYSTANDER_ANGLE_FRAC = 0.8
#: Joints inside its camera's image in every frame (a near person may be cut off at the legs).
BYSTANDER_IN_IMAGE_JOINTS = 11
BYSTANDER_TRIES = 200
#: Clips whose actors leave no rig with room for a bystander are drawn again (motions, paths).
CLIP_TRIES = 20


# --------------------------------------------------------------------------- motions


def eligible_clips(n_frames: int, fps: float, mocap_root: Path | None = None) -> list[mocap.MocapClip]:
    """Validation clips holding ``n_frames`` frames at exactly ``fps`` (an integer stride)."""
    out = []
    for source, path in mocap.split_files(mocap_root)[mocap.VALIDATION]:
        clip = mocap.load_clip(path, source)
        stride = max(1, int(round(clip.fps / fps)))
        if abs(clip.fps / stride - fps) <= 1e-3 * fps and (n_frames - 1) * stride < clip.num_frames:
            out.append(clip)
    return out


@dataclass(frozen=True)
class Window:
    """A motion window: where it comes from and its canonical joints ``NAMES`` (T, J + 1, 3) m."""

    clip: mocap.MocapClip
    start: int
    stride: int
    joints: np.ndarray

    def provenance(self) -> dict:
        file = f"{self.clip.source.name}/{self.clip.path.name}"
        return {"file": file, "start_frame": self.start, "stride": self.stride}


def draw_window(rng: np.random.Generator, clip: mocap.MocapClip, n_frames: int, fps: float) -> Window:
    """The toolkit's window choice (``synth.window_frames`` at the one target rate ``fps``)."""
    cfg = synth.SynthConfig(window=n_frames, target_fps=(fps,))
    start, stride = synth.window_frames(rng, clip.num_frames, clip.fps, cfg)
    frames = slice(start, start + (n_frames - 1) * stride + 1, stride)
    return Window(clip, start, stride, clip.canonical(frames, skeleton.sample_marker_offsets(rng), NAMES))


def facing_angle(joints: np.ndarray) -> float:
    """Mean heading (rad about +Z) of a body (T, J + 1, 3): forward = (left hip - right hip) x up."""
    across = joints[:, NAMES.index("left_hip")] - joints[:, NAMES.index("right_hip")]
    forward = np.cross(across, mocap.CANONICAL_UP).mean(axis=0)
    return float(np.arctan2(forward[1], forward[0]))


def pinned(rng: np.random.Generator, window: Window, heading: float) -> np.ndarray:
    """The window's body (augmented: mirror, scale) facing ``heading``, its pelvis pinned on
    the vertical axis in every frame, feet on the floor z = 0: (T, J + 1, 3) m."""
    body, _ = synth.augment_subject(rng, window.joints, NAMES, SUBJECT)
    body[..., :2] -= body[:, PELVIS_INDEX, None, :2]
    return body @ synth.rotation_about_z(heading - facing_angle(body)).T


# --------------------------------------------------------------------------- paths


@dataclass(frozen=True)
class Layout:
    """Straight pelvis paths (K, T, 2) m and the designed close passes."""

    positions: np.ndarray
    headings: np.ndarray  # (K,) rad
    passes: list[dict]  # {"actors": [a, b], "frame": f, "kind": "pass" | "cross", "closest_m": c}


def _heading_vector(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def partner_of(k: int, n_actors: int, rng: np.random.Generator) -> int | None:
    """Pairs (0, 1), (2, 3); with an odd count the last actor joins a random earlier one."""
    if k % 2 == 1:
        return k - 1
    if k == n_actors - 1 and k > 0:
        return int(rng.integers(k))
    return None


def draw_layout(rng: np.random.Generator, n_actors: int, times: np.ndarray) -> Layout:
    """Paths ``p_k(t) = anchor_k + velocity_k t`` with one designed close pass per partner."""
    for _ in range(LAYOUT_TRIES):
        anchors, velocities, headings, passes = [], [], [], []
        for k in range(n_actors):
            speed = rng.uniform(*SPEED_M_S)
            partner = partner_of(k, n_actors, rng)
            if partner is None:
                heading = rng.uniform(0.0, 2.0 * np.pi)
                t_meet = rng.uniform(*MEET_TIME_FRAC) * times[-1]
                radius, angle = MEET_DISC_RADIUS_M * np.sqrt(rng.random()), rng.uniform(0.0, 2.0 * np.pi)
                at_meet = radius * _heading_vector(angle)
            else:
                passing = rng.random() < PASS_PROBABILITY
                turn = np.pi + np.deg2rad(rng.normal(0.0, PASS_HEADING_SD_DEG)) if passing else \
                    rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(*CROSS_ANGLE_DEG))
                heading = headings[partner] + turn
                lo, hi = (int(round(f * (len(times) - 1))) for f in MEET_TIME_FRAC)
                frame = int(rng.integers(lo, hi + 1))
                t_meet = times[frame]
                relative = speed * _heading_vector(heading) - velocities[partner]
                normal = np.array([-relative[1], relative[0]]) / np.linalg.norm(relative)
                closest = rng.uniform(*CLOSEST_APPROACH_M)
                at_meet = anchors[partner] + velocities[partner] * t_meet + rng.choice([-1.0, 1.0]) * closest * normal
                passes.append({"actors": [partner, k], "frame": frame, "kind": "pass" if passing else "cross",
                               "closest_m": round(float(closest), 4)})  # fmt: skip
            velocity = speed * _heading_vector(heading)
            anchors.append(at_meet - velocity * t_meet)
            velocities.append(velocity)
            headings.append(heading)
        positions = np.array(anchors)[:, None] + np.array(velocities)[:, None] * times[None, :, None]
        gaps = np.linalg.norm(positions[:, None] - positions[None, :], axis=-1).min(axis=-1)
        np.fill_diagonal(gaps, np.inf)
        if gaps.min() >= MIN_SEPARATION_M and np.linalg.norm(positions, axis=-1).max() <= VOLUME_RADIUS_M:
            return Layout(positions, np.array(headings), passes)
    raise RuntimeError(f"no layout of {n_actors} actors in {LAYOUT_TRIES} tries")


def min_pelvis_distance_m(actors: np.ndarray) -> float:
    """Smallest 3D distance between two actors' pelvis over the clip (actors (K, T, J + 1, 3))."""
    pelvis = actors[:, :, PELVIS_INDEX]
    d = np.linalg.norm(pelvis[:, None] - pelvis[None, :], axis=-1)  # (K, K, T)
    d[np.arange(len(actors)), np.arange(len(actors))] = np.inf
    return float(d.min())


# --------------------------------------------------------------------------- rig and bystander


def in_image(cameras, points: np.ndarray) -> np.ndarray:
    """(..., V, J) joints of world ``points`` (..., J, 3) in front of and inside each camera."""
    flags = []
    for cam in cameras:
        uv, front = cam_mod.project(cam, points)
        flags.append(front & cam_mod.inside_image(cam, uv))
    return np.stack(flags, axis=-2)


def rig_covers(cameras, actors: np.ndarray) -> bool:
    """Every actor (K, T, J, 3) has IN_IMAGE_JOINTS in every image in MIN_IN_IMAGE_FRAC of the frames."""
    counts = in_image(cameras, actors[..., :PELVIS_INDEX, :]).sum(axis=-1)  # (K, T, V)
    return bool(((counts >= IN_IMAGE_JOINTS).mean(axis=1) >= MIN_IN_IMAGE_FRAC).all())


def bystander_fits(cam, others, placed: np.ndarray) -> np.ndarray:
    """(N,) whether each candidate bystander (N, T, J + 1, 3) has BYSTANDER_IN_IMAGE_JOINTS
    inside ``cam``'s image in every frame and no joint inside any of the ``others``."""
    joints = placed[..., :PELVIS_INDEX, :]
    own = (in_image([cam], joints)[..., 0, :].sum(axis=-1) >= BYSTANDER_IN_IMAGE_JOINTS).all(axis=1)
    return own & ~in_image(others, joints).any(axis=(1, 2, 3))


def place_bystander(rng: np.random.Generator, cameras, view: int, body: np.ndarray,
                    actors: np.ndarray) -> np.ndarray | None:  # fmt: skip
    """``body`` (T, J + 1, 3), pinned at the origin, moved in front of camera ``view``, nearer
    to it than every actor (``bystander_fits``); None if none of BYSTANDER_TRIES spots fits."""
    cam = cameras[view]
    centre = cam.centre
    forward = cam.R[2, :2] / np.linalg.norm(cam.R[2, :2])  # optical axis, horizontal part
    actor_range = np.linalg.norm(actors[:, :, PELVIS_INDEX, :2] - centre[:2], axis=-1).min()
    half_fov = np.arctan2(cam.width / 2.0, cam.K[0, 0])
    farthest = actor_range - BYSTANDER_CLEARANCE_M
    if farthest < BYSTANDER_MIN_DISTANCE_M:
        return None
    # Candidate spots: a distance and a turn off the optical axis.
    distance = rng.uniform(BYSTANDER_MIN_DISTANCE_M, farthest, BYSTANDER_TRIES)
    turn = rng.uniform(-1.0, 1.0, BYSTANDER_TRIES) * BYSTANDER_ANGLE_FRAC * half_fov
    c, s = np.cos(turn), np.sin(turn)
    direction = np.stack([c * forward[0] - s * forward[1], s * forward[0] + c * forward[1]], axis=-1)
    spots = centre[:2] + distance[:, None] * direction
    offsets = np.concatenate([spots, np.zeros((len(spots), 1))], axis=-1)[:, None, None]  # (N, 1, 1, 3)
    others = [c for v, c in enumerate(cameras) if v != view]
    middle = len(body) // 2
    for k in np.flatnonzero(bystander_fits(cam, others, body[None, middle : middle + 1] + offsets)):  # screen
        if bystander_fits(cam, others, body[None] + offsets[k])[0]:
            return body + offsets[k, 0]
    return None


class NoScene(RuntimeError):
    """No rig fits these actors (``draw_scene``)."""


def draw_scene(rng: np.random.Generator, actors: np.ndarray, bystander_body: np.ndarray, n_views: int):
    """(cameras, bystander view, bystander (T, J + 1, 3), rigs drawn): a covering rig where
    a bystander fits before a random camera (views tried in random order)."""
    flat = actors.reshape(-1, *actors.shape[2:])
    for tries in range(1, RIG_TRIES + 1):
        cameras = synth.random_rig(rng, flat, n_views, RIG)
        if not rig_covers(cameras, actors):
            continue
        for view in rng.permutation(n_views):
            placed = place_bystander(rng, cameras, int(view), bystander_body, actors)
            if placed is not None:
                return cameras, int(view), placed, tries
    raise NoScene(f"no rig of {n_views} views covering the actors with room for a bystander in {RIG_TRIES} tries")


# --------------------------------------------------------------------------- 2D


@dataclass
class PersonView:
    """One person in one view: true projection and what the detector reports (T frames)."""

    owner: int
    truth: np.ndarray  # (T, J, 2) raw pixels of the true joints (NaN behind)
    depth: np.ndarray  # (T, J) camera z, m
    visible: np.ndarray  # (T, J) true joint in front and inside the image
    keypoints: np.ndarray  # (T, J, 2) reported (where present)
    sigma: np.ndarray  # (T, J, 2)
    present: np.ndarray  # (T, J)
    source_joint: np.ndarray  # (T, J) the true joint each slot holds (swaps)
    hidden: np.ndarray | None = None  # (T, J) true joints occluded by a nearer person
    replaced: int = 0  # reported slots replaced by an occluder's keypoint


def corrupt_person(rng, cameras, joints3d: np.ndarray, owner: int, cfg: synth.CorruptionConfig) -> list[PersonView]:
    """The toolkit's 2D corruption of one person (``synth`` steps in ``synth.corrupt``'s order,
    without the truncation shift), sized on its per-frame box; one PersonView per camera."""
    truth, front = synth.project_views(cameras, joints3d)
    visible = in_image(cameras, joints3d)
    box = trials.body_box_size(truth, visible)
    obs = synth._base_noise(rng, truth, front, box, JOINTS, cfg)
    synth._swaps(rng, obs, JOINTS, cfg)
    content = obs.content_truth(truth)
    gone = ~np.stack([cam_mod.inside_image(c, content[:, v]) for v, c in enumerate(cameras)], axis=1)
    obs.labels[obs.present & gone] |= synth.LABEL_DTYPE(int(Corruption.TRUNCATED))
    obs.present &= ~gone
    synth._occlusions(rng, obs, content, box, cfg)
    synth._outliers(rng, obs, content, box, cameras, cfg, JOINTS)
    synth._bad_view(rng, obs, joints3d, cameras, cfg)
    depth = np.stack([cam_mod.world_to_camera(c, joints3d)[..., 2] for c in cameras], axis=1)
    source = obs.source_joint.astype(np.int64)
    return [PersonView(owner, truth[:, v], depth[:, v], visible[:, v], obs.keypoints[:, v], obs.sigma[:, v],
                       obs.present[:, v], source[:, v]) for v in range(len(cameras))]  # fmt: skip


_SEG_A = np.array([JOINTS.index(a) for a, _, _ in SILHOUETTE])
_SEG_B = np.array([JOINTS.index(b) for _, b, _ in SILHOUETTE])
_SEG_RADIUS = np.array([r for _, _, r in SILHOUETTE])


def frame_box_size(truth: np.ndarray) -> np.ndarray:
    """(T,) largest side of each frame's box of the finite points of ``truth`` (T, J, 2); 0 if none."""
    finite = np.isfinite(truth).all(axis=-1, keepdims=True)
    lo = np.where(finite, truth, np.inf).min(axis=1)
    hi = np.where(finite, truth, -np.inf).max(axis=1)
    return np.where(finite.any(axis=(1, 2)), (hi - lo).max(axis=-1), 0.0)


def inside_silhouette(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(T, N) whether ``points`` (T, N, 2) fall in the capsule silhouette of a person whose
    true joints are ``truth`` (T, J, 2) (radius: SILHOUETTE fraction of its frame's box)."""
    radius = _SEG_RADIUS[None] * frame_box_size(truth)[:, None]  # (T, S)
    a, b = truth[:, None, _SEG_A], truth[:, None, _SEG_B]  # (T, 1, S, 2)
    ab, ap = b - a, points[:, :, None] - a
    along = np.clip(np.sum(ap * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    distance = np.linalg.norm(ap - along[..., None] * ab, axis=-1)  # (T, N, S), NaN for a missing end
    return np.any(distance <= radius[:, None], axis=-1)


def by_slot(per_joint: np.ndarray, source_joint: np.ndarray) -> np.ndarray:
    """Per-true-joint values (T, J, ...) read per slot: slot k holds true joint ``source_joint[t, k]``."""
    index = source_joint.reshape(source_joint.shape + (1,) * (per_joint.ndim - 2))
    return np.take_along_axis(per_joint, index, axis=1)


def occlude(rng: np.random.Generator, persons: list[PersonView]) -> None:
    """Inter-person occlusion of one view, in place (module docstring, step 5). The nearest
    occluder of a joint supplies the replacement keypoint; replacements read the occluder's
    report before this view's occlusion."""
    reported = [(p.keypoints.copy(), p.present.copy()) for p in persons]
    for i, p in enumerate(persons):
        occluder_depth = np.full(p.present.shape, np.inf)
        swap_from = np.zeros(p.present.shape + (2,))
        swap_ok = np.zeros(p.present.shape, dtype=bool)
        for j, q in enumerate(persons):
            if j == i:
                continue
            depth = np.nanmedian(np.where(np.isfinite(q.truth[..., 0]), q.depth, np.nan), axis=1)  # (T,)
            hit = p.visible & (p.depth > depth[:, None]) & inside_silhouette(p.truth, q.truth)
            hit &= depth[:, None] < occluder_depth
            if not hit.any():
                continue
            occluder_depth[hit] = np.broadcast_to(depth[:, None], hit.shape)[hit]
            gaps = np.linalg.norm(p.truth[:, :, None] - q.truth[:, None], axis=-1)  # (T, J, J)
            nearest = np.argmin(np.where(np.isfinite(gaps), gaps, np.inf), axis=-1)  # (T, J)
            kp, ok = reported[j]
            swap_from[hit] = np.take_along_axis(kp, nearest[..., None], axis=1)[hit]
            swap_ok[hit] = np.take_along_axis(ok, nearest, axis=1)[hit]
        p.hidden = np.isfinite(occluder_depth)
        # Slot k holds the observation of true joint source_joint[k] (swaps): hidden follows it.
        slot_hidden = by_slot(p.hidden, p.source_joint) & p.present
        guess = slot_hidden & by_slot(swap_ok, p.source_joint)
        guess &= rng.random(slot_hidden.shape) < OCCLUSION_SWAP_PROBABILITY
        p.keypoints[guess] = by_slot(swap_from, p.source_joint)[guess]
        p.replaced = int(guess.sum())
        p.present &= ~(slot_hidden & ~guess)


# --------------------------------------------------------------------------- clips


@dataclass
class Clip:
    """One generated clip, in memory (metres; the JSON is written by ``clip_json``)."""

    cameras: list
    actors: np.ndarray  # (K, T, J + 1, 3) m, NAMES
    bystander: np.ndarray  # (T, J + 1, 3) m
    bystander_view: int
    views: list[list[PersonView]]  # [view][person]: actors 0..K-1 then (in its view) the bystander
    listed: list[list[list[int]]]  # [frame][view] indices into views[v], shuffled
    layout: Layout
    windows: list[Window]  # actors', then the bystander's
    rigs_drawn: int

    @property
    def occluded_keypoints(self) -> int:
        return int(sum(p.hidden.sum() for people in self.views for p in people if p.owner != BYSTANDER))

    def owners(self) -> list[list[list[int]]]:
        return [[[self.views[v][i].owner for i in frame[v]] for v in range(len(frame))] for frame in self.listed]


def make_clip(rng: np.random.Generator, clips: list[mocap.MocapClip], n_actors: int, n_frames: int, n_views: int,
              fps: float, cfg: synth.CorruptionConfig) -> Clip:  # fmt: skip
    """One clip (module docstring): actors on close-passing paths, rig, bystander, 2D."""
    times = np.arange(n_frames) / fps
    for attempt in range(CLIP_TRIES):
        chosen = rng.choice(len(clips), size=n_actors + 1, replace=False)
        windows = [draw_window(rng, clips[int(c)], n_frames, fps) for c in chosen]
        layout = draw_layout(rng, n_actors, times)
        actors = np.stack([pinned(rng, w, h) for w, h in zip(windows, layout.headings)])
        actors[..., :2] += layout.positions[:, :, None]
        bystander_body = pinned(rng, windows[-1], rng.uniform(0.0, 2.0 * np.pi))
        try:
            cameras, by_view, bystander, rigs = draw_scene(rng, actors, bystander_body, n_views)
            break
        except NoScene:
            if attempt == CLIP_TRIES - 1:
                raise
    people = [corrupt_person(rng, cameras, a[:, :PELVIS_INDEX], k, cfg) for k, a in enumerate(actors)]
    views = [[person[v] for person in people] for v in range(n_views)]
    views[by_view].extend(corrupt_person(rng, [cameras[by_view]], bystander[:, :PELVIS_INDEX], BYSTANDER, cfg))
    for persons in views:
        occlude(rng, persons)
    listed = [[[int(i) for i in rng.permutation(len(persons)) if persons[i].present[t].sum() >= MIN_LISTED_JOINTS]
               for persons in views] for t in range(n_frames)]  # fmt: skip
    return Clip(cameras, actors, bystander, by_view, views, listed, layout, windows, rigs)


def _rows(a: np.ndarray, present: np.ndarray, digits: int) -> list:
    """(J, 2) -> lists rounded to ``digits``, null where not present."""
    return bench._nullable(np.where(present[:, None], np.round(a, digits), np.nan))


def clip_json(i: int, clip: Clip, fps: float, digits: tuple[int, int, int]) -> dict:
    """The clip's object of the ``upose3d-multiperson-bench-v1`` file."""
    px, sd, mm = digits
    names = [c.name for c in clip.cameras]
    frames = [
        {"views": [{"camera": names[v], "persons": [
            {"keypoints": _rows(clip.views[v][p].keypoints[t], clip.views[v][p].present[t], px),
             "sigma": _rows(clip.views[v][p].sigma[t], clip.views[v][p].present[t], sd)} for p in listed[v]]}
            for v in range(len(names))]}
        for t, listed in enumerate(clip.listed)
    ]  # fmt: skip
    return {
        "id": i,
        "actors": len(clip.actors),
        "frame_rate": float(fps),
        "cameras": [bench.camera_mm(c) for c in clip.cameras],
        "frames": frames,
        "owners": clip.owners(),
        "joints3d_mm": np.round(clip.actors[:, :, :PELVIS_INDEX] * M_TO_MM, mm).tolist(),
        "bystander_view": names[clip.bystander_view],
        "min_pelvis_distance_mm": round(min_pelvis_distance_m(clip.actors) * M_TO_MM, mm),
        "occluded_keypoints": clip.occluded_keypoints,
    }


def clip_stats(clip: Clip) -> dict:
    """Per-clip provenance and statistics for the generator block."""
    actors = [p for people in clip.views for p in people if p.owner != BYSTANDER]
    listed = np.array([[sum(clip.views[v][i].owner != BYSTANDER for i in view) for v, view in enumerate(frame)]
                       for frame in clip.listed])  # (T, V) actors listed  # fmt: skip
    return {
        "actors": [w.provenance() for w in clip.windows[:-1]],
        "bystander": clip.windows[-1].provenance(),
        "passes": clip.layout.passes,
        "rigs_drawn": clip.rigs_drawn,
        "min_pelvis_distance_mm": round(min_pelvis_distance_m(clip.actors) * M_TO_MM, 1),
        "occluded_keypoints": clip.occluded_keypoints,
        "occlusion_replaced_keypoints": int(sum(p.replaced for p in actors)),
        "actor_keypoints_reported": int(sum(p.present.sum() for p in actors)),
        "actors_listed_per_view_mean": round(float(listed.mean()), 3),
        "actor_views_unlisted": int(listed.size * len(clip.actors) - listed.sum()),
        "bystander_frames_listed": int(sum(any(clip.views[clip.bystander_view][i].owner == BYSTANDER
                                               for i in frame[clip.bystander_view]) for frame in clip.listed)),
    }  # fmt: skip


def summarize(stats: list[dict]) -> dict:
    """Set-wide statistics of the per-clip ones."""
    d = np.array([s["min_pelvis_distance_mm"] for s in stats])
    occ = np.array([s["occluded_keypoints"] for s in stats])
    return {
        "min_pelvis_distance_mm": {"min": float(d.min()), "median": round(float(np.median(d)), 1),
                                   "max": float(d.max())},
        "occluded_keypoints": {"total": int(occ.sum()), "min": int(occ.min()), "median": float(np.median(occ)),
                               "max": int(occ.max())},
        "bystander_frames_listed": int(sum(s["bystander_frames_listed"] for s in stats)),
        "occlusion_replaced_keypoints": int(sum(s["occlusion_replaced_keypoints"] for s in stats)),
        "actor_keypoints_reported": int(sum(s["actor_keypoints_reported"] for s in stats)),
        "actor_views_unlisted": int(sum(s["actor_views_unlisted"] for s in stats)),
        "actors_listed_per_view_mean": round(float(np.mean([s["actors_listed_per_view_mean"] for s in stats])), 3),
        "rigs_drawn_max": int(max(s["rigs_drawn"] for s in stats)),
    }  # fmt: skip


# --------------------------------------------------------------------------- file


def generate(path: Path, seed: int, n_clips: int, n_frames: int, n_views: int, fps: float,
             actor_counts=ACTOR_COUNTS, digits=SET_DIGITS, corruption: synth.CorruptionConfig | None = None,
             command: str = "") -> dict:  # fmt: skip
    """Writes one ``upose3d-multiperson-bench-v1`` file; returns its generator block."""
    cfg = corruption or synth.corruption_config(CORRUPTION_OVERRIDES)
    clips = eligible_clips(n_frames, fps)
    if len(clips) <= max(actor_counts):
        raise SystemExit(f"only {len(clips)} validation files hold {n_frames} frames at {fps} fps")
    rng = np.random.default_rng(seed)
    bodies, stats = [], []
    dumps = lambda obj: json.dumps(obj, separators=(",", ":"), allow_nan=False)  # noqa: E731
    for i in range(n_clips):
        clip = make_clip(rng, clips, actor_counts[i % len(actor_counts)], n_frames, n_views, fps, cfg)
        bodies.append(dumps(clip_json(i, clip, fps, digits)))
        stats.append(clip_stats(clip))
    generator = {
        "script": SCRIPT, "seed": seed, "clips": n_clips, "frames": n_frames, "views": n_views, "fps": fps,
        "git": bench.git(["rev-parse", "HEAD"]),
        "toolkit_has_uncommitted_changes": bool(bench.git(["status", "--porcelain", "--", "training/upose3d_train"])),
        "command": command,
        "split": mocap.VALIDATION,
        "actor_counts": [actor_counts[i % len(actor_counts)] for i in range(n_clips)],
        "paths": {"speed_m_s": list(SPEED_M_S), "closest_approach_m": list(CLOSEST_APPROACH_M),
                  "meet_time_frac": list(MEET_TIME_FRAC), "pass_probability": PASS_PROBABILITY,
                  "cross_angle_deg": list(CROSS_ANGLE_DEG), "min_separation_m": MIN_SEPARATION_M,
                  "volume_radius_m": VOLUME_RADIUS_M,
                  "travel": "each motion's own horizontal pelvis travel removed frame by frame, the body turned "
                            "to face its straight path"},
        "rig": {**dataclasses.asdict(RIG), "in_image_joints": IN_IMAGE_JOINTS, "min_in_image_frac": MIN_IN_IMAGE_FRAC},
        "corruption": dataclasses.asdict(cfg),
        "corruption_overrides": CORRUPTION_OVERRIDES,
        "box": "per person and view, the median over frames of its per-frame keypoint box (px)",
        "occlusion": {"silhouette": [list(s) for s in SILHOUETTE], "radius": "fraction of the occluder's frame box",
                      "replaced_probability": OCCLUSION_SWAP_PROBABILITY, "depth": "occluder's median joint depth",
                      "replacement": "the occluder's reported keypoint of its joint nearest in the image; own sigma"},
        "bystander": {"min_distance_m": BYSTANDER_MIN_DISTANCE_M, "clearance_m": BYSTANDER_CLEARANCE_M,
                      "in_image_joints": BYSTANDER_IN_IMAGE_JOINTS, "owner": BYSTANDER,
                      "other_images": "no joint inside any other camera's image in any frame"},
        "min_listed_joints": MIN_LISTED_JOINTS,
        "rounding": {"pixels_decimals": digits[0], "sigma_decimals": digits[1], "joints3d_mm_decimals": digits[2]},
        "pelvis": "min_pelvis_distance_mm uses the toolkit's canonical joint 'pelvis' (not written)",
        "summary": summarize(stats),
        "clip_details": stats,
    }  # fmt: skip
    header = {"format": FORMAT, "units": "mm", "joints": list(JOINTS), "generator": generator}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as f:
        f.write(dumps(header)[:-1] + ',"clips":[' + ",".join(bodies) + "]}\n")
    os.replace(tmp, path)
    return generator


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help=f"default {DEFAULT_OUT} ({FIXTURE_OUT} with --fixture)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--clips", type=int, default=DEFAULT_CLIPS)
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES)
    p.add_argument("--views", type=int, default=DEFAULT_VIEWS)
    p.add_argument("--fps", type=float, default=DEFAULT_FPS)
    p.add_argument("--fixture", action="store_true",
                   help="write the Rust tests' fixture: 1 clip, 3 actors, 16 frames, 4 views, rounded "
                        "(--clips, --frames, --views ignored)")
    args = p.parse_args(argv)
    argv_used = sys.argv[1:] if argv is None else list(argv)
    command = shlex.join([".venv/bin/python", SCRIPT, *argv_used])
    if args.fixture:
        n_clips, n_frames, n_views = FIXTURE["clips"], FIXTURE["frames"], FIXTURE["views"]
        counts, digits, out = (FIXTURE["actors"],), FIXTURE_DIGITS, args.out or FIXTURE_OUT
    else:
        n_clips, n_frames, n_views = args.clips, args.frames, args.views
        counts, digits, out = ACTOR_COUNTS, SET_DIGITS, args.out or DEFAULT_OUT
    if n_clips < 1 or n_frames < 2 or n_views < 2 or args.fps <= 0:
        raise SystemExit("--clips >= 1, --frames >= 2, --views >= 2 and --fps > 0 please")
    started = time.time()
    gen = generate(out, args.seed, n_clips, n_frames, n_views, args.fps, counts, digits, command=command)
    s = gen["summary"]
    print(f"{out}: {n_clips} clips x {n_frames} frames x {n_views} views in {time.time() - started:.1f} s "
          f"({out.stat().st_size / 1e6:.2f} MB); min pelvis distance mm {s['min_pelvis_distance_mm']}, "
          f"occluded keypoints {s['occluded_keypoints']}, actors listed per view {s['actors_listed_per_view_mean']}",
          file=sys.stderr)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
