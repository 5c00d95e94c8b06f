#!/usr/bin/env python3
"""Convert the BlazePose models of the ``mediapipe==0.10.21`` wheel to ONNX.

Sources (Apache-2.0, inside the installed wheel):

* ``mediapipe/modules/pose_detection/pose_detection.tflite``   -> ``blazepose-detector.onnx``
* ``mediapipe/modules/pose_landmark/pose_landmark_full.tflite`` -> ``blazepose-landmark-full.onnx``

What the script changes (nothing else):

1. The detector stores 38 of its float16 convolution weights DENSIFY-packed
   (TFLite sparse CSR). tf2onnx cannot read those, so they are expanded here into
   plain dense float16 constants, the DENSIFY ops are removed and the now unused
   sparse tensors are dropped. The rebuilt TFLite model is checked to give
   bit-identical outputs to the original before it is converted.
2. Both models go through tf2onnx (opset 13). The float16 weights become float32
   initializers (exact).
3. The graph input is renamed ``image`` and the outputs get descriptive names;
   the batch axis is made dynamic (``N``): the few Reshape constants that
   hard-code batch 1 are patched to copy the input's batch dimension. Nodes and
   tensors are renamed deterministically, so a rerun gives identical files.
4. DESIGN.md "Model files" metadata_props are written (kind, joint_names,
   version, license, trained_on, input_size, layout, mean, std, family) plus the
   decoding parameters a server needs (outputs, anchors, decoding, roi, ...), all
   taken from mediapipe's own graph configs.

Parity: the original TFLite models (TFLite interpreter) and the ONNX models
(onnxruntime, all graph optimizations on, as the server runs them) are fed the
same inputs: seeded random tensors, a batch (dynamic-batch check), and a real
frame decoded with ffmpeg from the Pose2Sim demo video (detector: the letterboxed
frame; landmark model: the ROI crop derived from the detection). Max absolute
differences per output are printed and written to the JSON report.

It then runs MediaPipe itself on the frame (its pose graph, and its Python
solution API; ``--skip-mediapipe-check`` skips this) and compares its ROI and
landmarks with a from-scratch reference decoding of the ONNX outputs (the
decoding docs/blazepose.md describes), in pixels. Any figure outside its
tolerance makes the script exit 1.

The constants (anchors, decoding, ROI, ranges) are read back from the graph
configurations compiled into the wheel and checked before anything is written.

Run it through ``scripts/convert-blazepose.sh`` (which makes the pinned venv).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from importlib import metadata as importlib_metadata
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")

import warnings  # noqa: E402

import numpy as np  # noqa: E402

# tf.lite.Interpreter is deprecated in favour of ai_edge_litert; it is still the
# reference runtime of the pinned tensorflow-cpu 2.19.1.
warnings.filterwarnings("ignore", message=r".*tf\.lite\.Interpreter is deprecated")

MEDIAPIPE_VERSION = "0.10.21"
DETECTOR_SRC = "mediapipe/modules/pose_detection/pose_detection.tflite"
LANDMARK_SRC = "mediapipe/modules/pose_landmark/pose_landmark_full.tflite"
DETECTOR_OUT = "blazepose-detector.onnx"
LANDMARK_OUT = "blazepose-landmark-full.onnx"
OPSET = 13
THREADS = 2

BLAZEPOSE_33 = [
    "nose",
    "left_eye_inner",
    "left_eye",
    "left_eye_outer",
    "right_eye_inner",
    "right_eye",
    "right_eye_outer",
    "left_ear",
    "right_ear",
    "mouth_left",
    "mouth_right",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_pinky",
    "right_pinky",
    "left_index",
    "right_index",
    "left_thumb",
    "right_thumb",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
]
DETECTOR_KEYPOINTS = ["hip_center", "full_body_size", "shoulder_center", "upper_body_size"]

# TFLite output name -> ONNX output name, in the models' output order.
DETECTOR_OUTPUTS = {"Identity": "regressors", "Identity_1": "scores"}
LANDMARK_OUTPUTS = {
    "Identity": "landmarks",
    "Identity_1": "pose_flag",
    "Identity_2": "segmentation",
    "Identity_3": "heatmap",
    "Identity_4": "world_landmarks",
}

# --- Parameters of mediapipe 0.10.21's graphs (PoseDetectionCpu, PoseDetectionToRoi,
# PoseLandmarkByRoiCpu, TensorsToPoseLandmarksAndSegmentation, PoseLandmarksToRoi),
# read from the CalculatorGraphConfigs compiled into the wheel.
SSD_ANCHORS = {
    "num_layers": 5,
    "min_scale": 0.1484375,
    "max_scale": 0.75,
    "input_size_height": 224,
    "input_size_width": 224,
    "anchor_offset_x": 0.5,
    "anchor_offset_y": 0.5,
    "strides": [8, 16, 32, 32, 32],
    "aspect_ratios": [1.0],
    "interpolated_scale_aspect_ratio": 1.0,
    "reduce_boxes_in_lowest_layer": False,
    "fixed_anchor_size": True,
    "num_anchors": 2254,
}
DETECTION_DECODING = {
    "num_boxes": 2254,
    "num_coords": 12,
    "box_coord_offset": 0,
    "box_format": "x_center,y_center,width,height (reverse_output_order=true)",
    "keypoint_coord_offset": 4,
    "num_keypoints": 4,
    "num_values_per_keypoint": 2,
    "x_scale": 224.0,
    "y_scale": 224.0,
    "w_scale": 224.0,
    "h_scale": 224.0,
    "apply_exponential_on_box_size": False,
    "sigmoid_score": True,
    "score_clipping_thresh": 100.0,
    "min_score_thresh": 0.5,
    "nms": {"algorithm": "weighted", "overlap_type": "iou", "min_suppression_threshold": 0.3},
    "max_detections_used": 1,
}
ROI_FROM_KEYPOINTS = {
    "center_keypoint": 0,
    "scale_keypoint": 1,
    "rotation_vector_start_keypoint_index": 0,
    "rotation_vector_end_keypoint_index": 1,
    "rotation_vector_target_angle_degrees": 90.0,
    "box_size": "2 * |kp1 - kp0| in pixels (square)",
    "scale_x": 1.25,
    "scale_y": 1.25,
    "square_long": True,
}
# kernel_size 7 is what the graph config says and what MediaPipe runs when the
# RefineLandmarksFromHeatmapCalculatorOptions extension is registered (measured in Python
# once the option module is imported; C++ builds link it in). mediapipe 0.10.21's Python solution API
# (mp.solutions.pose) does not import that module, so the option is silently dropped and
# the calculator's default 9 applies there. The MediaPipe check measures both.
HEATMAP_REFINEMENT = {
    "kernel_size": 7,
    "python_solutions_api_kernel_size": 9,
    "min_confidence_to_refine": 0.5,
    "refine_presence": False,
    "refine_visibility": False,
    "activation": "sigmoid",
}
TRAINED_ON = (
    "Google internal data, not released. The BlazePose paper (Bazarevsky et al. 2020, "
    "arXiv:2006.10204) describes ~60K in-the-wild images of one or a few people in common poses "
    "and ~25K images of a single person doing fitness exercises; the landmark model is "
    "'BlazePose GHUM 3D' (3D targets from GHUM model fitting). See Google's BlazePose GHUM 3D "
    "model card, linked from mediapipe docs/solutions/models.md#pose."
)


def log(msg: str) -> None:
    print(msg, flush=True)


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def wheel_file(rel: str) -> Path:
    """A file of the installed mediapipe wheel, checking the version first."""
    version = importlib_metadata.version("mediapipe")
    if version != MEDIAPIPE_VERSION:
        sys.exit(f"mediapipe {version} installed, {MEDIAPIPE_VERSION} required")
    dist = importlib_metadata.distribution("mediapipe")
    path = Path(dist.locate_file(rel))
    if not path.is_file():
        sys.exit(f"{rel} not found in the mediapipe wheel")
    return path


# ---------------------------------------------------------------------------
# Step 0: read the graph configs compiled into the wheel and check the constants.

GRAPH_TYPES = (
    "PoseDetectionCpu",
    "PoseDetectionToRoi",
    "PoseLandmarkByRoiCpu",
    "TensorsToPoseLandmarksAndSegmentation",
)


def read_graph_configs() -> dict:
    """The wheel ships its subgraphs only as serialized CalculatorGraphConfigs inside
    the framework bindings library (no .pbtxt files). Each one ends with its
    ``type`` field (field 20); parse backwards from there to the longest valid
    message. Returns {type: CalculatorGraphConfig}."""
    import re

    from mediapipe.framework import calculator_pb2

    option_types()  # register the option extensions before parsing
    lib = next(
        Path(importlib_metadata.distribution("mediapipe").locate_file("mediapipe/python")).glob(
            "_framework_bindings*.so"
        )
    )
    data = lib.read_bytes()
    found = {}
    for name in GRAPH_TYPES:
        tag = b"\xa2\x01" + bytes([len(name)]) + name.encode()
        for m in re.finditer(re.escape(tag), data):
            best = None
            for start in range(m.start() - 1, max(0, m.start() - 20000), -1):
                if data[start] != 0x0A:  # field 1 (node), length-delimited
                    continue
                cfg = calculator_pb2.CalculatorGraphConfig()
                try:
                    cfg.ParseFromString(data[start : m.end()])
                except Exception:  # noqa: BLE001 - not a message boundary
                    continue
                if cfg.type == name and cfg.node and all(n.calculator for n in cfg.node):
                    best = cfg
            if best is not None:
                found[name] = best
                break
        if name not in found:
            raise RuntimeError(f"graph {name} not found in {lib.name}")
    return found


def option_types() -> dict:
    """Calculator name -> options message type. Importing these modules registers the
    proto extensions, which must happen before a graph config is parsed (else the
    options stay unknown fields and read back empty)."""
    from mediapipe.calculators.tensor import (
        image_to_tensor_calculator_pb2,
        tensors_to_detections_calculator_pb2,
        tensors_to_landmarks_calculator_pb2,
    )
    from mediapipe.calculators.tflite import ssd_anchors_calculator_pb2
    from mediapipe.calculators.util import (
        detections_to_rects_calculator_pb2,
        non_max_suppression_calculator_pb2,
        rect_transformation_calculator_pb2,
        refine_landmarks_from_heatmap_calculator_pb2,
        thresholding_calculator_pb2,
    )

    ext = {
        "ImageToTensorCalculator": image_to_tensor_calculator_pb2.ImageToTensorCalculatorOptions,
        "SsdAnchorsCalculator": ssd_anchors_calculator_pb2.SsdAnchorsCalculatorOptions,
        "TensorsToDetectionsCalculator": tensors_to_detections_calculator_pb2.TensorsToDetectionsCalculatorOptions,
        "NonMaxSuppressionCalculator": non_max_suppression_calculator_pb2.NonMaxSuppressionCalculatorOptions,
        "AlignmentPointsRectsCalculator": detections_to_rects_calculator_pb2.DetectionsToRectsCalculatorOptions,
        "RectTransformationCalculator": rect_transformation_calculator_pb2.RectTransformationCalculatorOptions,
        "TensorsToLandmarksCalculator": tensors_to_landmarks_calculator_pb2.TensorsToLandmarksCalculatorOptions,
        "RefineLandmarksFromHeatmapCalculator": (
            refine_landmarks_from_heatmap_calculator_pb2.RefineLandmarksFromHeatmapCalculatorOptions
        ),
        "ThresholdingCalculator": thresholding_calculator_pb2.ThresholdingCalculatorOptions,
    }
    return ext


def graph_options(graphs: dict) -> dict:
    """Options of the calculators that define pre- and post-processing, as dicts."""
    from google.protobuf.json_format import MessageToDict

    ext = option_types()
    out = {}
    for gname, cfg in graphs.items():
        for i, node in enumerate(cfg.node):
            if node.calculator in ext:
                opts = node.options.Extensions[ext[node.calculator].ext]
                key = f"{gname}/{i}:{node.calculator}"
                out[key] = MessageToDict(opts, preserving_proto_field_name=True)
    return out


def check_graph_constants(opts: dict) -> None:
    """The constants of this script must be what the wheel's graphs say."""

    def one(prefix: str, calc: str, nth: int = 0) -> dict:
        hits = [v for k, v in opts.items() if k.startswith(prefix + "/") and k.endswith(":" + calc)]
        if len(hits) <= nth:
            raise RuntimeError(f"{prefix}: no {calc}")
        return hits[nth]

    problems = []

    def expect(what: str, got, want) -> None:
        if isinstance(want, float) or isinstance(got, float):
            ok = got is not None and abs(float(got) - float(want)) < 1e-6
        else:
            ok = got == want
        if not ok:
            problems.append(f"{what}: graph has {got!r}, script uses {want!r}")

    det_in = one("PoseDetectionCpu", "ImageToTensorCalculator")
    expect("detector input width", det_in.get("output_tensor_width"), 224)
    expect("detector input height", det_in.get("output_tensor_height"), 224)
    expect("detector keep_aspect_ratio", det_in.get("keep_aspect_ratio"), True)
    expect("detector range min", det_in["output_tensor_float_range"].get("min", 0.0), -1.0)
    expect("detector range max", det_in["output_tensor_float_range"].get("max", 0.0), 1.0)
    expect("detector border", det_in.get("border_mode"), "BORDER_ZERO")
    anchors = one("PoseDetectionCpu", "SsdAnchorsCalculator")
    for k in ("num_layers", "min_scale", "max_scale", "strides", "aspect_ratios", "fixed_anchor_size"):
        expect(f"anchors {k}", anchors.get(k), SSD_ANCHORS[k])
    expect("anchors input width", anchors.get("input_size_width"), SSD_ANCHORS["input_size_width"])
    expect("anchors input height", anchors.get("input_size_height"), SSD_ANCHORS["input_size_height"])
    dec = one("PoseDetectionCpu", "TensorsToDetectionsCalculator")
    for k in (
        "num_boxes",
        "num_coords",
        "keypoint_coord_offset",
        "num_keypoints",
        "num_values_per_keypoint",
        "x_scale",
        "y_scale",
        "w_scale",
        "h_scale",
        "score_clipping_thresh",
        "min_score_thresh",
        "sigmoid_score",
    ):
        expect(f"decoding {k}", dec.get(k), DETECTION_DECODING[k])
    expect("decoding reverse_output_order", dec.get("reverse_output_order"), True)
    nms = one("PoseDetectionCpu", "NonMaxSuppressionCalculator")
    expect(
        "nms threshold", nms.get("min_suppression_threshold"), DETECTION_DECODING["nms"]["min_suppression_threshold"]
    )
    expect("nms algorithm", nms.get("algorithm"), "WEIGHTED")
    expect("nms overlap", nms.get("overlap_type"), "INTERSECTION_OVER_UNION")
    rot = one("PoseDetectionToRoi", "AlignmentPointsRectsCalculator")
    expect("roi start keypoint", rot.get("rotation_vector_start_keypoint_index", 0), 0)
    expect("roi end keypoint", rot.get("rotation_vector_end_keypoint_index"), 1)
    expect("roi target angle", rot.get("rotation_vector_target_angle_degrees"), 90.0)
    rect = one("PoseDetectionToRoi", "RectTransformationCalculator")
    expect("roi scale_x", rect.get("scale_x"), ROI_FROM_KEYPOINTS["scale_x"])
    expect("roi scale_y", rect.get("scale_y"), ROI_FROM_KEYPOINTS["scale_y"])
    expect("roi square_long", rect.get("square_long"), True)
    lm_in = one("PoseLandmarkByRoiCpu", "ImageToTensorCalculator")
    expect("landmark input width", lm_in.get("output_tensor_width"), 256)
    expect("landmark input height", lm_in.get("output_tensor_height"), 256)
    expect("landmark range min", lm_in["output_tensor_float_range"].get("min", 0.0), 0.0)
    expect("landmark range max", lm_in["output_tensor_float_range"].get("max", 0.0), 1.0)
    expect("landmark border (unspecified = replicate)", lm_in.get("border_mode"), None)
    tl = one("TensorsToPoseLandmarksAndSegmentation", "TensorsToLandmarksCalculator")
    expect("num_landmarks", tl.get("num_landmarks"), 39)
    expect("landmark input_image_width", tl.get("input_image_width"), 256)
    expect("visibility activation", tl.get("visibility_activation"), "SIGMOID")
    expect("presence activation", tl.get("presence_activation"), "SIGMOID")
    ref = one("TensorsToPoseLandmarksAndSegmentation", "RefineLandmarksFromHeatmapCalculator")
    expect("heatmap kernel", ref.get("kernel_size"), HEATMAP_REFINEMENT["kernel_size"])
    expect("heatmap min confidence", ref.get("min_confidence_to_refine", 0.5), 0.5)
    thr = one("TensorsToPoseLandmarksAndSegmentation", "ThresholdingCalculator")
    expect("pose flag threshold", thr.get("threshold"), 0.5)
    if problems:
        raise RuntimeError("graph constants differ:\n  " + "\n  ".join(problems))


# ---------------------------------------------------------------------------
# Step 1: expand the detector's DENSIFY-packed weights.


def densify_tensor(model, tensor) -> np.ndarray:
    """Dense values of a sparse constant (TFLite SparsityParameters).

    The detector only uses the layout "all dimensions dense except the last one,
    which is CSR, identity traversal order, no blocks"; anything else is refused.
    """
    sp = tensor.sparsity
    rank = len(tensor.shape)
    if list(sp.traversalOrder) != list(range(rank)) or (sp.blockMap is not None and len(sp.blockMap)):
        raise ValueError(f"unsupported sparsity layout in {tensor.name!r}")
    dims = sp.dimMetadata
    if len(dims) != rank or any(d.format != 0 for d in dims[:-1]) or dims[-1].format != 1:
        raise ValueError(f"unsupported sparse dimension formats in {tensor.name!r}")
    dtype = {1: np.float16, 0: np.float32}[tensor.type]
    values = np.frombuffer(bytes(model.buffers[tensor.buffer].data), dtype)
    rows, cols = int(np.prod(tensor.shape[:-1])), int(tensor.shape[-1])
    segments = np.asarray(dims[-1].arraySegments.values, np.int64)
    indices = np.asarray(dims[-1].arrayIndices.values, np.int64)
    if len(segments) != rows + 1 or segments[-1] != len(values) or len(indices) != len(values):
        raise ValueError(f"inconsistent CSR data in {tensor.name!r}")
    if len(indices) and (indices.min() < 0 or indices.max() >= cols):
        raise ValueError(f"CSR column index out of range in {tensor.name!r}")
    dense = np.zeros((rows, cols), dtype)
    for r in range(rows):
        a, b = segments[r], segments[r + 1]
        dense[r, indices[a:b]] = values[a:b]
    return dense.reshape(tuple(int(d) for d in tensor.shape))


def densify_tflite(src: Path, dst: Path) -> int:
    from tensorflow.lite.python import schema_py_generated as schema
    from tensorflow.lite.tools import flatbuffer_utils

    model = flatbuffer_utils.read_model(str(src))
    if len(model.subgraphs) != 1:
        raise ValueError("expected one subgraph")
    sg = model.subgraphs[0]
    densify_codes = {
        i
        for i, c in enumerate(model.operatorCodes)
        if max(c.builtinCode, c.deprecatedBuiltinCode) == schema.BuiltinOperator.DENSIFY
    }
    kept, replaced = [], 0
    for op in sg.operators:
        if op.opcodeIndex not in densify_codes:
            kept.append(op)
            continue
        dense = densify_tensor(model, sg.tensors[op.inputs[0]])
        out = sg.tensors[op.outputs[0]]
        if list(out.shape) != list(dense.shape):
            raise ValueError(f"DENSIFY output shape mismatch for {out.name!r}")
        buf = schema.BufferT()
        buf.data = np.frombuffer(dense.tobytes(), np.uint8)
        model.buffers.append(buf)
        out.buffer = len(model.buffers) - 1
        replaced += 1
    sg.operators = kept
    # Drop tensors no op uses any more (the sparse originals), renumbering the rest.
    used = set(sg.inputs) | set(sg.outputs)
    for op in sg.operators:
        used.update(i for i in op.inputs if i >= 0)
        used.update(op.outputs)
    order = sorted(used)
    remap = {old: new for new, old in enumerate(order)}
    for i, t in enumerate(sg.tensors):
        if i not in used and t.buffer > 0:
            model.buffers[t.buffer].data = None
    sg.tensors = [sg.tensors[i] for i in order]
    sg.inputs = [remap[i] for i in sg.inputs]
    sg.outputs = [remap[i] for i in sg.outputs]
    for op in sg.operators:
        op.inputs = [remap[i] if i >= 0 else -1 for i in op.inputs]
        op.outputs = [remap[i] for i in op.outputs]
    if any(t.sparsity is not None for t in sg.tensors):
        raise ValueError("sparse tensors left after densification")
    flatbuffer_utils.write_model(model, str(dst))
    return replaced


# ---------------------------------------------------------------------------
# Runtimes.


class TfliteModel:
    def __init__(self, path: Path):
        import tensorflow as tf

        self.interp = tf.lite.Interpreter(model_path=str(path), num_threads=THREADS)
        self.interp.allocate_tensors()
        self.input = self.interp.get_input_details()[0]
        self.outputs = self.interp.get_output_details()
        self.output_names = [d["name"] for d in self.outputs]
        self.ops = sorted({o["op_name"] for o in self.interp._get_ops_details()})

    def run(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Runs a batch sample by sample (the TFLite models have batch 1)."""
        per_sample = []
        for i in range(x.shape[0]):
            self.interp.set_tensor(self.input["index"], x[i : i + 1].astype(np.float32))
            self.interp.invoke()
            per_sample.append({d["name"]: self.interp.get_tensor(d["index"]).copy() for d in self.outputs})
        return {k: np.concatenate([s[k] for s in per_sample]) for k in self.output_names}


class OnnxModel:
    def __init__(self, path: Path):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = THREADS
        so.inter_op_num_threads = 1
        self.sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.input_name = self.sess.get_inputs()[0].name
        self.output_names = [o.name for o in self.sess.get_outputs()]

    def run(self, x: np.ndarray) -> dict[str, np.ndarray]:
        outs = self.sess.run(None, {self.input_name: x.astype(np.float32)})
        return dict(zip(self.output_names, outs, strict=True))


# ---------------------------------------------------------------------------
# Step 2-4: convert, rename, dynamic batch, metadata.


def convert_tflite(src: Path, dst: Path) -> None:
    import tf2onnx

    tf2onnx.convert.from_tflite(str(src), opset=OPSET, output_path=str(dst))


def _rename(graph, old: str, new: str) -> None:
    for node in graph.node:
        node.input[:] = [new if n == old else n for n in node.input]
        node.output[:] = [new if n == old else n for n in node.output]
    for vi in list(graph.input) + list(graph.output):
        if vi.name == old:
            vi.name = new


def canonicalize(graph) -> None:
    """Deterministic node order and tensor names.

    tf2onnx numbers the tensors it makes with process-global counters whose values
    vary from run to run, so two conversions of the same model differ in names and
    node order. Here nodes are re-sorted topologically with ties broken by a
    structural hash (op, attributes, and the hashes of what feeds them), and every
    tensor except the graph's inputs and outputs is renamed in that order, so the
    same source gives a byte-identical ONNX file.
    """
    import heapq

    from onnx import numpy_helper

    inits = {i.name: i for i in graph.initializer}
    keep = {v.name for v in graph.input} | {v.name for v in graph.output}
    producer, tensor_sig, node_sig = {}, {}, {}
    for name, init in inits.items():
        value = numpy_helper.to_array(init)
        tensor_sig[name] = hashlib.sha256(
            b"init" + str((init.data_type, list(init.dims))).encode() + np.ascontiguousarray(value).tobytes()
        ).hexdigest()
    for v in graph.input:
        tensor_sig[v.name] = hashlib.sha256(b"input:" + v.name.encode()).hexdigest()
    for idx, node in enumerate(graph.node):  # ONNX node lists are topologically sorted
        h = hashlib.sha256()
        h.update(f"{node.domain}:{node.op_type}".encode())
        for a in sorted(node.attribute, key=lambda a: a.name):
            h.update(a.SerializeToString(deterministic=True))
        for i in node.input:
            h.update(b"|" + tensor_sig.get(i, "").encode())
        node_sig[idx] = h.hexdigest()
        for k, o in enumerate(node.output):
            tensor_sig[o] = hashlib.sha256(f"{node_sig[idx]}:{k}".encode()).hexdigest()
            producer[o] = idx
    consumers = {idx: set() for idx in range(len(graph.node))}
    pending = {}
    for idx, node in enumerate(graph.node):
        deps = {producer[i] for i in node.input if i in producer}
        pending[idx] = len(deps)
        for d in deps:
            consumers[d].add(idx)
    ready = [(node_sig[i], i) for i, n in pending.items() if n == 0]
    heapq.heapify(ready)
    order = []
    while ready:
        _, idx = heapq.heappop(ready)
        order.append(idx)
        for c in sorted(consumers[idx]):
            pending[c] -= 1
            if pending[c] == 0:
                heapq.heappush(ready, (node_sig[c], c))
    if len(order) != len(graph.node):
        raise ValueError("graph has a cycle")
    nodes = [graph.node[i] for i in order]
    rename, n_init, n_tensor = {}, 0, 0
    for node in nodes:
        for i in node.input:
            if i and i not in keep and i not in rename and i in inits:
                rename[i] = f"w{n_init}"
                n_init += 1
        for o in node.output:
            if o and o not in keep and o not in rename:
                rename[o] = f"t{n_tensor}"
                n_tensor += 1
    new_nodes = []
    for k, node in enumerate(nodes):
        n = type(node)()
        n.CopyFrom(node)
        n.input[:] = [rename.get(i, i) for i in node.input]
        n.output[:] = [rename.get(o, o) for o in node.output]
        n.name = f"n{k}_{node.op_type}"
        new_nodes.append(n)
    new_inits = []
    for old, new in sorted(((o, r) for o, r in rename.items() if o in inits), key=lambda t: int(t[1][1:])):
        t = type(inits[old])()
        t.CopyFrom(inits[old])
        t.name = new
        new_inits.append(t)
    del graph.node[:]
    graph.node.extend(new_nodes)
    del graph.initializer[:]
    graph.initializer.extend(new_inits)


def finish_onnx(path: Path, output_map: dict[str, str], props: dict[str, str]) -> None:
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    g = model.graph
    if len(g.input) != 1:
        raise ValueError("expected one graph input")
    _rename(g, g.input[0].name, "image")
    names = [o.name for o in g.output]
    if names != list(output_map):
        raise ValueError(f"unexpected outputs {names}")
    for old, new in output_map.items():
        _rename(g, old, new)

    # Dynamic batch: graph inputs/outputs get a symbolic first axis; Reshape shape
    # constants whose first entry hard-codes batch 1 copy the input's axis 0 instead.
    for vi in list(g.input) + list(g.output):
        dim0 = vi.type.tensor_type.shape.dim[0]
        if dim0.dim_value != 1:
            raise ValueError(f"{vi.name}: batch axis is not 1")
        dim0.ClearField("dim_value")
        dim0.dim_param = "N"
    del g.value_info[:]
    inits = {i.name: i for i in g.initializer}
    patched = set()
    for node in g.node:
        if node.op_type != "Reshape" or node.input[1] not in inits or node.input[1] in patched:
            continue
        shape = numpy_helper.to_array(inits[node.input[1]]).copy()
        if shape[0] == 1:
            shape[0] = 0  # allowzero=0 (default): 0 copies the input's dimension
            inits[node.input[1]].CopyFrom(numpy_helper.from_array(shape, node.input[1]))
        patched.add(node.input[1])
    for node in g.node:
        if node.op_type == "Reshape" and any(a.name == "allowzero" and a.i for a in node.attribute):
            raise ValueError("Reshape with allowzero=1")

    canonicalize(g)
    model.producer_name = "upose3d convert_blazepose.py (tf2onnx)"
    del model.metadata_props[:]
    for k, v in props.items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


def common_props(src_rel: str, src_sha: str, versions: dict[str, str]) -> dict[str, str]:
    return {
        "version": f"mediapipe-{MEDIAPIPE_VERSION}",
        "license": "Apache-2.0",
        "trained_on": TRAINED_ON,
        "family": "blazepose",
        "source": f"mediapipe=={MEDIAPIPE_VERSION} (PyPI wheel): {src_rel}",
        "source_sha256": src_sha,
        "converter": (
            f"training/scripts/convert_blazepose.py; tf2onnx {versions['tf2onnx']}, "
            f"tensorflow-cpu {versions['tensorflow-cpu']}, opset {OPSET}"
        ),
        "color": "RGB",
        "input_name": "image",
        "docs": "docs/blazepose.md",
    }


def detector_props(src_sha: str, versions: dict[str, str]) -> dict[str, str]:
    p = {"kind": "detector", "joint_names": json.dumps(DETECTOR_KEYPOINTS)}
    p.update(common_props(DETECTOR_SRC, src_sha, versions))
    p.update(
        {
            "input_size": json.dumps([224, 224]),
            "layout": "NHWC",
            # mediapipe ImageToTensorCalculator output_tensor_float_range [-1, 1]
            "mean": json.dumps([0.5, 0.5, 0.5]),
            "std": json.dumps([0.5, 0.5, 0.5]),
            "input_range": json.dumps([-1.0, 1.0]),
            "resize": json.dumps(
                {
                    "keep_aspect_ratio": True,
                    "pad": "centered letterbox",
                    "border": "zero (black pixels, -1.0 after normalization)",
                    "interpolation": "bilinear",
                }
            ),
            "outputs": json.dumps(
                {
                    "regressors": {
                        "shape": ["N", 2254, 12],
                        "meaning": (
                            "per anchor: [x_center, y_center, w, h, kp0_x, kp0_y, kp1_x, kp1_y, kp2_x, kp2_y, "
                            "kp3_x, kp3_y] in 224-px input units; centres and keypoints are offsets from the "
                            "anchor centre: value/224 + anchor (normalized); the box is the face box"
                        ),
                    },
                    "scores": {
                        "shape": ["N", 2254, 1],
                        "meaning": "logit per anchor; score = sigmoid(clamp(x, -100, 100))",
                    },
                }
            ),
            "keypoints": json.dumps(
                {
                    "hip_center": "midpoint of the hips (ROI centre)",
                    "full_body_size": (
                        "kp1: |kp1 - kp0| is the radius of the circle around the whole body; "
                        "kp0->kp1 gives the body's rotation"
                    ),
                    "shoulder_center": "midpoint of the shoulders",
                    "upper_body_size": "kp3: |kp3 - kp2| is the radius of the upper-body circle",
                }
            ),
            "anchors": json.dumps(SSD_ANCHORS),
            "decoding": json.dumps(DETECTION_DECODING),
            "roi": json.dumps(ROI_FROM_KEYPOINTS),
        }
    )
    return p


def landmark_props(src_sha: str, versions: dict[str, str]) -> dict[str, str]:
    p = {"kind": "estimator2d", "joint_names": json.dumps(BLAZEPOSE_33)}
    p.update(common_props(LANDMARK_SRC, src_sha, versions))
    p.update(
        {
            "input_size": json.dumps([256, 256]),
            "layout": "NHWC",
            # mediapipe ImageToTensorCalculator output_tensor_float_range [0, 1]
            "mean": json.dumps([0.0, 0.0, 0.0]),
            "std": json.dumps([1.0, 1.0, 1.0]),
            "input_range": json.dumps([0.0, 1.0]),
            "resize": json.dumps(
                {"crop": "rotated square ROI (see roi)", "border": "replicate", "interpolation": "bilinear"}
            ),
            "num_landmarks": "39",
            "outputs": json.dumps(
                {
                    "landmarks": {
                        "shape": ["N", 195],
                        "layout": "39 x [x, y, z, visibility, presence]",
                        "meaning": (
                            "x, y, z in 256-px crop units (z: depth relative to the hips, same scale as x); "
                            "visibility and presence are logits (sigmoid). Rows 0-32 are joint_names, 33-34 "
                            "the auxiliary ROI keypoints (hip_center, full_body_size), 35-38 unused"
                        ),
                    },
                    "pose_flag": {
                        "shape": ["N", 1],
                        "meaning": (
                            "probability that a pose is in the crop (sigmoid applied in the model); "
                            "mediapipe's threshold 0.5"
                        ),
                    },
                    "segmentation": {
                        "shape": ["N", 256, 256, 1],
                        "meaning": "person mask logits over the crop (sigmoid)",
                    },
                    "heatmap": {
                        "shape": ["N", 64, 64, 39],
                        "meaning": "per-landmark heatmap logits (sigmoid), HWC, cell = 4 crop px; used to refine x, y",
                    },
                    "world_landmarks": {
                        "shape": ["N", 117],
                        "layout": "39 x [x, y, z]",
                        "meaning": "metres, origin between the hips, in the crop's rotated frame",
                    },
                }
            ),
            "auxiliary_landmarks": json.dumps({"33": "hip_center", "34": "full_body_size"}),
            "activations": json.dumps(
                {
                    "visibility": "sigmoid",
                    "presence": "sigmoid",
                    "heatmap": "sigmoid",
                    "segmentation": "sigmoid",
                    "pose_flag": "none",
                }
            ),
            "heatmap_refinement": json.dumps(HEATMAP_REFINEMENT),
            "pose_flag_threshold": "0.5",
            "roi": json.dumps(ROI_FROM_KEYPOINTS),
        }
    )
    return p


# ---------------------------------------------------------------------------
# Reference decoding (own implementation of the steps docs/blazepose.md describes).


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def ssd_anchors(o=SSD_ANCHORS) -> np.ndarray:
    """Anchor centres [2254, 2] (x, y), normalized; fixed_anchor_size so w = h = 1."""
    n, strides = o["num_layers"], o["strides"]
    anchors, layer = [], 0
    while layer < n:
        per_cell = 0
        last = layer
        while last < n and strides[last] == strides[layer]:
            per_cell += len(o["aspect_ratios"]) + (1 if o["interpolated_scale_aspect_ratio"] > 0 else 0)
            last += 1
        stride = strides[layer]
        fh = math.ceil(o["input_size_height"] / stride)
        fw = math.ceil(o["input_size_width"] / stride)
        for y in range(fh):
            for x in range(fw):
                for _ in range(per_cell):
                    anchors.append(((x + o["anchor_offset_x"]) / fw, (y + o["anchor_offset_y"]) / fh))
        layer = last
    return np.asarray(anchors, np.float64)


def decode_detections(regressors: np.ndarray, scores: np.ndarray, anchors: np.ndarray):
    """One image: returns list of (score, box[xmin, ymin, w, h], keypoints[4, 2]) normalized to the 224 input."""
    d = DETECTION_DECODING
    raw = regressors.astype(np.float64)
    s = sigmoid(np.clip(scores.astype(np.float64)[:, 0], -d["score_clipping_thresh"], d["score_clipping_thresh"]))
    cx = raw[:, 0] / d["x_scale"] + anchors[:, 0]
    cy = raw[:, 1] / d["y_scale"] + anchors[:, 1]
    w = raw[:, 2] / d["w_scale"]
    h = raw[:, 3] / d["h_scale"]
    kp = raw[:, 4:12].reshape(-1, 4, 2) / np.array([d["x_scale"], d["y_scale"]]) + anchors[:, None, :]
    keep = np.nonzero(s >= d["min_score_thresh"])[0]
    dets = [(s[i], np.array([cx[i] - w[i] / 2, cy[i] - h[i] / 2, w[i], h[i]]), kp[i]) for i in keep]
    return weighted_nms(dets, d["nms"]["min_suppression_threshold"])


def iou(a, b) -> float:
    ax1, ay1, ax2, ay2 = a[0], a[1], a[0] + a[2], a[1] + a[3]
    bx1, by1, bx2, by2 = b[0], b[1], b[0] + b[2], b[1] + b[3]
    iw, ih = max(0.0, min(ax2, bx2) - max(ax1, bx1)), max(0.0, min(ay2, by2) - max(ay1, by1))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def weighted_nms(dets, threshold):
    remaining = sorted(dets, key=lambda t: -t[0])
    out = []
    while remaining:
        top = remaining[0]
        cands = [t for t in remaining if iou(top[1], t[1]) > threshold]
        rest = [t for t in remaining if iou(top[1], t[1]) <= threshold]
        ws = np.array([t[0] for t in cands])
        box = sum(t[0] * t[1] for t in cands) / ws.sum()
        kps = sum(t[0] * t[2] for t in cands) / ws.sum()
        out.append((top[0], box, kps))
        remaining = rest
    return out


def letterbox_input(img: np.ndarray, size: int):
    """Whole image -> [size, size, 3] RGB uint8 via a centered letterbox, plus the
    padding (left, top, right, bottom) as fractions of the padded square."""
    import cv2

    h, w = img.shape[:2]
    side = max(h, w)
    roi = (w / 2.0, h / 2.0, float(side), float(side), 0.0)
    crop = crop_roi(img, roi, size, size, cv2.BORDER_CONSTANT)
    px, py = (side - w) / 2.0 / side, (side - h) / 2.0 / side
    return crop, (px, py, px, py)


def crop_roi(img: np.ndarray, roi, out_w: int, out_h: int, border) -> np.ndarray:
    """roi = (cx, cy, width, height, rotation) in pixels/radians. Output pixel (u, v)
    samples the source at c + R(rotation) @ ((u/out_w - 0.5) * width, (v/out_h - 0.5) * height)."""
    import cv2

    cx, cy, rw, rh, rot = roi
    c, s = math.cos(rot), math.sin(rot)
    # source = A @ [u, v, 1]
    a = np.array(
        [
            [c * rw / out_w, -s * rh / out_h, cx - c * rw / 2 + s * rh / 2],
            [s * rw / out_w, c * rh / out_h, cy - s * rw / 2 - c * rh / 2],
        ]
    )
    return cv2.warpAffine(
        img, a, (out_w, out_h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border, borderValue=0
    )


def normalize_radians(a: float) -> float:
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


def roi_from_keypoints(kp0, kp1, img_w: int, img_h: int):
    """kp0, kp1 normalized (x, y) in the image -> (cx, cy, size, size, rotation) in pixels."""
    r = ROI_FROM_KEYPOINTS
    x0, y0 = kp0[0] * img_w, kp0[1] * img_h
    x1, y1 = kp1[0] * img_w, kp1[1] * img_h
    size = 2.0 * math.hypot(x1 - x0, y1 - y0)
    rotation = normalize_radians(
        math.radians(r["rotation_vector_target_angle_degrees"]) - math.atan2(-(y1 - y0), x1 - x0)
    )
    return (x0, y0, size * r["scale_x"], size * r["scale_y"], rotation)


def refine_from_heatmap(xy: np.ndarray, heatmap: np.ndarray, kernel_size: int | None = None) -> np.ndarray:
    """xy [39, 2] normalized crop coordinates; heatmap [64, 64, 39] logits."""
    o = HEATMAP_REFINEMENT
    hh, hw, _ = heatmap.shape
    off = ((kernel_size or o["kernel_size"]) - 1) // 2
    out = xy.copy()
    for k in range(xy.shape[0]):
        col, row = int(xy[k, 0] * hw), int(xy[k, 1] * hh)  # truncation toward zero, as C++
        if col < 0 or col >= hw or row < 0 or row >= hh:
            continue
        r0, r1 = max(0, row - off), min(hh, row + off + 1)
        c0, c1 = max(0, col - off), min(hw, col + off + 1)
        conf = sigmoid(heatmap[r0:r1, c0:c1, k].astype(np.float64))
        total = conf.sum()
        if conf.max() >= o["min_confidence_to_refine"] and total > 0:
            rows, cols = np.mgrid[r0:r1, c0:c1]
            out[k, 0] = (cols * conf).sum() / total / hw
            out[k, 1] = (rows * conf).sum() / total / hh
    return out


def decode_landmarks(out: dict[str, np.ndarray], i: int, roi, img_w: int, img_h: int, kernel_size: int | None = None):
    """-> (pixels [33, 2] in the image, visibility [33], presence [33], pose_flag)."""
    d = decode_landmarks_full(out, i, roi, img_w, img_h, kernel_size)
    return d["pixels"], d["visibility"], d["presence"], d["pose_flag"]


# --- Landmark uncertainty (docs/blazepose.md section 4). The Rust server implements the
# same formulas; models/blazepose-landmark-full.sigma.json holds the calibration.

#: A heatmap cell is this many crop pixels (256 / 64).
HEATMAP_CELL_CROP_PX = 4.0
#: Visibility floor of the visibility factor ``max(visibility, floor) ** (-2 * exponent)``.
SIGMA_VISIBILITY_FLOOR = 0.05
#: The uncalibrated heatmap sigma: scale 1, floor 0, exponent 0.
UNCALIBRATED_SIGMA = {"scale": 1.0, "floor_crop_px": 0.0, "visibility_exponent": 0.0}


def unrefined_sigma_crop_px(kernel_size: int | None = None) -> float:
    """The sigma (crop px) given to a landmark the heatmap does not refine: the window's side."""
    return float((kernel_size or HEATMAP_REFINEMENT["kernel_size"]) * HEATMAP_CELL_CROP_PX)


def heatmap_covariance(xy: np.ndarray, heatmap: np.ndarray, kernel_size: int | None = None):
    """Per-landmark covariance of the heatmap window, in crop pixels².

    ``xy`` [L, 2] are the UNREFINED normalized crop coordinates (raw / 256), ``heatmap``
    [64, 64, L] logits. The window and the "refined" test are refine_from_heatmap's.
    Refined: ``16 * (C + I/12)`` with C the conf-weighted covariance of the window's
    (col, row) cell indices (1/12: one cell's variance; a cell is 4 crop px).
    Not refined: ``(kernel * 4)**2 * I``. Returns (cov [L, 2, 2] in (x, y) order, refined [L] bool).
    """
    o = HEATMAP_REFINEMENT
    hh, hw, _ = heatmap.shape
    kernel = kernel_size or o["kernel_size"]
    off = (kernel - 1) // 2
    cell2 = HEATMAP_CELL_CROP_PX**2
    n = xy.shape[0]
    cov = np.zeros((n, 2, 2))
    refined = np.zeros(n, dtype=bool)
    for k in range(n):
        col, row = int(xy[k, 0] * hw), int(xy[k, 1] * hh)  # truncation toward zero, as C++
        if 0 <= col < hw and 0 <= row < hh:
            r0, r1 = max(0, row - off), min(hh, row + off + 1)
            c0, c1 = max(0, col - off), min(hw, col + off + 1)
            conf = sigmoid(heatmap[r0:r1, c0:c1, k].astype(np.float64))
            total = conf.sum()
            if conf.max() >= o["min_confidence_to_refine"] and total > 0:
                rows, cols = np.mgrid[r0:r1, c0:c1]
                mc = (cols * conf).sum() / total
                mr = (rows * conf).sum() / total
                dc, dr = cols - mc, rows - mr
                var_c = (conf * dc * dc).sum() / total
                var_r = (conf * dr * dr).sum() / total
                cov_cr = (conf * dc * dr).sum() / total
                cov[k] = cell2 * (np.array([[var_c, cov_cr], [cov_cr, var_r]]) + np.eye(2) / 12.0)
                refined[k] = True
                continue
        cov[k] = unrefined_sigma_crop_px(kernel) ** 2 * np.eye(2)
    return cov, refined


def calibrated_covariance(cov_crop: np.ndarray, visibility: np.ndarray, calibration: dict) -> np.ndarray:
    """``(scale² Σ_crop + floor² I) * max(visibility, 0.05) ** (-2 * exponent)``, crop px².

    ``calibration``: scale, floor_crop_px, visibility_exponent (and optionally
    visibility_floor), as in models/blazepose-landmark-full.sigma.json.
    """
    scale = float(calibration["scale"])
    floor = float(calibration["floor_crop_px"])
    expo = float(calibration["visibility_exponent"])
    vfloor = float(calibration.get("visibility_floor", SIGMA_VISIBILITY_FLOOR))
    factor = np.maximum(np.asarray(visibility, np.float64), vfloor) ** (-2.0 * expo)
    return (scale**2 * cov_crop + floor**2 * np.eye(2)) * factor[:, None, None]


def covariance_to_image(cov_crop: np.ndarray, roi) -> np.ndarray:
    """Crop-pixel covariances [L, 2, 2] -> image pixels²: ``R S Σ S Rᵀ`` with
    S = diag(width, height) / 256 (= size/256 for the square ROI) and R the ROI rotation."""
    _, _, rw, rh, rot = roi
    c, s = math.cos(rot), math.sin(rot)
    m = np.array([[c, -s], [s, c]]) @ np.diag([rw / 256.0, rh / 256.0])
    return m @ cov_crop @ m.T


def axis_sigma(cov: np.ndarray) -> np.ndarray:
    """[L, 2, 2] -> per-axis sigma [L, 2] = sqrt(diag)."""
    return np.sqrt(np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1))


def decode_landmarks_full(
    out: dict[str, np.ndarray],
    i: int,
    roi,
    img_w: int,
    img_h: int,
    kernel_size: int | None = None,
    calibration: dict | None = None,
) -> dict:
    """Everything decode_landmarks computes, plus z, refinement flags and sigmas.

    Keys: pixels [33, 2], z [33] (px, z * size), visibility [33], presence [33],
    pose_flag, refined [33], cov_crop [33, 2, 2] (heatmap covariance, crop px²),
    sigma_heatmap [33, 2] (uncalibrated, image px), sigma [33, 2] (calibrated with
    ``calibration``; None without one), all_pixels [39, 2] (rows 33, 34: the
    auxiliary ROI points).
    """
    raw = out["landmarks"][i].reshape(39, 5).astype(np.float64)
    xy0 = raw[:, :2] / 256.0
    heatmap = out["heatmap"][i]
    xy = refine_from_heatmap(xy0, heatmap, kernel_size)
    cx, cy, rw, rh, rot = roi
    lx, ly = (xy[:, 0] - 0.5) * rw, (xy[:, 1] - 0.5) * rh
    c, s = math.cos(rot), math.sin(rot)
    px = np.stack([cx + c * lx - s * ly, cy + s * lx + c * ly], axis=1)
    vis = sigmoid(raw[:, 3])
    cov_crop, refined = heatmap_covariance(xy0, heatmap, kernel_size)
    sigma_heatmap = axis_sigma(covariance_to_image(cov_crop, roi))
    sigma = None
    if calibration is not None:
        sigma = axis_sigma(covariance_to_image(calibrated_covariance(cov_crop, vis, calibration), roi))[:33]
    return {
        "pixels": px[:33],
        "z": raw[:33, 2] / 256.0 * rw,
        "visibility": vis[:33],
        "presence": sigmoid(raw[:33, 4]),
        "pose_flag": float(out["pose_flag"][i, 0]),
        "refined": refined[:33],
        "cov_crop": cov_crop[:33],
        "sigma_heatmap": sigma_heatmap[:33],
        "sigma": sigma,
        "all_pixels": px,
    }


def roi_from_landmark_pixels(p0, p1):
    """Tracking ROI from the auxiliary landmarks 33 (p0) and 34 (p1), image pixels:
    roi_from_keypoints' formulas without the normalization."""
    r = ROI_FROM_KEYPOINTS
    x0, y0 = float(p0[0]), float(p0[1])
    x1, y1 = float(p1[0]), float(p1[1])
    size = 2.0 * math.hypot(x1 - x0, y1 - y0)
    rotation = normalize_radians(
        math.radians(r["rotation_vector_target_angle_degrees"]) - math.atan2(-(y1 - y0), x1 - x0)
    )
    return (x0, y0, size * r["scale_x"], size * r["scale_y"], rotation)


def detect_pose(frame: np.ndarray, detector, anchors: np.ndarray | None = None):
    """Static-image detection: letterbox -> detector -> decode + weighted NMS -> best
    detection -> letterbox removal. ``detector(x)`` maps [1, 224, 224, 3] float32 to
    {"regressors", "scores"}. Returns None (no detection) or a dict with score,
    box_normalized [x, y, w, h], keypoints_normalized [4, 2] (normalized image
    coordinates), padding (l, t, r, b) and roi (roi_from_keypoints of kp0, kp1)."""
    h, w = frame.shape[:2]
    inp, pad = letterbox_input(frame, 224)
    x = (inp.astype(np.float32) / 255.0 - 0.5) / 0.5
    out = detector(x[None])
    anchors = ssd_anchors() if anchors is None else anchors
    dets = decode_detections(out["regressors"][0], out["scores"][0], anchors)
    if not dets:
        return None
    score, box, kps = dets[0]
    sx, sy = 1.0 - pad[0] - pad[2], 1.0 - pad[1] - pad[3]
    kps_img = np.stack([(kps[:, 0] - pad[0]) / sx, (kps[:, 1] - pad[1]) / sy], axis=1)
    box_img = np.array([(box[0] - pad[0]) / sx, (box[1] - pad[1]) / sy, box[2] / sx, box[3] / sy])
    return {
        "score": float(score),
        "box_normalized": box_img,
        "keypoints_normalized": kps_img,
        "padding": pad,
        "detections": len(dets),
        "roi": roi_from_keypoints(kps_img[0], kps_img[1], w, h),
    }


def landmarks_in_roi(frame: np.ndarray, roi, landmark_model, kernel_size: int | None = None,
                     calibration: dict | None = None) -> dict:
    """Crop (replicate border) -> landmark model -> decode_landmarks_full; also the
    tracking ROI of the next frame ("next_roi", from the auxiliary landmarks)."""
    import cv2

    h, w = frame.shape[:2]
    crop = crop_roi(frame, roi, 256, 256, cv2.BORDER_REPLICATE)
    out = landmark_model(crop.astype(np.float32)[None] / 255.0)
    d = decode_landmarks_full(out, 0, roi, w, h, kernel_size, calibration)
    d["next_roi"] = roi_from_landmark_pixels(d["all_pixels"][33], d["all_pixels"][34])
    return d


# ---------------------------------------------------------------------------
# Parity.


def read_frame(video: Path, index: int) -> np.ndarray:
    ffprobe = shutil.which("ffprobe")
    ffmpeg = shutil.which("ffmpeg")
    if not (ffmpeg and ffprobe):
        raise RuntimeError("ffmpeg/ffprobe not found (Debian package ffmpeg)")
    probe = subprocess.run(
        [
            ffprobe,
            "-v",
            "error",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=width,height",
            "-of",
            "json",
            str(video),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    st = json.loads(probe.stdout)["streams"][0]
    w, h = int(st["width"]), int(st["height"])
    raw = subprocess.run(
        [
            ffmpeg,
            "-v",
            "error",
            "-i",
            str(video),
            "-vf",
            f"select=eq(n\\,{index})",
            "-frames:v",
            "1",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-",
        ],
        check=True,
        capture_output=True,
    ).stdout
    if len(raw) != w * h * 3:
        raise RuntimeError(f"frame {index} of {video}: got {len(raw)} bytes, expected {w * h * 3}")
    return np.frombuffer(raw, np.uint8).reshape(h, w, 3)


def max_abs(a: dict, b: dict, names: dict[str, str]) -> dict[str, dict[str, float]]:
    """Per output: max |tflite - onnx| and, for scale, max |tflite|."""
    return {
        onnx_name: {
            "max_abs_diff": float(np.max(np.abs(a[tfl_name].astype(np.float64) - b[onnx_name]))),
            "max_abs_value": float(np.max(np.abs(a[tfl_name]))),
        }
        for tfl_name, onnx_name in names.items()
    }


def parity(det_tfl: Path, lm_tfl: Path, det_onnx: Path, lm_onnx: Path, frame: np.ndarray | None, frame_desc: str):
    det_t, lm_t = TfliteModel(det_tfl), TfliteModel(lm_tfl)
    det_o, lm_o = OnnxModel(det_onnx), OnnxModel(lm_onnx)
    rng = np.random.default_rng(20241)
    report = {"detector": {}, "landmark": {}}

    x = rng.uniform(-1.0, 1.0, (1, 224, 224, 3)).astype(np.float32)
    report["detector"]["random_uniform_-1_1"] = max_abs(det_t.run(x), det_o.run(x), DETECTOR_OUTPUTS)
    x = rng.uniform(0.0, 1.0, (1, 256, 256, 3)).astype(np.float32)
    report["landmark"]["random_uniform_0_1"] = max_abs(lm_t.run(x), lm_o.run(x), LANDMARK_OUTPUTS)
    x = rng.uniform(-1.0, 1.0, (3, 224, 224, 3)).astype(np.float32)
    report["detector"]["random_batch3"] = max_abs(det_t.run(x), det_o.run(x), DETECTOR_OUTPUTS)
    x = rng.uniform(0.0, 1.0, (3, 256, 256, 3)).astype(np.float32)
    report["landmark"]["random_batch3"] = max_abs(lm_t.run(x), lm_o.run(x), LANDMARK_OUTPUTS)

    real = None
    if frame is not None:
        import cv2

        h, w = frame.shape[:2]
        inp, pad = letterbox_input(frame, 224)
        x = (inp.astype(np.float32) / 255.0 - 0.5) / 0.5
        t_out, o_out = det_t.run(x[None]), det_o.run(x[None])
        report["detector"][f"real_frame ({frame_desc})"] = max_abs(t_out, o_out, DETECTOR_OUTPUTS)
        anchors = ssd_anchors()
        assert anchors.shape[0] == 2254
        decoded = {}
        for tag, out, names in (
            ("tflite", t_out, ("Identity", "Identity_1")),
            ("onnx", o_out, ("regressors", "scores")),
        ):
            dets = decode_detections(out[names[0]][0], out[names[1]][0], anchors)
            decoded[tag] = dets
        real = {"frame": frame_desc, "image_size": [h, w], "letterbox_padding_lrtb": list(pad)}
        if not decoded["onnx"]:
            log("  no detection on the real frame: landmark real-frame parity skipped")
            return report, real
        score, box, kps = decoded["onnx"][0]
        # letterbox removal
        sx = 1.0 - pad[0] - pad[2]
        sy = 1.0 - pad[1] - pad[3]
        kps_img = np.stack([(kps[:, 0] - pad[0]) / sx, (kps[:, 1] - pad[1]) / sy], axis=1)
        box_img = [(box[0] - pad[0]) / sx, (box[1] - pad[1]) / sy, box[2] / sx, box[3] / sy]
        t_score, _, t_kps = decoded["tflite"][0]
        real["detections"] = len(decoded["onnx"])
        real["detection_score"] = float(score)
        real["detection_score_tflite"] = float(t_score)
        real["detection_box_px"] = [box_img[0] * w, box_img[1] * h, box_img[2] * w, box_img[3] * h]
        real["detection_keypoints_px"] = [[float(p[0] * w), float(p[1] * h)] for p in kps_img]
        real["detector_keypoint_max_diff_px_vs_tflite"] = float(np.max(np.abs(kps - t_kps)) * max(h, w))
        roi = roi_from_keypoints(kps_img[0], kps_img[1], w, h)
        real["roi_px"] = {"cx": roi[0], "cy": roi[1], "width": roi[2], "height": roi[3], "rotation_rad": roi[4]}
        crop = crop_roi(frame, roi, 256, 256, cv2.BORDER_REPLICATE)
        x = crop.astype(np.float32)[None] / 255.0
        t_out, o_out = lm_t.run(x), lm_o.run(x)
        report["landmark"][f"real_frame_roi_crop ({frame_desc})"] = max_abs(t_out, o_out, LANDMARK_OUTPUTS)
        t_ren = {v: t_out[k] for k, v in LANDMARK_OUTPUTS.items()}
        px_o, vis, pres, flag = decode_landmarks(o_out, 0, roi, w, h)
        px_t, _, _, _ = decode_landmarks(t_ren, 0, roi, w, h)
        real["pose_flag"] = flag
        real["landmark_max_diff_px_vs_tflite"] = float(np.max(np.abs(px_o - px_t)))
        real["landmarks_px"] = {
            n: [round(float(p[0]), 3), round(float(p[1]), 3)] for n, p in zip(BLAZEPOSE_33, px_o, strict=True)
        }
        real["visibility"] = {n: round(float(v), 4) for n, v in zip(BLAZEPOSE_33, vis, strict=True)}
        real["_crop"] = crop
        real["_lm_out"] = o_out
        real["_roi"] = roi
    return report, real


_MP_SOLUTION_SNIPPET = """
import json, sys
import numpy as np
import mediapipe as mp
frame = np.load(sys.argv[1])
with mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1, enable_segmentation=False) as pose:
    res = pose.process(frame)
h, w = frame.shape[:2]
lms = [[l.x * w, l.y * h, l.visibility] for l in res.pose_landmarks.landmark] if res.pose_landmarks else None
print(json.dumps(lms))
"""


def _compare(ours_px: np.ndarray, ours_vis: np.ndarray, mp_px: np.ndarray, mp_vis: np.ndarray) -> dict:
    d = np.linalg.norm(ours_px - mp_px, axis=1)
    return {
        "landmarks_px": {
            "mean": float(d.mean()),
            "median": float(np.median(d)),
            "max": float(d.max()),
            "max_joint": BLAZEPOSE_33[int(d.argmax())],
        },
        "visibility_max_abs_diff": float(np.max(np.abs(ours_vis - mp_vis))),
    }


def check_against_mediapipe(frame: np.ndarray, real: dict, lm_out: dict, roi) -> dict:
    """Compares the reference decoding of the ONNX outputs with MediaPipe itself.

    1. In this process, the pose_landmark_cpu graph (model_complexity 1 = full, no
       smoothing, no tracking) with every option extension registered: MediaPipe as
       configured (heatmap kernel 7). Also compares the detection ROI.
    2. In a fresh process, the Python solution API ``mp.solutions.pose.Pose``, which
       drops the heatmap-refinement options (kernel 9), against a kernel-9 decoding.
    """
    from mediapipe.python.solution_base import SolutionBase

    option_types()
    h, w = frame.shape[:2]
    graph = SolutionBase(
        binary_graph_path="mediapipe/modules/pose_landmark/pose_landmark_cpu.binarypb",
        side_inputs={
            "model_complexity": 1,
            "smooth_landmarks": False,
            "enable_segmentation": False,
            "smooth_segmentation": False,
            "use_prev_landmarks": False,
        },
        outputs=["pose_landmarks", "pose_rect_from_detection"],
    )
    try:
        res = graph.process({"image": np.ascontiguousarray(frame)})
    finally:
        graph.close()
    if not res.pose_landmarks:
        return {"mediapipe": "no pose found"}
    rr = res.pose_rect_from_detection
    r = real["roi_px"]
    ours = np.array([real["landmarks_px"][n] for n in BLAZEPOSE_33])
    vis = np.array([real["visibility"][n] for n in BLAZEPOSE_33])
    mp_px = np.array([[lm.x * w, lm.y * h] for lm in res.pose_landmarks.landmark])
    mp_vis = np.array([lm.visibility for lm in res.pose_landmarks.landmark])
    out = {
        "roi_size_px": r["width"],
        "roi_center_size_max_abs_diff_px": float(
            max(
                abs(r["cx"] - rr.x_center * w),
                abs(r["cy"] - rr.y_center * h),
                abs(r["width"] - rr.width * w),
                abs(r["height"] - rr.height * h),
            )
        ),
        "roi_rotation_abs_diff_rad": float(abs(r["rotation_rad"] - rr.rotation)),
        f"graph_vs_reference_kernel{HEATMAP_REFINEMENT['kernel_size']}": _compare(ours, vis, mp_px, mp_vis),
    }
    with tempfile.TemporaryDirectory(prefix="blazepose-mp-") as tmp:
        path = Path(tmp) / "frame.npy"
        np.save(path, np.ascontiguousarray(frame))
        proc = subprocess.run(
            [sys.executable, "-c", _MP_SOLUTION_SNIPPET, str(path)], check=True, capture_output=True, text=True
        )
    lms = json.loads(proc.stdout.strip().splitlines()[-1])
    if lms is None:
        out["solutions_api"] = "no pose found"
        return out
    k = HEATMAP_REFINEMENT["python_solutions_api_kernel_size"]
    px9, vis9, _, _ = decode_landmarks(lm_out, 0, roi, w, h, kernel_size=k)
    sol = np.array(lms)
    out[f"solutions_api_vs_reference_kernel{k}"] = _compare(px9, vis9, sol[:, :2], sol[:, 2])
    px7 = ours
    out[f"solutions_api_vs_reference_kernel{HEATMAP_REFINEMENT['kernel_size']}"] = _compare(
        px7, vis, sol[:, :2], sol[:, 2]
    )
    return out


# ---------------------------------------------------------------------------


def main() -> int:
    repo = Path(__file__).resolve().parents[2]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out-dir", type=Path, default=repo / "models")
    # Same convention as upose3d_train.paths (not imported: this runs in its own venv).
    shared = Path(os.environ.get("UPOSE3D_SHARED") or repo.parent / "shared")
    ap.add_argument("--video", type=Path, default=shared / "data/video/pose2sim-demo/videos/cam01.mp4")
    ap.add_argument("--frame", type=int, default=50, help="frame index of --video used for the real-frame parity")
    ap.add_argument("--report", type=Path, default=None, help="JSON report (default OUT_DIR/blazepose-conversion.json)")
    ap.add_argument(
        "--skip-mediapipe-check",
        action="store_true",
        help="do not compare the reference decoding with MediaPipe itself (saves ~40 s)",
    )
    ap.add_argument("--save-crop", type=Path, default=None, help="write the real-frame landmark crop as PNG")
    args = ap.parse_args()

    versions = {
        p: importlib_metadata.version(p)
        for p in ("mediapipe", "tensorflow-cpu", "tf2onnx", "onnx", "onnxruntime", "numpy", "protobuf")
    }
    log(f"versions: {versions}")
    det_src, lm_src = wheel_file(DETECTOR_SRC), wheel_file(LANDMARK_SRC)
    opts = graph_options(read_graph_configs())
    check_graph_constants(opts)
    log(f"graph configs: {len(opts)} calculator option sets read from the wheel, constants match")
    det_sha, lm_sha = sha256(det_src), sha256(lm_src)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    det_dst, lm_dst = args.out_dir / DETECTOR_OUT, args.out_dir / LANDMARK_OUT

    # Apache-2.0 section 4(a): ship the licence text beside the converted models
    # (the wheel's LICENSE, up to the separate notice for files we do not use).
    lic = Path(
        importlib_metadata.distribution("mediapipe").locate_file(f"mediapipe-{MEDIAPIPE_VERSION}.dist-info/LICENSE")
    )
    text = lic.read_text().split("=" * 20)[0].rstrip() + "\n"
    if "Apache License" not in text or "Version 2.0" not in text:
        raise RuntimeError(f"unexpected licence file {lic}")
    (args.out_dir / "LICENSE-Apache-2.0.txt").write_text(text)

    with tempfile.TemporaryDirectory(prefix="blazepose-") as tmp:
        tmp = Path(tmp)
        dense = tmp / "pose_detection_dense.tflite"
        n = densify_tflite(det_src, dense)
        log(f"detector: expanded {n} DENSIFY-packed weights")
        orig, rebuilt = TfliteModel(det_src), TfliteModel(dense)
        if "DENSIFY" in rebuilt.ops:
            raise RuntimeError("DENSIFY left in the rebuilt detector")
        x = np.random.default_rng(7).uniform(-1, 1, (2, 224, 224, 3)).astype(np.float32)
        a, b = orig.run(x), rebuilt.run(x)
        dense_diff = {k: float(np.max(np.abs(a[k] - b[k]))) for k in a}
        log(f"detector: densified TFLite vs original, max abs diff {dense_diff}")
        if any(v != 0.0 for v in dense_diff.values()):
            raise RuntimeError("densified detector differs from the original")

        for src, dst, outputs, props in (
            (dense, det_dst, DETECTOR_OUTPUTS, detector_props(det_sha, versions)),
            (lm_src, lm_dst, LANDMARK_OUTPUTS, landmark_props(lm_sha, versions)),
        ):
            raw = tmp / (dst.stem + ".raw.onnx")
            log(f"tf2onnx: {src.name} -> {dst.name}")
            convert_tflite(src, raw)
            finish_onnx(raw, outputs, props)
            shutil.move(str(raw), str(dst))

    frame, frame_desc = None, ""
    if args.video.is_file() and not (shutil.which("ffmpeg") and shutil.which("ffprobe")):
        log("WARNING: ffmpeg/ffprobe not found (Debian package ffmpeg): real-frame parity skipped")
    elif args.video.is_file():
        frame = read_frame(args.video, args.frame)
        frame_desc = f"{args.video.parent.parent.name}/{args.video.name} frame {args.frame}"
    else:
        log(f"video {args.video} not found: real-frame parity skipped")
    rep, real = parity(det_src, lm_src, det_dst, lm_dst, frame, frame_desc)
    crop = real.pop("_crop", None) if real else None
    lm_out = real.pop("_lm_out", None) if real else None
    roi = real.pop("_roi", None) if real else None
    if crop is not None and args.save_crop:
        import cv2

        cv2.imwrite(str(args.save_crop), crop[:, :, ::-1])
    if real and not args.skip_mediapipe_check and "landmarks_px" in real:
        real["mediapipe_check"] = check_against_mediapipe(frame, real, lm_out, roi)

    import onnx

    files = {}
    for p in (det_dst, lm_dst):
        m = onnx.load(str(p))
        files[p.name] = {
            "sha256": sha256(p),
            "bytes": p.stat().st_size,
            "inputs": {
                i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in m.graph.input
            },
            "outputs": {
                o.name: [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim] for o in m.graph.output
            },
            "opset": OPSET,
        }
    report = {
        "versions": versions,
        "sources": {
            DETECTOR_SRC: {"sha256": det_sha, "bytes": det_src.stat().st_size},
            LANDMARK_SRC: {"sha256": lm_sha, "bytes": lm_src.stat().st_size},
        },
        "graph_options": opts,
        "densify": {"weights_expanded": n, "rebuilt_vs_original_max_abs": dense_diff},
        "files": files,
        "parity_max_abs_onnxruntime_vs_tflite": rep,
        "real_frame": real,
    }
    report_path = args.report or (args.out_dir / "blazepose-conversion.json")
    report_path.write_text(json.dumps(report, indent=2) + "\n")
    log(json.dumps({k: report[k] for k in ("files", "parity_max_abs_onnxruntime_vs_tflite")}, indent=2))
    if real:
        log(json.dumps({k: v for k, v in real.items() if k not in ("landmarks_px", "visibility")}, indent=2))
    log(f"report: {report_path}")
    worst = max(v["max_abs_diff"] for per in rep.values() for case in per.values() for v in case.values())
    log(f"worst max abs difference over all outputs and cases: {worst:.3g}")
    failures = parity_failures(rep, real)
    for f in failures:
        log(f"PARITY FAILURE: {f}")
    return 1 if failures else 0


def parity_failures(rep: dict, real: dict | None) -> list[str]:
    """Tolerances: float32 reordering noise of two runtimes, not a model change.
    Segmentation logits reach ~1e3 and get a looser relative bound."""
    out = []
    for model, cases in rep.items():
        for case, outs in cases.items():
            for name, v in outs.items():
                rel = 5e-3 if name == "segmentation" else 1e-4
                tol = rel * v["max_abs_value"] + 1e-3
                if not v["max_abs_diff"] <= tol:
                    out.append(f"{model} {case} {name}: {v['max_abs_diff']:.3g} > {tol:.3g}")
    if real:
        for key, tol in (("detector_keypoint_max_diff_px_vs_tflite", 0.05), ("landmark_max_diff_px_vs_tflite", 0.05)):
            if key in real and not real[key] <= tol:
                out.append(f"{key}: {real[key]:.3g} px > {tol} px")
        mpc = real.get("mediapipe_check")
        if mpc:
            if "roi_center_size_max_abs_diff_px" not in mpc:
                out.append(f"mediapipe check: {mpc}")
            else:
                if not mpc["roi_center_size_max_abs_diff_px"] <= 0.05:
                    out.append(f"ROI vs mediapipe: {mpc['roi_center_size_max_abs_diff_px']:.3g} px")
                key = f"graph_vs_reference_kernel{HEATMAP_REFINEMENT['kernel_size']}"
                if not mpc[key]["landmarks_px"]["mean"] <= 0.1:
                    out.append(f"landmarks vs mediapipe: mean {mpc[key]['landmarks_px']['mean']:.3g} px")
    return out


if __name__ == "__main__":
    sys.exit(main())
