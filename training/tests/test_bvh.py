"""BVH parsing and forward kinematics: a synthetic fixture always, the mocap sets if present."""

import numpy as np
import pytest
from support import requires_mocap

from upose3d_train import bvh, mocap

#: Expected FK of tests/fixtures/tiny.bvh, worked out by hand (cm).
#: Frame 1: root Zrotation 90; frame 2: root and Spine Xrotation 90, Head Xrotation 90 (listed
#: last of Y Z X); frame 3: root Z 90 then X 90 (intrinsic order matters).
TINY_EXPECTED = {
    "Hips": [(0, 90, 0), (10, 90, 5), (0, 90, 0), (0, 90, 0)],
    "Spine": [(0, 100, 0), (0, 90, 5), (0, 90, 10), (0, 90, 10)],
    "Head": [(0, 108, 0), (-8, 90, 5), (0, 82, 10), (0, 90, 18)],
    "Head_end": [(0, 113, 0), (-13, 90, 5), (0, 82, 5), (0, 90, 23)],
    "LeftLeg": [(4, 88, 0), (12, 94, 5), (4, 90, -2), (0, 94, -2)],
    "LeftLeg_end": [(4, 68, 0), (32, 94, 5), (4, 90, -22), (0, 94, -22)],
}
TINY_BONES = {"Spine": 10.0, "Head": 8.0, "Head_end": 5.0, "LeftLeg": np.sqrt(20.0), "LeftLeg_end": 20.0}
#: Relative bone-length variation allowed on real files (float32 cache, 6-digit BVH text).
BONE_REL_TOL = 1e-4
STATURE_RANGE_M = (1.4, 2.1)


def test_tiny_hierarchy(tiny_bvh_path):
    motion = bvh.load_bvh(tiny_bvh_path)
    assert motion.names == ["Hips", "Spine", "Head", "Head_end", "LeftLeg", "LeftLeg_end"]
    assert motion.parents.tolist() == [-1, 0, 1, 2, 0, 4]
    assert motion.motion.shape == (4, 15)
    assert motion.joints[2].channels == ("Yrotation", "Zrotation", "Xrotation")
    assert motion.frame_time == pytest.approx(0.0333333)


def test_tiny_forward_kinematics(tiny_bvh_path):
    fk = bvh.forward_kinematics(bvh.load_bvh(tiny_bvh_path))
    for name, expected in TINY_EXPECTED.items():
        assert np.allclose(fk.positions[:, fk.index(name)], expected, atol=1e-9), name
    assert np.allclose(fk.rotations @ np.swapaxes(fk.rotations, -1, -2), np.eye(3), atol=1e-12)


def test_tiny_bone_lengths_constant(tiny_bvh_path):
    fk = bvh.forward_kinematics(bvh.load_bvh(tiny_bvh_path))
    lengths = bvh.bone_lengths(fk)
    for name, length in TINY_BONES.items():
        assert np.allclose(lengths[:, fk.index(name)], length), name


def test_position_mode_add(tiny_bvh_path):
    fk = bvh.forward_kinematics(bvh.load_bvh(tiny_bvh_path), position_mode="add")
    assert np.allclose(fk.positions[1, 0], (10, 90, 5))  # root offset is 0: same as replace


def test_axis_rotation_right_handed():
    assert np.allclose(bvh.axis_rotation("Z", 90.0) @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(bvh.axis_rotation("X", 90.0) @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(bvh.axis_rotation("Y", 90.0) @ [0, 0, 1], [1, 0, 0])


@pytest.mark.parametrize(
    "text",
    ["", "HIERARCHY\nMOTION\n", "HIERARCHY\nROOT a\n{\nOFFSET 0 0\n}", "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Wrotation\n}\n"],
)
def test_parse_errors(text):
    with pytest.raises(bvh.BvhParseError):
        bvh.parse_bvh(text)


def test_truncated_motion_is_an_error(tiny_bvh_path):
    text = tiny_bvh_path.read_text().rsplit("\n", 2)[0]  # drop the last frame
    with pytest.raises(bvh.BvhParseError):
        bvh.parse_bvh(text)


def test_fk_cache_round_trip(tiny_bvh_path, tmp_path):
    first = bvh.load_fk_cached(tiny_bvh_path, tmp_path)
    assert len(list((tmp_path / bvh.CACHE_SUBDIR).glob("*.npz"))) == 1
    second = bvh.load_fk_cached(tiny_bvh_path, tmp_path)
    assert first.names == second.names and np.array_equal(first.positions, second.positions)
    direct = bvh.forward_kinematics(bvh.load_bvh(tiny_bvh_path))
    assert np.allclose(first.positions, direct.positions, atol=1e-4)


def test_detect_unit():
    assert bvh.detect_unit(170.0) == "cm"
    assert bvh.detect_unit(1.72) == "m"
    assert bvh.detect_unit(1750.0) == "mm"
    assert bvh.detect_unit(30.5) == "cmu_asf"
    assert bvh.detect_unit(68.0) == "inch"


# --------------------------------------------------------------------------- shared mocap sets


def _all_mocap_files():
    if not mocap.paths.mocap_dir().is_dir():
        return []
    return [(s, p) for s in mocap.SOURCES.values() for p in s.files()]


def _translating_joints(motion: bvh.BvhMotion) -> set[int]:
    """Joints whose position channels change over the clip (their 'bone' is root motion)."""
    out = set()
    for j, joint in enumerate(motion.joints):
        cols = [joint.channel_start + k for k, c in enumerate(joint.channels) if c in bvh.POSITION_CHANNELS]
        if cols and np.ptp(motion.motion[:, cols], axis=0).max() > 0:
            out.add(j)
    return out


@requires_mocap
def test_every_mocap_file():
    """Every BVH parses; bones keep their length; unit, up axis and stature are plausible."""
    files = _all_mocap_files()
    assert files, "mocap folder present but no BVH found"
    for source, path in files:
        motion = bvh.load_bvh(path)
        fk = bvh.forward_kinematics(motion)
        lengths = bvh.bone_lengths(fk)
        fixed = [j for j in range(len(fk.names)) if fk.parents[j] >= 0 and j not in _translating_joints(motion)]
        spread = np.ptp(lengths[:, fixed], axis=0)
        scale = np.maximum(lengths[:, fixed].max(axis=0), 1.0)
        assert np.all(spread <= BONE_REL_TOL * scale), f"{path.name}: bone lengths vary"
        assert mocap.detect_unit(fk, source) == source.unit, path.name
        assert bvh.detect_up_axis(fk.positions) == source.up_axis, path.name
        stature = mocap.stature_m(mocap.load_clip(path, source))
        assert STATURE_RANGE_M[0] <= stature <= STATURE_RANGE_M[1], f"{path.name}: {stature:.2f} m"


@requires_mocap
def test_mocap_sets_present_and_split():
    splits = mocap.split_files()
    train = {p for _, p in splits[mocap.TRAIN]}
    val = {p for _, p in splits[mocap.VALIDATION]}
    assert train and val and not (train & val)
    names = {p.name for p in val}
    assert "131_03.bvh" in names and "003_01.bvh" in names
    assert all(mocap._bandai_style(p) in {"old", "proud", "elderly"} for p in val if p.name.startswith("dataset-"))
    for source in mocap.SOURCES.values():
        assert source.files(), f"{source.name}: no files"
