"""Export of a trained compiler: ONNX model, flow file and golden files for the Rust tests.

Owns: the ONNX export of the compiler (DESIGN.md "Model files": inputs ``points`` f32
[B, T, J, V, F] and ``mask`` f32 [B, T, J, V], outputs ``mu`` and ``sigma`` f32
[B, T, J, 2]; B and V dynamic, T and J fixed; opset 17, IR version 9 because ONNX
Runtime 1.31 rejects newer IR versions), its ``metadata_props``, the flow file
``<name>.flow.json`` (docs/flow.md) with ``<name>.flow.golden.json`` (log G at a set of
residuals), the golden I/O file ``<name>.golden.json`` (inputs with PyTorch outputs),
and a one-thread ONNX Runtime timing of a 4-view window. With ``--int8`` the served
``<name>.onnx`` is the dynamically quantized graph (``quantize_int8``: int8 weights per
output channel, activations quantized per tensor at run time) and the golden states the
normwise tolerance its outputs keep against the float32 PyTorch model.

    cd training && ../.venv/bin/python -m upose3d_train.export \\
        --checkpoint runs/compiler-shipped/best.pt --out-dir ../models
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

from . import __version__, compiler as comp
from . import mocap, paths, synth
from .compiler import PoseCompiler

OPSET = 17
#: ONNX Runtime 1.31 reads IR versions up to 10 for these models; opset 17 needs IR >= 8.
IR_VERSION = 9
INPUT_NAMES = ("points", "mask")
OUTPUT_NAMES = ("mu", "sigma")
DEFAULT_NAME = "compiler-coco17-t9"
GENERATED_BY = "training/upose3d_train/export.py"
#: Tolerance the Rust tests check ONNX outputs against the PyTorch outputs with.
IO_TOLERANCE = 1e-4
#: Tolerance of the flow golden (float64 both sides).
FLOW_TOLERANCE = 1e-5
LICENSE = (
    "CC BY-NC 4.0: non-commercial use only. The weights are derived from the "
    "Bandai-Namco-Research-Motiondataset (CC BY-NC 4.0) and CMU Graphics Lab mocap; "
    "the upose3d code is licensed separately."
)
NORMALIZATION = "reference-view box at the window centre (docs/pointcloud.md)"
#: Residual points of the flow golden: a grid, a few far points and random draws.
FLOW_GRID = np.linspace(-4.0, 4.0, 9)
FLOW_FAR_POINTS = [[0.0, 0.0], [10.0, -10.0], [-25.0, 3.0], [0.3, 40.0]]
FLOW_RANDOM_POINTS = 16
#: Layers that stay float32 in an int8 export (node-name fragments): the input embedding,
#: whose inputs are coordinates to a fraction of a pixel, and the RLE outputs mu / sigma.
FLOAT_LAYERS = ("/point_encoder/embed/", "/head/mu/", "/head/sigma/")
#: Node types of a quantized matrix product (what ``quantize_dynamic`` and ONNX Runtime make).
QUANTIZED_OPS = ("MatMulInteger", "DynamicQuantizeMatMul")
#: An int8 golden allows this many times the normwise deviation measured at export ...
QUANTIZED_TOLERANCE_MARGIN = 3.0
#: ... and an export whose measured deviation is above this is refused (quantization broke it).
QUANTIZED_MAX_RTOL = 0.05
#: View counts of the golden I/O cases.
GOLDEN_VIEW_COUNTS = (2, 3, 4)
GOLDEN_SEED = 4242
TIMING_VIEWS = 4
TIMING_RUNS = 200
TIMING_WARMUP = 20


# --------------------------------------------------------------------------- ONNX


def export_onnx(model: PoseCompiler, path: Path, metadata: dict[str, str]) -> onnx.ModelProto:
    """Write the ONNX graph of ``model`` (without its flow) with ``metadata`` to ``path``."""
    cfg = model.cfg
    model = model.eval()
    example_views = 3
    points = torch.zeros(2, cfg.window, cfg.num_joints, example_views, cfg.num_features)
    mask = torch.ones(2, cfg.window, cfg.num_joints, example_views)
    dynamic = {"points": {0: "B", 3: "V"}, "mask": {0: "B", 3: "V"}, "mu": {0: "B"}, "sigma": {0: "B"}}
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            comp.InferenceWrapper(model).eval(), (points, mask), str(path), input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES), opset_version=OPSET, dynamic_axes=dynamic, dynamo=False,
        )  # fmt: skip
    proto = onnx.load(str(path))
    proto.ir_version = IR_VERSION
    fix_output_shapes(proto, cfg.window, cfg.num_joints)
    set_metadata(proto, metadata)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    return proto


def set_metadata(proto: onnx.ModelProto, metadata: dict[str, str]) -> None:
    """Replace the graph's ``metadata_props`` by ``metadata``."""
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value


def fix_output_shapes(proto: onnx.ModelProto, window: int, joints: int) -> None:
    """Declare the outputs as [B, T, J, 2] (the exporter leaves T symbolic)."""
    for output in proto.graph.output:
        dims = output.type.tensor_type.shape.dim
        for axis, value in ((1, window), (2, joints), (3, 2)):
            dims[axis].Clear()
            dims[axis].dim_value = value
        dims[0].Clear()
        dims[0].dim_param = "B"


def compiler_metadata(cfg: comp.CompilerConfig, version: str, trained_on: str, flow_file: str) -> dict[str, str]:
    return {
        "kind": "compiler",
        "joint_names": json.dumps(list(cfg.joint_names)),
        "version": version,
        "license": LICENSE,
        "trained_on": trained_on,
        "window": str(cfg.window),
        "point_features": json.dumps(list(cfg.point_features)),
        "normalization": NORMALIZATION,
        "flow": flow_file,
        "architecture": json.dumps(cfg.to_dict()),
    }


def describe_training(state: dict) -> str:
    """The ``trained_on`` text: data sources and the training run."""
    sources = ", ".join(f"{s.name} ({s.folder})" for s in mocap.SOURCES.values())
    step = state.get("step", "?")
    return (
        "synthetic multi-view windows (upose3d_train.synth: random rigs, 2D corruption) from the train split "
        f"of the mocap sets {sources}; {step} steps"
    )


def quantize_int8(path: Path) -> dict:
    """Replace the float32 graph at ``path`` by its dynamic int8 quantization.

    Every ``Gemm`` / ``MatMul`` with a weight operand gets int8 weights (symmetric, one
    scale per output channel) and uint8 activations quantized per tensor at run time,
    except ``FLOAT_LAYERS``. Metadata and the IR version are kept; ``quantization`` is
    added to the metadata. Returns what was quantized.
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    proto = onnx.load(str(path))
    keep = [n.name for n in proto.graph.node if any(f in n.name for f in FLOAT_LAYERS)]
    # quantize_dynamic rewrites a Gemm as "<name>_MatMul" + Add before choosing nodes.
    keep += [f"{name}_MatMul" for name in keep]
    quantized_path = path.with_name(path.stem + ".int8.tmp.onnx")
    quantize_dynamic(str(path), str(quantized_path), weight_type=QuantType.QInt8, per_channel=True,
                     op_types_to_quantize=["Gemm", "MatMul"], nodes_to_exclude=keep)  # fmt: skip
    quantized = onnx.load(str(quantized_path))
    quantized_path.unlink()
    names = [n.name for n in quantized.graph.node if n.op_type in QUANTIZED_OPS]
    if not names or any(f in n for n in names for f in FLOAT_LAYERS):
        raise RuntimeError(f"int8 export: unexpected quantized layers {names}")
    scheme = {"scheme": "dynamic int8", "weights": "int8, symmetric, per output channel",
              "activations": "uint8, per tensor, at run time", "float_layers": list(FLOAT_LAYERS),
              "quantized_layers": len(names)}  # fmt: skip
    quantized.ir_version = IR_VERSION
    set_metadata(quantized, {p.key: p.value for p in proto.metadata_props} | {"quantization": json.dumps(scheme)})
    onnx.checker.check_model(quantized)
    onnx.save(quantized, str(path))
    return scheme


def normwise_deviation(actual: np.ndarray, expected: np.ndarray) -> float:
    """Largest |actual - expected| over the largest |expected| (the tolerance's measure)."""
    expected = np.asarray(expected, dtype=np.float64)
    return float(np.max(np.abs(np.asarray(actual, dtype=np.float64) - expected)) / np.max(np.abs(expected)))


def quantized_tolerance(path: Path, golden: dict) -> dict:
    """The normwise deviation of the int8 model at ``path`` from the golden's float32
    PyTorch outputs (worst case and output), and the tolerance the golden states for it."""
    session = ort_session(path)
    worst = 0.0
    for case in golden["cases"]:
        feed = {"points": np.asarray(case["points"], np.float32), "mask": np.asarray(case["mask"], np.float32)}
        for name, out in zip(OUTPUT_NAMES, session.run(None, feed)):
            worst = max(worst, normwise_deviation(out, case[name]))
    if worst > QUANTIZED_MAX_RTOL:
        raise RuntimeError(f"int8 export: outputs deviate by {worst:.3g} of their scale (> {QUANTIZED_MAX_RTOL})")
    return {"measured_rtol": worst, "rtol": QUANTIZED_TOLERANCE_MARGIN * worst,
            "why": f"normwise, {QUANTIZED_TOLERANCE_MARGIN:g} x the deviation measured at export on these cases"}


# --------------------------------------------------------------------------- flow files


def flow_golden(flow: comp.RealNVP, seed: int = GOLDEN_SEED) -> dict:
    """log G (float64 PyTorch) at grid, far and random residual points."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(FLOW_GRID, FLOW_GRID), axis=-1).reshape(-1, 2)
    points = np.concatenate([grid, np.asarray(FLOW_FAR_POINTS), rng.normal(0.0, 1.5, (FLOW_RANDOM_POINTS, 2))])
    double = comp.RealNVP(len(flow.s), flow.s[0][0].out_features, flow.slope).double()
    double.load_state_dict({k: v.double() for k, v in flow.state_dict().items()})
    with torch.no_grad():
        log_g = double.log_prob(torch.from_numpy(points)).numpy()
    return {"generated_by": GENERATED_BY, "tolerance": FLOW_TOLERANCE, "points": points.tolist(), "log_g": log_g.tolist()}


def write_json(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc) + "\n")


# --------------------------------------------------------------------------- golden I/O


@dataclass(frozen=True)
class IoCase:
    name: str
    points: np.ndarray  # (B, T, J, V, F) float32
    mask: np.ndarray  # (B, T, J, V) float32


def synthetic_cases(cfg: comp.CompilerConfig, seed: int = GOLDEN_SEED) -> list[IoCase]:
    """Point clouds of validation-split samples (random clouds when no mocap is present)."""
    rng = np.random.default_rng(seed)
    cases = []
    try:
        dataset = synth.SynthDataset(split=mocap.VALIDATION, config=synth.SynthConfig(window=cfg.window, joints=cfg.joint_names))
        for views in GOLDEN_VIEW_COUNTS:
            clouds = dataset.sample(rng, views).point_clouds()
            cases.append(IoCase(f"synthetic_{views}_views", clouds.points.astype(np.float32), clouds.mask.astype(np.float32)))
    except FileNotFoundError:
        for views in GOLDEN_VIEW_COUNTS:
            cases.append(random_case(rng, cfg, views, views, f"random_{views}_views"))
    cases.append(random_case(rng, cfg, 2, 3, "random_with_missing_references"))
    return cases


def random_case(rng: np.random.Generator, cfg: comp.CompilerConfig, batch: int, views: int, name: str) -> IoCase:
    """Random clouds honouring the contract: masked points are 0, no reference = nothing valid."""
    shape = (batch, cfg.window, cfg.num_joints, views)
    mask = (rng.random(shape) > 0.25).astype(np.float32)
    mask *= mask[..., :1]
    points = np.zeros(shape + (cfg.num_features,), dtype=np.float32)
    points[..., 0:2] = rng.normal(0.0, 0.6, shape + (2,))
    points[..., 2:4] = np.exp(rng.normal(-3.5, 0.8, shape + (2,)))
    points[..., 0, 4] = 1.0
    return IoCase(name, points * mask[..., None], mask)


def io_golden(model: PoseCompiler, cases: list[IoCase], onnx_name: str) -> dict:
    model.eval()
    out = []
    with torch.no_grad():
        for case in cases:
            mu, sigma = model(torch.from_numpy(case.points), torch.from_numpy(case.mask))
            out.append({"name": case.name, "points": case.points.tolist(), "mask": case.mask.tolist(),
                        "mu": mu.numpy().tolist(), "sigma": sigma.numpy().tolist()})  # fmt: skip
    return {"generated_by": GENERATED_BY, "model": onnx_name, "tolerance": IO_TOLERANCE, "cases": out}


# --------------------------------------------------------------------------- ONNX Runtime


def ort_session(path: Path, threads: int = 1):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def time_ort(path: Path, cfg: comp.CompilerConfig, views: int = TIMING_VIEWS, threads: int = 1) -> dict:
    """Median ms per window of ``views`` views (batch = one item per reference view)."""
    session = ort_session(path, threads)
    rng = np.random.default_rng(0)
    case = random_case(rng, cfg, views, views, "timing")
    feed = {"points": case.points, "mask": case.mask}
    for _ in range(TIMING_WARMUP):
        session.run(None, feed)
    times = []
    for _ in range(TIMING_RUNS):
        t0 = time.perf_counter()
        session.run(None, feed)
        times.append(time.perf_counter() - t0)
    return {"views": views, "threads": threads, "median_ms": 1e3 * float(np.median(times)), "p90_ms": 1e3 * float(np.percentile(times, 90))}


# --------------------------------------------------------------------------- everything


def export_all(model: PoseCompiler, out_dir: Path, name: str, version: str, trained_on: str, int8: bool = False) -> dict:
    """Write ``<name>.onnx`` (``int8``: quantized), ``.flow.json``, ``.flow.golden.json``
    and ``.golden.json`` (with an int8 model: its ``quantization`` and tolerance)."""
    onnx_path = out_dir / f"{name}.onnx"
    flow_name = f"{name}.flow.json"
    export_onnx(model, onnx_path, compiler_metadata(model.cfg, version, trained_on, flow_name))
    write_json(out_dir / flow_name, comp.flow_to_json(model.flow))
    write_json(out_dir / f"{name}.flow.golden.json", flow_golden(model.flow))
    golden = io_golden(model, synthetic_cases(model.cfg), onnx_path.name)
    result = {"onnx": str(onnx_path), "flow": str(out_dir / flow_name)}
    if int8:
        scheme = quantize_int8(onnx_path)
        golden["quantization"] = scheme | quantized_tolerance(onnx_path, golden)
        result["quantization"] = golden["quantization"]
    write_json(out_dir / f"{name}.golden.json", golden)
    return result


def main(argv=None) -> int:
    from .train import model_from_checkpoint

    parser = argparse.ArgumentParser(prog="python -m upose3d_train.export", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--out-dir", type=Path, default=paths.REPO_ROOT / "models")
    parser.add_argument("--name", default=DEFAULT_NAME)
    parser.add_argument("--version", default=None, help="metadata version (default <toolkit version>+step<N>)")
    parser.add_argument("--no-timing", action="store_true")
    parser.add_argument("--int8", action="store_true", help="serve the dynamic int8 quantization (quantize_int8)")
    args = parser.parse_args(argv)
    model, _, state = model_from_checkpoint(args.checkpoint)
    version = args.version or f"{__version__}+step{state.get('step', 0)}"
    result = export_all(model, args.out_dir, args.name, version, describe_training(state), int8=args.int8)
    if not args.no_timing:
        result["ort_timing"] = time_ort(Path(result["onnx"]), model.cfg)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
