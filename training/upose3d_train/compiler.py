"""The UPose3D pose compiler (Davoodnia et al., ECCV 2024), in PyTorch.

Owns: the compiler's configuration (``CompilerConfig``, with the paper's defaults and
the smaller shipped configuration), the network (point-cloud encoder, temporal and
joint position embeddings, criss-cross spatiotemporal encoder, RLE head), the RealNVP
residual flow of docs/flow.md and the RLE negative log-likelihood used for training.

Input and output follow DESIGN.md "Model files" (compiler ONNX contract):

- ``points`` f32 [B, T, J, V, F]: one cross-view point cloud per (reference view,
  frame, joint), features ``pointcloud.POINT_FEATURES`` (docs/pointcloud.md);
- ``mask`` f32 [B, T, J, V]: 1 = valid point;
- ``mu``, ``sigma`` f32 [B, T, J, 2] in the normalized frame of the reference view.

Masking: the values of a masked point never reach the output (they are zeroed on
entry, excluded as attention keys and from the max-pool). A cloud whose reference
point is masked (the reference keypoint is missing) is replaced by a learned
"missing" token, and such tokens are not used as keys by the spatiotemporal
encoder (each token always sees itself, so no attention row is empty); the
compiler then predicts that keypoint from its spatial and temporal context.

The flow is not part of the ONNX graph: it is exported to ``<model>.flow.json``
(``flow_to_json``) and evaluated by the server's density code.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as nnf

from . import skeleton
from .pointcloud import POINT_FEATURES

#: Additive attention bias of a masked key (finite: a fully masked row stays finite).
MASK_BIAS = -1e9
#: Value a masked point takes in the max-pool over points.
POOL_FILL = -1e9
#: Added to every predicted sigma (normalized units) so that log(sigma) is finite.
SIGMA_EPS = 1e-4
#: Predicted sigma at initialization (normalized units, i.e. fractions of the half box).
INITIAL_SIGMA = 0.1
#: Std of the initial weights of the last linear layers of the head.
HEAD_INIT_STD = 1e-3
#: Gain of the flow's Xavier initialization (RLE's: the flow starts near the identity).
FLOW_INIT_GAIN = 0.01
#: Added to sigma features before the log of the derived inputs (normalized units).
LOG_SIGMA_EPS = 1e-3
#: Gain of the reference offsets among the derived inputs (offsets are ~0.01 for good points).
OFFSET_GAIN = 10.0
#: Laplace scale of the RLE residual density Q (docs/flow.md).
LAPLACE_SCALE = 1.0 / math.sqrt(2.0)
FLOW_FORMAT = "upose3d-realnvp-v1"
LOG_2PI = math.log(2.0 * math.pi)
SIGMA_ACTIVATIONS = ("sigmoid", "softplus")


@dataclass(frozen=True)
class CompilerConfig:
    """Architecture of the pose compiler and its residual flow."""

    window: int = 27  # T: frames per window (odd: 1, 3, 9, 27)
    joint_names: tuple[str, ...] = skeleton.COCO_17
    point_features: tuple[str, ...] = POINT_FEATURES
    hidden: int = 64  # H: width of every token
    heads: int = 4
    point_blocks: int = 4  # N: self-attention blocks of the point-cloud encoder
    # False: the point blocks keep only their point-wise feed-forward (a PointNet before
    # the max-pool; the clouds still meet in it and in the criss-cross blocks). Attention
    # over a cloud's V points costs as much as the rest of the model at 4 views and grows
    # as V^3 over a rig.
    point_attention: bool = True
    st_blocks: int = 4  # M: criss-cross blocks of the spatiotemporal encoder
    ffn_ratio: float = 2.0
    head_hidden: int = 1024  # RLE head MLP width
    sigma_activation: str = "sigmoid"  # or "softplus"
    # Predict mu as an offset from the reference point's (x, y) when that point is valid.
    mu_residual: bool = False
    # Give the point encoder derived inputs too: log sigma and the offset of each point
    # from the reference point (computed inside the graph from the contract's features).
    derived_features: bool = False
    dropout: float = 0.0
    flow_layers: int = 6  # RealNVP coupling layers (masks alternate [0, 1], [1, 0])
    flow_hidden: int = 64
    flow_leaky_slope: float = 0.01

    def __post_init__(self) -> None:
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError("window must be a positive odd number of frames")
        if self.hidden % 2 or (self.hidden // 2) % self.heads:
            raise ValueError("hidden/2 must be divisible by heads (criss-cross halves)")
        if self.sigma_activation not in SIGMA_ACTIVATIONS:
            raise ValueError(f"sigma_activation must be one of {SIGMA_ACTIVATIONS}")
        if self.flow_layers < 1:
            raise ValueError("the flow needs at least one coupling layer")

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_features(self) -> int:
        return len(self.point_features)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "CompilerConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown compiler config keys: {sorted(unknown)}")
        values = dict(data)
        for key in ("joint_names", "point_features"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


#: The paper's compiler (hidden 64, 4 + 4 blocks, RLE head 1024, T = 27).
PAPER_CONFIG = CompilerConfig()
#: The configuration the shipped model is trained with (sized for CPU training, see train.py).
SHIPPED_CONFIG = CompilerConfig(
    window=1, hidden=64, heads=4, point_blocks=2, st_blocks=3, head_hidden=256,
    sigma_activation="softplus", mu_residual=True, derived_features=True,
)  # fmt: skip
#: A tiny configuration for tests.
TINY_CONFIG = CompilerConfig(
    window=3, joint_names=skeleton.COCO_17[:5], hidden=16, heads=2, point_blocks=1, st_blocks=1,
    head_hidden=16, flow_layers=2, flow_hidden=8, mu_residual=True, derived_features=True,
)  # fmt: skip
PRESETS = {"paper": PAPER_CONFIG, "shipped": SHIPPED_CONFIG, "tiny": TINY_CONFIG}


# --------------------------------------------------------------------------- attention


def key_bias(valid: torch.Tensor) -> torch.Tensor:
    """Additive bias (N, 1, 1, L) from key validity (N, L) bool."""
    return torch.where(valid, 0.0, MASK_BIAS).to(torch.float32)[:, None, None, :]


def key_bias_with_self(valid: torch.Tensor, eye: torch.Tensor) -> torch.Tensor:
    """Bias (N, 1, L, L): invalid keys masked, except that every query sees itself.

    ``eye`` is the (L, L) bool identity, a constant (L is T or J, fixed per model).
    """
    allowed = valid[:, None, :] | eye[None]
    return torch.where(allowed, 0.0, MASK_BIAS).to(torch.float32)[:, None, :, :]


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """Scaled dot-product attention over (N, heads, L, d) with an additive bias."""
    scores = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(q.shape[-1]))
    return torch.matmul(torch.softmax(scores + bias, dim=-1), v)


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """(N, L, D) -> (N, heads, L, D / heads)."""
    n, length, dim = x.shape
    return x.reshape(n, length, heads, dim // heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(N, heads, L, d) -> (N, L, heads * d)."""
    n, heads, length, d = x.shape
    return x.transpose(1, 2).reshape(n, length, heads * d)


class FlatLinear(nn.Linear):
    """``nn.Linear`` applied to the rows of a 2-D view of its input.

    The same weights and the same result; the ONNX export becomes one ``Gemm`` with its
    bias instead of a batched ``MatMul`` and a broadcast ``Add``, which ONNX Runtime runs
    about a quarter faster for the compiler's (tokens, 64) activations.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows = super().forward(x.reshape(-1, self.in_features))
        return rows.reshape(*x.shape[:-1], self.out_features)


class FeedForward(nn.Module):
    def __init__(self, dim: int, ratio: float, dropout: float) -> None:
        super().__init__()
        inner = max(int(round(dim * ratio)), 1)
        self.net = nn.Sequential(FlatLinear(dim, inner), nn.GELU(), nn.Dropout(dropout), FlatLinear(inner, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class MaskedSelfAttention(nn.Module):
    """Multi-head self-attention over (N, L, D) with an additive key bias."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = FlatLinear(dim, 3 * dim)
        self.out = FlatLinear(dim, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        q, k, v = (split_heads(part, self.heads) for part in self.qkv(x).chunk(3, dim=-1))
        return self.drop(self.out(merge_heads(attention(q, k, v, bias))))


class PointBlock(nn.Module):
    """Pre-norm transformer block over the points of each cloud (without ``attention``:
    its point-wise feed-forward alone)."""

    def __init__(self, dim: int, heads: int, ffn_ratio: float, dropout: float, attention: bool = True) -> None:
        super().__init__()
        if attention:
            self.norm1 = nn.LayerNorm(dim)
            self.attn = MaskedSelfAttention(dim, heads, dropout)
        self.attention = attention
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio, dropout)

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        if self.attention:
            x = x + self.attn(self.norm1(x), bias)
        return x + self.ffn(self.norm2(x))


# --------------------------------------------------------------------------- point-cloud encoder


class DerivedFeatures(nn.Module):
    """(N, V, F) -> (N, V, 4): log(sigma_x, sigma_y + eps) and OFFSET_GAIN * (p - p_ref)."""

    COUNT = 4

    def __init__(self, point_features: tuple[str, ...]) -> None:
        super().__init__()
        names = list(point_features)
        self.register_buffer("xy_index", torch.tensor([names.index("x"), names.index("y")]), persistent=False)
        self.register_buffer("sigma_index", torch.tensor([names.index("sigma_x"), names.index("sigma_y")]), persistent=False)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xy = torch.index_select(points, -1, self.xy_index)
        sigma = torch.index_select(points, -1, self.sigma_index)
        offset = (xy - xy[:, 0:1]) * OFFSET_GAIN
        return torch.cat([torch.log(sigma.clamp_min(0.0) + LOG_SIGMA_EPS), offset], dim=-1)


class PointCloudEncoder(nn.Module):
    """Clouds (N, V, F) + mask (N, V) -> one token (N, H) per cloud.

    Embedding, N masked self-attention blocks over the points, max-pool over the
    valid points, plus a residual from the reference point's (point 0) embedding.
    A cloud without a valid reference point becomes the learned ``missing`` token.
    """

    def __init__(self, cfg: CompilerConfig) -> None:
        super().__init__()
        self.derived = DerivedFeatures(cfg.point_features) if cfg.derived_features else None
        extra = DerivedFeatures.COUNT if cfg.derived_features else 0
        self.embed = FlatLinear(cfg.num_features + extra, cfg.hidden)
        self.blocks = nn.ModuleList(
            PointBlock(cfg.hidden, cfg.heads, cfg.ffn_ratio, cfg.dropout, cfg.point_attention) for _ in range(cfg.point_blocks)
        )
        self.norm = nn.LayerNorm(cfg.hidden)
        self.missing = nn.Parameter(torch.zeros(cfg.hidden))

    def forward(self, points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        if self.derived is not None:
            points = torch.cat([points, self.derived(points)], dim=-1)
        embedded = self.embed(points)
        h = embedded
        bias = key_bias(valid)
        for block in self.blocks:
            h = block(h, bias)
        pooled = torch.where(valid[..., None], h, POOL_FILL).amax(dim=1)
        token = self.norm(pooled + embedded[:, 0])
        present = valid[:, 0:1]
        return torch.where(present, token, self.missing[None, :])


# --------------------------------------------------------------------------- spatiotemporal encoder


class CrissCrossAttention(nn.Module):
    """Q, K, V split into a temporal and a joint half; attention along each axis, concatenated."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = FlatLinear(dim, 3 * dim)
        self.out = FlatLinear(dim, dim)
        self.drop = nn.Dropout(dropout)

    def _axis_attention(self, q, k, v, bias) -> torch.Tensor:
        """q, k, v (N, L, d) attended along L."""
        heads = [split_heads(x, self.heads) for x in (q, k, v)]
        return merge_heads(attention(*heads, bias))

    def forward(self, x: torch.Tensor, temporal_bias: torch.Tensor, joint_bias: torch.Tensor) -> torch.Tensor:
        b, t, j, dim = x.shape
        half = dim // 2
        q, k, v = self.qkv(x).chunk(3, dim=-1)

        def temporal(z: torch.Tensor) -> torch.Tensor:  # (B, T, J, d) -> (B*J, T, d)
            return z[..., :half].permute(0, 2, 1, 3).reshape(b * j, t, half)

        def joint(z: torch.Tensor) -> torch.Tensor:  # (B, T, J, d) -> (B*T, J, d)
            return z[..., half:].reshape(b * t, j, dim - half)

        along_t = self._axis_attention(temporal(q), temporal(k), temporal(v), temporal_bias)
        along_t = along_t.reshape(b, j, t, half).permute(0, 2, 1, 3)
        along_j = self._axis_attention(joint(q), joint(k), joint(v), joint_bias).reshape(b, t, j, dim - half)
        return self.drop(self.out(torch.cat([along_t, along_j], dim=-1)))


class CrissCrossBlock(nn.Module):
    """Pre-norm criss-cross attention, then feed-forward, each with a residual."""

    def __init__(self, dim: int, heads: int, ffn_ratio: float, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = CrissCrossAttention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio, dropout)

    def forward(self, x: torch.Tensor, temporal_bias: torch.Tensor, joint_bias: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), temporal_bias, joint_bias)
        return x + self.ffn(self.norm2(x))


# --------------------------------------------------------------------------- RLE head


def inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


def inverse_sigmoid(y: float) -> float:
    return math.log(y / (1.0 - y))


class RleHead(nn.Module):
    """Token (.., H) -> mu (.., 2) and sigma (.., 2) > 0."""

    def __init__(self, cfg: CompilerConfig) -> None:
        super().__init__()
        self.activation = cfg.sigma_activation
        self.norm = nn.LayerNorm(cfg.hidden)
        self.hidden = FlatLinear(cfg.hidden, cfg.head_hidden)
        self.mu = FlatLinear(cfg.head_hidden, 2)
        self.sigma = FlatLinear(cfg.head_hidden, 2)
        self._init_outputs(cfg)

    def _init_outputs(self, cfg: CompilerConfig) -> None:
        for layer in (self.mu, self.sigma):
            nn.init.normal_(layer.weight, std=HEAD_INIT_STD)
        nn.init.zeros_(self.mu.bias)
        start = INITIAL_SIGMA - SIGMA_EPS
        nn.init.constant_(self.sigma.bias, inverse_softplus(start) if cfg.sigma_activation == "softplus" else inverse_sigmoid(start))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = nnf.gelu(self.hidden(self.norm(x)))
        raw_sigma = self.sigma(h)
        positive = nnf.softplus(raw_sigma) if self.activation == "softplus" else torch.sigmoid(raw_sigma)
        return self.mu(h), positive + SIGMA_EPS


# --------------------------------------------------------------------------- the compiler


class PoseCompiler(nn.Module):
    """points [B, T, J, V, F], mask [B, T, J, V] -> mu, sigma [B, T, J, 2]."""

    def __init__(self, cfg: CompilerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.point_encoder = PointCloudEncoder(cfg)
        self.temporal_embedding = nn.Parameter(torch.zeros(cfg.window, cfg.hidden))
        self.joint_embedding = nn.Parameter(torch.zeros(cfg.num_joints, cfg.hidden))
        nn.init.normal_(self.temporal_embedding, std=0.02)
        nn.init.normal_(self.joint_embedding, std=0.02)
        self.blocks = nn.ModuleList(CrissCrossBlock(cfg.hidden, cfg.heads, cfg.ffn_ratio, cfg.dropout) for _ in range(cfg.st_blocks))
        self.head = RleHead(cfg)
        self.flow = RealNVP(cfg.flow_layers, cfg.flow_hidden, cfg.flow_leaky_slope)
        self.register_buffer("temporal_eye", torch.eye(cfg.window, dtype=torch.bool), persistent=False)
        self.register_buffer("joint_eye", torch.eye(cfg.num_joints, dtype=torch.bool), persistent=False)

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, t, j, v, f = points.shape
        valid = mask > 0.5
        points = torch.where(valid[..., None], points, 0.0)  # masked values never reach the output
        tokens = self.point_encoder(points.reshape(b * t * j, v, f), valid.reshape(b * t * j, v)).reshape(b, t, j, -1)
        tokens = tokens + self.temporal_embedding[None, :, None, :] + self.joint_embedding[None, None, :, :]
        present = valid[..., 0]  # (B, T, J): the reference keypoint exists
        temporal_bias = key_bias_with_self(present.permute(0, 2, 1).reshape(b * j, t), self.temporal_eye)
        joint_bias = key_bias_with_self(present.reshape(b * t, j), self.joint_eye)
        for block in self.blocks:
            tokens = block(tokens, temporal_bias, joint_bias)
        mu, sigma = self.head(tokens)
        if self.cfg.mu_residual:
            mu = mu + points[..., 0, 0:2]  # zero where the reference point is masked
        return mu, sigma

    def num_parameters(self, include_flow: bool = True) -> int:
        params = self.parameters() if include_flow else (p for n, p in self.named_parameters() if not n.startswith("flow."))
        return sum(p.numel() for p in params)


class InferenceWrapper(nn.Module):
    """The ONNX graph: the compiler without its flow."""

    def __init__(self, model: PoseCompiler) -> None:
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model(points, mask)


# --------------------------------------------------------------------------- RealNVP flow (docs/flow.md)


def flow_masks(num_layers: int) -> torch.Tensor:
    """Alternating binary masks [0, 1], [1, 0], ... (num_layers, 2)."""
    return torch.tensor([[0.0, 1.0] if layer % 2 == 0 else [1.0, 0.0] for layer in range(num_layers)])


def _coupling_net(hidden: int, slope: float, final_tanh: bool) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Linear(2, hidden), nn.LeakyReLU(slope), nn.Linear(hidden, hidden), nn.LeakyReLU(slope), nn.Linear(hidden, 2)]
    if final_tanh:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class RealNVP(nn.Module):
    """2-D RealNVP with a standard-normal base: ``log_prob(y) = log G(y)`` (docs/flow.md)."""

    def __init__(self, num_layers: int = 6, hidden: int = 64, slope: float = 0.01) -> None:
        super().__init__()
        self.slope = slope
        self.register_buffer("masks", flow_masks(num_layers))
        self.s = nn.ModuleList(_coupling_net(hidden, slope, final_tanh=True) for _ in range(num_layers))
        self.t = nn.ModuleList(_coupling_net(hidden, slope, final_tanh=False) for _ in range(num_layers))
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight, gain=FLOW_INIT_GAIN)
                nn.init.zeros_(module.bias)

    def log_prob(self, y: torch.Tensor) -> torch.Tensor:
        """log G at points (..., 2)."""
        z = y
        log_det = torch.zeros(y.shape[:-1], dtype=y.dtype, device=y.device)
        for layer in reversed(range(len(self.s))):
            m = self.masks[layer]
            z_masked = m * z
            s = self.s[layer](z_masked) * (1 - m)
            t = self.t[layer](z_masked) * (1 - m)
            z = (1 - m) * (z - t) * torch.exp(-s) + z_masked
            log_det = log_det - s.sum(dim=-1)
        return -0.5 * (z * z).sum(dim=-1) - LOG_2PI + log_det


def _linear_to_json(layer: nn.Linear) -> dict:
    return {"weight": layer.weight.detach().double().tolist(), "bias": layer.bias.detach().double().tolist()}


def _linears(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


def flow_to_json(flow: RealNVP) -> dict:
    """The ``<model>.flow.json`` document (docs/flow.md)."""
    return {
        "format": FLOW_FORMAT,
        "dim": 2,
        "leaky_relu_slope": flow.slope,
        "q": {"family": "laplace", "scale": LAPLACE_SCALE},
        "base": "standard_normal",
        "masks": flow.masks.int().tolist(),
        "layers": [
            {"s": [_linear_to_json(x) for x in _linears(s)], "t": [_linear_to_json(x) for x in _linears(t)]}
            for s, t in zip(flow.s, flow.t)
        ],
    }


# --------------------------------------------------------------------------- RLE loss


def laplace_nll(residual: torch.Tensor, scale: float = LAPLACE_SCALE) -> torch.Tensor:
    """``-log Q(x̄)`` per axis: ``log(2 b) + |x̄| / b``."""
    return math.log(2.0 * scale) + residual.abs() / scale


def rle_nll(
    mu: torch.Tensor, sigma: torch.Tensor, target: torch.Tensor, flow: RealNVP, log_sigma_weight: float = 1.0
) -> torch.Tensor:
    """``-log P(target)`` of docs/flow.md per keypoint (..., ) from (..., 2) tensors.

    ``Σ_d log sigma_d − log G(x̄) − log Q(x̄)`` with ``x̄ = (target − mu) / sigma``
    (the additive constant of the unnormalized density omitted). ``log_sigma_weight=2``
    gives the original RLE code's loss, which counts ``log sigma`` in both its flow
    term and its Q term.
    """
    residual = (target - mu) / sigma
    log_g = flow.log_prob(residual)
    return log_sigma_weight * torch.log(sigma).sum(dim=-1) - log_g + laplace_nll(residual).sum(dim=-1)


def masked_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted mean; values at zero weight may be non-finite and are ignored."""
    safe = torch.where(weight > 0, values, torch.zeros_like(values))
    return (safe * weight).sum() / weight.sum().clamp_min(1.0)


# --------------------------------------------------------------------------- numpy reference (tests, golden)


def numpy_log_g(flow_json: dict, y: np.ndarray) -> np.ndarray:
    """log G of docs/flow.md evaluated straight from a flow JSON document, in float64."""
    slope = flow_json["leaky_relu_slope"]

    def run(net: list[dict], x: np.ndarray, final) -> np.ndarray:
        for n, layer in enumerate(net):
            x = x @ np.asarray(layer["weight"]).T + np.asarray(layer["bias"])
            x = np.where(x > 0, x, slope * x) if n < len(net) - 1 else final(x)
        return x

    z = np.asarray(y, dtype=np.float64)
    log_det = np.zeros(z.shape[:-1])
    for mask, layer in reversed(list(zip(flow_json["masks"], flow_json["layers"]))):
        m = np.asarray(mask, dtype=np.float64)
        z_masked = m * z
        s = run(layer["s"], z_masked, np.tanh) * (1 - m)
        t = run(layer["t"], z_masked, lambda x: x) * (1 - m)
        z = (1 - m) * (z - t) * np.exp(-s) + z_masked
        log_det -= s.sum(axis=-1)
    return -0.5 * (z * z).sum(axis=-1) - LOG_2PI + log_det
