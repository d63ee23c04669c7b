"""esnet.refine: the box mean, the colour guided filter, the guided weighted median, the row warp and the windowed
ZNCC, each against a slow per-pixel reference written here from the definitions; then what a user relies on
(blurred outlines come back sharp, a slanted surface stays where it is, the local match finds the true disparity
of a textured road within its radius whatever the cameras' gains) and the `refine` / `match` options of the
evaluate stage and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from esnet.refine import box_mean, guided_filter, local_match, shift_rows, weighted_median, zncc
from esnet.sgm import guided_sgm


def slow_box(x: np.ndarray, r: int) -> np.ndarray:
    out = np.zeros_like(x)
    h, w = x.shape[-2:]
    for i in range(h):
        for j in range(w):
            out[..., i, j] = x[..., max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1].mean((-1, -2))
    return out


def slow_guided(image: np.ndarray, p: np.ndarray, r: int, eps: float) -> np.ndarray:
    """He et al., eq. (5)-(8): per window (clipped to the image) the least-squares affine map from the colour to p,
    then each pixel averages the maps of the windows that hold it. image (3, H, W), p (H, W), float64."""
    _, h, w = image.shape
    a, b = np.zeros((3, h, w)), np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            win = (slice(max(0, i - r), i + r + 1), slice(max(0, j - r), j + r + 1))
            colours = image[(slice(None), *win)].reshape(3, -1)
            values = p[win].ravel()
            mu, mean_p = colours.mean(1), values.mean()
            sigma = (colours - mu[:, None]) @ (colours - mu[:, None]).T / colours.shape[1]
            cov = (colours - mu[:, None]) @ (values - mean_p) / colours.shape[1]
            a[:, i, j] = np.linalg.solve(sigma + eps * np.eye(3), cov)
            b[i, j] = mean_p - a[:, i, j] @ mu
    return (slow_box(a, r) * image).sum(0) + slow_box(b, r)


def test_box_mean_averages_the_window_clipped_to_the_image():
    x = torch.rand(2, 3, 11, 14, dtype=torch.float64)
    for r in (1, 3, 20):
        assert torch.allclose(box_mean(x, r), torch.from_numpy(slow_box(x.numpy(), r)), atol=1e-12)


def test_guided_filter_is_he_et_al_s_windowed_least_squares():
    g = torch.Generator().manual_seed(0)
    image, p = torch.rand(3, 9, 12, generator=g), torch.rand(2, 9, 12, generator=g)
    ours = guided_filter(image, p, 2, 1e-2)
    for k in range(2):
        ref = slow_guided(image.double().numpy(), p[k].double().numpy(), 2, 1e-2)
        assert np.abs(ours[k].numpy() - ref).max() < 1e-4


def slow_weighted_median(d: np.ndarray, image: np.ndarray, r: int, eps: float) -> np.ndarray:
    """The exact weighted median under the guided filter's kernel: the weight of pixel j at pixel i is the filter's
    response at i to a unit impulse at j; the median is the smallest value whose cumulative weight (clipped to
    [0, 1] and made non-decreasing, as the weights can be negative) reaches half."""
    h, w = d.shape
    kernel = np.stack([slow_guided(image, np.eye(h * w)[n].reshape(h, w), r, eps).ravel() for n in range(h * w)], 1)
    values = np.unique(d)
    below = d.ravel()[None, :] <= values[:, None]  # (values, pixels)
    out = np.empty(h * w)
    for i in range(h * w):
        cdf = np.maximum.accumulate(np.clip(below @ kernel[i], 0, 1))
        out[i] = values[np.argmax(cdf >= 0.5)]
    return out.reshape(h, w)


def test_weighted_median_is_the_exact_weighted_median_within_one_level_below():
    """With the map's values on the levels (integers 0..11, 12 levels), the level found is the exact median; the
    answer is interpolated from the level below it, so it lies within one level below the exact median."""
    g = torch.Generator().manual_seed(1)
    image = torch.rand(3, 7, 9, generator=g)
    d = torch.randint(0, 12, (7, 9), generator=g).float()
    d[0, 0], d[0, 1] = 0, 11
    exact = slow_weighted_median(d.numpy(), image.double().numpy(), 2, 1e-2)
    ours = weighted_median(d, image, 2, 1e-2, levels=12).numpy()
    assert (ours <= exact + 1e-4).all() and (ours > exact - 1 - 1e-4).all()


def edge_scene(h: int = 40, w: int = 80):
    """A near square (disparity 30) on a far background (10), each its own colour with a little texture, and a
    prediction blurred across the outline as a small network's is."""
    g = np.random.default_rng(0)
    truth = np.full((h, w), 10.0, np.float32)
    truth[10:30, 25:55] = 30.0
    image = np.where(truth[..., None] > 20, [0.8, 0.3, 0.2], [0.2, 0.4, 0.7]) + g.normal(0, 0.02, (h, w, 3))
    blurred = truth.copy()
    for axis in (0, 1):  # a 9-px moving average each way: a 4-px ramp on both sides of every edge
        blurred = np.apply_along_axis(
            lambda v: np.convolve(np.pad(v, 4, "edge"), np.ones(9) / 9, "valid"), axis, blurred
        )
    return truth, blurred.astype(np.float32), np.clip(image, 0, 1).astype(np.float32)


def test_a_blurred_outline_comes_back_sharper():
    """Radius 7 over a band 8 px wide: the error halves and a third of the 2-px outliers go; the rest need a window
    wider than twice the band (the pixels nearest the outline see as many blurred neighbours as sharp ones)."""
    truth, blurred, image = edge_scene()
    out = weighted_median(torch.from_numpy(blurred), torch.from_numpy(image), radius=7).numpy()
    before, after = np.abs(blurred - truth), np.abs(out - truth)
    assert after.mean() < before.mean() / 1.8, (before.mean(), after.mean())
    assert (after > 2).mean() < 0.75 * (before > 2).mean()
    assert out.shape == truth.shape and out.dtype == np.float32


def test_a_slanted_surface_keeps_its_disparities_on_average():
    h, w = 48, 64
    ramp = np.tile(np.linspace(5, 40, h, dtype=np.float32)[:, None], (1, w))  # a road: 0.75 px per row
    image = np.random.default_rng(2).random((h, w, 3)).astype(np.float32)
    out = weighted_median(torch.from_numpy(ramp), torch.from_numpy(image), radius=7).numpy()
    error = np.abs(out - ramp)[8:-8, 8:-8]  # away from the borders, where a clipped window is one-sided
    assert error.mean() < 0.35  # colour noise makes the weights random: a median of a third of a row's slope


def test_the_fast_guided_filter_on_a_shrunk_guide_stays_close_to_the_full_one():
    """He and Sun's subsampling: on maps that vary over more than the subsampling step, the coefficients fitted on
    a guide shrunk 2 or 3 times give nearly the full filter's output, at the full size."""
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 48), torch.linspace(0, 1, 64), indexing="ij")
    image = torch.stack([xx, yy, (xx + yy) / 2]) * 0.8 + 0.1
    p = torch.stack([torch.sin(6 * xx) * torch.cos(4 * yy), (xx > 0.5).float()])
    full = guided_filter(image, p, 8, 1e-2)
    for s in (2, 3):
        fast = guided_filter(image, p, 8, 1e-2, subsample=s)
        assert fast.shape == full.shape and (fast - full).abs().mean() < 0.02, s


def test_wide_windows_subsample_and_still_sharpen():
    truth, blurred, image = edge_scene()
    d, guide = torch.from_numpy(blurred), torch.from_numpy(image)
    auto = weighted_median(d, guide, radius=12).numpy()  # subsample 3 by default
    full = weighted_median(d, guide, radius=12, subsample=1).numpy()
    before, error_auto, error_full = (np.abs(x - truth).mean() for x in (blurred, auto, full))
    assert error_full < before / 1.8 and error_auto <= 1.1 * error_full, (before, error_auto, error_full)


def test_weighted_median_rejects_an_image_of_another_size_and_keeps_a_constant_map():
    with pytest.raises(ValueError, match=r"is not the \(3, H, W\) or \(H, W, 3\)"):
        weighted_median(torch.zeros(10, 12), torch.zeros(3, 10, 11))
    flat = torch.full((10, 12), 7.5)
    assert torch.equal(weighted_median(flat, torch.rand(10, 12, 3)), flat)


def test_shift_rows_samples_the_right_view_along_its_row_as_np_interp_does():
    g = torch.Generator().manual_seed(3)
    image, d = torch.rand(5, 17, generator=g), torch.rand(5, 17, generator=g) * 8 - 1
    out, inside = shift_rows(image, d)
    for y in range(5):
        x = np.arange(17) - d[y].numpy()
        assert np.allclose(out[y].numpy(), np.interp(x, np.arange(17), image[y].numpy()), atol=1e-6)
        assert (inside[y].numpy() == ((x >= 0) & (x <= 16))).all()


def test_zncc_is_the_correlation_coefficient_of_each_clipped_window():
    g = torch.Generator().manual_seed(4)
    a = torch.rand(9, 11, generator=g, dtype=torch.float64)
    b = 0.5 * a + 0.5 * torch.rand(9, 11, generator=g, dtype=torch.float64)
    ours = zncc(a, b, 2).numpy()
    for i in range(9):
        for j in range(11):
            win = (slice(max(0, i - 2), i + 3), slice(max(0, j - 2), j + 3))
            ref = np.corrcoef(a.numpy()[win].ravel(), b.numpy()[win].ravel())[0, 1]
            assert abs(ours[i, j] - ref) < 1e-9
    assert torch.equal(zncc(torch.ones(6, 6), torch.rand(6, 6), 1), torch.zeros(6, 6))  # a flat window: 0


def road_pair(h: int = 48, w: int = 160):
    """A textured road seen by two cameras: disparity 6 + 0.5 px per row (a slant no fronto-parallel window
    fits), the right view each left row shifted by its disparity: rows of random values every 4 px, linearly
    interpolated, so a shifted row is exactly the texture at the shifted positions."""
    g = np.random.default_rng(5)
    knots = g.random((h, w // 4 + 40))
    texture = lambda u, y: np.interp(u, np.arange(knots.shape[1]) * 4 - 80, knots[y])  # noqa: E731
    truth = np.tile((6 + 0.5 * np.arange(h, dtype=np.float32))[:, None], (1, w))
    left = np.stack([texture(np.arange(w), y) for y in range(h)])
    right = np.stack([texture(np.arange(w) + truth[y, 0], y) for y in range(h)])
    return truth, torch.from_numpy(left).float(), torch.from_numpy(right).float()


def test_local_match_finds_a_slanted_road_within_its_radius_whatever_the_gain():
    """The prediction off by a smooth error of up to 3 px (1.2 px on average) comes back within a fifth of a pixel
    of the truth on average and half a pixel at the 95th percentile (away from the left border, where the match
    falls outside the right view), also when one camera is darker. The error left is the error's own variation
    inside a 7x7 window (up to 0.4 px per row here) and the parabola's sub-pixel bias (0.03 px on a perfect
    prediction)."""
    truth, left, right = road_pair()
    h, w = truth.shape
    error = 3 * np.sin(np.arange(w) / 9)[None] * np.cos(np.arange(h) / 7)[:, None]
    predicted = torch.from_numpy(truth + error.astype(np.float32))
    for r in (right, 0.6 * right + 0.25):
        out = local_match(predicted, left, r, radius=4).numpy()
        interior = np.s_[4:-4, 40:-4]
        left_over = np.abs(out - truth)[interior]
        assert left_over.mean() < 0.2 and np.percentile(left_over, 95) < 0.5, left_over.mean()
        assert np.abs(error[interior]).mean() > 1.1


def test_local_match_keeps_the_prediction_where_there_is_nothing_to_match():
    """Flat views, and views that match no offset (unrelated noise), leave the prediction as it is."""
    d = torch.full((20, 40), 5.0) + torch.rand(20, 40)
    assert torch.equal(local_match(d, torch.full((20, 40), 0.5), torch.full((20, 40), 0.5)), d)
    g = torch.Generator().manual_seed(6)
    left, right = torch.rand(20, 40, generator=g), torch.rand(20, 40, generator=g)
    kept = (local_match(d, left, right, min_zncc=0.9) == d).float().mean()
    assert kept > 0.95
    with pytest.raises(ValueError, match="is not the"):
        local_match(d, torch.rand(20, 41), right)


def test_local_match_never_makes_a_disparity_negative():
    """An untrained network answers about 0 everywhere; unrelated views then offer their best score at any offset,
    and a negative disparity would be no match at all (and cannot be written as KITTI's uint16 PNG)."""
    g = torch.Generator().manual_seed(7)
    near_zero = torch.rand(30, 50, generator=g) * 0.3
    out = local_match(near_zero, torch.rand(30, 50, generator=g), torch.rand(30, 50, generator=g), min_zncc=-1)
    assert out.min() >= 0 and not torch.equal(out, near_zero)


# ------------------------------------------------------------------------------------- the product's `refine`


def test_refine_is_part_of_an_evaluate_stage_key_only_when_set():
    from stages.kinds_config import EvaluateConfig

    plain = EvaluateConfig(data="sf:test").key_fields()
    assert "refine" not in plain and "match" not in plain
    assert EvaluateConfig(data="sf:test", refine=7).key_fields()["refine"] == 7
    assert EvaluateConfig(data="sf:test", refine=7, match=8).key_fields()["match"] == 8
    assert "passes" not in EvaluateConfig(data="sf:test", refine=7, passes=1).key_fields()
    assert EvaluateConfig(data="sf:test", match=8, passes=2).key_fields()["passes"] == 2
    for bad in ({"refine": -1}, {"match": 33}, {"refine": 7, "passes": 0}, {"match": 8, "passes": 5}):
        with pytest.raises(ValueError):
            EvaluateConfig(data="sf:test", **bad)
    with pytest.raises(ValueError, match="`passes` repeats the refinement: give `refine` or `match` too"):
        EvaluateConfig(data="sf:test", passes=2)


def test_a_second_pass_refines_the_first_pass_s_result():
    """`passes: 2` is the match and the median applied again to their own output, each at the radii divided by
    the prediction's factor, and it moves the map further than one pass."""
    from stages.evaluation import sharpen

    g = torch.Generator().manual_seed(3)
    texture = (torch.rand(48, 96, generator=g) * 255).to(torch.uint8)
    left = texture[:, :, None].expand(48, 96, 3).numpy().copy()
    right = torch.roll(texture, -5, dims=1)[:, :, None].expand(48, 96, 3).numpy().copy()  # true disparity 5
    guess = torch.full((48, 96), 2.0) + torch.rand(48, 96, generator=g)
    once = sharpen(guess, left, right, 3, 2, 0.5)
    twice = sharpen(guess, left, right, 3, 2, 0.5, passes=2)
    assert torch.equal(twice, sharpen(once, left, right, 3, 2, 0.5))
    inner = (slice(8, -8), slice(16, -16))
    assert (twice - 5).abs()[inner].mean() < (once - 5).abs()[inner].mean()


def test_evaluate_refine_filters_each_prediction_with_esnet_refine(tmp_path, kitti_small):
    """`orchestrate evaluate --refine`: the same pairs, each prediction through the filter (the saved files are
    esnet.refine's output on the unrefined ones), and different scores."""
    from click.testing import CliRunner

    from esnet.data import build_dataset, read_pfm
    from orchestrator.cli import main

    runner = CliRunner()
    data = f"kitti2015={kitti_small}:val"
    for name, options in (("0", ["--refine", "0"]), ("3", ["--refine", "3"]), ("m", ["--refine", "3", "--match", "4"])):
        pred = tmp_path / f"pred{name}"
        args = ["evaluate", "--method", "sgbm", "--data", data, "--max-pairs", "2", *options,
                "--save-predictions", str(pred), "--json", str(tmp_path / f"r{name}.json")]  # fmt: skip
        result = runner.invoke(main, args)
        assert result.exit_code == 0, result.output
    sample = build_dataset("kitti2015", kitti_small, "val")[0]
    raw, done, both = (read_pfm(tmp_path / f"pred{r}" / f"{sample['id']}.pfm") for r in ("0", "3", "m"))
    left, right = (torch.from_numpy(sample[v]).float() / 255 for v in ("left", "right"))
    expected = weighted_median(torch.from_numpy(raw), left, 3).numpy()
    assert np.allclose(done, expected, atol=1e-4) and not np.allclose(done, raw)
    matched = local_match(torch.from_numpy(raw), left, right, 4)
    assert np.allclose(both, weighted_median(matched, left, 3).numpy(), atol=1e-4) and not np.allclose(both, done)
    metrics = [json.loads((tmp_path / f"r{r}.json").read_text())["metrics"] for r in ("0", "3")]
    assert metrics[0]["count"] == metrics[1]["count"] and metrics[0]["epe"] != metrics[1]["epe"]
    bad = runner.invoke(main, ["evaluate", "--method", "sgbm", "--data", data, "--refine", "-2"])
    assert bad.exit_code == 2 and "Traceback" not in bad.output


def test_predict_refines_by_default_and_no_sgm_refine_0_gives_the_network_s_own_map(tmp_path, kitti_small):
    from click.testing import CliRunner

    from esnet.data import read_image, read_pfm
    from esnet.models import build_model, save_model
    from orchestrator.cli import main

    torch.manual_seed(0)
    ckpt = tmp_path / "m.pt"
    save_model(build_model("esnet", width=0.0625), ckpt, stage="t", seed=0, steps=0)
    left, right = (kitti_small / "training" / side / "000000_10.png" for side in ("image_2", "image_3"))
    runner = CliRunner()
    maps = {}
    for args in ([], ["--refine", "0", "--no-sgm"]):
        out = tmp_path / f"d{len(args)}.pfm"
        result = runner.invoke(main, ["predict", "--checkpoint", str(ckpt), str(left), str(right), "--out", str(out),
                                      "--scale", "1", *args])  # fmt: skip
        assert result.exit_code == 0, result.output
        maps[len(args)] = read_pfm(out)
    assert result.output.strip().endswith("(scale 1, refine 0, match 0, passes 1, sgm off)")
    views = [read_image(p) for p in (left, right)]
    # the default: semi-global matching around the network's map, then the median of radius 7
    matched = guided_sgm(torch.from_numpy(maps[3]), *views)[0]
    expected = weighted_median(matched, torch.from_numpy(views[0]).float() / 255, 7)
    assert np.allclose(maps[0], expected.numpy(), atol=1e-4) and not np.allclose(maps[0], maps[3], atol=0.5)
