"""`protocol: devkit` (ours, the default) and `protocol: authors` (esnet.protocols): hand-computed cases for each of
the authors' rules, and the devkit path giving exactly what it gave before `protocol` existed."""

import numpy as np
import pytest
import torch
from torch import nn

from esnet.metrics import DisparityMetrics
from esnet.models.network import StereoOutput
from esnet.protocols import (
    AuthorsMetrics,
    authors_d1_outliers,
    authors_geometry,
    authors_network_size,
    crop_top_left_padding,
    pad_top_left,
    resize_disparity,
    resize_views,
)
from stages.evaluation import PairResult, predictions, score
from stages.kinds_config import EvaluateConfig

# ------------------------------------------------------------------------------------------------ pixel rules


def test_epe_counts_only_0_lt_gt_lt_192():
    # 2x4: gt 0 (invalid for both), 192 and 250 (devkit scores them, the authors do not), 10, 20, 30, 191, 5.
    gt = np.array([[0.0, 10.0, 20.0, 192.0], [250.0, 30.0, 191.0, 5.0]])
    pred = np.array([[7.0, 11.0, 22.0, 182.0], [150.0, 33.0, 191.0, 9.0]])
    # authors: |err| over 10, 20, 30, 191, 5 -> 1, 2, 3, 0, 4 -> 10 / 5
    a = AuthorsMetrics(batch_size=4)
    a.update(pred, gt)
    assert a.compute()["epe"] == pytest.approx(2.0)
    assert a.compute()["pixels"] == 5
    # devkit: also 192 (err 10) and 250 (err 100) -> 120 / 7
    d = DisparityMetrics()
    d.update(pred, gt)
    assert d.compute()["epe"] == pytest.approx(120.0 / 7.0)


def test_d1_thresholds_are_inclusive():
    # err exactly 3 px at gt 40 (5 % = 2) and at gt 60 (5 % = 3): the authors' outliers (neither err < 3 nor
    # err < 5 %), not the devkit's (err > 3 fails). err 4 at gt 100 (5 % = 5) and err 2 at gt 10: no outlier.
    gt = np.array([[40.0, 60.0, 100.0, 10.0]])
    pred = np.array([[43.0, 63.0, 104.0, 12.0]])  # errs 3, 3, 4 (5 % = 5), 2
    err = np.abs(pred - gt)
    assert authors_d1_outliers(err, gt).tolist() == [[True, True, False, False]]
    a = AuthorsMetrics(batch_size=8)
    a.update(pred, gt)
    assert a.compute()["d1_all"] == pytest.approx(50.0)
    d = DisparityMetrics()
    d.update(pred, gt)
    assert d.compute()["d1_all"] == pytest.approx(0.0)
    assert bool(authors_d1_outliers(np.array([np.nan]), np.array([50.0]))[0])  # NaN: an outlier


def test_d1_has_no_upper_disparity_bound():
    gt = np.array([[250.0, 10.0]])
    pred = np.array([[200.0, 10.0]])
    a = AuthorsMetrics(batch_size=8)
    a.update(pred, gt)
    out = a.compute()
    assert out["d1_all"] == pytest.approx(50.0)  # 250 counts for D1
    assert out["epe"] == pytest.approx(0.0)  # but not for EPE


# ------------------------------------------------------------------------------------------------ averaging


def _image(n_valid: int, n_outliers: int, width: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """A 1 x width image with `n_valid` valid pixels (gt 10) of which `n_outliers` are off by 5 px (an outlier
    under both rules), the rest exact; the remaining pixels have gt 0."""
    gt = np.zeros((1, width))
    gt[0, :n_valid] = 10.0
    pred = gt.copy()
    pred[0, :n_outliers] += 5.0
    return pred, gt


def test_d1_is_a_mean_of_batch_rates_not_a_pooled_rate():
    # image A: 2 valid, 1 outlier (50 %); image B: 10 valid, 0 outliers (0 %).
    imgs = [_image(2, 1), _image(10, 0)]
    per_batch = AuthorsMetrics(batch_size=1)  # each image its own batch
    pooled = DisparityMetrics()
    for pred, gt in imgs:
        per_batch.update(pred, gt)
        pooled.update(pred, gt)
    assert per_batch.compute()["d1_all"] == pytest.approx(25.0)  # (50 + 0) / 2
    assert pooled.compute()["d1_all"] == pytest.approx(100.0 / 12.0)  # 1 / 12
    one_batch = AuthorsMetrics(batch_size=8)  # both in one batch: pooled within it
    for pred, gt in imgs:
        one_batch.update(pred, gt)
    assert one_batch.compute()["d1_all"] == pytest.approx(100.0 / 12.0)


def test_kitti_batches_of_8_last_partial_batch_weighs_as_much():
    # 10 images in batches of 8 and 2: the first batch 0 %, the second 1 outlier of 2 valid each -> 50 %.
    a = AuthorsMetrics(batch_size=8)
    for _ in range(8):
        a.update(*_image(10, 0))
    for _ in range(2):
        a.update(*_image(2, 1))
    out = a.compute()
    assert out["batches"] == 2
    assert out["d1_all"] == pytest.approx(25.0)  # (0 + 50) / 2, not 2 / 84


def test_epe_batch_mean_is_weighted_by_images_and_skips_nan_batches():
    a = AuthorsMetrics(batch_size=4)
    for _ in range(4):  # batch 1: 8 pixels, each off by 1 -> EPE 1
        a.update(np.array([[11.0, 9.0]]), np.array([[10.0, 10.0]]))
    a.update(np.array([[16.0]]), np.array([[10.0]]))  # batch 2: one pixel off by 6, three images without one
    for _ in range(3):
        a.update(np.array([[5.0]]), np.array([[0.0]]))
    # weighted by images per batch: (4 * 1 + 4 * 6) / 8, not pooled over pixels (8 + 6) / 9
    assert a.compute()["epe"] == pytest.approx(3.5)
    a.update(np.array([[np.nan, 10.0]]), np.array([[10.0, 10.0]]))  # batch 3: NaN -> left out (`loss == loss`)
    for _ in range(3):
        a.update(np.array([[10.0]]), np.array([[10.0]]))
    assert a.compute()["epe"] == pytest.approx(3.5)
    a.update(np.array([[12.0]]), np.array([[10.0]]))  # batch 4, partial: EPE 2, weight 1
    assert a.compute()["epe"] == pytest.approx(30.0 / 9.0)
    assert a.compute()["batches"] == 4
    b = AuthorsMetrics(batch_size=4)  # no pixel at all: no value, not 0 or NaN
    for _ in range(4):
        b.update(np.array([[0.0]]), np.array([[0.0]]))
    assert "epe" not in b.compute() and "d1_all" not in b.compute()


def test_compute_does_not_close_the_open_batch():
    a = AuthorsMetrics(batch_size=2)
    a.update(*_image(2, 1))
    assert a.compute()["d1_all"] == pytest.approx(50.0)
    a.update(*_image(2, 0))  # joins the same batch: (1 / 4), one batch
    assert a.compute()["d1_all"] == pytest.approx(25.0)
    assert a.compute()["batches"] == 1


# ------------------------------------------------------------------------------------------------ geometry


def test_network_sizes_are_theirs_at_native_sizes():
    assert authors_network_size(540, 960) == (576, 960)  # Scene Flow, their scale_size
    assert authors_network_size(400, 881) == (448, 896)  # DrivingStereo
    assert authors_network_size(375, 1242) == (384, 1280)  # KITTI, their crop box
    assert authors_network_size(370, 1224) == (384, 1280)


def test_resize_views_is_half_pixel_bilinear_with_a_mirrored_border():
    # [0, 10] -> 4 samples at source positions -0.25, 0.25, 0.75, 1.25, mirrored to 0.25, 0.25, 0.75, 0.75
    out = resize_views(torch.tensor([[[[0.0, 10.0]]]]), (1, 4))
    assert out.flatten().tolist() == pytest.approx([2.5, 2.5, 7.5, 7.5])
    from scipy import ndimage  # scikit-image's resize(order=1, mode='reflect') is this zoom

    x = np.random.default_rng(0).uniform(0, 255, (5, 7))
    ref = ndimage.zoom(x, (8 / 5, 9 / 7), order=1, mode="mirror", grid_mode=True)
    got = resize_views(torch.from_numpy(x)[None, None], (8, 9))[0, 0].numpy()
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_resize_disparity_multiplies_by_the_width_ratio():
    d = torch.full((1, 1, 2, 4), 3.0)
    assert torch.allclose(resize_disparity(d, (2, 8)), torch.full((1, 1, 2, 8), 6.0))  # x 8 / 4
    assert torch.allclose(resize_disparity(d, (5, 4)), torch.full((1, 1, 5, 4), 3.0))  # height only: x 1
    # a ramp 0, 4 over 2 columns -> 4 columns at positions -0.25, 0.25, 0.75, 1.25 (clamped), then x 2
    ramp = torch.tensor([[[[0.0, 4.0]]]])
    assert resize_disparity(ramp, (1, 4)).flatten().tolist() == pytest.approx([0.0, 2.0, 6.0, 8.0])


def test_pad_top_left_puts_the_image_bottom_right():
    img = torch.arange(6.0).view(1, 1, 2, 3).repeat(1, 2, 1, 1)
    out = pad_top_left(img, (4, 5), fill=[-1.0, -2.0])
    assert out.shape == (1, 2, 4, 5)
    assert torch.equal(out[0, 0, 2:, 2:], img[0, 0]) and torch.equal(out[0, 1, 2:, 2:], img[0, 1])
    assert (out[0, 0, :2] == -1).all() and (out[0, 0, :, :2] == -1).all() and (out[0, 1, :2] == -2).all()
    assert torch.equal(crop_top_left_padding(out, (2, 3)), img)
    with pytest.raises(ValueError):
        pad_top_left(img, (1, 5))


# ------------------------------------------------------------------------------------------------ end to end


class _FakeData:
    """A dataset of one kind: `n` pairs of `h` x `w`, gt disparity 8 everywhere but one invalid row."""

    def __init__(self, name: str, n: int, h: int, w: int) -> None:
        self.name, self.n, self.h, self.w = name, n, h, w

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng(i)
        gt = np.full((self.h, self.w), 8.0, np.float32)
        gt[0] = 0.0
        left = rng.integers(0, 256, (self.h, self.w, 3), dtype=np.uint8)
        return {"id": f"p{i}", "left": left, "right": left.copy(), "disparity": gt, "valid": gt > 0}


class _Echo(nn.Module):
    """Predicts the column index x (a ramp in px) at whatever size it is given; records the sizes it saw and the
    first view's red channel."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[torch.Tensor] = []

    def forward(self, left, right):
        self.seen.append(left.clone())
        b, _, h, w = left.shape
        x = torch.arange(w, dtype=left.dtype).view(1, 1, 1, w).expand(b, 1, h, w)
        return StereoOutput([x.clone()])


def test_authors_drivingstereo_resizes_in_and_back_with_the_width_ratio():
    model = _Echo()
    (r,) = predictions(model, _FakeData("drivingstereo", 1, 40, 70), torch.device("cpu"), protocol="authors")
    assert model.seen[0].shape[-2:] == (64, 128)
    assert r.disparity.shape == (40, 70)
    # a ramp x' on 128 columns; output column x samples x' = (x + 0.5) 128/70 - 0.5, times 70/128:
    # x + 0.5 (1 - 70/128) (interior columns, where no clamping happens)
    x = np.arange(3, 67)
    np.testing.assert_allclose(r.disparity[5, 3:-3], x + 0.5 * (1 - 70 / 128), atol=1e-4)


def test_authors_kitti_pads_black_top_left_and_crops_back():
    model = _Echo()
    data = _FakeData("kitti2015", 1, 40, 70)
    (r,) = predictions(model, data, torch.device("cpu"), protocol="authors")
    seen = model.seen[0]
    assert seen.shape[-2:] == (64, 128)
    black = (0.0 - 0.485) / 0.229
    assert torch.allclose(seen[0, 0, :24], torch.tensor(black)) and torch.allclose(
        seen[0, 0, :, :58], torch.tensor(black)
    )
    assert not torch.allclose(seen[0, 0, 24:, 58:], torch.tensor(black))
    np.testing.assert_allclose(r.disparity[0], np.arange(58, 128))  # the bottom-right 40 x 70, not the top-left


def test_authors_score_uses_the_dataset_batch():
    # KITTI batch 8: 9 pairs -> batches of 8 and 1
    data = _FakeData("kitti2015", 9, 2, 3)
    results = []
    for i in range(9):
        s = data[i]
        pred = s["disparity"].copy()
        if i == 8:
            pred[1, 0] += 10.0  # 1 outlier of 3 valid pixels in the last batch
        results.append(PairResult(s, pred, None))
    out = score(results, protocol="authors", kind="kitti2015")
    assert out["batches"] == 2
    assert out["d1_all"] == pytest.approx(100.0 / 3.0 / 2.0)  # (0 + 33.3) / 2
    assert score(results)["d1_all"] == pytest.approx(100.0 / 27.0)  # devkit: 1 of 27 pooled
    with pytest.raises(ValueError, match="authors"):
        score(results, protocol="authors", kind="middlebury2014")


# ------------------------------------------------------------------------------------------------ devkit unchanged


def test_devkit_is_the_default_and_gives_exactly_the_old_numbers():
    from esnet.models import predict

    torch.manual_seed(0)
    model = _Echo()
    data = _FakeData("drivingstereo", 3, 40, 70)
    default = list(predictions(model, data, torch.device("cpu")))
    devkit = list(predictions(model, data, torch.device("cpu"), protocol="devkit"))
    for a, b in zip(default, devkit, strict=True):
        assert np.array_equal(a.disparity, b.disparity)
    # the devkit prediction: the network on the edge-padded views, cropped (esnet.models.predict), at 40 x 70
    assert model.seen[0].shape[-2:] == (64, 128)
    np.testing.assert_array_equal(default[0].disparity[0], np.arange(70))
    ref = DisparityMetrics()
    for r in default:
        ref.update(r.disparity, r.sample["disparity"], r.sample["valid"], r.sample.get("fg"))
    assert score(default) == ref.compute()
    assert score(default, protocol="devkit", kind="drivingstereo") == ref.compute()
    t = torch.from_numpy(np.zeros((1, 3, 40, 70), np.float32))
    assert predict(model, t, t).disparity.shape == (1, 1, 40, 70)


def test_protocol_enters_the_key_only_when_not_the_default():
    base = {"data": "k:val"}
    devkit = EvaluateConfig.model_validate(base)
    explicit = EvaluateConfig.model_validate({**base, "protocol": "devkit"})
    authors = EvaluateConfig.model_validate({**base, "protocol": "authors"})
    assert devkit.protocol == "devkit"
    assert "protocol" not in devkit.key_fields()
    assert devkit.key_fields() == explicit.key_fields()
    assert authors.key_fields() != devkit.key_fields() and authors.key_fields()["protocol"] == "authors"
    with pytest.raises(ValueError):
        EvaluateConfig.model_validate({**base, "protocol": "paper"})


def test_scale_enters_the_key_only_when_not_the_native_size_and_never_with_sgbm_or_the_authors_protocol():
    from stages.kinds_config import PretrainConfig, TrainConfig

    base = {"data": "k:val"}
    native = EvaluateConfig.model_validate(base)
    assert (
        "scale" not in native.key_fields()
        and native.key_fields() == EvaluateConfig.model_validate({**base, "scale": 1}).key_fields()
    )
    auto = EvaluateConfig.model_validate({**base, "scale": "auto"}).key_fields()
    assert auto["scale"] == "auto" and auto["auto_target"] == 0.65  # the rule `auto` follows is part of the key
    assert EvaluateConfig.model_validate({**base, "scale": 0.5}).key_fields()["scale"] == 0.5
    for bad in (
        {"scale": 0},
        {"scale": "half"},
        {"scale": 0.5, "method": "sgbm"},
        {"scale": 0.5, "protocol": "authors"},
    ):
        with pytest.raises(ValueError):
            EvaluateConfig.model_validate({**base, **bad})
    # Training zoom: unset leaves the key as before the field; [low, high] must be ordered.
    train = {"data": "k", "preset": "quick"}
    assert "scale" not in TrainConfig.model_validate(train).key_fields()
    assert TrainConfig.model_validate({**train, "scale": [0.8, 1.6]}).key_fields()["scale"] == [0.8, 1.6]
    with pytest.raises(ValueError, match="low <= high"):
        PretrainConfig.model_validate({"data": "k", "iterations": 1, "scale": [2, 1]})


def test_geometry_refuses_kinds_the_authors_never_evaluated():
    assert authors_geometry("sceneflow", 540, 960).mode == "resize"
    assert authors_geometry("kitti2015", 375, 1242).mode == "pad"
    with pytest.raises(ValueError, match="devkit"):
        authors_geometry("pairs", 10, 10)


def test_spec_refuses_authors_on_other_kinds(tmp_path):
    from orchestrator.spec import SpecError, load_pipeline

    path = tmp_path / "p.yaml"
    text = (
        "name: p\ndatasets:\n  d: {{kind: {kind}, root: /d}}\n"
        "stages:\n  e: {{kind: evaluate, data: d, protocol: authors}}\n"
    )
    path.write_text(text.format(kind="kitti2015"))
    assert load_pipeline(path, env={}).stages["e"].config.protocol == "authors"
    path.write_text(text.format(kind="middlebury2014"))
    with pytest.raises(SpecError, match="protocol: authors"):
        load_pipeline(path, env={})


def test_cli_evaluate_protocol_authors(tmp_path, kitti_root):
    import json

    from click.testing import CliRunner

    from esnet.models import build_model, save_model
    from orchestrator.cli import main

    torch.manual_seed(0)
    ckpt = save_model(build_model("esnet", width=0.0625), tmp_path / "m.pt", stage="t", seed=0, steps=0)
    common = ["evaluate", "--checkpoint", str(ckpt), "--data", f"kitti2015={kitti_root}:train", "--max-pairs", "3"]
    out = {}
    for protocol in ("devkit", "authors"):
        path = tmp_path / f"{protocol}.json"
        result = CliRunner().invoke(main, [*common, "--protocol", protocol, "--json", str(path)])
        assert result.exit_code == 0, result.output
        out[protocol] = json.loads(path.read_text())
    authors, devkit = out["authors"], out["devkit"]
    assert authors["protocol"] == "authors" and "protocol" not in devkit  # devkit reports as before
    assert authors["metrics"]["batches"] == 1 and {"epe", "d1_all"} <= authors["metrics"].keys()
    assert "d1_fg" in devkit["metrics"] and "d1_fg" not in authors["metrics"]
    pairs = authors["pairs"]
    assert len(pairs) == 3 and all(p["batches"] == 1 for p in pairs)
    bad = CliRunner().invoke(main, [*common[:4], f"middlebury2014={tmp_path}", "--protocol", "authors"])
    assert bad.exit_code == 2 and "--protocol authors" in bad.output


def test_evaluate_stage_logs_authors_metrics_under_the_usual_names(tmp_path, kitti_root):
    from esnet.data import KITTI2015
    from stages import get_kind
    from stages.config import ModelConfig
    from stages.local import LocalContext

    logged = {}
    metrics = {}
    for protocol in ("devkit", "authors"):
        cfg = get_kind("evaluate").Config.model_validate({"data": "k:val", "visualize": 0, "protocol": protocol})
        ctx = LocalContext(
            "eval", cfg, ModelConfig(arch="esnet", width=0.0625), tmp_path / protocol,
            {"k": lambda s: KITTI2015(kitti_root, s)},
        )  # fmt: skip
        torch.manual_seed(0)
        metrics[protocol] = get_kind("evaluate").run(ctx).metrics
        logged[protocol] = {name for _, name, _ in ctx.metrics}
    assert {"eval/epe", "eval/d1_all"} <= logged["authors"] and "eval/d1_fg" not in logged["authors"]
    assert {"eval/epe", "eval/d1_all", "eval/d1_fg"} <= logged["devkit"]
    assert metrics["authors"]["batches"] == 1  # the 2 val pairs of this world: one KITTI batch
