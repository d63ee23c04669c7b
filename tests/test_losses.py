"""Losses against hand-computed values on tiny tensors."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from esnet.losses import (
    LossOutput,
    UnsupervisedLossConfig,
    edge_aware_smoothness,
    multiscale_smooth_l1,
    photometric_loss,
    supervised_loss,
    unsupervised_loss,
)


def t(a):
    """Nested list -> (1,1,h,w) float64 tensor."""
    return torch.tensor(a, dtype=torch.float64)[None, None]


GT4 = [[1.0, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16]]


# ---------------------------------------------------------------- supervised


def test_dense_multiscale_hand_computed():
    gt = t(GT4)
    pr0 = gt.clone()
    pr0[0, 0, 0, 0] = 1.5  # |diff| 0.5 -> 0.5 * 0.5^2 = 0.125
    pr0[0, 0, 3, 3] = 18.0  # |diff| 2 -> 2 - 0.5 = 1.5
    # gt_1 = 2x2 block means of GT4: [[3.5, 5.5], [11.5, 13.5]]; not divided by 2
    pr1 = t([[3.5, 5.5], [11.5, 10.5]])  # |diff| 3 -> 2.5
    pr2 = t([[9.0]])  # gt_2 = 8.5, |diff| 0.5 -> 0.125
    out = multiscale_smooth_l1([pr0, pr1, pr2], gt, weights=[1.0, 0.5, 0.25], return_terms=True)
    assert isinstance(out, LossOutput)
    assert out.terms["sl1_s0"].item() == pytest.approx(1.625 / 16)
    assert out.terms["sl1_s1"].item() == pytest.approx(2.5 / 4)
    assert out.terms["sl1_s2"].item() == pytest.approx(0.125)
    assert out.total.item() == pytest.approx(1.625 / 16 + 0.5 * 0.625 + 0.25 * 0.125)
    # (B,H,W) gt and the alias give the same number
    alt = supervised_loss([pr0, pr1, pr2], gt[:, 0], weights=[1.0, 0.5, 0.25])
    assert alt.item() == pytest.approx(out.total.item())


def test_sparse_gt_drops_empty_cells_and_renormalises():
    nan = float("nan")
    gt = t([[4.0, 8, nan, nan], [0, 0, nan, nan], [10, 0, 2, 2], [0, 0, 2, 6]])
    valid = torch.tensor([[1, 1, 0, 0], [0, 0, 0, 0], [1, 0, 1, 1], [0, 0, 1, 1]], dtype=torch.bool)[None, None]
    # scale 1: TL (4+8)/2 = 6 (dense avgpool would give 3), TR no valid pixel -> dropped, BL 10, BR 3
    pr1 = t([[7.0, 1000.0], [10.0, 3.0]])  # |diff| 1 -> 0.5; the 1000 is dropped
    # scale 0: the 7 valid pixels; one error of 3 px -> 2.5
    pr0 = torch.where(valid, gt, torch.zeros_like(gt))
    pr0[0, 0, 3, 3] = 9.0
    out = multiscale_smooth_l1([pr0, pr1], gt, valid, weights=[1.0, 1.0], return_terms=True)
    assert out.terms["sl1_s0"].item() == pytest.approx(2.5 / 7)
    assert out.terms["sl1_s1"].item() == pytest.approx(0.5 / 3)
    assert out.total.item() == pytest.approx(2.5 / 7 + 0.5 / 3)
    assert torch.isfinite(out.total)


def test_max_disp_and_zero_gt_filtering():
    gt = t([[10.0, 200.0, 0.0, 5.0]])
    pr = t([[11.0, 0.0, 50.0, 5.0]])
    # kept: 10 (|diff| 1 -> 0.5) and 5 (0); 200 >= max_disp and 0 are dropped
    assert multiscale_smooth_l1([pr], gt, weights=[1.0]).item() == pytest.approx(0.5 / 2)
    # no upper bound: 200 joins with |diff| 200 -> 199.5
    assert multiscale_smooth_l1([pr], gt, weights=[1.0], max_disp=None).item() == pytest.approx(200.0 / 3)


def test_beta_sets_the_quadratic_zone_and_zero_is_l1():
    gt = t([[10.0, 20.0, 30.0, 40.0]])
    pr = t([[10.5, 23.0, 29.0, 40.0]])  # |diff| 0.5, 3, 1, 0
    # beta 0: plain L1; beta 2: 0.5 d^2 / 2 below 2 px, d - 1 above
    assert multiscale_smooth_l1([pr], gt, weights=[1.0], beta=0.0).item() == pytest.approx(4.5 / 4)
    assert multiscale_smooth_l1([pr], gt, weights=[1.0], beta=2.0).item() == pytest.approx((0.0625 + 2 + 0.25) / 4)


def test_zero_weight_scales_are_skipped():
    gt = t(GT4)
    pr0 = gt + 0.5
    # a zero-weight scale is never looked at: None, or even a wrongly sized NaN tensor, is fine
    junk = torch.full((1, 1, 7, 7), float("nan"))
    out = multiscale_smooth_l1([pr0, None, junk], gt, weights=[2.0, 0.0, 0.0], return_terms=True)
    assert out.total.item() == pytest.approx(2.0 * 0.125)
    assert set(out.terms) == {"sl1_s0"}


def test_scale_without_kept_pixels_is_zero_and_backward_works():
    gt = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
    pr0 = torch.rand(1, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    loss = multiscale_smooth_l1([pr0], gt, weights=[1.0])
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(pr0.grad, torch.zeros_like(pr0))


def test_validation_errors():
    gt = t(GT4)
    with pytest.raises(ValueError, match=r"len\(weights\) = 2.*len\(preds\) = 1"):
        multiscale_smooth_l1([gt], gt, weights=[1.0, 1.0])
    with pytest.raises(ValueError, match="all weights are zero"):
        multiscale_smooth_l1([gt], gt, weights=[0.0])
    with pytest.raises(ValueError, match="pr1"):
        multiscale_smooth_l1([gt, gt], gt, weights=[1.0, 1.0])  # pr1 at full size: wrong order / size


def test_supervised_gradients_reach_every_weighted_scale():
    torch.manual_seed(0)
    gt = torch.rand(2, 1, 64, 64) * 50 + 1
    preds = [torch.rand(2, 1, 64 >> s, 64 >> s, requires_grad=True) for s in range(7)]
    weights = [1.0, 0.5, 0.0, 0.25, 0.1, 0.1, 0.1]
    multiscale_smooth_l1(preds, gt, weights=weights).backward()
    for s, (p, w) in enumerate(zip(preds, weights, strict=True)):
        if w == 0:
            assert p.grad is None, s
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, s


# ---------------------------------------------------------------- unsupervised


def _preds(value, b, h, w, scales=7, requires_grad=False):
    return [torch.full((b, 1, h >> s, w >> s), float(value), requires_grad=requires_grad) for s in range(scales)]


def _shifted_pair(k, b=1, h=16, w=32, seed=0):
    """left and right with right(x) = left(x + k): disparity k maps every left pixel with x >= k."""
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(b, 3, h, w, generator=g)
    right = torch.rand(b, 3, h, w, generator=g)
    right[..., : w - k] = left[..., k:]
    return left, right


def test_identity_warp_gives_zero_loss():
    left = torch.rand(2, 3, 16, 32, generator=torch.Generator().manual_seed(1))
    out = unsupervised_loss(_preds(0.0, 2, 16, 32), left, left.clone())
    for s in range(4):
        assert out.terms[f"pe_s{s}"].item() == pytest.approx(0.0, abs=1e-5)
        assert out.terms[f"sm_s{s}"].item() == 0.0
    assert out.total.item() == pytest.approx(0.0, abs=1e-4)
    assert set(out.terms) == {f"{n}_s{s}" for n in ("pe", "sm") for s in range(4)}


def test_shifted_right_image_matched_by_true_disparity():
    k = 4
    left, right = _shifted_pair(k)
    from esnet.ops import warp

    warped = warp(right, torch.full((1, 1, 16, 32), float(k)), padding="border")
    err = photometric_loss(warped, left, reduction="none")
    assert err.shape == (1, 1, 16, 32)
    # interior: columns whose 3x3 SSIM window only sees x >= k
    assert err[..., k + 1 :].abs().max().item() < 1e-5
    assert err[..., :k].mean().item() > 1e-2  # border columns are not reconstructible

    good = unsupervised_loss(_preds(k, 1, 16, 32), left, right)
    for wrong in (k - 1.5, k + 1.0):
        bad = unsupervised_loss(_preds(wrong, 1, 16, 32), left, right)
        assert bad.total.item() > good.total.item()
        for s in range(4):
            assert bad.terms[f"pe_s{s}"] > good.terms[f"pe_s{s}"]
    # constant disparity upsampled is the same field at every scale
    for s in range(1, 4):
        assert good.terms[f"pe_s{s}"].item() == pytest.approx(good.terms["pe_s0"].item(), abs=1e-6)


def test_downsampled_mode_scales_the_disparity():
    k = 4  # a whole pixel at scales 0, 1, 2
    left, right = _shifted_pair(k)
    cfg = UnsupervisedLossConfig(upsample_to_full=False, scales=3)
    good = unsupervised_loss(_preds(k, 1, 16, 32), left, right, cfg)
    bad = unsupervised_loss(_preds(k + 2, 1, 16, 32), left, right, cfg)
    for s in range(3):
        assert bad.terms[f"pe_s{s}"] > good.terms[f"pe_s{s}"]
    # at scale 2 the image is 4x8 and the shift is exactly 1 px: interior columns match
    left2 = F.interpolate(left, size=(4, 8), mode="area")
    right2 = F.interpolate(right, size=(4, 8), mode="area")
    from esnet.ops import warp

    err = photometric_loss(warp(right2, torch.ones(1, 1, 4, 8), padding="border"), left2, reduction="none")
    assert err[..., 2:].abs().max().item() < 1e-5


def test_total_is_lambda_weighted_sum_and_scale_weighting():
    torch.manual_seed(0)
    left, right = torch.rand(1, 3, 16, 32), torch.rand(1, 3, 16, 32)
    preds = [torch.rand(1, 1, 16 >> s, 32 >> s) * 8 + 1 for s in range(7)]
    out = unsupervised_loss(preds, left, right)
    expect = sum(5.0 * out.terms[f"pe_s{s}"] + 0.1 * out.terms[f"sm_s{s}"] for s in range(4))
    assert out.total.item() == pytest.approx(expect.item(), rel=1e-6)
    w = unsupervised_loss(preds, left, right, UnsupervisedLossConfig(smooth_scale_weighting=True))
    for s in range(4):
        assert w.terms[f"sm_s{s}"].item() == pytest.approx(out.terms[f"sm_s{s}"].item() / 2**s, rel=1e-6)
        assert w.terms[f"pe_s{s}"].item() == pytest.approx(out.terms[f"pe_s{s}"].item())
    with pytest.raises(dataclasses.FrozenInstanceError):
        UnsupervisedLossConfig().alpha = 0.5  # type: ignore[misc]


def test_unsupervised_gradients_reach_each_used_scale():
    torch.manual_seed(0)
    left, right = torch.rand(2, 3, 16, 32), torch.rand(2, 3, 16, 32)
    preds = [(torch.rand(2, 1, 16 >> s, 32 >> s) * 4 + 1).requires_grad_() for s in range(7)]
    unsupervised_loss(preds, left, right).total.backward()
    for s in range(4):
        assert preds[s].grad is not None and preds[s].grad.abs().sum() > 0, s
    for s in range(4, 7):
        assert preds[s].grad is None, s


def test_smoothness_hand_computed():
    d = t([[1.0, 3.0], [1.0, 1.0]])
    flat = torch.zeros(1, 1, 2, 2, dtype=torch.float64)
    # dx: |3-1|, |1-1| -> mean 1; dy: |1-1|, |1-3| -> mean 1
    assert edge_aware_smoothness(d, flat, normalize=False).item() == pytest.approx(2.0)
    # normalised by the mean 1.5
    assert edge_aware_smoothness(d, flat).item() == pytest.approx(2.0 / 1.5)
    # an image edge exactly where the disparity jumps: dx_I = 1 on row 0, dy_I = 1 on column 1; channels are
    # averaged: gradients 0, 1, 2 across three channels -> mean 1
    img = torch.stack([t([[0.0, c], [0.0, 0.0]])[0, 0] for c in (0.0, 1.0, 2.0)])[None]
    assert edge_aware_smoothness(d, img, normalize=False).item() == pytest.approx(2 * math.exp(-1.0))
    # constant disparity: zero, with or without normalisation, whatever the image
    rnd = torch.rand(1, 3, 8, 8)
    assert edge_aware_smoothness(torch.full((1, 1, 4, 4), 7.0), rnd).item() == 0.0
    assert edge_aware_smoothness(torch.full((1, 1, 4, 4), 7.0), rnd, normalize=False).item() == 0.0


def _numpy_dssim(x, y, window=3, sigma=1.5, c1=1e-4, c2=9e-4, eps=1e-12):
    """Independent SSIM: normalised Gaussian window, reflect padding, (1 - SSIM)/2 clamped to [0, 1]."""
    r = window // 2
    g = np.exp(-(np.arange(-r, r + 1) ** 2) / (2 * sigma**2))
    k = np.outer(g, g) / np.outer(g, g).sum()

    def blur(a):
        p = np.pad(a, r, mode="reflect")
        h, w = a.shape
        return sum(k[i, j] * p[i : i + h, j : j + w] for i in range(window) for j in range(window))

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    ssim = (2 * mx * my + c1) * (2 * sxy + c2) / ((mx**2 + my**2 + c1) * (sxx + syy + c2) + eps)
    return np.clip((1 - ssim) / 2, 0, 1)


def test_ssim_term_matches_independent_numpy():
    rng = np.random.default_rng(3)
    a, b = rng.random((2, 5, 6)), rng.random((2, 5, 6))
    expect = np.mean([_numpy_dssim(a[c], b[c]) for c in range(2)], axis=0)
    got = photometric_loss(torch.from_numpy(b)[None], torch.from_numpy(a)[None], alpha=1.0, reduction="none")
    np.testing.assert_allclose(got[0, 0].numpy(), expect, rtol=1e-10, atol=1e-12)
    # alpha = 0 is the channel-mean L1
    l1 = photometric_loss(torch.from_numpy(b)[None], torch.from_numpy(a)[None], alpha=0.0)
    assert l1.item() == pytest.approx(np.abs(a - b).mean())
