"""Writes a small RealNVP *test fixture* flow and its log-densities.

tests/fixtures/flow/fixture.flow.json holds random weights in the format of
docs/flow.md; fixture.flow.golden.json holds log G at a set of residual points,
computed here by a plain numpy implementation of docs/flow.md, independent of the
Rust one that the tests check against it. Not a model: the weights are random.

    .venv/bin/python training/scripts/make_flow_fixture.py
"""

import json
import pathlib

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "tests" / "fixtures" / "flow"
HIDDEN = 16
COUPLINGS = 6
SLOPE = 0.01
Q_SCALE = 1.0 / np.sqrt(2.0)
SEED = 7
# Small weights give a gentle flow, like a trained RLE flow (a perturbed Gaussian).
WEIGHT_SCALE = 0.15


def random_net(rng):
    shapes = [(HIDDEN, 2), (HIDDEN, HIDDEN), (2, HIDDEN)]
    return [{"weight": (rng.normal(size=s) * WEIGHT_SCALE).tolist(), "bias": (rng.normal(size=s[0]) * 0.1).tolist()} for s in shapes]


def run_net(net, x, last_tanh):
    h = x
    for i, layer in enumerate(net):
        h = np.asarray(layer["weight"]) @ h + np.asarray(layer["bias"])
        if i < len(net) - 1:
            h = np.where(h < 0, SLOPE * h, h)
    return np.tanh(h) if last_tanh else h


def log_g(flow, y):
    z = np.asarray(y, dtype=np.float64)
    log_det = 0.0
    for mask, layer in reversed(list(zip(flow["masks"], flow["layers"]))):
        m = np.asarray(mask, dtype=np.float64)
        zm = m * z
        s = run_net(layer["s"], zm, True) * (1 - m)
        t = run_net(layer["t"], zm, False) * (1 - m)
        z = (1 - m) * (z - t) * np.exp(-s) + zm
        log_det -= s.sum()
    return -0.5 * float(z @ z) - np.log(2 * np.pi) + log_det


def main():
    rng = np.random.default_rng(SEED)
    flow = {
        "format": "upose3d-realnvp-v1",
        "dim": 2,
        "leaky_relu_slope": SLOPE,
        "q": {"family": "laplace", "scale": Q_SCALE},
        "base": "standard_normal",
        "masks": [[0, 1], [1, 0]] * (COUPLINGS // 2),
        "layers": [{"s": random_net(rng), "t": random_net(rng)} for _ in range(COUPLINGS)],
    }
    points = np.concatenate([rng.normal(size=(40, 2)) * 2.0, [[0.0, 0.0], [11.5, -3.0], [-20.0, 15.0]]])
    golden = {"points": points.tolist(), "log_g": [log_g(flow, p) for p in points]}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "fixture.flow.json").write_text(json.dumps(flow))
    (OUT / "fixture.flow.golden.json").write_text(json.dumps(golden))
    print("wrote", OUT)


if __name__ == "__main__":
    main()
