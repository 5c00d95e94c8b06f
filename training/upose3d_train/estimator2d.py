"""The paper's 2D estimator family: HRNet (W32/W48) and CPN-style backbones with an RLE head.

Owns: the backbone definitions (``HRNet``: four-stage multi-resolution network with
repeated fusion, Sun et al. CVPR 2019; ``CPN``: ResNet + GlobalNet feature pyramid +
RefineNet, Chen et al. CVPR 2018), the RLE regression head (global pooling -> mu and
sigma per joint, Li et al. ICCV 2021) with the same RealNVP residual flow as the
compiler (``compiler.RealNVP``, docs/flow.md), the conversion of the head's normalized
crop coordinates to crop pixels, and the ONNX export to DESIGN.md's RLE 2D contract:
``image`` f32 [N, 3, H, W] -> ``mu``, ``sigma`` f32 [N, J, 2] in input-crop pixels
(pixel (0, 0) is the centre of the top-left pixel), with the estimator metadata.

Normalized crop coordinates: ``u_n = (u_px + 0.5) / W - 0.5`` (so the crop spans
[-0.5, 0.5]); ``sigma_px = sigma_n * W`` (x) and ``* H`` (y). Training (``train2d``)
evaluates the RLE loss in the normalized frame.

Nothing here is shipped as a model: with no trained weights a network of this family
is only a test of shapes and the contract (DESIGN.md: "no untrained weights are ever
shipped as a default").
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import onnx
import torch
from torch import nn
from torch.nn import functional as nnf

from . import compiler as comp
from . import skeleton

BN_MOMENTUM = 0.1
#: ImageNet normalization of the input: ``(pixel / 255 - mean) / std``.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: Default crop (height, width) of the COCO top-down estimators.
DEFAULT_INPUT_SIZE = (256, 192)
SIGMA_EPS = 1e-4
#: Xavier gain of the RLE head's output layers (the RLE reference implementation's 0.01).
HEAD_INIT_GAIN = 0.01
FAMILIES = ("hrnet", "cpn")
#: HRNet stem output channels and the stage-1 bottleneck planes.
STEM_CHANNELS = 64
#: CPN pyramid width.
CPN_PYRAMID_CHANNELS = 256


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class HRNetConfig:
    """HRNet-W<width>: branch widths width * (1, 2, 4, 8)."""

    width: int = 32
    stage1_blocks: int = 4
    # Stem output channels (stage-1 bottleneck planes); 64 in the paper, smaller only for test fixtures.
    stem_channels: int = STEM_CHANNELS
    # (modules, blocks per branch) of stages 2, 3, 4 (official: 1, 4, 3 modules of 4 blocks).
    stage_modules: tuple[int, int, int] = (1, 4, 3)
    blocks: int = 4

    @property
    def branch_channels(self) -> tuple[int, ...]:
        return tuple(self.width * 2**i for i in range(4))


@dataclass(frozen=True)
class CPNConfig:
    """CPN-style: ResNet (Bottleneck blocks per stage) + GlobalNet + RefineNet."""

    resnet_layers: tuple[int, int, int, int] = (3, 4, 6, 3)  # ResNet-50
    base_width: int = 64
    pyramid_channels: int = CPN_PYRAMID_CHANNELS


@dataclass(frozen=True)
class Estimator2dConfig:
    family: str = "hrnet"  # "hrnet" or "cpn"
    hrnet: HRNetConfig = field(default_factory=HRNetConfig)
    cpn: CPNConfig = field(default_factory=CPNConfig)
    joint_names: tuple[str, ...] = skeleton.COCO_17
    input_size: tuple[int, int] = DEFAULT_INPUT_SIZE  # (height, width)
    flow_layers: int = 6
    flow_hidden: int = 64
    flow_leaky_slope: float = 0.01

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}")

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Estimator2dConfig":
        """Inverse of ``to_dict`` (checkpoints and the ``architecture`` metadata)."""
        values = dict(data)
        values["hrnet"] = HRNetConfig(**{**values.get("hrnet", {}), "stage_modules": tuple(values.get("hrnet", {}).get("stage_modules", (1, 4, 3)))})
        cpn = dict(values.get("cpn", {}))
        if "resnet_layers" in cpn:
            cpn["resnet_layers"] = tuple(cpn["resnet_layers"])
        values["cpn"] = CPNConfig(**cpn)
        values["joint_names"] = tuple(values.get("joint_names", skeleton.COCO_17))
        values["input_size"] = tuple(values.get("input_size", DEFAULT_INPUT_SIZE))
        return cls(**values)


#: The paper's input resolutions (height, width).
RESOLUTIONS = {"256x192": (256, 192), "384x288": (384, 288)}
_BACKBONES = {
    "hrnet-w32": dict(family="hrnet", hrnet=HRNetConfig(width=32)),
    "hrnet-w48": dict(family="hrnet", hrnet=HRNetConfig(width=48)),
    "cpn-resnet50": dict(family="cpn"),
}
#: ``<backbone>-<H>x<W>`` for every backbone and resolution; the short names are the
#: usual pairings (HRNet-W32 and CPN at 256x192, HRNet-W48 at 384x288).
PRESETS = {
    **{f"{name}-{res}": Estimator2dConfig(**spec, input_size=size) for name, spec in _BACKBONES.items() for res, size in RESOLUTIONS.items()},
    "hrnet-w32": Estimator2dConfig(**_BACKBONES["hrnet-w32"], input_size=RESOLUTIONS["256x192"]),
    "hrnet-w48": Estimator2dConfig(**_BACKBONES["hrnet-w48"], input_size=RESOLUTIONS["384x288"]),
    "cpn-resnet50": Estimator2dConfig(**_BACKBONES["cpn-resnet50"], input_size=RESOLUTIONS["256x192"]),
    # Tiny variants for tests.
    "hrnet-tiny": Estimator2dConfig(
        family="hrnet", hrnet=HRNetConfig(width=4, stage1_blocks=1, stage_modules=(1, 1, 1), blocks=1), input_size=(64, 48),
        flow_layers=2, flow_hidden=8,
    ),
    "cpn-tiny": Estimator2dConfig(
        family="cpn", cpn=CPNConfig(resnet_layers=(1, 1, 1, 1), base_width=8, pyramid_channels=16), input_size=(64, 48),
        flow_layers=2, flow_hidden=8,
    ),
}  # fmt: skip


# --------------------------------------------------------------------------- building blocks


def conv_bn(cin: int, cout: int, kernel: int = 3, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False), nn.BatchNorm2d(cout, momentum=BN_MOMENTUM)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.body = nn.Sequential(conv_bn(cin, planes, 3, stride), conv_bn(planes, cout, 3, 1, relu=False))
        self.shortcut = conv_bn(cin, cout, 1, stride, relu=False) if stride != 1 or cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nnf.relu(self.body(x) + self.shortcut(x))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, expansion: int | None = None) -> None:
        super().__init__()
        cout = planes * (expansion or self.expansion)
        self.body = nn.Sequential(conv_bn(cin, planes, 1), conv_bn(planes, planes, 3, stride), conv_bn(planes, cout, 1, relu=False))
        self.shortcut = conv_bn(cin, cout, 1, stride, relu=False) if stride != 1 or cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nnf.relu(self.body(x) + self.shortcut(x))


# --------------------------------------------------------------------------- HRNet


class FuseLayer(nn.Module):
    """Output branch i = ReLU(sum over input branches j of resample_j->i(x_j))."""

    def __init__(self, channels: tuple[int, ...], out_index: int) -> None:
        super().__init__()
        self.out_index = out_index
        ops = []
        for j, cj in enumerate(channels):
            ci = channels[out_index]
            if j == out_index:
                ops.append(nn.Identity())
            elif j > out_index:  # lower resolution: 1x1 conv, then upsample
                ops.append(conv_bn(cj, ci, 1, relu=False))
            else:  # higher resolution: stride-2 3x3 convs
                steps = [conv_bn(cj, cj, 3, 2) for _ in range(out_index - j - 1)]
                steps.append(conv_bn(cj, ci, 3, 2, relu=False))
                ops.append(nn.Sequential(*steps))
        self.ops = nn.ModuleList(ops)

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor:
        target = xs[self.out_index]
        total = target
        for j, (op, x) in enumerate(zip(self.ops, xs)):
            if j == self.out_index:
                continue
            y = op(x)
            if j > self.out_index:  # to the target's size (equals 2^(j-i) x when H, W divide by 32)
                y = nnf.interpolate(y, size=target.shape[-2:], mode="nearest")
            total = total + y
        return nnf.relu(total)


class HighResolutionModule(nn.Module):
    """Parallel branches of BasicBlocks, then multi-resolution fusion."""

    def __init__(self, channels: tuple[int, ...], blocks: int) -> None:
        super().__init__()
        self.branches = nn.ModuleList(nn.Sequential(*[BasicBlock(c, c) for _ in range(blocks)]) for c in channels)
        self.fuse = nn.ModuleList(FuseLayer(channels, i) for i in range(len(channels)))

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        xs = [branch(x) for branch, x in zip(self.branches, xs)]
        return [fuse(xs) for fuse in self.fuse]


class Transition(nn.Module):
    """Adapts n branches to n + 1: 3x3 convs where widths differ, a stride-2 conv for the new one."""

    def __init__(self, cin: tuple[int, ...], cout: tuple[int, ...]) -> None:
        super().__init__()
        ops = []
        for i, c in enumerate(cout):
            if i < len(cin):
                ops.append(conv_bn(cin[i], c, 3) if cin[i] != c else nn.Identity())
            else:
                ops.append(conv_bn(cin[-1], c, 3, 2))
        self.ops = nn.ModuleList(ops)
        self.n_in = len(cin)

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        return [op(xs[i] if i < self.n_in else xs[-1]) for i, op in enumerate(self.ops)]


class HRNet(nn.Module):
    """Image (N, 3, H, W) -> features (N, C_out) pooled from all four branches."""

    def __init__(self, cfg: HRNetConfig) -> None:
        super().__init__()
        stem = cfg.stem_channels
        self.stem = nn.Sequential(conv_bn(3, stem, 3, 2), conv_bn(stem, stem, 3, 2))
        layer1 = [Bottleneck(stem, stem)]
        layer1 += [Bottleneck(stem * Bottleneck.expansion, stem) for _ in range(cfg.stage1_blocks - 1)]
        self.layer1 = nn.Sequential(*layer1)
        widths = cfg.branch_channels
        stages, transitions = [], []
        previous = (stem * Bottleneck.expansion,)
        for stage, modules in enumerate(cfg.stage_modules, start=2):
            channels = widths[:stage]
            transitions.append(Transition(previous, channels))
            stages.append(nn.Sequential(*[HighResolutionModule(channels, cfg.blocks) for _ in range(modules)]))
            previous = channels
        self.transitions = nn.ModuleList(transitions)
        self.stages = nn.ModuleList(stages)
        self.out_channels = sum(widths)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        xs = [self.layer1(self.stem(image))]
        for transition, stage in zip(self.transitions, self.stages):
            xs = stage(transition(xs))
        return torch.cat([x.mean(dim=(2, 3)) for x in xs], dim=1)


# --------------------------------------------------------------------------- CPN


class ResNet(nn.Module):
    """ResNet of Bottleneck blocks; returns C2..C5."""

    def __init__(self, layers: tuple[int, int, int, int], base: int) -> None:
        super().__init__()
        self.stem = nn.Sequential(conv_bn(3, base, 7, 2), nn.MaxPool2d(3, 2, 1))
        stages, cin = [], base
        for i, blocks in enumerate(layers):
            planes = base * 2**i
            stride = 1 if i == 0 else 2
            stage = [Bottleneck(cin, planes, stride)] + [Bottleneck(planes * 4, planes) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*stage))
            cin = planes * 4
        self.stages = nn.ModuleList(stages)
        self.channels = tuple(base * 2**i * 4 for i in range(4))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out


class CPN(nn.Module):
    """ResNet + GlobalNet (top-down pyramid) + RefineNet -> pooled features (N, C_out)."""

    def __init__(self, cfg: CPNConfig) -> None:
        super().__init__()
        self.resnet = ResNet(cfg.resnet_layers, cfg.base_width)
        p = cfg.pyramid_channels
        self.lateral = nn.ModuleList(conv_bn(c, p, 1) for c in self.resnet.channels)
        self.smooth = nn.ModuleList(conv_bn(p, p, 3) for _ in self.resnet.channels)
        # RefineNet: deeper levels get more bottlenecks (3, 2, 1, 0 for C5..C2), expansion 2.
        levels = len(self.resnet.channels)
        self.refine = nn.ModuleList(
            nn.Sequential(*[Bottleneck(p, p // 2, expansion=2) for _ in range(level)]) for level in range(levels)
        )
        self.final = Bottleneck(p * levels, p // 2, expansion=2)
        self.out_channels = p

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        c = self.resnet(image)
        top_down = [None] * len(c)
        x = self.lateral[-1](c[-1])
        top_down[-1] = x
        for i in range(len(c) - 2, -1, -1):
            x = self.lateral[i](c[i]) + nnf.interpolate(x, size=c[i].shape[-2:], mode="nearest")
            top_down[i] = x
        global_out = [smooth(t) for smooth, t in zip(self.smooth, top_down)]
        size = global_out[0].shape[-2:]
        refined = [nnf.interpolate(r(g), size=size, mode="nearest") if i else r(g) for i, (r, g) in enumerate(zip(self.refine, global_out))]
        return self.final(torch.cat(refined, dim=1)).mean(dim=(2, 3))


BACKBONES = {"hrnet": lambda cfg: HRNet(cfg.hrnet), "cpn": lambda cfg: CPN(cfg.cpn)}


# --------------------------------------------------------------------------- the estimator


class RleHead2d(nn.Module):
    """Pooled features -> normalized mu (N, J, 2) and sigma (N, J, 2) (sigmoid, as RLE)."""

    def __init__(self, features: int, joints: int) -> None:
        super().__init__()
        self.joints = joints
        self.mu = nn.Linear(features, joints * 2)
        self.sigma = nn.Linear(features, joints * 2)
        # As the RLE reference code: tiny output weights, so training starts at mu = crop centre and
        # sigma = 1/2 whatever the scale of the pooled features (HRNet's are O(1)-O(10) in train mode);
        # the default init gives residuals of ~100 sigma and a first loss in the thousands.
        for layer in (self.mu, self.sigma):
            nn.init.xavier_uniform_(layer.weight, gain=HEAD_INIT_GAIN)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu = self.mu(x).reshape(-1, self.joints, 2)
        sigma = torch.sigmoid(self.sigma(x)).reshape(-1, self.joints, 2) + SIGMA_EPS
        return mu, sigma


class Estimator2d(nn.Module):
    """Backbone + RLE head + residual flow; ``forward`` returns normalized crop coordinates."""

    def __init__(self, cfg: Estimator2dConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = BACKBONES[cfg.family](cfg)
        self.head = RleHead2d(self.backbone.out_channels, cfg.num_joints)
        self.flow = comp.RealNVP(cfg.flow_layers, cfg.flow_hidden, cfg.flow_leaky_slope)
        height, width = cfg.input_size
        self.register_buffer("crop_size", torch.tensor([float(width), float(height)]), persistent=False)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.head(self.backbone(image))

    def to_pixels(self, mu_n: torch.Tensor, sigma_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (mu_n + 0.5) * self.crop_size - 0.5, sigma_n * self.crop_size

    def to_normalized(self, uv_px: torch.Tensor) -> torch.Tensor:
        return (uv_px + 0.5) / self.crop_size - 0.5

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


class PixelOutputs(nn.Module):
    """The ONNX graph: image -> mu, sigma in crop pixels."""

    def __init__(self, model: Estimator2d) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.to_pixels(*self.model(image))


# --------------------------------------------------------------------------- export


def estimator_metadata(cfg: Estimator2dConfig, version: str, license_text: str, trained_on: str, flow_file: str) -> dict[str, str]:
    return {
        "kind": "estimator2d",
        "joint_names": json.dumps(list(cfg.joint_names)),
        "version": version,
        "license": license_text,
        "trained_on": trained_on,
        "input_size": json.dumps(list(cfg.input_size)),
        "layout": "NCHW",
        "mean": json.dumps(list(IMAGENET_MEAN)),
        "std": json.dumps(list(IMAGENET_STD)),
        "family": "rle",
        "flow": flow_file,
        "architecture": json.dumps(cfg.to_dict()),
    }


def export_estimator(model: Estimator2d, out_dir: Path, name: str, version: str, license_text: str, trained_on: str) -> Path:
    """Write ``<name>.onnx`` (RLE 2D contract) and ``<name>.flow.json``; returns the ONNX path."""
    from .export import IR_VERSION, OPSET, write_json

    model = model.eval()
    height, width = model.cfg.input_size
    path = out_dir / f"{name}.onnx"
    out_dir.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            PixelOutputs(model).eval(), (torch.zeros(1, 3, height, width),), str(path), input_names=["image"],
            output_names=["mu", "sigma"], opset_version=OPSET, dynamo=False,
            dynamic_axes={"image": {0: "N"}, "mu": {0: "N"}, "sigma": {0: "N"}},
        )  # fmt: skip
    proto = onnx.load(str(path))
    proto.ir_version = IR_VERSION
    flow_file = f"{name}.flow.json"
    for key, value in estimator_metadata(model.cfg, version, license_text, trained_on, flow_file).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    write_json(out_dir / flow_file, comp.flow_to_json(model.flow))
    return path
