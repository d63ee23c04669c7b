"""The models run channels_last: every op must give the NCHW result (values and gradients) on NHWC inputs."""

import pytest
import torch

from esnet.ops import correlation, deform_conv2d, disparity_offsets, local_correlation, warp


def nhwc(x):
    return x.contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize("channels", [1, 3, 16])
@pytest.mark.parametrize("radius", [1, 2])
def test_local_correlation_nhwc_equals_nchw(channels, radius):
    torch.manual_seed(0)
    left, right = (
        torch.randn(2, channels, 5, 9, dtype=torch.float64),
        torch.randn(2, channels, 5, 9, dtype=torch.float64),
    )
    torch.testing.assert_close(
        local_correlation(nhwc(left), nhwc(right), radius), local_correlation(left, right, radius)
    )
    a, b = nhwc(left).requires_grad_(), nhwc(right).requires_grad_()
    assert torch.autograd.gradcheck(lambda x, y: local_correlation(x, y, radius), (a, b))


def test_correlation_warp_and_deform_nhwc_equal_nchw():
    torch.manual_seed(0)
    left, right = torch.randn(1, 8, 6, 20), torch.randn(1, 8, 6, 20)
    torch.testing.assert_close(correlation(nhwc(left), nhwc(right), 6), correlation(left, right, 6))
    disp = torch.rand(1, 1, 6, 20) * 5
    torch.testing.assert_close(warp(nhwc(left), disp), warp(left, disp))
    # It keeps the layout it was given: the FMM multiplies the warped map with channels_last features.
    assert warp(nhwc(left), disp).is_contiguous(memory_format=torch.channels_last)
    assert warp(left, disp).is_contiguous()
    weight = torch.randn(8, 8, 3, 3)
    offsets = disparity_offsets(disp)
    torch.testing.assert_close(
        deform_conv2d(nhwc(left), offsets, nhwc(weight)), deform_conv2d(left, offsets, weight), atol=1e-5, rtol=1e-5
    )


@pytest.mark.parametrize("kernel", [1, 3, 5])
def test_disparity_deform_conv2d_equals_the_generic_deformable_conv(kernel):
    """ESNet-M's warp: a plain conv + 1-D interpolation must equal deform_conv2d with offsets (0, -d) for every
    tap, values and gradients, including disparities that leave the image on either side."""
    from esnet.ops import disparity_deform_conv2d

    torch.manual_seed(kernel)
    x = torch.randn(2, 5, 6, 11, dtype=torch.float64)
    disp = torch.rand(2, 1, 6, 11, dtype=torch.float64) * 16 - 3
    weight = torch.randn(4, 5, kernel, kernel, dtype=torch.float64)
    reference = deform_conv2d(x, disparity_offsets(disp, kernel), weight, padding=kernel // 2)
    torch.testing.assert_close(disparity_deform_conv2d(x, disp, weight), reference)
    torch.testing.assert_close(disparity_deform_conv2d(nhwc(x), disp, nhwc(weight)), reference)
    args = (x.requires_grad_(), disp.requires_grad_(), weight.requires_grad_())
    assert torch.autograd.gradcheck(disparity_deform_conv2d, args)


@pytest.mark.parametrize("padding", ["border", "zeros"])
def test_warp_of_wide_nhwc_maps_by_row_gathers_equals_grid_sampling(padding):
    """From 16 channels on, channels_last maps are warped by whole-pixel gathers instead of grid_sample: the same
    values (whole-pixel disparities too) and gradients, for disparities that leave the image on either side."""
    torch.manual_seed(1)
    x = torch.randn(2, 16, 4, 9, dtype=torch.float64)
    disp = torch.rand(2, 1, 4, 9, dtype=torch.float64) * 14 - 3
    whole = disp.round()
    for d in (disp, whole):
        out = warp(nhwc(x), d, padding)
        assert out.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(out, warp(x, d, padding))
    args = (nhwc(x).requires_grad_(), disp.requires_grad_())
    assert torch.autograd.gradcheck(lambda a, d: warp(a, d, padding), args)


def test_disparity_deform_conv2d_wide_nhwc_equals_the_generic_deformable_conv():
    from esnet.ops import disparity_deform_conv2d

    torch.manual_seed(2)
    x = torch.randn(1, 16, 5, 10, dtype=torch.float64)
    disp = torch.rand(1, 1, 5, 10, dtype=torch.float64) * 16 - 3
    weight = torch.randn(16, 16, 3, 3, dtype=torch.float64)
    reference = deform_conv2d(x, disparity_offsets(disp, 3), weight, padding=1)
    out = disparity_deform_conv2d(nhwc(x), disp, nhwc(weight))
    assert out.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(out, reference)
    args = (nhwc(x).requires_grad_(), disp.requires_grad_(), nhwc(weight).requires_grad_())
    assert torch.autograd.gradcheck(disparity_deform_conv2d, args)


def test_warp_of_wide_nhwc_bf16_maps_takes_fp32_disparities():
    torch.manual_seed(3)
    x = torch.randn(1, 16, 4, 9)
    disp = torch.rand(1, 1, 4, 9) * 6
    for padding in ("border", "zeros"):
        out = warp(nhwc(x).bfloat16(), disp, padding)
        assert out.dtype == torch.bfloat16
        torch.testing.assert_close(out.float(), warp(x, disp, padding), atol=0.05, rtol=0.02)
