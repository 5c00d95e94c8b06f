"""RLE 2D estimator training path: augmentation, metrics, crops as the server makes them,
resumable training, export and the committed contract fixture (tests/fixtures/rle)."""

import json
import math

import numpy as np
import onnx
import pytest
import torch

from upose3d_train import estimator2d as E, eval2d, export as X, paths, skeleton, train2d as T2
from upose3d_train.tolerance import F64_REORDER_ATOL, F64_REORDER_RTOL, f32_model_atol

torch.set_num_threads(1)
FIXTURE_DIR = paths.REPO_ROOT / "tests" / "fixtures" / "rle"
TINY = "hrnet-tiny"


# --------------------------------------------------------------------------- a tiny COCO-format set on disk


def person_points(rng, centre=(48.0, 36.0), scale=1.0) -> np.ndarray:
    """17 COCO keypoints of a standing figure around ``centre`` (image pixels)."""
    template = np.array([
        [0, -26], [-2, -28], [2, -28], [-4, -27], [4, -27], [-8, -18], [8, -18], [-11, -8], [11, -8],
        [-12, 2], [12, 2], [-5, 2], [5, 2], [-6, 14], [6, 14], [-6, 26], [6, 26],
    ], dtype=float)  # fmt: skip
    return np.asarray(centre) + scale * template + rng.normal(0, 0.5, template.shape)


def write_tiny_coco(root, n_images=6, seed=0, size=(72, 96)):
    """PNG images with a bright dot per keypoint; returns (annotations.json, image folder)."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True, exist_ok=True)
    doc = {"images": [], "annotations": [], "categories": [{"id": 1, "name": "person", "keypoints": list(skeleton.COCO_17)}]}
    for i in range(n_images):
        pts = person_points(rng, centre=(48 + rng.uniform(-6, 6), 36 + rng.uniform(-3, 3)), scale=rng.uniform(0.9, 1.1))
        img = np.full(size + (3,), 30, np.uint8)
        for k, (u, v) in enumerate(np.round(pts).astype(int)):
            img[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2] = [255, 12 * k, 255 - 12 * k]
        name = f"{i:03d}.png"
        Image.fromarray(img).save(root / "images" / name)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        kp = np.column_stack([pts, np.full(17, 2.0)])
        doc["images"].append({"id": i + 1, "file_name": name, "width": size[1], "height": size[0]})
        doc["annotations"].append({"id": i + 1, "image_id": i + 1, "category_id": 1, "iscrowd": 0, "num_keypoints": 17,
                                   "keypoints": kp.reshape(-1).tolist(), "bbox": [*lo, *(hi - lo)], "area": float(np.prod(hi - lo))})  # fmt: skip
    path = root / "annotations.json"
    path.write_text(json.dumps(doc))
    return path, root / "images"


@pytest.fixture(scope="module")
def tiny_coco(tmp_path_factory):
    return write_tiny_coco(tmp_path_factory.mktemp("coco"))


def tiny_config(annotations, images, **changes) -> T2.Train2dConfig:
    base = T2.Train2dConfig(
        preset=TINY, model=E.PRESETS[TINY], annotations=str(annotations), images=str(images), val_annotations=str(annotations),
        val_images=str(images), batch_size=2, workers=0, seed=3, threads=1, log_every=1, eval_every=2, checkpoint_minutes=1e9,
        optim=T2.OptimConfig(lr=1e-3, weight_decay=1e-4, warmup_steps=1, steps=4),
    )  # fmt: skip
    return T2.dataclasses.replace(base, **changes)


# --------------------------------------------------------------------------- presets and configuration


def test_presets_cover_both_resolutions_for_every_backbone():
    for backbone in ("hrnet-w32", "hrnet-w48", "cpn-resnet50"):
        for res, size in (("256x192", (256, 192)), ("384x288", (384, 288))):
            cfg = E.PRESETS[f"{backbone}-{res}"]
            assert cfg.input_size == size and cfg.joint_names == skeleton.COCO_17
    assert E.PRESETS["hrnet-w32"].input_size == (256, 192) and E.PRESETS["hrnet-w48"].input_size == (384, 288)
    assert E.PRESETS["hrnet-w48-384x288"].hrnet.width == 48 and E.PRESETS["cpn-resnet50-256x192"].family == "cpn"


@pytest.mark.parametrize("preset", ["hrnet-tiny", "cpn-tiny", "hrnet-w48-384x288"])
def test_config_round_trips_through_json(preset):
    cfg = E.PRESETS[preset]
    assert E.Estimator2dConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_train_config_round_trips_through_json(tiny_coco):
    cfg = tiny_config(*tiny_coco)
    assert T2.Train2dConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


# --------------------------------------------------------------------------- crops as the server makes them


def test_box_crop_matches_the_server_convention():
    # rle.rs: the_box_centre_lands_on_the_crop_centre_pixel
    affine = T2.box_crop_affine([100.0, 50.0, 60.0, 120.0], (256, 192))
    np.testing.assert_allclose(T2.crop_to_image(np.array([95.5, 127.5]), affine), [130.0, 110.0], atol=1e-9)
    assert abs(affine[1, 1] - 150.0 / 256.0) < 1e-12 and abs(affine[0, 0] - affine[1, 1]) < 1e-12
    assert affine[0, 1] == affine[1, 0] == 0.0


def test_u8_warp_reproduces_the_server_sampler():
    image = np.zeros((4, 6, 3), np.uint8)
    image[..., 0] = (np.arange(6) * 10)[None]
    image[..., 1] = (np.arange(4) * 10)[:, None]
    image[..., 2] = 200
    identity = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    np.testing.assert_array_equal(T2.warp_crop_u8(image, identity, (4, 6)), image)
    shifted = np.array([[1.0, 0, 0.5], [0, 1.0, 0]])  # image.rs: half_pixel_samples_average_their_neighbours
    np.testing.assert_array_equal(T2.warp_crop_u8(image, shifted, (1, 2)).reshape(-1), [5, 0, 200, 15, 0, 200])
    far = np.array([[1.0, 0, -10.0], [0, 1.0, 100.0]])
    np.testing.assert_array_equal(T2.warp_crop_u8(image, far, (1, 1)).reshape(-1), [0, 0, 0])


def test_u8_warp_agrees_with_the_training_warp():
    v, u = np.mgrid[0:80, 0:100]
    image = np.stack([u * 2, v * 3, (u + v)], axis=-1).astype(np.uint8)
    affine = T2.crop_to_image_affine([50.0, 40.0], [40.0, 50.0], 0.3, False, (64, 48))  # well inside the image
    exact = T2.warp_crop_u8(image, affine, (64, 48)).astype(float)
    smooth = T2.warp_crop(image, affine, (64, 48)).permute(1, 2, 0).numpy() * 255.0
    # 1/32-px coordinates on gradients of at most 3 levels per pixel, and rounding to uint8.
    assert np.abs(exact - smooth).max() <= 0.6


def test_decode_scales_sigma_by_the_crop_scale():
    affine = np.array([[2.0, 0.0, 10.0], [0.0, 2.0, 20.0]])  # rle.rs: decoding_maps_mu_and_scales_sigma
    mu, sigma = T2.decode_to_image(np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([[0.5, 1.0], [2.0, 3.0]]), affine)
    np.testing.assert_allclose(mu[0], [12.0, 24.0])
    np.testing.assert_allclose(sigma[1], [4.0, 6.0])


# --------------------------------------------------------------------------- augmentation


def test_half_body_box_frames_one_body_part():
    rng = np.random.default_rng(0)
    pts = person_points(rng)
    visible = np.ones(17, bool)
    lower = T2.lower_body_mask(skeleton.COCO_17)
    assert [n for n, low in zip(skeleton.COCO_17, lower) if low] == [n for n in skeleton.COCO_17 if n.endswith(("hip", "knee", "ankle"))]
    parts = set()
    for seed in range(20):
        box = T2.half_body_box(pts, visible, lower, np.random.default_rng(seed), (64, 48))
        for part, chosen in (("upper", pts[~lower]), ("lower", pts[lower])):
            lo, hi = chosen.min(axis=0), chosen.max(axis=0)
            if np.allclose(box[:2] + box[2:] / 2, (lo + hi) / 2, atol=1e-9):
                parts.add(part)
                np.testing.assert_allclose(box[2:] * T2.BOX_PADDING, (hi - lo) * T2.HALF_BODY_CROP, atol=1e-9)
                break
        else:
            raise AssertionError(f"box {box} frames neither body part")
    assert parts == {"upper", "lower"}
    few = visible.copy()
    few[T2.HALF_BODY_MIN_JOINTS:] = False
    assert T2.half_body_box(pts, few, lower, rng, (64, 48)) is None


def test_half_body_crops_zoom_on_a_part(tiny_coco):
    cfg = E.PRESETS[TINY]
    people = T2.read_coco(*tiny_coco, cfg.num_joints)
    always = T2.CocoKeypoints(people, cfg, train=True, half_body=1.0)
    never = T2.CocoKeypoints(people, cfg, train=True, half_body=0.0)
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    a, b = always.augmentation(people[0], rng_a), never.augmentation(people[0], rng_b)
    assert a.bbox[3] < 0.8 * people[0].bbox[3]
    np.testing.assert_array_equal(b.bbox, people[0].bbox)
    item = always[(0, (5, 0))]
    # Joints of the other half fall outside the crop and get zero weight; in-crop targets are within [-0.5, 0.5].
    assert 0 < item["weight"].sum() < 17
    assert (item["target"][item["weight"] > 0].abs() <= 0.5 + 1e-6).all()


def test_keyed_items_are_reproducible(tiny_coco):
    cfg = E.PRESETS[TINY]
    ds = T2.CocoKeypoints(T2.read_coco(*tiny_coco, cfg.num_joints), cfg, train=True, seed=4)
    a, b, c = ds[(1, (7, 0))], ds[(1, (7, 0))], ds[(1, (8, 0))]
    torch.testing.assert_close(a["image"], b["image"])
    assert not torch.equal(a["affine"], c["affine"])


def test_step_batches_depend_only_on_the_step():
    s = T2.StepBatches(10, 3, seed=1)
    it = iter(s)
    first = [next(it) for _ in range(7)]
    resumed = iter(T2.StepBatches(10, 3, seed=1, start_step=4))
    assert [next(resumed) for _ in range(3)] == first[4:]
    epoch0 = sorted(i for batch in first[:3] for i, _ in batch)
    assert len(set(epoch0)) == 9


# --------------------------------------------------------------------------- metrics


def test_oks_of_known_errors():
    names = ["left_hip", "nose"]
    gt = np.zeros((1, 2, 2))
    pred = np.array([[[3.0, 4.0], [0.0, 0.0]]])
    area = np.array([400.0])
    k = eval2d.COCO_SIGMAS["left_hip"]
    expected_hip = math.exp(-25.0 / (2 * 400.0 * (2 * k) ** 2))
    np.testing.assert_allclose(eval2d.oks(pred, gt, np.array([[True, False]]), area, names), [expected_hip])
    np.testing.assert_allclose(eval2d.oks(pred, gt, np.array([[True, True]]), area, names), [(expected_hip + 1.0) / 2])
    assert np.isnan(eval2d.oks(pred, gt, np.array([[False, False]]), area, names)[0])


def test_perfect_predictions_give_ap_one():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0, 100, (5, 17, 2))
    visible = rng.random((5, 17)) > 0.2
    bbox = np.tile([0.0, 0.0, 100.0, 100.0], (5, 1))
    m = eval2d.keypoint_metrics(gt, rng.uniform(0, 0.1, (5, 17, 2)), gt, visible, bbox, np.full(5, 1e4), skeleton.COCO_17)
    assert m["ap"] == m["ap50"] == m["ap75"] == m["ar"] == 1.0
    assert m["pck@0.05"] == m["pck@0.1"] == 1.0 and m["mean_error_px"] == 0.0 and m["people"] == 5


def test_ap_follows_the_coco_interpolation():
    oks = np.array([0.9, 0.6])
    # Thresholds 0.50-0.60: both true positives (AP 1); 0.65-0.90: only the first (recall 0.5,
    # precision 1 up to recall 0.5: 51 of the 101 recall points); 0.95: none.
    expected = (3 * 1.0 + 6 * 51 / 101 + 0.0) / 10
    assert eval2d.coco_ap(oks, np.array([0.9, 0.8]))["ap"] == pytest.approx(expected)
    # The better-scored prediction is the poor one: precision 1/2 at recall 1/2.
    swapped = (3 * 1.0 + 6 * 0.5 * 51 / 101) / 10
    assert eval2d.coco_ap(oks, np.array([0.8, 0.9]))["ap"] == pytest.approx(swapped)
    assert eval2d.coco_ap(oks, np.array([0.9, 0.8]))["ap75"] == pytest.approx(51 / 101)
    assert eval2d.coco_ap(oks, np.array([0.9, 0.8]))["ar"] == pytest.approx((3 * 1.0 + 6 * 0.5) / 10)


def test_pck_counts_errors_within_alpha_of_the_box():
    gt = np.zeros((1, 4, 2))
    pred = np.array([[[4.0, 0.0], [0.0, 6.0], [9.0, 0.0], [30.0, 0.0]]])
    visible = np.array([[True, True, True, False]])
    bbox = np.array([[0.0, 0.0, 50.0, 100.0]])  # longer side 100 px
    assert eval2d.pck(pred, gt, visible, bbox, 0.05) == pytest.approx(1 / 3)
    assert eval2d.pck(pred, gt, visible, bbox, 0.1) == pytest.approx(1.0)


def test_scores_come_from_sigma():
    sigma = np.array([[[0.1, 0.3], [0.2, 0.2]], [[0.5, 0.5], [0.5, 0.5]]])
    np.testing.assert_allclose(eval2d.scores_from_sigma(sigma), [0.8, 0.5])


# --------------------------------------------------------------------------- training


def test_loss_falls_when_overfitting_a_tiny_set(tiny_coco):
    cfg = E.PRESETS[TINY]
    torch.manual_seed(0)
    ds = T2.CocoKeypoints(T2.read_coco(*tiny_coco, cfg.num_joints)[:4], cfg, train=False)
    batch = {k: torch.stack([ds[i][k] for i in range(4)]) for k in ("image", "target", "weight")}
    model = E.Estimator2d(cfg)
    optimizer = T2.make_optimizer(model, T2.OptimConfig(lr=3e-3, weight_decay=0.0))
    losses = []
    for _ in range(60):
        model.train()
        loss = T2.rle_loss(model, batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) - 1.0, losses


def test_resumed_training_continues_identically(tiny_coco, tmp_path):
    cfg = tiny_config(*tiny_coco)
    T2.train(cfg, tmp_path / "straight", echo=False)
    T2.train(cfg, tmp_path / "split", max_steps=2, echo=False)
    T2.train(cfg, tmp_path / "split", resume=True, echo=False)
    a = T2.load_checkpoint(tmp_path / "straight" / T2.CHECKPOINT_NAME)
    b = T2.load_checkpoint(tmp_path / "split" / T2.CHECKPOINT_NAME)
    assert a["step"] == b["step"] == 4
    for key, value in a["model"].items():
        torch.testing.assert_close(b["model"][key], value, rtol=0, atol=1e-6, msg=key)
    log = [json.loads(line) for line in (tmp_path / "split" / T2.LOG_NAME).read_text().splitlines()]
    straight = [json.loads(line) for line in (tmp_path / "straight" / T2.LOG_NAME).read_text().splitlines()]
    loss = lambda records: [r["loss"] for r in records if r["event"] == "train"]  # noqa: E731
    np.testing.assert_allclose(loss(log), loss(straight), rtol=1e-5)
    starts = [r for r in log if r["event"] == "start"]
    assert len(starts) == 2 and not starts[0]["resumed"] and starts[1]["resumed"] and starts[1]["step"] == 2
    vals = [r for r in straight if r["event"] == "val"]
    assert [r["step"] for r in vals] == [0, 2, 4] and all({"ap", "ap50", "pck@0.05", "val_loss"} <= set(r) for r in vals)
    assert (tmp_path / "straight" / T2.BEST_NAME).is_file() and (tmp_path / "straight" / T2.CONFIG_NAME).is_file()


def test_cli_train_eval_export(tiny_coco, tmp_path, capsys):
    annotations, images = tiny_coco
    run = tmp_path / "run"
    T2.main(["train", "--preset", TINY, "--annotations", str(annotations), "--images", str(images), "--val-annotations", str(annotations),
             "--val-images", str(images), "--run-dir", str(run), "--steps", "2", "--batch-size", "2", "--workers", "0",
             "--threads", "1", "--eval-every", "2", "--device", "cpu"])  # fmt: skip
    capsys.readouterr()
    T2.main(["eval", "--checkpoint", str(run / "best.pt"), "--annotations", str(annotations), "--images", str(images),
             "--workers", "0", "--device", "cpu", "--out", str(tmp_path / "metrics.json")])  # fmt: skip
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["people"] == 6 and 0.0 <= metrics["ap"] <= 1.0 and metrics["step"] == 2
    capsys.readouterr()
    T2.main(["export", "--checkpoint", str(run / "best.pt"), "--out-dir", str(tmp_path / "models"), "--name", "tiny-rle",
             "--trained-on", "tests", "--license", "test", "--parity-annotations", str(annotations), "--parity-images", str(images)])  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert summary["max_abs_diff_mu_px"] < T2.PARITY_TOLERANCE_PX and summary["step"] == 2
    proto = onnx.load(str(tmp_path / "models" / "tiny-rle.onnx"))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["family"] == "rle" and meta["trained_on"] == "tests" and meta["flow"] == "tiny-rle.flow.json"
    assert meta["version"].endswith("+step2")
    assert E.Estimator2dConfig.from_dict(json.loads(meta["architecture"])) == E.PRESETS[TINY]
    for suffix in (".flow.json", ".flow.golden.json", ".parity.json"):
        assert (tmp_path / "models" / f"tiny-rle{suffix}").is_file()


# --------------------------------------------------------------------------- the committed contract fixture


@pytest.fixture(scope="module")
def golden():
    return json.loads((FIXTURE_DIR / "golden.json").read_text())


def test_fixture_is_marked_untrained(golden):
    proto = onnx.load(str(FIXTURE_DIR / golden["model"]))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["trained_on"] == "untrained test fixture (random weights)"
    assert meta["kind"] == "estimator2d" and meta["family"] == "rle" and meta["flow"] == golden["flow_file"]
    assert json.loads(meta["joint_names"]) == list(skeleton.COCO_17) == golden["joint_names"]
    assert json.loads(meta["input_size"]) == golden["input_size"]
    # The committed files only: the server's flow table cache (`*.flow.table`, git-ignored,
    # rebuilt when missing) may sit beside the flow once the Rust tests have run.
    committed = [p for p in FIXTURE_DIR.iterdir() if p.is_file() and p.suffix != ".table"]
    assert sum(p.stat().st_size for p in committed) < 1_000_000


def fixture_session(optimization: str):
    """ONNX Runtime on the fixture: ``all`` = the default graph optimisations (fused Conv+BN,
    NCHWc convolution kernels), ``none`` = the unfused graph (im2col + SGEMM): two different
    float32 kernel paths on every machine, whatever its CPU."""
    import onnxruntime as ort

    if optimization == "all":
        return X.ort_session(FIXTURE_DIR / "hrnet-rle-fixture.onnx")
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    return ort.InferenceSession(str(FIXTURE_DIR / "hrnet-rle-fixture.onnx"), options, providers=["CPUExecutionProvider"])


def check_fixture_case(session, golden, case):
    """One golden case through the server's path: crop affine and uint8 crop exactly (a few
    IEEE-exact float64 operations, then integer arithmetic), the network's mu / sigma in image
    pixels within the float32 model tolerance of the PyTorch golden."""
    from PIL import Image

    size = tuple(golden["input_size"])
    with Image.open(FIXTURE_DIR / case["image"]) as img:
        image = np.array(img.convert("RGB"))
    affine = T2.box_crop_affine(case["bbox"], size)
    # A handful of float64 multiplications / divisions of the box (no reduction): reordered-float64 tolerance.
    np.testing.assert_allclose(affine[:, :2], case["image_from_crop"]["linear"], rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL)
    np.testing.assert_allclose(affine[:, 2], case["image_from_crop"]["offset"], rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL)
    crop = T2.warp_crop_u8(image, affine, size)
    np.testing.assert_array_equal(crop.reshape(-1), case["crop_u8"], err_msg=case["name"])
    mu, sigma = session.run(None, {"image": T2.normalize_crop(crop)[None]})
    mu_img, sigma_img = T2.decode_to_image(mu[0].astype(float), sigma[0].astype(float), affine)
    # float32 network (ONNX Runtime here vs PyTorch when the golden was written, each with the
    # kernels its CPU selects): F32_MODEL_RTOL (1e-5) of the largest crop-pixel output, carried
    # to image pixels by the crop scale (decode multiplies by |diag(linear)|, equal entries).
    # Measured <= 1.0e-6 of that scale (AVX2 vs AVX-512, fused vs unfused graph). The golden's
    # ``torch_ort_tolerance_px`` (1e-4 px absolute) was 1.6e-6 relative on a 65 px sigma: too tight.
    for key, got in (("mu", mu_img), ("sigma", sigma_img)):
        atol = fixture_tolerance_px(case, key, affine)
        np.testing.assert_allclose(got, case[key], rtol=0, atol=atol, err_msg=f"{case['name']} {key} (image px, atol {atol:.3g})")


def fixture_tolerance_px(case, key, affine) -> float:
    """The absolute tolerance on ``case[key]`` (image px): F32_MODEL_RTOL of the largest
    crop-pixel output of that tensor, times the crop scale."""
    return f32_model_atol(case[f"crop_{key}"], scale=abs(affine[0, 0]))


@pytest.mark.parametrize("optimization", ["all", "none"])
def test_fixture_golden_reproduces_with_onnx_runtime(golden, optimization):
    session = fixture_session(optimization)
    for case in golden["cases"]:
        check_fixture_case(session, golden, case)


@pytest.mark.parametrize("key,index", [("mu", (5, 1)), ("sigma", (9, 0)), ("sigma", (16, 1))])
def test_fixture_golden_check_catches_a_value_off_by_ten_tolerances(golden, key, index):
    """The tolerance keeps the test's power: one output moved by 10x its tolerance fails."""
    import copy

    session = fixture_session("all")
    for case in golden["cases"]:
        bad = copy.deepcopy(case)
        affine = T2.box_crop_affine(case["bbox"], tuple(golden["input_size"]))
        tolerance = fixture_tolerance_px(case, key, affine)
        bad[key][index[0]][index[1]] += 10.0 * tolerance
        with pytest.raises(AssertionError, match=key):
            check_fixture_case(session, golden, bad)


def test_fixture_flow_golden_matches_the_flow_file(golden):
    from upose3d_train import compiler as C

    flow = json.loads((FIXTURE_DIR / golden["flow_file"]).read_text())
    log_g = C.numpy_log_g(flow, np.asarray(golden["flow"]["points"]))
    # float64 NumPy vs the float64 PyTorch that wrote the golden: reordered-float64 tolerance
    # (measured <= 1.6e-14 relative with NumPy's AVX2 loops and OpenBLAS's Haswell kernel off).
    np.testing.assert_allclose(log_g, golden["flow"]["log_g"], rtol=F64_REORDER_RTOL, atol=F64_REORDER_ATOL)
    for ex in golden["rle_nll"]["examples"]:
        r = (np.asarray(ex["x"]) - ex["mu"]) / np.asarray(ex["sigma"])
        b = flow["q"]["scale"]
        nll = np.log(ex["sigma"]).sum() - C.numpy_log_g(flow, r) + (np.log(2 * b) + np.abs(r) / b).sum()
        assert nll == pytest.approx(ex["neg_log_p"], rel=F64_REORDER_RTOL, abs=F64_REORDER_ATOL)


def test_precise_batchnorm_uses_exact_training_batch_statistics(tiny_coco):
    cfg = E.PRESETS[TINY]
    ds = T2.CocoKeypoints(T2.read_coco(*tiny_coco, cfg.num_joints), cfg, train=True, seed=2)
    sampler = T2.StepBatches(len(ds), 2, seed=2)
    torch.manual_seed(0)
    model = E.Estimator2d(cfg)
    first_conv, first_bn = model.backbone.stem[0][0], model.backbone.stem[0][1]
    first_bn.running_mean.fill_(123.0)
    T2.precise_batchnorm(model, ds, sampler, step=5, batches=2, device=torch.device("cpu"))
    with torch.no_grad():
        images = torch.stack([ds[item]["image"] for s in (3, 4) for item in sampler.batch(s)])
        expected = first_conv(images).mean(dim=(0, 2, 3))
    torch.testing.assert_close(first_bn.running_mean, expected, rtol=1e-4, atol=1e-5)
    assert first_bn.momentum == E.BN_MOMENTUM and model.training
