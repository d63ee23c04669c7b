"""esnet.ops against slow, independent references written here (per-pixel numpy loops on tiny tensors)."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from esnet.ops import (
    DeformConv2d,
    correlation,
    correlation_loop,
    deform_conv2d,
    disparity_offsets,
    local_correlation,
    warp,
)

# ---------------------------------------------------------------------------------------------------------------
# Independent references
# ---------------------------------------------------------------------------------------------------------------


def ref_correlation(left, right, disps):
    """out[b, k, y, x] = mean_c l[b, c, y, x] * r[b, c, y, x - disps[k]], 0 where x - d is outside [0, W)."""
    left, right = left.detach().double().numpy(), right.detach().double().numpy()
    B, C, H, W = left.shape
    out = np.zeros((B, len(disps), H, W))
    for b in range(B):
        for k, d in enumerate(disps):
            for y in range(H):
                for x in range(W):
                    if 0 <= x - d < W:
                        out[b, k, y, x] = np.dot(left[b, :, y, x], right[b, :, y, x - d]) / C
    return torch.from_numpy(out)


def ref_bilinear(img, py, px, padding):
    """Bilinear sample of img (C, H, W) at pixel (py, px); pixel centres are integers."""
    C, H, W = img.shape
    if padding == "border":
        px, py = min(max(px, 0.0), W - 1.0), min(max(py, 0.0), H - 1.0)
    x0, y0 = math.floor(px), math.floor(py)
    wx, wy = px - x0, py - y0
    val = np.zeros(C)
    for yy, fy in ((y0, 1 - wy), (y0 + 1, wy)):
        for xx, fx in ((x0, 1 - wx), (x0 + 1, wx)):
            if 0 <= yy < H and 0 <= xx < W:
                val += fy * fx * img[:, yy, xx]
    return val


def ref_warp(x, disp, padding):
    x, disp = x.detach().double().numpy(), disp.detach().double().numpy()
    B, C, H, W = x.shape
    out = np.zeros_like(x)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                out[b, :, i, j] = ref_bilinear(x[b], float(i), j - disp[b, 0, i, j], padding)
    return torch.from_numpy(out)


def ref_deform(x, offset, weight, bias=None, padding=1, dilation=1):
    x, offset, weight = (t.detach().double().numpy() for t in (x, offset, weight))
    B, Cin, H, W = x.shape
    Cout, _, K, _ = weight.shape
    Ho, Wo = offset.shape[-2:]
    out = np.zeros((B, Cout, Ho, Wo))
    for b in range(B):
        for i in range(Ho):
            for j in range(Wo):
                for ky in range(K):
                    for kx in range(K):
                        k = ky * K + kx
                        py = i - padding + ky * dilation + offset[b, 2 * k, i, j]
                        px = j - padding + kx * dilation + offset[b, 2 * k + 1, i, j]
                        v = ref_bilinear(x[b], py, px, "zeros")
                        out[b, :, i, j] += weight[:, :, ky, kx] @ v
    if bias is not None:
        out += bias.detach().double().numpy().reshape(1, Cout, 1, 1)
    return torch.from_numpy(out)


def rand(*shape, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g, dtype=dtype)


def fractional(t):
    """Push values away from integers: bilinear sampling has kinks there, where finite differences lie."""
    return torch.floor(t) + 0.2 + 0.6 * torch.frac(t).abs()


# ---------------------------------------------------------------------------------------------------------------
# correlation
# ---------------------------------------------------------------------------------------------------------------

# (B, C, H, W, D): one block per row; a width with a divisor block and a halo spanning several blocks; a prime
# width (padded blocks); D larger than W; a single displacement.
CORR_CASES = [(2, 3, 3, 11, 5), (1, 4, 2, 96, 40), (2, 2, 2, 53, 7), (1, 3, 2, 6, 9), (2, 2, 3, 5, 1)]


@pytest.mark.parametrize("B,C,H,W,D", CORR_CASES)
@pytest.mark.parametrize("fn", [correlation, correlation_loop], ids=["vectorised", "loop"])
def test_correlation_matches_reference(fn, B, C, H, W, D):
    left, right = rand(B, C, H, W, seed=1), rand(B, C, H, W, seed=2)
    out = fn(left, right, D)
    assert out.shape == (B, D, H, W)
    torch.testing.assert_close(out, ref_correlation(left, right, range(D)), rtol=1e-12, atol=1e-12)


def test_correlation_is_exactly_zero_where_the_partner_is_outside_the_image():
    # The vectorised op reads the previous row's tail for x - d < 0 and masks it: large values there must not leak.
    left = torch.ones(2, 4, 3, 100)
    right = torch.full((2, 4, 3, 100), 1e6)
    out = correlation(left, right, 40)
    for d in range(40):
        assert torch.all(out[:, d, :, :d] == 0), d
        assert torch.all(out[:, d, :, d:] == 1e6), d


def test_correlation_peaks_at_the_true_shift():
    # right(x) = left(x + s): the left pixel x matches right x - s, so channel s carries the largest score
    # (unit feature vectors: by Cauchy-Schwarz a vector's product with itself beats that with any other).
    s = 7
    base = F.normalize(rand(1, 16, 4, 80, dtype=torch.float32, seed=3), dim=1)
    left, right = base[..., : 80 - s], base[..., s:]
    out = correlation(left, right, 20)
    assert torch.all(out[..., 20:].argmax(1) == s)


def test_correlation_float32_matches_loop_values_and_gradients():
    left = rand(2, 32, 5, 97, dtype=torch.float32, seed=4).requires_grad_()
    right = rand(2, 32, 5, 97, dtype=torch.float32, seed=5).requires_grad_()
    g = rand(2, 40, 5, 97, dtype=torch.float32, seed=6)
    fast = correlation(left, right, 40)
    slow = correlation_loop(left, right, 40)
    assert (fast - slow).abs().max() <= 1e-5
    gf = torch.autograd.grad(fast, (left, right), g)
    gs = torch.autograd.grad(slow, (left, right), g)
    for a, b in zip(gf, gs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


# One block per row; two blocks of 27 over a row padded to 54; D > W.
def test_correlation_backward_from_a_sum_and_with_one_input_trainable():
    # loss = volume.sum() hands backward an expanded (stride-0) gradient; frozen inputs get no gradient.
    left = rand(2, 8, 3, 70, dtype=torch.float32, seed=37).requires_grad_()
    right = rand(2, 8, 3, 70, dtype=torch.float32, seed=38)
    (ours,) = torch.autograd.grad(correlation(left, right, 40).sum(), (left,))
    (ref,) = torch.autograd.grad(correlation_loop(left, right, 40).sum(), (left,))
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5)
    right.requires_grad_()
    left = left.detach()
    (ours,) = torch.autograd.grad(correlation(left, right, 40).sum(), (right,))
    (ref,) = torch.autograd.grad(correlation_loop(left, right, 40).sum(), (right,))
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("B,C,H,W,D", [(2, 2, 2, 7, 4), (1, 1, 1, 53, 5), (1, 1, 1, 4, 6)])
def test_correlation_gradcheck(B, C, H, W, D):
    left = rand(B, C, H, W, seed=7).requires_grad_()
    right = rand(B, C, H, W, seed=8).requires_grad_()
    # fast_mode checks random projections of the Jacobian: full Jacobians of the bigger cases take seconds.
    assert torch.autograd.gradcheck(lambda a, b: correlation(a, b, D), (left, right), fast_mode=W > 16)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
@pytest.mark.parametrize("W,D,block", [(10, 4, 3), (10, 4, 2), (9, 5, 4), (12, 1, 5)])
def test_correlation_row_blocking_values_and_gradcheck(layout, W, D, block):
    # The public op only cuts rows wider than 32 px; force narrow blocks (halo over 1-2 previous blocks, a padded
    # last block, a single displacement) on tiny maps so that the full Jacobian check stays cheap.
    from esnet.ops.cost_volume import _band_correlation

    memory_format = torch.channels_last if layout == "nhwc" else torch.contiguous_format
    left = rand(2, 3, 2, W, seed=35).contiguous(memory_format=memory_format).requires_grad_()
    right = rand(2, 3, 2, W, seed=36).contiguous(memory_format=memory_format).requires_grad_()
    torch.testing.assert_close(_band_correlation(left, right, D, block), ref_correlation(left, right, range(D)))
    assert torch.autograd.gradcheck(lambda a, b: _band_correlation(a, b, D, block), (left, right))


@pytest.mark.parametrize("lo,hi", [(-2, 2), (0, 3), (-3, 0), (-1, 4)])
@pytest.mark.parametrize("W,block", [(10, 3), (9, 4), (2, 2), (5, 8)])
def test_flat_band_correlation_values_and_gradcheck(lo, hi, W, block):
    # The NHWC path of correlation (d = 0 .. D-1) and of local_correlation (d = -R .. R) reads both maps as one
    # flat pixel sequence: windows cross rows (masked), the first and last reach past the maps (padded copies),
    # rows may need padding to whole blocks, and on the tiniest maps one window spans several rows.
    from esnet.ops.cost_volume import _flat_correlation

    nhwc = torch.channels_last
    left = rand(2, 3, 2, W, seed=37).contiguous(memory_format=nhwc).requires_grad_()
    right = rand(2, 3, 2, W, seed=38).contiguous(memory_format=nhwc).requires_grad_()
    out = _flat_correlation(left, right, lo, hi, block)
    assert out.is_contiguous(memory_format=nhwc)
    torch.testing.assert_close(out, ref_correlation(left, right, range(lo, hi + 1)))
    assert torch.autograd.gradcheck(lambda a, b: _flat_correlation(a, b, lo, hi, block), (left, right))


@pytest.mark.parametrize("left_nhwc,right_nhwc", [(True, True), (True, False), (False, True)])
def test_correlation_channels_last_inputs(left_nhwc, right_nhwc):
    # The models run channels_last: such maps are correlated in place and give a channels_last volume.
    def layout(x, nhwc):
        return x.contiguous(memory_format=torch.channels_last) if nhwc else x

    left = rand(2, 16, 3, 96, dtype=torch.float32, seed=39)
    right = rand(2, 16, 3, 96, dtype=torch.float32, seed=40)
    g = rand(2, 40, 3, 96, dtype=torch.float32, seed=41)
    a = layout(left, left_nhwc).requires_grad_()
    b = layout(right, right_nhwc).requires_grad_()
    out = correlation(a, b, 40)
    assert out.is_contiguous(memory_format=torch.channels_last)
    ref_a, ref_b = left.clone().requires_grad_(), right.clone().requires_grad_()
    ref = correlation_loop(ref_a, ref_b, 40)
    assert (out - ref).abs().max() <= 1e-5
    for ours, theirs in zip(
        torch.autograd.grad(out, (a, b), g), torch.autograd.grad(ref, (ref_a, ref_b), g), strict=True
    ):
        torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-5)


def test_correlation_accepts_non_contiguous_inputs():
    left = rand(2, 5, 3, 12, seed=9).permute(0, 1, 3, 2).contiguous().permute(0, 1, 3, 2)  # channels-last-ish
    right = rand(2, 3, 12, 5, seed=10).permute(0, 3, 1, 2)
    torch.testing.assert_close(correlation(left, right, 4), ref_correlation(left, right, range(4)))


@pytest.mark.parametrize("fn", [correlation, correlation_loop])
def test_correlation_rejects_bad_input(fn):
    with pytest.raises(ValueError, match="B, C, H, W"):
        fn(torch.zeros(3, 4, 5), torch.zeros(3, 4, 5), 2)
    with pytest.raises(ValueError, match="same shape"):
        fn(torch.zeros(1, 3, 4, 5), torch.zeros(1, 3, 4, 6), 2)
    with pytest.raises(ValueError, match="max_disp"):
        fn(torch.zeros(1, 3, 4, 5), torch.zeros(1, 3, 4, 5), 0)


# ---------------------------------------------------------------------------------------------------------------
# local_correlation
# ---------------------------------------------------------------------------------------------------------------


# C < 16 takes the broadcast path, C >= 16 the banded-matmul path of ``correlation``.
LOCAL_CASES = [(2, 3, 3, 9, 2), (1, 2, 2, 3, 2), (1, 17, 2, 61, 3), (2, 16, 3, 5, 2), (1, 16, 2, 2, 2), (2, 2, 2, 5, 0)]


@pytest.mark.parametrize("B,C,H,W,R", LOCAL_CASES)
def test_local_correlation_matches_reference(B, C, H, W, R):
    left, right = rand(B, C, H, W, seed=11), rand(B, C, H, W, seed=12)
    out = local_correlation(left, right, R)
    assert out.shape == (B, 2 * R + 1, H, W)
    torch.testing.assert_close(out, ref_correlation(left, right, range(-R, R + 1)), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("C", [2, 16])
def test_local_correlation_channel_order_and_zero_borders(C):
    left = torch.ones(1, C, 2, 8)
    right = torch.full((1, C, 2, 8), 3.0)
    out = local_correlation(left, right, 2)
    # Channel k is d = k - 2: d > 0 looks left (zero in the first d columns), d < 0 looks right.
    for k, d in enumerate(range(-2, 3)):
        inside = torch.zeros(8, dtype=torch.bool)
        inside[max(d, 0) : 8 + min(d, 0)] = True
        assert torch.all(out[0, k][:, inside] == 3.0), d
        assert torch.all(out[0, k][:, ~inside] == 0.0), d


@pytest.mark.parametrize("C", [3, 32])
def test_local_correlation_peaks_at_the_residual_shift(C):
    base = F.normalize(rand(1, C, 3, 40, dtype=torch.float32, seed=13), dim=1)
    left, right = base[..., 1:-2], base[..., 2:-1]  # right(x) = left(x + 1): d = +1 is channel 3
    assert torch.all(local_correlation(left, right, 2)[..., 2:-2].argmax(1) == 3)
    left, right = base[..., 2:-1], base[..., 1:-2]  # right(x) = left(x - 1): d = -1 is channel 1
    assert torch.all(local_correlation(left, right, 2)[..., 2:-2].argmax(1) == 1)


@pytest.mark.parametrize("C", [2, 16])
def test_local_correlation_gradcheck(C):
    left = rand(1, C, 2, 6, seed=14).requires_grad_()
    right = rand(1, C, 2, 6, seed=15).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: local_correlation(a, b, 2), (left, right), fast_mode=C > 8)


def test_local_correlation_rejects_bad_input():
    with pytest.raises(ValueError, match="same shape"):
        local_correlation(torch.zeros(1, 2, 3, 4), torch.zeros(1, 3, 3, 4))
    with pytest.raises(ValueError, match="B, C, H, W"):
        local_correlation(torch.zeros(2, 3, 4), torch.zeros(2, 3, 4))
    with pytest.raises(ValueError, match="radius"):
        local_correlation(torch.zeros(1, 2, 3, 4), torch.zeros(1, 2, 3, 4), -1)


# ---------------------------------------------------------------------------------------------------------------
# warp
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("padding", ["border", "zeros"])
@pytest.mark.parametrize("shape", [(2, 3, 4, 7), (1, 2, 1, 6), (1, 2, 5, 1), (1, 1, 1, 1)])
def test_warp_matches_reference(padding, shape):
    B, C, H, W = shape
    x = rand(B, C, H, W, seed=16)
    # Disparities from -2 to 6 px: samples inside, between pixels, and past both edges.
    disp = rand(B, 1, H, W, seed=17) * 3 + 2
    torch.testing.assert_close(warp(x, disp, padding), ref_warp(x, disp, padding), rtol=1e-9, atol=1e-9)


def test_warp_reconstructs_the_left_image_from_a_shifted_pair():
    s = 3
    scene = rand(1, 3, 6, 30, dtype=torch.float32, seed=18)
    left, right = scene[..., :-s], scene[..., s:]  # left(x) = right(x - s)
    out = warp(right, torch.full((1, 1, 6, 30 - s), float(s)), padding="border")
    torch.testing.assert_close(out[..., s:], left[..., s:], rtol=0, atol=1e-5)
    # Samples left of the image: border repeats column 0, zeros gives 0.
    torch.testing.assert_close(out[..., :s], right[..., :1].expand(-1, -1, -1, s), rtol=0, atol=1e-5)
    zeros = warp(right, torch.full((1, 1, 6, 30 - s), float(s)), padding="zeros")
    assert torch.all(zeros[..., :s].abs() < 1e-6)


def test_warp_by_zero_is_identity():
    x = rand(2, 3, 5, 9, dtype=torch.float32, seed=19)
    for padding in ("border", "zeros"):
        torch.testing.assert_close(warp(x, torch.zeros(2, 1, 5, 9), padding), x, rtol=0, atol=1e-6)


@pytest.mark.parametrize("padding", ["border", "zeros"])
def test_warp_gradcheck(padding):
    x = rand(1, 2, 3, 5, seed=20).requires_grad_()
    disp = fractional(rand(1, 1, 3, 5, seed=21) * 2 + 1).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, d: warp(a, d, padding), (x, disp))


def test_warp_rejects_bad_input():
    x = torch.zeros(1, 3, 4, 5)
    with pytest.raises(ValueError, match="padding"):
        warp(x, torch.zeros(1, 1, 4, 5), padding="reflection")
    with pytest.raises(ValueError, match=r"\(1, 1, 4, 5\)"):
        warp(x, torch.zeros(1, 1, 4, 6))
    with pytest.raises(ValueError, match=r"\(1, 1, 4, 5\)"):
        warp(x, torch.zeros(1, 2, 4, 5))
    with pytest.raises(ValueError, match=r"\(1, 1, 4, 5\)"):
        warp(x, torch.zeros(1, 4, 5))
    with pytest.raises(ValueError, match="B, C, H, W"):
        warp(torch.zeros(3, 4, 5), torch.zeros(1, 1, 4, 5))


# ---------------------------------------------------------------------------------------------------------------
# deformable convolution
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "B,Cin,Cout,H,W,K,padding,dilation",
    [(2, 2, 3, 4, 5, 3, 1, 1), (1, 3, 2, 5, 4, 3, 2, 2), (1, 2, 2, 5, 6, 3, 0, 1), (1, 1, 2, 1, 4, 3, 1, 1)],
)
def test_deform_conv2d_matches_reference(B, Cin, Cout, H, W, K, padding, dilation):
    Ho, Wo = H + 2 * padding - dilation * (K - 1), W + 2 * padding - dilation * (K - 1)
    x = rand(B, Cin, H, W, seed=22)
    offset = rand(B, 2 * K * K, Ho, Wo, seed=23) * 1.5  # reaches outside the image too
    weight = rand(Cout, Cin, K, K, seed=24)
    bias = rand(Cout, seed=25)
    out = deform_conv2d(x, offset, weight, padding=padding, dilation=dilation, bias=bias)
    expected = ref_deform(x, offset, weight, bias, padding=padding, dilation=dilation)
    torch.testing.assert_close(out, expected, rtol=1e-9, atol=1e-9)


def test_deform_conv2d_with_zero_offsets_is_a_plain_convolution():
    x = rand(2, 4, 7, 9, dtype=torch.float32, seed=26)
    weight = rand(5, 4, 3, 3, dtype=torch.float32, seed=27)
    for padding, dilation in ((1, 1), (2, 2)):
        Ho, Wo = 7 + 2 * padding - 2 * dilation, 9 + 2 * padding - 2 * dilation
        out = deform_conv2d(x, torch.zeros(2, 18, Ho, Wo), weight, padding=padding, dilation=dilation)
        expected = F.conv2d(x, weight, padding=padding, dilation=dilation)
        torch.testing.assert_close(out, expected, rtol=1e-4, atol=1e-4)


def test_deform_identity_with_disparity_offsets_equals_zero_padded_warp():
    C = 4
    x = rand(2, C, 6, 11, dtype=torch.float32, seed=28)
    disp = rand(2, 1, 6, 11, dtype=torch.float32, seed=29).abs() * 4  # fractional, some samples off the left edge
    layer = DeformConv2d(C, C, 3, padding=1)
    with torch.no_grad():
        layer.weight.zero_()
        for c in range(C):
            layer.weight[c, c, 1, 1] = 1.0
    out = layer(x, disparity_offsets(disp, 3))
    torch.testing.assert_close(out, warp(x, disp, padding="zeros"), rtol=0, atol=1e-6)
    assert not torch.allclose(out, warp(x, disp, padding="border"), atol=1e-3)  # the edge really is zero-padded


def test_disparity_offsets_layout():
    disp = rand(2, 1, 3, 4, dtype=torch.float32, seed=30)
    off = disparity_offsets(disp, 3)
    assert off.shape == (2, 18, 3, 4)
    for k in range(9):
        assert torch.all(off[:, 2 * k] == 0)  # dy
        assert torch.equal(off[:, 2 * k + 1], -disp[:, 0])  # dx
    assert disparity_offsets(disp, 1).shape == (2, 2, 3, 4)
    with pytest.raises(ValueError, match="B, 1, H, W"):
        disparity_offsets(torch.zeros(2, 2, 3, 4))


def test_deform_conv2d_gradcheck():
    x = rand(1, 2, 3, 4, seed=31).requires_grad_()
    offset = fractional(rand(1, 18, 3, 4, seed=32)).requires_grad_()
    weight = rand(2, 2, 3, 3, seed=33).requires_grad_()
    bias = rand(2, seed=34).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, o, w, b: deform_conv2d(a, o, w, bias=b), (x, offset, weight, bias))


def test_deform_conv2d_module_parameters():
    layer = DeformConv2d(3, 5, 3, padding=1)
    assert layer.weight.shape == (5, 3, 3, 3) and layer.bias is None
    assert [n for n, _ in layer.named_parameters()] == ["weight"]
    assert torch.isfinite(layer.weight).all() and layer.weight.std() > 0
    with_bias = DeformConv2d(3, 5, 3, padding=1, bias=True)
    assert with_bias.bias.shape == (5,)
    x, off = rand(1, 3, 4, 4, dtype=torch.float32), rand(1, 18, 4, 4, dtype=torch.float32)
    torch.testing.assert_close(with_bias(x, off), deform_conv2d(x, off, with_bias.weight, bias=with_bias.bias))
    assert with_bias(x, off).shape == (1, 5, 4, 4)


def test_deform_conv2d_rejects_bad_input():
    x, w = torch.zeros(1, 2, 4, 5), torch.zeros(3, 2, 3, 3)
    with pytest.raises(ValueError, match=r"offset of shape \(1, 18, 4, 5\)"):
        deform_conv2d(x, torch.zeros(1, 18, 4, 4), w)
    with pytest.raises(ValueError, match=r"offset of shape \(1, 18, 4, 5\)"):
        deform_conv2d(x, torch.zeros(1, 9, 4, 5), w)
    with pytest.raises(ValueError, match="weight"):
        deform_conv2d(x, torch.zeros(1, 18, 4, 5), torch.zeros(3, 4, 3, 3))
    with pytest.raises(ValueError, match="expected x"):
        deform_conv2d(torch.zeros(2, 4, 5), torch.zeros(1, 18, 4, 5), w)
    with pytest.raises(ValueError, match="bias"):
        deform_conv2d(x, torch.zeros(1, 18, 4, 5), w, bias=torch.zeros(2))
    with pytest.raises(ValueError, match="dilation"):
        deform_conv2d(x, torch.zeros(1, 18, 4, 5), w, dilation=0)
