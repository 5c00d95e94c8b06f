"""The pose compiler: shapes, masking, the RealNVP flow vs docs/flow.md, the RLE loss."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from upose3d_train import compiler as C
from upose3d_train.tolerance import assert_f32_model_close

CFG = C.TINY_CONFIG
F = CFG.num_features
# One thread: on a busy 2-core machine a second OpenMP thread makes small ops ~20x slower.
torch.set_num_threads(1)


@pytest.fixture
def model() -> C.PoseCompiler:
    torch.manual_seed(0)
    m = C.PoseCompiler(CFG)
    randomize(m, std=0.3)  # away from the near-identity initialization, so masking bugs would show
    return m.eval()


def randomize(module: torch.nn.Module, std: float) -> None:
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0.0, std)


def random_input(rng: np.random.Generator, batch: int, views: int, cfg=CFG, drop: float = 0.3):
    """Contract-shaped input: masked points are zero, a missing reference masks its cloud."""
    shape = (batch, cfg.window, cfg.num_joints, views)
    mask = (rng.random(shape) > drop).astype(np.float32)
    mask *= mask[..., :1]
    points = rng.normal(0.0, 0.5, shape + (cfg.num_features,)).astype(np.float32)
    points[..., 2:4] = np.abs(points[..., 2:4]) * 0.1 + 0.01
    points[..., 4] = 0.0
    points[..., 0, 4] = 1.0
    return torch.from_numpy(points * mask[..., None]), torch.from_numpy(mask)


@pytest.mark.parametrize("views", [1, 2, 5])
def test_output_shapes_and_positive_sigma(model, rng, views):
    points, mask = random_input(rng, 3, views)
    with torch.no_grad():
        mu, sigma = model(points, mask)
    assert mu.shape == sigma.shape == (3, CFG.window, CFG.num_joints, 2)
    assert torch.isfinite(mu).all() and torch.isfinite(sigma).all()
    assert (sigma > 0).all()


@pytest.mark.parametrize("preset", ["paper", "shipped"])
def test_presets_build_and_run(preset, rng):
    cfg = dataclasses.replace(C.PRESETS[preset], window=1)
    m = C.PoseCompiler(cfg).eval()
    points, mask = random_input(rng, 2, 3, cfg)
    with torch.no_grad():
        mu, sigma = m(points, mask)
    assert mu.shape == (2, 1, cfg.num_joints, 2) and (sigma > 0).all()


def test_paper_defaults():
    cfg = C.PAPER_CONFIG
    assert (cfg.hidden, cfg.heads, cfg.point_blocks, cfg.st_blocks, cfg.head_hidden) == (64, 4, 4, 4, 1024)
    assert cfg.joint_names[0] == "nose" and len(cfg.joint_names) == 17


def test_masked_point_values_do_not_matter(model, rng):
    points, mask = random_input(rng, 2, 4)
    with torch.no_grad():
        mu, sigma = model(points, mask)
        garbage = points.clone()
        hidden = mask == 0
        garbage[hidden] = torch.from_numpy(rng.normal(0.0, 100.0, (int(hidden.sum()), F)).astype(np.float32))
        garbage[hidden.nonzero()[:3].unbind(1)] = float("nan")
        mu2, sigma2 = model(garbage, mask)
    assert torch.equal(mu, mu2) and torch.equal(sigma, sigma2)


def test_masking_one_point_equals_removing_it(model, rng):
    """A masked extra view is the same as not having that view at all."""
    points, mask = random_input(rng, 2, 3)
    padded_points = torch.cat([points, torch.randn(points.shape[:3] + (1, F))], dim=3)
    padded_mask = torch.cat([mask, torch.zeros(mask.shape[:3] + (1,))], dim=3)
    with torch.no_grad():
        mu, sigma = model(points, mask)
        mu2, sigma2 = model(padded_points, padded_mask)
    # One more (masked) view changes the length, hence the order, of float32 reductions.
    assert_f32_model_close(mu2, mu, "mu")
    assert_f32_model_close(sigma2, sigma, "sigma")


def test_a_valid_point_does_change_outputs(model, rng):
    points, mask = random_input(rng, 1, 3, drop=0.0)
    with torch.no_grad():
        mu, _ = model(points, mask)
        moved = points.clone()
        moved[0, 0, 1, 2, 0:2] += 0.5
        mu2, _ = model(moved, mask)
    assert not torch.allclose(mu, mu2)


def test_missing_reference_still_predicts_from_context(model, rng):
    points, mask = random_input(rng, 1, 3, drop=0.0)
    mask[0, :, 2, :] = 0.0  # joint 2 missing in every frame
    points[0, :, 2] = 0.0
    with torch.no_grad():
        mu, sigma = model(points, mask)
        moved = points.clone()
        moved[0, :, 0, :, 0:2] += 0.3  # another joint moves: joint 2's guess follows its context
        mu2, _ = model(moved, mask)
    assert torch.isfinite(mu).all() and torch.isfinite(sigma).all()
    assert not torch.allclose(mu[0, :, 2], mu2[0, :, 2])


def test_criss_cross_mixes_frames_and_joints(model, rng):
    points, mask = random_input(rng, 1, 2, drop=0.0)
    with torch.no_grad():
        mu, _ = model(points, mask)
        moved = points.clone()
        moved[0, 0, 0, :, 0:2] += 0.5  # frame 0, joint 0
        mu2, _ = model(moved, mask)
    changed = (mu - mu2).abs().amax(dim=-1)[0]  # (T, J)
    assert changed[CFG.window - 1, 0] > 0  # same joint, another frame (temporal half)
    assert changed[0, CFG.num_joints - 1] > 0  # same frame, another joint (joint half)


def test_config_round_trip_and_validation():
    d = C.SHIPPED_CONFIG.to_dict()
    assert C.CompilerConfig.from_dict(d) == C.SHIPPED_CONFIG
    with pytest.raises(ValueError):
        C.CompilerConfig(window=4)
    with pytest.raises(ValueError):
        C.CompilerConfig.from_dict({"no_such_field": 1})


# --------------------------------------------------------------------------- flow and loss


@pytest.fixture
def flow() -> C.RealNVP:
    torch.manual_seed(1)
    f = C.RealNVP(num_layers=4, hidden=8, slope=0.01)
    randomize(f, std=0.4)
    return f.double()


def test_flow_matches_numpy_reference(flow, rng):
    doc = C.flow_to_json(flow)
    assert doc["format"] == C.FLOW_FORMAT and doc["masks"] == [[0, 1], [1, 0], [0, 1], [1, 0]]
    assert len(doc["layers"][0]["s"]) == 3 and np.asarray(doc["layers"][0]["s"][0]["weight"]).shape == (8, 2)
    y = rng.normal(0.0, 2.0, (64, 2))
    with torch.no_grad():
        torch_log_g = flow.log_prob(torch.from_numpy(y)).numpy()
    np.testing.assert_allclose(C.numpy_log_g(doc, y), torch_log_g, atol=1e-10)


def test_flow_is_a_normalized_density(flow):
    grid = np.linspace(-12.0, 12.0, 481)
    cell = (grid[1] - grid[0]) ** 2
    pts = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)
    with torch.no_grad():
        mass = float(torch.exp(flow.log_prob(torch.from_numpy(pts))).sum()) * cell
    assert mass == pytest.approx(1.0, abs=2e-3)


def test_rle_nll_is_the_documented_formula(flow, rng):
    mu = torch.from_numpy(rng.normal(size=(5, 2)))
    sigma = torch.from_numpy(rng.uniform(0.05, 0.5, (5, 2)))
    target = torch.from_numpy(rng.normal(size=(5, 2)))
    r = (target - mu) / sigma
    b = 1 / math.sqrt(2)
    with torch.no_grad():
        expected = torch.log(sigma).sum(-1) - flow.log_prob(r) + (math.log(2 * b) + r.abs() / b).sum(-1)
        got = C.rle_nll(mu, sigma, target, flow)
        original = C.rle_nll(mu, sigma, target, flow, log_sigma_weight=2.0)
    torch.testing.assert_close(got, expected)
    torch.testing.assert_close(original - got, torch.log(sigma).sum(-1))


def test_masked_mean_ignores_non_finite_at_zero_weight():
    values = torch.tensor([1.0, float("inf"), 3.0])
    weight = torch.tensor([1.0, 0.0, 1.0])
    assert float(C.masked_mean(values, weight)) == 2.0


def test_loss_decreases_on_a_fixed_batch(rng):
    torch.manual_seed(0)
    m = C.PoseCompiler(CFG)
    points, mask = random_input(rng, 8, 3)
    target = points[..., 0, 0:2] + 0.05 * torch.randn(points.shape[:3] + (2,))
    weight = torch.ones(points.shape[:3])
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        mu, sigma = m(points, mask)
        loss = C.masked_mean(C.rle_nll(mu, sigma, target, m.flow), weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] - 0.5
