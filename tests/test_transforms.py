"""Seeded augmentation, crop alignment, normalisation, padding and collation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from esnet.data import (
    EvalTransform,
    TrainTransform,
    color_jitter,
    denormalize,
    normalize,
    pad_to_multiple,
    random_crop,
    random_scaled_crop,
    unpad,
)


def raw_sample(h: int = 60, w: int = 80, seed: int = 0, masks: bool = True) -> dict:
    """Images whose pixels encode their coordinates, so crops can be checked against the maps."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    left = np.stack([yy % 256, xx % 256, rng.integers(0, 256, (h, w))], -1).astype(np.uint8)
    s = {
        "id": f"scene/{seed:04d}",
        "left": left,
        "right": left[:, :, ::-1].copy(),
        "disparity": (yy * 1000 + xx).astype(np.float32),
        "valid": (xx % 3 != 0),
    }
    if masks:
        s["valid_noc"] = xx % 5 != 0
        s["occlusion"] = yy % 2 == 0
        s["fg"] = xx < w // 2
    return s


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], torch.Tensor):
            assert torch.equal(a[k], b[k]), k
        else:
            assert a[k] == b[k]


def test_same_seed_same_output_different_seed_differs():
    s = raw_sample()
    t = TrainTransform((32, 48))
    a = t(s, np.random.default_rng(7))
    b = t(s, np.random.default_rng(7))
    assert_same(a, b)
    c = t(s, np.random.default_rng(8))
    assert not torch.equal(a["left"], c["left"])


def test_rng_state_resume_is_exact():
    """Restoring a generator's state mid-stream reproduces the following samples."""
    s = raw_sample()
    t = TrainTransform((32, 48))
    rng = np.random.default_rng(3)
    t(s, rng)
    state = rng.bit_generator.state
    nxt = t(s, rng)
    rng2 = np.random.default_rng(0)
    rng2.bit_generator.state = state
    assert_same(nxt, t(s, rng2))


def test_transform_does_not_touch_global_rng():
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    TrainTransform((32, 48))(raw_sample(), np.random.default_rng(0))
    assert (np.random.get_state()[1] == before).all()


def test_crop_keeps_maps_aligned():
    s = raw_sample()
    for seed in range(20):
        c = random_crop(s, (20, 30), np.random.default_rng(seed))
        assert c["left"].shape == (20, 30, 3) and c["disparity"].shape == (20, 30)
        y0, x0 = int(c["left"][0, 0, 0]), int(c["left"][0, 0, 1])
        np.testing.assert_array_equal(c["disparity"], s["disparity"][y0 : y0 + 20, x0 : x0 + 30])
        for k in ("right", "valid", "valid_noc", "occlusion", "fg"):
            np.testing.assert_array_equal(c[k], s[k][y0 : y0 + 20, x0 : x0 + 30])
        assert c["id"] == s["id"]
    # the tensors of the full transform stay aligned too
    out = TrainTransform((20, 30), jitter=0.0)(s, np.random.default_rng(1))
    y0, x0 = (round(float(v) * 255) for v in out["left_img"][:2, 0, 0])
    np.testing.assert_array_equal(out["disparity"][0].numpy(), s["disparity"][y0 : y0 + 20, x0 : x0 + 30])


def test_kitti_rule_bounds():
    H, w_, h_ = 100, 40, 30
    s = raw_sample(H, 80)
    ys = {int(random_crop(s, (h_, w_), np.random.default_rng(i), kitti_rule=True)["left"][0, 0, 0]) for i in range(300)}
    assert min(ys) >= H // 4 and max(ys) <= H - h_
    assert min(ys) == H // 4 and max(ys) == H - h_  # both ends reachable
    ys_free = {int(random_crop(s, (h_, w_), np.random.default_rng(i))["left"][0, 0, 0]) for i in range(300)}
    assert min(ys_free) < H // 4
    # too short for the rule: falls back to [0, H - h]
    short = raw_sample(32, 80)
    ys = {
        int(random_crop(short, (30, 40), np.random.default_rng(i), kitti_rule=True)["left"][0, 0, 0]) for i in range(50)
    }
    assert ys <= {0, 1, 2}


def test_crop_larger_than_image_pads_with_zeros():
    s = raw_sample(20, 30)
    c = random_crop(s, (32, 40), np.random.default_rng(0))
    assert c["left"].shape == (32, 40, 3) and c["valid"].shape == (32, 40)
    np.testing.assert_array_equal(c["left"][:20, :30], s["left"])
    assert (c["left"][20:] == 0).all() and (c["left"][:, 30:] == 0).all()
    assert not c["valid"][20:].any() and (c["disparity"][:, 30:] == 0).all()


def test_color_jitter_range_and_identity():
    img = raw_sample()["left"]
    out = color_jitter(img, np.random.default_rng(0))
    assert out.dtype == np.float32 and out.shape == img.shape and 0 <= out.min() and out.max() <= 1
    same = color_jitter(img, np.random.default_rng(0), 0, 0, 0)
    np.testing.assert_allclose(same, img / 255.0, atol=1e-6)
    # float input in [0, 1] gives the same as uint8 input
    np.testing.assert_allclose(
        color_jitter(img.astype(np.float32) / 255, np.random.default_rng(4)),
        color_jitter(img, np.random.default_rng(4)),
        atol=1e-6,
    )
    # a pure brightness change scales the image
    r = np.random.default_rng(5)
    fb = np.random.default_rng(5).uniform(0.6, 1.4)
    np.testing.assert_allclose(color_jitter(img, r, 0.4, 0, 0), np.clip(img / 255.0 * fb, 0, 1), atol=1e-5)


def test_views_jittered_independently():
    s = raw_sample()
    s["right"] = s["left"].copy()
    out = TrainTransform((32, 48))(s, np.random.default_rng(2))
    assert torch.equal(out["left_img"], out["right_img"])
    assert not torch.allclose(out["left"], out["right"])


def test_normalize_denormalize_inverse():
    img = raw_sample()["left"]
    n = normalize(img)
    assert n.dtype == np.float32
    np.testing.assert_allclose(n[..., 0], (img[..., 0] / 255 - 0.485) / 0.229, atol=1e-5)
    np.testing.assert_allclose(denormalize(n), img / 255.0, atol=1e-6)
    t = torch.from_numpy(img.transpose(2, 0, 1).copy()).float()[None] / 255
    nt = normalize(t)
    np.testing.assert_allclose(nt[0].permute(1, 2, 0).numpy(), n, atol=1e-5)
    assert torch.allclose(denormalize(nt), t, atol=1e-6)


@pytest.mark.parametrize("mode", ["replicate", "constant"])
def test_pad_to_multiple_and_back(mode):
    x = torch.randn(2, 3, 50, 70)
    p, pad = pad_to_multiple(x, 64, mode=mode)
    assert p.shape == (2, 3, 64, 128) and pad == (14, 58)
    assert torch.equal(unpad(p, pad), x)
    if mode == "replicate":
        assert torch.equal(p[..., 63, :70], x[..., 49, :]) and torch.equal(p[..., :50, 127], x[..., :, 69])
    else:
        assert (p[..., 50:, :] == 0).all()
    m = torch.rand(1, 50, 70) > 0.5
    pm, padm = pad_to_multiple(m, 32, mode=mode)
    assert pm.dtype == torch.bool and pm.shape == (1, 64, 96) and torch.equal(unpad(pm, padm), m)
    same, zero = pad_to_multiple(torch.zeros(1, 64, 128))
    assert zero == (0, 0) and torch.equal(unpad(same, zero), same)


def test_train_output_types_and_collate():
    t = TrainTransform((32, 48), kitti_rule=True)
    rng = np.random.default_rng(0)
    outs = [t(raw_sample(seed=i), rng) for i in range(3)]
    o = outs[0]
    assert set(o) == {
        "id",
        "left",
        "right",
        "left_img",
        "right_img",
        "disparity",
        "valid",
        "valid_noc",
        "occlusion",
        "fg",
    }
    for k in ("left", "right", "left_img", "right_img"):
        assert o[k].dtype == torch.float32 and o[k].shape == (3, 32, 48) and o[k].is_contiguous()
    assert 0 <= o["left_img"].min() and o["left_img"].max() <= 1
    assert o["disparity"].dtype == torch.float32 and o["disparity"].shape == (1, 32, 48)
    for k in ("valid", "valid_noc", "occlusion", "fg"):
        assert o[k].dtype == torch.bool and o[k].shape == (1, 32, 48)
    b = default_collate(outs)
    assert b["left"].shape == (3, 3, 32, 48) and b["valid"].shape == (3, 1, 32, 48)
    assert b["id"] == ["scene/0000", "scene/0001", "scene/0002"]


def test_no_ground_truth_and_eval_transform():
    s = raw_sample(masks=False)
    del s["disparity"], s["valid"]
    o = TrainTransform((32, 48))(s, np.random.default_rng(0))
    assert set(o) == {"id", "left", "right", "left_img", "right_img"}
    e = EvalTransform()(raw_sample())
    assert e["left"].shape == (3, 60, 80) and e["disparity"].shape == (1, 60, 80)
    np.testing.assert_allclose(e["left_img"].permute(1, 2, 0).numpy(), raw_sample()["left"] / 255.0, atol=1e-6)
    np.testing.assert_allclose(denormalize(e["left"]), e["left_img"], atol=1e-5)


def _shifted_pair(h: int, w: int, d: int, seed: int = 0) -> dict:
    """A fronto-parallel plane at disparity d: left(x) = right(x - d)."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (h, w + d, 3)).astype(np.uint8), (0, 0), 1.5)
    return {
        "id": "plane",
        "left": tex[:, :w].copy(),
        "right": tex[:, d:].copy(),
        "disparity": np.full((h, w), float(d), np.float32),
        "valid": np.ones((h, w), bool),
        "occlusion": np.zeros((h, w), bool),
    }


def test_a_zoomed_crop_is_the_crop_of_the_resized_pair_with_disparities_scaled():
    s = _shifted_pair(40, 120, 4)
    out = random_scaled_crop(s, (32, 96), np.random.default_rng(3), (1.5, 1.5))
    # Independent reference: resize the whole pair with cv2.resize (same pixel-centre convention), then crop at
    # the offset the same generator draws after the factor.
    rng = np.random.default_rng(3)
    rng.uniform()
    y, x = int(rng.integers(0, 60 - 32 + 1)), int(rng.integers(0, 180 - 96 + 1))
    for key in ("left", "right"):
        ref = cv2.resize(s[key], (180, 60), interpolation=cv2.INTER_LINEAR)[y : y + 32, x : x + 96]
        assert np.abs(out[key].astype(int) - ref.astype(int)).max() <= 1, key
    assert out["disparity"].shape == (32, 96) and np.allclose(out["disparity"], 6.0)
    assert out["valid"].dtype == bool and out["valid"].all() and not out["occlusion"].any()
    # The zoomed pair is still a pair at the zoomed disparity: left(u) = right(u - 6).
    left, right = out["left"].astype(float), out["right"].astype(float)
    assert np.abs(left[:, 6:] - right[:, :-6]).mean() < 2.0
    assert np.abs(left[:, 4:] - right[:, :-4]).mean() > 3 * np.abs(left[:, 6:] - right[:, :-6]).mean()


def test_the_zoom_factor_is_raised_until_the_crop_fits_and_draws_are_fixed_in_number():
    s = raw_sample(40, 80)
    rng = np.random.default_rng(0)
    out = random_scaled_crop(s, (32, 64), rng, (0.25, 0.5))  # 0.5 x 80 = 40 < 64: raised to 64 / 80
    assert out["left"].shape == (32, 64, 3)
    assert np.isin(np.round(out["disparity"] / 0.8), s["disparity"]).all()  # source values, times the raised 0.8
    ref = np.random.default_rng(0)
    ref.uniform(), ref.integers(0, 1), ref.integers(0, 1)
    assert rng.bit_generator.state == ref.bit_generator.state
    for key in ("valid", "valid_noc", "occlusion", "fg"):
        assert out[key].dtype == bool and out[key].shape == (32, 64)


def test_nearest_sampling_never_invents_a_disparity_between_two_surfaces():
    s = _shifted_pair(40, 120, 4)
    s["disparity"][:, 60:] = 20.0  # an edge: only 4 x s and 20 x s may appear
    out = random_scaled_crop(s, (32, 96), np.random.default_rng(1), (1.2, 1.9))
    values = np.unique(out["disparity"])
    assert len(values) == 2 and np.isclose(values[1] / values[0], 5.0)


def test_train_transform_without_a_scale_is_the_plain_crop_bitwise():
    s = raw_sample()
    a = TrainTransform((32, 48))(s, np.random.default_rng(5))
    b = TrainTransform((32, 48), scale=(1.0, 1.0))(s, np.random.default_rng(5))
    assert_same(a, b)
    c = TrainTransform((32, 48), scale=(1.5, 2.0))(s, np.random.default_rng(5))
    assert c["left"].shape == a["left"].shape and not torch.equal(a["disparity"], c["disparity"])
