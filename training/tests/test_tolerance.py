"""upose3d_train.tolerance: the nested golden comparison and its reports."""

import math

import pytest

from upose3d_train import tolerance as T

DOC = {"name": "a", "n": 3, "flag": True, "none": None, "values": [1.0, 250.0, 0.0], "nested": {"p": [[0.5, -2.0]]}}


def copy_doc():
    import copy

    return copy.deepcopy(DOC)


def test_identical_documents_agree():
    result = T.compare_nested(copy_doc(), DOC, rtol=1e-12, atol=1e-12)
    assert result.ok and result.floats == 5 and result.worst_ratio == 0.0


def test_floats_within_tolerance_agree_and_the_worst_is_named():
    doc = copy_doc()
    doc["values"][1] = 250.0 * (1 + 5e-13)  # half the relative tolerance
    doc["values"][2] = 3e-13  # under the absolute floor
    result = T.compare_nested(doc, DOC, rtol=1e-12, atol=1e-12)
    assert result.ok and result.worst_path == "$.values[1]" and 0.4 < result.worst_ratio < 0.6


@pytest.mark.parametrize("path", [("values", 0), ("values", 1), ("values", 2), ("nested", "p", 0, 1)])
def test_one_value_ten_tolerances_off_fails(path):
    bad = T.perturbed(DOC, path, 10.0, rtol=1e-12, atol=1e-12)
    result = T.compare_nested(bad, DOC, rtol=1e-12, atol=1e-12)
    assert len(result.offences) == 1 and result.offences[0].ratio == pytest.approx(10.0, rel=1e-3)
    with pytest.raises(AssertionError, match=r"10(\.\d+)?x the tolerance"):
        T.assert_nested_close(bad, DOC, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "change",
    [
        lambda d: d.update(name="b"),
        lambda d: d.update(n=4),
        lambda d: d.update(n=3.0),  # int vs float: a schema change
        lambda d: d.update(flag=False),
        lambda d: d.update(none=0.0),
        lambda d: d.update(extra=1),
        lambda d: d.pop("name"),
        lambda d: d["values"].append(1.0),
        lambda d: d["values"].__setitem__(0, math.nan),
    ],
)
def test_structure_strings_and_ints_are_exact(change):
    doc = copy_doc()
    change(doc)
    assert not T.compare_nested(doc, DOC, rtol=1e-12, atol=1e-12).ok


def test_offences_sorted_worst_first():
    doc = copy_doc()
    doc["values"][0] += 1e-9
    doc["values"][1] += 1e-6
    result = T.compare_nested(doc, DOC, rtol=1e-12, atol=1e-12)
    assert [o.path for o in result.offences] == ["$.values[1]", "$.values[0]"]


def test_f32_model_tolerance_is_normwise():
    expected = [[100.0, 0.01]]
    assert T.f32_model_atol(expected) == pytest.approx(1e-3)
    T.assert_f32_model_close([[100.0 + 9e-4, 0.01 + 9e-4]], expected)
    with pytest.raises(AssertionError):
        T.assert_f32_model_close([[100.0, 0.01 + 1e-2]], expected)
