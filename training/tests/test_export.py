"""ONNX export of the compiler: contract, metadata, PyTorch <-> ONNX Runtime parity, golden files."""

import json

import numpy as np
import onnx
import pytest
import torch

from upose3d_train import compiler as C, export as E, paths

torch.set_num_threads(1)
CFG = C.TINY_CONFIG
PARITY_TOLERANCE = 1e-4
NAME = "tiny-compiler"
SHIPPED_ONNX = paths.REPO_ROOT / "models" / f"{E.DEFAULT_NAME}.onnx"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(3)
    model = C.PoseCompiler(CFG)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    model.eval()
    out = tmp_path_factory.mktemp("export")
    E.export_all(model, out, NAME, "test", "nothing: random weights")
    assert not model.training  # exporting must leave the model in eval mode
    return model, out


def test_graph_contract(exported):
    _, out = exported
    proto = onnx.load(str(out / f"{NAME}.onnx"))
    assert proto.ir_version <= 10
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [E.OPSET]

    def dims(value_info):
        return [d.dim_param or d.dim_value for d in value_info.type.tensor_type.shape.dim]

    inputs = {i.name: dims(i) for i in proto.graph.input}
    outputs = {o.name: dims(o) for o in proto.graph.output}
    t, j, f = CFG.window, CFG.num_joints, CFG.num_features
    assert inputs == {"points": ["B", t, j, "V", f], "mask": ["B", t, j, "V"]}
    assert outputs == {"mu": ["B", t, j, 2], "sigma": ["B", t, j, 2]}


def test_metadata(exported):
    _, out = exported
    meta = {p.key: p.value for p in onnx.load(str(out / f"{NAME}.onnx")).metadata_props}
    for key in ("kind", "joint_names", "version", "license", "trained_on", "window", "point_features", "normalization", "flow"):
        assert meta.get(key), key
    assert meta["kind"] == "compiler"
    assert json.loads(meta["joint_names"]) == list(CFG.joint_names)
    assert json.loads(meta["window"]) == CFG.window
    assert json.loads(meta["point_features"]) == ["x", "y", "sigma_x", "sigma_y", "is_reference"]
    assert meta["flow"] == f"{NAME}.flow.json" and (out / meta["flow"]).is_file()
    assert "non-commercial" in meta["license"]


@pytest.mark.parametrize("batch,views", [(1, 1), (2, 3), (5, 4), (3, 7)])
def test_onnxruntime_matches_pytorch(exported, batch, views):
    model, out = exported
    session = E.ort_session(out / f"{NAME}.onnx")
    case = E.random_case(np.random.default_rng(batch * 10 + views), CFG, batch, views, "parity")
    mu, sigma = session.run(None, {"points": case.points, "mask": case.mask})
    with torch.no_grad():
        mu_t, sigma_t = model(torch.from_numpy(case.points), torch.from_numpy(case.mask))
    np.testing.assert_allclose(mu, mu_t.numpy(), atol=PARITY_TOLERANCE, rtol=0)
    np.testing.assert_allclose(sigma, sigma_t.numpy(), atol=PARITY_TOLERANCE, rtol=0)


def check_io_golden(onnx_path, golden_path):
    golden = json.loads(golden_path.read_text())
    assert golden["model"] == onnx_path.name and golden["cases"]
    session = E.ort_session(onnx_path)
    for case in golden["cases"]:
        feed = {"points": np.asarray(case["points"], np.float32), "mask": np.asarray(case["mask"], np.float32)}
        mu, sigma = session.run(None, feed)
        np.testing.assert_allclose(mu, case["mu"], atol=golden["tolerance"], rtol=0)
        np.testing.assert_allclose(sigma, case["sigma"], atol=golden["tolerance"], rtol=0)


def check_flow_files(flow_path, golden_path):
    flow = json.loads(flow_path.read_text())
    golden = json.loads(golden_path.read_text())
    assert flow["format"] == C.FLOW_FORMAT and flow["q"]["family"] == "laplace"
    assert len(flow["masks"]) == len(flow["layers"])
    np.testing.assert_allclose(C.numpy_log_g(flow, np.asarray(golden["points"])), golden["log_g"], atol=golden["tolerance"])


def test_golden_io_file(exported):
    _, out = exported
    check_io_golden(out / f"{NAME}.onnx", out / f"{NAME}.golden.json")


def test_flow_file_and_golden(exported):
    _, out = exported
    check_flow_files(out / f"{NAME}.flow.json", out / f"{NAME}.flow.golden.json")


@pytest.mark.skipif(not SHIPPED_ONNX.is_file(), reason="no shipped compiler in models/")
def test_shipped_model_files():
    base = SHIPPED_ONNX.with_suffix("")
    check_io_golden(SHIPPED_ONNX, base.with_name(base.name + ".golden.json"))
    check_flow_files(base.with_name(base.name + ".flow.json"), base.with_name(base.name + ".flow.golden.json"))
