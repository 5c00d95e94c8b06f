"""RLE 2D estimators (random weights only): shapes, the ONNX contract, crops and targets."""

import json

import numpy as np
import onnx
import pytest
import torch

from upose3d_train import estimator2d as E, export as X, skeleton, train2d as T2
from upose3d_train.tolerance import assert_f32_model_close

torch.set_num_threads(1)


@pytest.mark.parametrize("preset", ["hrnet-tiny", "cpn-tiny"])
def test_forward_shapes(preset):
    cfg = E.PRESETS[preset]
    model = E.Estimator2d(cfg).eval()
    with torch.no_grad():
        mu, sigma = model(torch.randn(2, 3, *cfg.input_size))
    assert mu.shape == sigma.shape == (2, cfg.num_joints, 2)
    assert (sigma > 0).all() and torch.isfinite(mu).all()


@pytest.mark.parametrize("preset,low,high", [("hrnet-w32", 27e6, 31e6), ("hrnet-w48", 60e6, 68e6), ("cpn-resnet50", 25e6, 35e6)])
def test_paper_sized_backbones_build(preset, low, high):
    assert low < E.Estimator2d(E.PRESETS[preset]).num_parameters() < high


def test_pixel_conversion_round_trip():
    cfg = E.PRESETS["hrnet-tiny"]
    model = E.Estimator2d(cfg)
    height, width = cfg.input_size
    mu_n = torch.tensor([[[-0.5, -0.5], [0.5, 0.5], [0.0, 0.0]]])
    px, sigma_px = model.to_pixels(mu_n, torch.full_like(mu_n, 0.1))
    torch.testing.assert_close(px[0], torch.tensor([[-0.5, -0.5], [width - 0.5, height - 0.5], [(width - 1) / 2, (height - 1) / 2]]))
    torch.testing.assert_close(sigma_px[0, 0], torch.tensor([0.1 * width, 0.1 * height]))
    torch.testing.assert_close(model.to_normalized(px), mu_n)


def test_onnx_contract_and_parity(tmp_path):
    cfg = E.PRESETS["hrnet-tiny"]
    torch.manual_seed(0)
    model = E.Estimator2d(cfg).eval()
    path = E.export_estimator(model, tmp_path, "hrnet-tiny", "test", "test only", "nothing: random weights")
    proto = onnx.load(str(path))
    assert proto.ir_version <= 10
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["kind"] == "estimator2d" and meta["family"] == "rle" and meta["layout"] == "NCHW"
    assert json.loads(meta["input_size"]) == list(cfg.input_size)
    assert json.loads(meta["joint_names"]) == list(skeleton.COCO_17)
    assert (tmp_path / meta["flow"]).is_file()
    dims = [d.dim_param or d.dim_value for d in proto.graph.input[0].type.tensor_type.shape.dim]
    assert proto.graph.input[0].name == "image" and dims == ["N", 3, *cfg.input_size]
    assert [o.name for o in proto.graph.output] == ["mu", "sigma"]
    image = np.random.default_rng(0).normal(size=(3, 3, *cfg.input_size)).astype(np.float32)
    mu, sigma = X.ort_session(path).run(None, {"image": image})
    with torch.no_grad():
        mu_t, sigma_t = E.PixelOutputs(model)(torch.from_numpy(image))
    assert mu.shape == (3, cfg.num_joints, 2)
    # ONNX Runtime vs PyTorch, both float32: F32_MODEL_RTOL of each tensor's scale (crop pixels).
    assert_f32_model_close(mu, mu_t.numpy(), "mu (crop px)")
    assert_f32_model_close(sigma, sigma_t.numpy(), "sigma (crop px)")


# --------------------------------------------------------------------------- COCO crops


def dot_image(points: np.ndarray, size=(120, 160)) -> np.ndarray:
    """Black image with one bright pixel per point (channel 1 encodes the index)."""
    img = np.zeros(size + (3,), dtype=np.uint8)
    for k, (u, v) in enumerate(np.round(points).astype(int)):
        img[v, u] = [255, 10 * (k + 1), 0]
    return img


def coco_people(points: np.ndarray) -> list[T2.PersonRecord]:
    visible = np.ones(len(points), dtype=bool)
    lo, hi = points.min(axis=0), points.max(axis=0)
    return [T2.PersonRecord(T2.Path("dots.png"), points, visible, np.array([lo[0], lo[1], *(hi - lo)]))]


@pytest.mark.parametrize("flip", [False, True])
def test_crop_targets_land_on_the_keypoints(flip):
    cfg = E.PRESETS["hrnet-tiny"]
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.integers(50, 110, 17), rng.integers(30, 90, 17)]).astype(float)
    points[:, 0] += np.arange(17)  # keep them apart
    image = dot_image(points)
    ds = T2.CocoKeypoints(coco_people(points), cfg, train=False, loader=lambda _: image)
    people = ds.people[0]
    centre, size = T2.crop_box(people.bbox, cfg.input_size)
    affine = T2.crop_to_image_affine(centre, size, 0.0, flip, cfg.input_size)
    crop = T2.warp_crop(image, affine, cfg.input_size)
    keypoints = T2.image_to_crop(points, affine)
    brightest = crop[0].flatten().argmax().item()
    assert crop.shape == (3, *cfg.input_size) and crop[0].max() > 0
    # the crop's brightest pixel is near one of the mapped keypoints
    v, u = divmod(brightest, cfg.input_size[1])
    assert np.min(np.linalg.norm(keypoints - [u, v], axis=1)) < 1.5
    item = ds[0]
    height, width = cfg.input_size
    px = (item["target"].numpy() + 0.5) * [width, height] - 0.5
    np.testing.assert_allclose(px, T2.image_to_crop(points, T2.crop_to_image_affine(centre, size, 0.0, False, cfg.input_size)), atol=1e-6)


def test_flip_relabels_left_and_right():
    cfg = E.PRESETS["hrnet-tiny"]
    points = np.column_stack([np.linspace(40, 120, 17), np.linspace(30, 90, 17)])
    ds = T2.CocoKeypoints(coco_people(points), cfg, train=True, loader=lambda _: np.zeros((120, 160, 3), np.uint8), seed=1)
    ds.augmentation = lambda person, rng: T2.Augmentation(person.bbox, 1.0, 0.0, True)
    item = ds[0]
    left, right = cfg.joint_names.index("left_wrist"), cfg.joint_names.index("right_wrist")
    # After a mirror, the slot "left_wrist" holds the (mirrored) right wrist: mirrored x order flips.
    target = item["target"].numpy()
    unflipped = T2.CocoKeypoints(coco_people(points), cfg, train=False, loader=ds.loader)[0]["target"].numpy()
    np.testing.assert_allclose(target[left, 0], -unflipped[right, 0], atol=1e-6)
    np.testing.assert_allclose(target[left, 1], unflipped[right, 1], atol=1e-6)


def test_rle_loss_backpropagates():
    cfg = E.PRESETS["cpn-tiny"]
    model = E.Estimator2d(cfg)
    batch = {"image": torch.randn(2, 3, *cfg.input_size), "target": torch.rand(2, cfg.num_joints, 2) - 0.5,
             "weight": torch.ones(2, cfg.num_joints)}  # fmt: skip
    loss = T2.rle_loss(model, batch)
    loss.backward()
    assert torch.isfinite(loss) and model.head.mu.weight.grad is not None
