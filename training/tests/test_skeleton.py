"""Canonical names, mirror map, virtual markers, and the rig maps on real data."""

import numpy as np
import pytest
from support import requires_mocap

from upose3d_train import mocap, skeleton as S


def test_name_sets():
    assert set(S.COCO_17) <= set(S.BLAZEPOSE_33)
    assert len(S.BLAZEPOSE_33) == 33 and len(set(S.CANONICAL_JOINTS)) == len(S.CANONICAL_JOINTS)
    assert {"pelvis", "spine", "thorax", "neck", "upper_neck", "head", "head_top"} <= set(S.CANONICAL_JOINTS)


def test_mirror_map():
    assert S.mirror_name("left_eye_inner") == "right_eye_inner"
    assert S.mirror_name("mouth_right") == "mouth_left"
    assert S.mirror_name("nose") == "nose"
    perm = S.mirror_permutation(S.CANONICAL_JOINTS)
    assert np.array_equal(perm[perm], np.arange(len(perm)))
    names = np.array(S.CANONICAL_JOINTS)
    assert all(S.mirror_name(a) == b for a, b in zip(names, names[perm]))
    with pytest.raises(ValueError):
        S.mirror_permutation(["left_knee"])


def test_every_canonical_joint_is_direct_or_virtual():
    virtual = set(S.virtual_marker_names())
    for skel in S.SKELETONS.values():
        missing = [n for n in S.CANONICAL_JOINTS if n not in skel.direct and n not in virtual]
        assert not missing, (skel.name, missing)
        assert not (set(skel.hands) and any(n in skel.direct for n in ("left_index", "left_thumb")))


def test_sampled_offsets_within_ranges_and_mirrored(rng):
    for _ in range(20):
        offsets = S.sample_marker_offsets(rng)
        for name, offset in offsets.items():
            spec, side = S.marker_spec(name)
            lo, hi = np.array(spec.low), np.array(spec.high)
            if side == "right" and spec.segment == "head":
                lo[S.HEAD_LATERAL_AXIS], hi[S.HEAD_LATERAL_AXIS] = -hi[S.HEAD_LATERAL_AXIS], -lo[S.HEAD_LATERAL_AXIS]
            slack = S.MARKER_ASYMMETRY_M if side else 0.0
            assert np.all(offset >= lo - slack - 1e-12) and np.all(offset <= hi + slack + 1e-12), name
        assert offsets["left_eye"][1] > 0 > offsets["right_eye"][1]


def _toy_rig():
    """Three-joint rig with Head axes = world axes: forward +Y, up +Z, so left = -X."""
    skel = S.SourceSkeleton(
        name="toy", direct={"upper_neck": "Head"}, anchors={},
        head=S.HeadFrame("Head", forward=(0.0, 1.0, 0.0), up=(0.0, 0.0, 1.0)),
        foot=S.FootFrame(pitch_deg=0.0, ball_height_m=0.0),
    )  # fmt: skip
    positions = np.array([[[0.0, 0.0, 1.6]]])
    rotations = np.eye(3)[None, None]
    return skel, positions, rotations


def test_head_markers_follow_head_frame():
    skel, positions, rotations = _toy_rig()
    offsets = S.mean_marker_offsets()
    got = S.canonical_positions(skel, ["Head"], positions, rotations, offsets, names=("nose", "left_ear", "right_ear"))
    forward, left, up = np.array([0, 1.0, 0]), np.array([-1.0, 0, 0]), np.array([0, 0, 1.0])
    for k, name in enumerate(("nose", "left_ear", "right_ear")):
        o = offsets[name]
        assert np.allclose(got[0, k], positions[0, 0] + o[0] * forward + o[1] * left + o[2] * up)
    assert got[0, 1, 0] < 0 < got[0, 2, 0]  # left ear on -X (the toy's left), right on +X
    # Turning the head 90 degrees about +Z turns the nose with it.
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = S.canonical_positions(skel, ["Head"], positions, turn[None, None], offsets, names=("nose",))
    assert np.allclose(turned[0, 0] - positions[0, 0], turn @ (got[0, 0] - positions[0, 0]))


def test_foot_frame_flat_foot():
    ankle, toe, knee = np.array([[0.0, 0.0, 0.1]]), np.array([[0.1, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.5]])
    axes = S.foot_axes(ankle, toe, knee, pitch_deg=45.0)
    assert np.allclose(axes[0, :, 0], [1, 0, 0]) and np.allclose(axes[0, :, 2], [0, 0, 1])


# --------------------------------------------------------------------------- real rigs


def _forward(joints):
    i = {n: k for k, n in enumerate(S.CANONICAL_JOINTS)}
    left = joints[:, i["left_hip"]] - joints[:, i["right_hip"]] + joints[:, i["left_shoulder"]] - joints[:, i["right_shoulder"]]
    fwd = np.cross(left, mocap.CANONICAL_UP)
    return i, fwd / np.linalg.norm(fwd, axis=-1, keepdims=True)


@requires_mocap
@pytest.mark.parametrize("source_name", list(mocap.SOURCES))
def test_rig_map_is_anatomical(source_name):
    """Left is the subject's left, the face is in front, head_top on top, all finite."""
    source = mocap.SOURCES[source_name]
    for path in source.files()[:: max(1, len(source.files()) // 5)]:
        joints = mocap.load_clip(path, source).canonical()
        assert np.isfinite(joints).all()
        i, fwd = _forward(joints)

        def along(a, b, direction):
            return np.mean(np.sum((joints[:, i[a]] - joints[:, i[b]]) * direction, axis=-1))

        # Toes ahead of ankles in a right-handed world means the labels are not mirrored.
        assert along("left_foot_index", "left_ankle", fwd) > 0.03, path.name
        assert along("left_heel", "left_foot_index", fwd) < -0.1, path.name
        assert along("nose", "upper_neck", fwd) > 0.03, path.name
        assert along("head_top", "upper_neck", mocap.CANONICAL_UP) > 0.1, path.name
        assert along("left_ear", "right_ear", np.cross(mocap.CANONICAL_UP, fwd)) > 0.1, path.name
