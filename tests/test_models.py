"""esnet.models: the authors' parameter counts, shapes, units, padding in predict, gradient flow, bad input."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from esnet.models import StereoOutput, auto_scale, build_model, predict
from esnet.models.blocks import IConv, cat_channels, upsample_to
from esnet.models.inference import AUTO_TARGET
from esnet.models.matching import FMM, MaskFMM

PAPER_PARAMS = {"fadnets": 71_982_720, "esnet": 71_988_768, "esnet_m": 72_268_487}


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


@pytest.mark.parametrize("name", sorted(PAPER_PARAMS))
def test_parameter_counts_equal_the_authors(name):
    assert n_params(build_model(name)) == PAPER_PARAMS[name]


@pytest.mark.parametrize("name", sorted(PAPER_PARAMS))
def test_output_shapes_and_types(name):
    torch.manual_seed(0)
    model = build_model(name, width=0.125)
    left, right = torch.randn(2, 3, 128, 192), torch.randn(2, 3, 128, 192)
    out = model(left, right)
    assert len(out.disparities) == 7
    for s, d in enumerate(out.disparities):
        assert d.shape == (2, 1, 128 >> s, 192 >> s)
    assert (out.disparity >= 0).all()  # only pr0 passes through the final ReLU
    if name == "esnet_m":
        assert [m.shape for m in out.mask_logits] == [(2, 1, 128 >> s, 192 >> s) for s in range(3)]
    else:
        assert out.mask_logits is None


def test_width_scales_channels_but_not_the_correlation():
    small = build_model("esnet", width=0.25)
    assert small.encoder.conv1[0].out_channels == 16
    assert small.encoder.conv3_1.conv1.in_channels == 40 + 8  # 40 displacements + redir(32 * 0.25)
    assert n_params(small) < PAPER_PARAMS["esnet"] / 10


def test_iconv_equals_the_transposed_convolution_it_replaces():
    torch.manual_seed(0)
    iconv = IConv(7, 5)
    nn.init.normal_(iconv.bias)
    ref = nn.ConvTranspose2d(7, 5, 3, 1, 1)
    ref.load_state_dict(iconv.state_dict())
    assert iconv.state_dict()["weight"].shape == (7, 5, 3, 3)  # ConvTranspose2d layout: state dicts unchanged
    back = IConv(7, 5)
    back.load_state_dict(ref.state_dict())
    torch.testing.assert_close(back.weight, iconv.weight)
    x = torch.randn(2, 7, 9, 11, dtype=torch.float64)
    torch.testing.assert_close(iconv.double()(x), ref.double()(x))


def shifted_pair(shift: int, channels=4, h=8, w=24):
    """Features where right(x) = left(x + shift): the true disparity is `shift` pixels at this scale."""
    torch.manual_seed(1)
    base = torch.randn(1, channels, h, w + shift)
    return base[..., :w], base[..., shift:]


@pytest.mark.parametrize("scale", [0, 1, 2])
def test_fmm_reads_coarse_disparity_in_full_resolution_pixels(scale):
    # A coarse prediction of shift * 2^s full-res pixels is a shift of `shift` pixels at scale s.
    shift = 3
    fl, fr = shifted_pair(shift)
    coarse = torch.full((1, 1, 4, 12), float(shift * 2**scale))
    out = FMM(scale)(fl, fr, coarse)
    interior = (..., slice(shift + 2, -2))
    assert out[:, 5][interior].abs().max() < 1e-5  # L2 distance to the warped features is zero
    centre = out[:, 2][interior]
    assert (centre > out[:, 0][interior]).float().mean() > 0.9  # d = 0 after warping matches best


def test_mask_fmm_warps_with_full_resolution_disparity():
    torch.manual_seed(0)
    m = MaskFMM(scale=2, coarse_channels=8, channels=4, conv2_channels=4, feat=4)
    with torch.no_grad():
        # Identity deformable weights and no trade-off term: warped = leaky(fr(x - d) * sigmoid(mask)).
        m.deform.weight.zero_()
        for c in range(4):
            m.deform.weight[c, c, 1, 1] = 1.0
        m.mu.weight.zero_()
        m.mu.bias.zero_()
    shift = 2
    fl, fr = shifted_pair(shift)
    fl, fr = fl.abs(), fr.abs()  # non-negative so LeakyReLU is the identity
    coarse = torch.full((1, 1, 4, 12), float(shift * 4))
    mask = torch.full((1, 1, 4, 12), 20.0)  # sigmoid ~ 1: nothing masked
    corr, mask_up = m(fl, fr, torch.randn(1, 8, 4, 12), coarse, mask)
    expected = (fl * fl).mean(1)
    torch.testing.assert_close(corr[:, 2, :, shift + 2 : -2], expected[..., shift + 2 : -2], atol=1e-4, rtol=1e-4)
    assert mask_up.shape == (1, 1, 8, 24)


@pytest.mark.parametrize("scale", [1, 0])
def test_mask_fmm_projects_before_upsampling_without_changing_the_function(scale):
    """features() = relu(adapt(upsample(conv2))), the authors' order, computed as relu(upsample(adapt(conv2)))."""
    torch.manual_seed(0)
    m = MaskFMM(scale=scale, coarse_channels=8, channels=3, conv2_channels=16, feat=4).double()
    nn.init.normal_(m.adapt.bias)  # a non-zero bias: it must pass through the resize unchanged
    conv2 = torch.randn(2, 16, 5, 7, dtype=torch.float64)
    like = torch.empty(2, 4, 5 * 2 ** (2 - scale), 7 * 2 ** (2 - scale), dtype=torch.float64)
    reference = torch.relu(m.adapt(upsample_to(conv2, like)))
    torch.testing.assert_close(m.features(conv2, like), reference)


@pytest.mark.parametrize("name", sorted(PAPER_PARAMS))
def test_gradients_reach_every_parameter(name):
    torch.manual_seed(0)
    model = build_model(name, width=0.125)
    out = model(torch.randn(1, 3, 128, 128), torch.randn(1, 3, 128, 128))
    loss = sum(d.mean() for d in out.disparities)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"no gradient reaches {missing}"


def test_mask_logits_receive_gradient_through_the_disparity_only():
    # The mask has no loss of its own: its head learns only through its effect on pr0.
    torch.manual_seed(0)
    model = build_model("esnet_m", width=0.125)
    out = model(torch.randn(1, 3, 64, 128), torch.randn(1, 3, 64, 128))
    out.disparity.mean().backward()
    mask_rows = [head.weight.grad[1] for head in (model.pred[2], model.pred[3], model.pred[4])]  # s = 3, 2, 1
    assert all(g.abs().sum() > 0 for g in mask_rows)


@pytest.mark.parametrize("name", sorted(PAPER_PARAMS))
@pytest.mark.parametrize("size", [(375, 1242), (500, 741)])
def test_predict_pads_and_crops_odd_sizes(name, size):
    torch.manual_seed(0)
    model = build_model(name, width=0.0625).train()
    h, w = size
    left, right = torch.randn(1, 3, h, w), torch.randn(1, 3, h, w)
    pred = predict(model, left, right)
    assert pred.disparity.shape == (1, 1, h, w)
    assert model.training  # restored
    if name == "esnet_m":
        assert pred.visibility.shape == (1, 1, h, w)
        assert ((pred.visibility >= 0) & (pred.visibility <= 1)).all()
    else:
        assert pred.visibility is None
    # The crop keeps the top-left window: equal to running the padded input by hand.
    padded = [torch.nn.functional.pad(x, (0, -w % 64, 0, -h % 64), mode="replicate") for x in (left, right)]
    with torch.no_grad():
        full = model.eval()(*padded).disparity
    torch.testing.assert_close(pred.disparity, full[..., :h, :w])


def test_bad_input_raises_value_error_saying_what_was_expected():
    model = build_model("esnet", width=0.125)
    with pytest.raises(ValueError, match="unknown model 'esnet2'.*fadnets, esnet, esnet_m"):
        build_model("esnet2")
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model(torch.randn(1, 1, 64, 64), torch.randn(1, 1, 64, 64))
    with pytest.raises(ValueError, match="shape of left"):
        model(torch.randn(1, 3, 64, 64), torch.randn(1, 3, 64, 128))
    with pytest.raises(ValueError, match="multiples of 64.*predict"):
        model(torch.randn(1, 3, 60, 64), torch.randn(1, 3, 60, 64))
    with pytest.raises(ValueError, match="shape of left"):
        predict(model, torch.randn(1, 3, 50, 70), torch.randn(1, 3, 50, 71))


def test_fmm_gradient_is_finite_where_features_match_exactly():
    # ReLU features are often exactly equal (both 0): the L2 channel must not send inf/NaN back (it once did).
    fl = torch.zeros(1, 4, 8, 16, requires_grad=True)
    fr = torch.zeros(1, 4, 8, 16, requires_grad=True)
    FMM(1)(fl, fr, torch.zeros(1, 1, 4, 8)).sum().backward()
    assert torch.isfinite(fl.grad).all() and torch.isfinite(fr.grad).all()


def test_cat_channels_equals_torch_cat_for_any_layouts_values_and_gradients():
    torch.manual_seed(0)
    nhwc = torch.channels_last
    parts = [
        torch.randn(2, 4, 3, 5).contiguous(memory_format=nhwc),
        torch.randn(2, 1, 3, 5),
        torch.randn(2, 3, 3, 5),  # NCHW
        torch.randn(2, 2, 3, 5, dtype=torch.float64).contiguous(memory_format=nhwc),
    ]
    parts = [p.requires_grad_() for p in parts]
    out = cat_channels(parts)
    assert out.is_contiguous(memory_format=nhwc) and out.dtype == torch.float64
    expected = torch.cat(parts, dim=1)
    torch.testing.assert_close(out, expected)
    grad = torch.randn_like(expected)
    got = torch.autograd.grad(out, parts, grad)
    want = torch.autograd.grad(expected, parts, grad)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w)


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_channel_norm_equals_vector_norm_and_has_zero_gradient_at_zero(layout):
    from esnet.models.matching import channel_norm

    x = torch.randn(2, 3, 4, 5, dtype=torch.float64)
    x[0, :, 1, 2] = 0  # e.g. an image matched by itself: the FMM's distance is 0 there
    x = x.contiguous(memory_format=layout).requires_grad_()
    ref = x.detach().clone().requires_grad_()
    out, want = channel_norm(x), torch.linalg.vector_norm(ref, dim=1, keepdim=True)
    torch.testing.assert_close(out, want)
    grad = torch.randn_like(want)
    (g,) = torch.autograd.grad(out, x, grad)
    (gw,) = torch.autograd.grad(want, ref, grad)
    torch.testing.assert_close(g, gw)
    assert torch.all(g[0, :, 1, 2] == 0)


class _Camera(nn.Module):
    """A stand-in network that sees a plane whose disparity is `fraction` of the image width (a camera's disparity
    in pixels grows with its resolution) and reports `fraction * W` px, capped at `cap` like a network at the
    edge of its training range."""

    def __init__(self, fraction: float, reference: float, cap: float = 1e9) -> None:
        super().__init__()
        self.fraction, self.cap, self.reference_disparity = fraction, cap, reference
        self.widths: list[int] = []

    def forward(self, left, right):
        row = left[0, 0, 0]  # a ramp over the image, constant over predict's replicated padding
        width = int((row < row.max() - 1e-3).sum()) + 1
        self.widths.append(width)
        d = torch.full_like(left[:, :1], min(self.fraction * width, self.cap))
        return StereoOutput(disparities=[d] * 7)


def test_predict_at_a_scale_resizes_the_views_and_brings_the_disparity_back_in_input_pixels():
    torch.manual_seed(0)
    model = build_model("esnet", width=0.125).eval()
    left, right = torch.randn(1, 3, 128, 256), torch.randn(1, 3, 128, 256)
    half = predict(model, left, right, 0.5).disparity
    # Reference by hand: the model on views shrunk to 64x128, the answer enlarged and doubled.
    small = [
        F.interpolate(x, size=(64, 128), mode="bilinear", align_corners=False, antialias=True) for x in (left, right)
    ]
    ref = 2 * F.interpolate(model(*small).disparity, size=(128, 256), mode="bilinear", align_corners=False)
    assert half.shape == (1, 1, 128, 256) and torch.allclose(half, ref, atol=1e-5)
    assert torch.equal(predict(model, left, right, 1.0).disparity, predict(model, left, right).disparity)
    with pytest.raises(ValueError, match="factor in"):
        predict(model, left, right, 0.0)


def test_auto_scale_brings_a_wide_cameras_disparities_to_the_training_range():
    left = right = torch.arange(512.0).expand(1, 3, 128, 512)
    # 64 px at 512 wide, trained up to 32 / 0.65 (its disparities brought to 65 % of the range): half size
    wide = _Camera(fraction=1 / 8, reference=32 / AUTO_TARGET)
    assert auto_scale(wide, left, right) == pytest.approx(0.5)
    # A network that saturates at 40 px underestimates: the factor is refined pass by pass towards the same 0.5.
    capped = _Camera(fraction=1 / 8, reference=32 / AUTO_TARGET, cap=40)
    assert auto_scale(capped, left, right) == pytest.approx(0.5, rel=0.05) and len(capped.widths) > 2
    pred = predict(wide, left, right, "auto").disparity  # at half size, back in input pixels
    assert torch.allclose(pred, torch.full_like(pred, 64.0))
    like = _Camera(fraction=1 / 8, reference=56 / AUTO_TARGET)  # a camera like the training one's stays as it is
    assert auto_scale(like, left, right) == 1.0
    with pytest.raises(ValueError, match="does not record"):
        auto_scale(_Camera(1 / 8, None), left, right)
