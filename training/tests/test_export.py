"""ONNX export of the compiler: contract, metadata, PyTorch <-> ONNX Runtime parity, golden files."""

import json

import numpy as np
import onnx
import pytest
import torch

from upose3d_train import compiler as C, export as E, paths
from upose3d_train.tolerance import F64_REORDER_ATOL, F64_REORDER_RTOL, assert_f32_model_close, f32_model_atol

torch.set_num_threads(1)
CFG = C.TINY_CONFIG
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


def test_every_linear_layer_exports_as_one_gemm(exported):
    model, out = exported
    proto = onnx.load(str(out / f"{NAME}.onnx"))
    ops = [node.op_type for node in proto.graph.node]
    linears = [m for m in model.modules() if isinstance(m, torch.nn.Linear)]
    flow_linears = [m for m in model.flow.modules() if isinstance(m, torch.nn.Linear)]
    assert all(isinstance(m, C.FlatLinear) for m in linears if not any(m is f for f in flow_linears))
    assert ops.count("Gemm") == len(linears) - len(flow_linears)  # the flow is not in the graph


def test_flat_linear_is_nn_linear_on_any_leading_shape():
    torch.manual_seed(0)
    flat = C.FlatLinear(6, 5)
    plain = torch.nn.Linear(6, 5)
    plain.load_state_dict(flat.state_dict())
    for shape in [(6,), (4, 6), (2, 3, 6), (2, 3, 4, 6)]:
        x = torch.randn(*shape)
        torch.testing.assert_close(flat(x), plain(x), rtol=1e-6, atol=1e-6)
        assert flat(x).shape == (*shape[:-1], 5)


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
    # Two float32 engines (ONNX Runtime's MLAS kernels vs PyTorch's): F32_MODEL_RTOL of each
    # output tensor's scale (normwise: small mu / sigma carry the absolute error of the O(1)
    # activations they come from). Measured <= 6e-7 of the scale.
    assert_f32_model_close(mu, mu_t.numpy(), "mu")
    assert_f32_model_close(sigma, sigma_t.numpy(), "sigma")


def check_io_golden(onnx_path, golden_path, golden=None):
    golden = json.loads(golden_path.read_text()) if golden is None else golden
    assert golden["model"] == onnx_path.name and golden["cases"]
    session = E.ort_session(onnx_path)
    for case in golden["cases"]:
        feed = {"points": np.asarray(case["points"], np.float32), "mask": np.asarray(case["mask"], np.float32)}
        mu, sigma = session.run(None, feed)
        # ONNX Runtime here vs the PyTorch float32 outputs written into the golden (on the
        # machine that wrote it): float32 model tolerance, normwise per tensor; an int8
        # model: the normwise tolerance its golden states (3x what export measured).
        if "quantization" in golden:
            rtol = golden["quantization"]["rtol"]
            assert 0 < rtol <= E.QUANTIZED_TOLERANCE_MARGIN * E.QUANTIZED_MAX_RTOL
            for key, out in (("mu", mu), ("sigma", sigma)):
                deviation = E.normwise_deviation(out, case[key])
                assert deviation <= rtol, f"{case['name']} {key}: normwise deviation {deviation:.3g} > {rtol:.3g}"
            continue
        assert_f32_model_close(mu, case["mu"], f"{case['name']} mu")
        assert_f32_model_close(sigma, case["sigma"], f"{case['name']} sigma")


def check_flow_files(flow_path, golden_path):
    flow = json.loads(flow_path.read_text())
    golden = json.loads(golden_path.read_text())
    assert flow["format"] == C.FLOW_FORMAT and flow["q"]["family"] == "laplace"
    assert len(flow["masks"]) == len(flow["layers"])
    # float64 NumPy vs the float64 PyTorch that wrote log_g: reordered-float64 tolerance (measured
    # <= 1.6e-14 relative; the golden's "tolerance", 1e-5, is the Rust float32 reader's).
    log_g = C.numpy_log_g(flow, np.asarray(golden["points"]))
    np.testing.assert_allclose(log_g, golden["log_g"], rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL)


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


@pytest.mark.parametrize("key", ["mu", "sigma"])
def test_io_golden_check_catches_a_value_off_by_ten_tolerances(exported, key):
    """The normwise float32 tolerance keeps the check's power: one output moved by 10x fails."""
    _, out = exported
    golden = json.loads((out / f"{NAME}.golden.json").read_text())
    case = golden["cases"][-1]
    flat = np.asarray(case[key])
    index = np.unravel_index(np.argmin(np.abs(flat)), flat.shape)  # the smallest value: hardest to catch
    flat[index] += 10.0 * f32_model_atol(case[key])
    case[key] = flat.tolist()
    with pytest.raises(AssertionError, match=key):
        check_io_golden(out / f"{NAME}.onnx", None, golden)


def test_flow_golden_check_catches_a_value_off_by_ten_tolerances(exported, tmp_path):
    _, out = exported
    golden = json.loads((out / f"{NAME}.flow.golden.json").read_text())
    value = golden["log_g"][7]
    golden["log_g"][7] = value + 10.0 * (F64_REORDER_ATOL + F64_REORDER_RTOL * abs(value))
    (tmp_path / "bad.json").write_text(json.dumps(golden))
    with pytest.raises(AssertionError):
        check_flow_files(out / f"{NAME}.flow.json", tmp_path / "bad.json")


@pytest.fixture(scope="module")
def exported_int8(exported, tmp_path_factory):
    model, _ = exported
    out = tmp_path_factory.mktemp("export_int8")
    result = E.export_all(model, out, NAME, "test", "nothing: random weights", int8=True)
    return model, out, result


def test_int8_export_quantizes_all_but_the_float_layers(exported_int8):
    model, out, result = exported_int8
    proto = onnx.load(str(out / f"{NAME}.onnx"))
    quantized = [n.name for n in proto.graph.node if n.op_type in E.QUANTIZED_OPS]
    linears = [m for m in model.modules() if isinstance(m, C.FlatLinear)]
    assert len(quantized) == len(linears) - len(E.FLOAT_LAYERS) == result["quantization"]["quantized_layers"]
    assert not [n for n in quantized if any(f in n for f in E.FLOAT_LAYERS)]
    assert proto.ir_version == E.IR_VERSION
    meta = {p.key: p.value for p in proto.metadata_props}
    assert json.loads(meta["quantization"])["scheme"] == "dynamic int8" and meta["kind"] == "compiler"


def test_int8_golden_states_a_tolerance_its_model_keeps(exported_int8):
    _, out, result = exported_int8
    golden = json.loads((out / f"{NAME}.golden.json").read_text())
    q = golden["quantization"]
    assert q == result["quantization"]
    assert 0 < q["measured_rtol"] <= E.QUANTIZED_MAX_RTOL and q["rtol"] == pytest.approx(E.QUANTIZED_TOLERANCE_MARGIN * q["measured_rtol"])
    check_io_golden(out / f"{NAME}.onnx", None, golden)
    # the float32 tolerance would not hold: the int8 model really is another model
    with pytest.raises(AssertionError):
        check_io_golden(out / f"{NAME}.onnx", None, {k: v for k, v in golden.items() if k != "quantization"})


def test_int8_golden_check_catches_a_value_off_by_ten_tolerances(exported_int8):
    _, out, _ = exported_int8
    golden = json.loads((out / f"{NAME}.golden.json").read_text())
    case = golden["cases"][0]
    mu = np.asarray(case["mu"])
    mu.flat[0] += 10.0 * golden["quantization"]["rtol"] * np.max(np.abs(mu))
    case["mu"] = mu.tolist()
    with pytest.raises(AssertionError, match="mu"):
        check_io_golden(out / f"{NAME}.onnx", None, golden)
