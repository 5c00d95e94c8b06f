"""Writes the tiny ONNX *test fixtures* under tests/fixtures/models/.

These are not models: they have no trained weights and compute trivial
functions of their inputs, so the Rust tests can exercise the model registry,
metadata validation, session pools and warm-up without shipping real models.

    .venv/bin/python training/scripts/make_fixture_models.py
"""

import json
import pathlib
import shutil

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "tests" / "fixtures" / "models"
OPSET = 17
# ONNX Runtime 1.31 reads IR versions up to 13; 9 is what opset 17 needs.
IR_VERSION = 9
FIXTURE_JOINTS = ["left_shoulder", "right_shoulder", "left_hip", "right_hip"]
POINT_FEATURES = ["x", "y", "sigma_x", "sigma_y", "is_reference"]
# The compiler fixture's flow: the random test flow of make_flow_fixture.py (run that first).
FIXTURE_FLOW_NAME = "fixture-compiler.flow.json"
SIGMA_FLOOR = 1e-3


def common_metadata(kind: str) -> dict:
    return {
        "kind": kind,
        "joint_names": json.dumps(FIXTURE_JOINTS),
        "version": "fixture-1",
        "license": "Apache-2.0 (test fixture)",
        "trained_on": "nothing: untrained test fixture, not a model",
    }


def save(graph, metadata: dict, name: str) -> None:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="upose3d-fixtures")
    model.ir_version = IR_VERSION
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    OUT.mkdir(parents=True, exist_ok=True)
    onnx.save(model, OUT / name)
    print("wrote", OUT / name)


def const(name: str, values, dtype=np.int64):
    return numpy_helper.from_array(np.asarray(values, dtype=dtype), name)


def compiler_fixture() -> None:
    """mu = the reference point's (x, y) times its mask; sigma = its (sigma_x, sigma_y) + floor."""
    window = 3
    points = helper.make_tensor_value_info("points", TensorProto.FLOAT, ["B", window, len(FIXTURE_JOINTS), "V", len(POINT_FEATURES)])
    mask = helper.make_tensor_value_info("mask", TensorProto.FLOAT, ["B", window, len(FIXTURE_JOINTS), "V"])
    mu = helper.make_tensor_value_info("mu", TensorProto.FLOAT, ["B", window, len(FIXTURE_JOINTS), 2])
    sigma = helper.make_tensor_value_info("sigma", TensorProto.FLOAT, ["B", window, len(FIXTURE_JOINTS), 2])
    nodes = [
        helper.make_node("Gather", ["points", "zero"], ["reference"], axis=3),
        helper.make_node("Gather", ["mask", "zero"], ["reference_mask"], axis=3),
        helper.make_node("Unsqueeze", ["reference_mask", "last_axis"], ["reference_mask_1"]),
        helper.make_node("Slice", ["reference", "xy_start", "xy_end", "last_axis"], ["xy"]),
        helper.make_node("Slice", ["reference", "sigma_start", "sigma_end", "last_axis"], ["raw_sigma"]),
        helper.make_node("Mul", ["xy", "reference_mask_1"], ["mu"]),
        helper.make_node("Abs", ["raw_sigma"], ["abs_sigma"]),
        helper.make_node("Add", ["abs_sigma", "floor"], ["sigma"]),
    ]
    initializers = [
        const("zero", 0),
        const("last_axis", [-1]),
        const("xy_start", [0]),
        const("xy_end", [2]),
        const("sigma_start", [2]),
        const("sigma_end", [4]),
        const("floor", [SIGMA_FLOOR], np.float32),
    ]
    graph = helper.make_graph(nodes, "fixture_compiler", [points, mask], [mu, sigma], initializers)
    metadata = common_metadata("compiler") | {
        "flow": FIXTURE_FLOW_NAME,
        "window": str(window),
        "point_features": json.dumps(POINT_FEATURES),
        "normalization": "reference-view box at the window centre (docs/pointcloud.md)",
    }
    save(graph, metadata, "fixture-compiler.onnx")
    shutil.copyfile(ROOT / "tests" / "fixtures" / "flow" / "fixture.flow.json", OUT / FIXTURE_FLOW_NAME)


def estimator_fixture() -> None:
    """mu = a fixed linear map of the image's channel means; sigma = softplus of it."""
    height, width = 64, 48
    joints = len(FIXTURE_JOINTS)
    rng = np.random.default_rng(0)
    image = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, height, width])
    mu = helper.make_tensor_value_info("mu", TensorProto.FLOAT, ["N", joints, 2])
    sigma = helper.make_tensor_value_info("sigma", TensorProto.FLOAT, ["N", joints, 2])
    nodes = [
        helper.make_node("GlobalAveragePool", ["image"], ["pooled"]),
        helper.make_node("Flatten", ["pooled"], ["features"], axis=1),
        helper.make_node("MatMul", ["features", "weights"], ["flat"]),
        helper.make_node("Reshape", ["flat", "shape"], ["mu"]),
        helper.make_node("Softplus", ["mu"], ["sigma"]),
    ]
    initializers = [
        numpy_helper.from_array(rng.normal(size=(3, joints * 2)).astype(np.float32), "weights"),
        const("shape", [-1, joints, 2]),
    ]
    graph = helper.make_graph(nodes, "fixture_estimator", [image], [mu, sigma], initializers)
    metadata = common_metadata("estimator2d") | {
        "input_size": json.dumps([height, width]),
        "layout": "NCHW",
        "mean": json.dumps([0.485, 0.456, 0.406]),
        "std": json.dumps([0.229, 0.224, 0.225]),
        "family": "rle",
    }
    save(graph, metadata, "fixture-estimator.onnx")


def broken_fixture() -> None:
    """A compiler whose metadata lacks `license`: the registry must refuse it."""
    out = OUT / "broken"
    out.mkdir(parents=True, exist_ok=True)
    model = onnx.load(OUT / "fixture-compiler.onnx")
    keep = [(p.key, p.value) for p in model.metadata_props if p.key not in ("license", "flow")]
    del model.metadata_props[:]
    for key, value in keep:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, out / "fixture-no-license.onnx")
    print("wrote", out / "fixture-no-license.onnx")


if __name__ == "__main__":
    compiler_fixture()
    estimator_fixture()
    broken_fixture()
