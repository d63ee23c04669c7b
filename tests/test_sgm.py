"""esnet.sgm against slow references (census, costs, the path recurrence) and on views with a known answer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from esnet.sgm import SGMParams, aggregate, census, census_cost, guided_sgm


def _slow_census(g: np.ndarray, height: int, width: int) -> np.ndarray:
    h, w = g.shape
    out = np.zeros((h, w), np.uint64)
    for y in range(h):
        for x in range(w):
            code = 0
            for dy in range(-(height // 2), height // 2 + 1):
                for dx in range(-(width // 2), width // 2 + 1):
                    if dy == 0 and dx == 0:
                        continue
                    yy, xx = min(max(y + dy, 0), h - 1), min(max(x + dx, 0), w - 1)
                    code = (code << 1) | int(g[yy, xx] < g[y, x])
            out[y, x] = code
    return out


def test_census_matches_a_loop_over_the_window():
    g = np.random.default_rng(0).integers(0, 8, (9, 11)).astype(np.float32)  # ties: equal is not darker
    for height, width in ((3, 3), (7, 9)):
        np.testing.assert_array_equal(census(g, height, width), _slow_census(g, height, width))
    with pytest.raises(ValueError, match="at most 64"):
        census(g, 9, 9)


def test_census_cost_is_the_hamming_distance_to_the_shifted_pixel():
    rng = np.random.default_rng(1)
    a, b = (rng.integers(0, 2**62, (4, 7), dtype=np.int64).astype(np.uint64) for _ in range(2))
    cost = census_cost(a, b, 5)
    for y in range(4):
        for x in range(7):
            for d in range(5):
                if x - d >= 0:
                    assert cost[y, x, d] == bin(int(a[y, x]) ^ int(b[y, x - d])).count("1")
    # where the match would fall outside the right view: that disparity's mean cost over the row's other pixels
    assert cost[2, 1, 3] == pytest.approx(cost[2, 3:, 3].mean())


def _slow_aggregate(cost: np.ndarray, grey: np.ndarray, p: SGMParams) -> np.ndarray:
    """Hirschmueller's recurrence written out pixel by pixel for the 8 directions."""
    h, w, n = cost.shape
    total = np.zeros_like(cost, dtype=np.float64)
    for ry, rx in ((1, -1), (1, 0), (1, 1), (-1, -1), (-1, 0), (-1, 1), (0, 1), (0, -1)):
        L = np.zeros_like(total)
        ys = range(h) if ry >= 0 else range(h - 1, -1, -1)
        xs = range(w) if rx >= 0 else range(w - 1, -1, -1)
        order = [(y, x) for y in ys for x in xs] if ry else [(y, x) for x in xs for y in ys]
        for y, x in order:
            py, px = y - ry, x - rx
            if not (0 <= py < h and 0 <= px < w):
                L[y, x] = cost[y, x]
                continue
            prev = L[py, px]
            low = prev.min()
            p2 = max(p.p1, p.p2 / (1 + abs(grey[y, x] - grey[py, px]) / p.edge))
            for d in range(n):
                cands = [prev[d], low + p2]
                cands += [prev[d - 1] + p.p1] if d > 0 else []
                cands += [prev[d + 1] + p.p1] if d < n - 1 else []
                L[y, x, d] = cost[y, x, d] + min(cands) - low
        total += L
    return total


def test_aggregation_matches_the_recurrence_written_out():
    rng = np.random.default_rng(2)
    cost = rng.uniform(0, 30, (5, 6, 4)).astype(np.float32)
    grey = rng.uniform(0, 255, (5, 6)).astype(np.float32)
    p = SGMParams(p1=3.0, p2=20.0, edge=40.0)
    got = aggregate(torch.from_numpy(cost), torch.from_numpy(grey), p).numpy()
    np.testing.assert_allclose(got, _slow_aggregate(cost, grey, p), rtol=1e-5, atol=1e-3)


def _views(disparity: np.ndarray, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A textured right view and the left view it makes under ``disparity`` (left x sees right x - d)."""
    h, w = disparity.shape
    right = np.random.default_rng(seed).uniform(0, 255, (h, w + 64, 3)).astype(np.float32)
    xs = np.arange(w)[None, :] - disparity + 64
    left = np.stack([np.stack([np.interp(xs[y], np.arange(w + 64), right[y, :, c]) for c in range(3)], -1)
                     for y in range(h)])  # fmt: skip
    return left.astype(np.uint8), right[:, 64:].astype(np.uint8)


def test_a_prior_some_pixels_off_is_pulled_to_the_views_match():
    truth = np.full((40, 80), 12.0)
    truth[:, 40:] = 20.0
    left, right = _views(truth)
    prior = torch.from_numpy(truth + 3.0).float()  # the network three pixels off everywhere
    d, valid = guided_sgm(prior, left, right)
    region = np.broadcast_to(np.arange(80)[None, :] >= 24, truth.shape)
    inside = valid.numpy() & region
    assert inside[region].mean() > 0.8  # the rest: the 8 columns either side of the jump that two pixels match
    assert np.abs(d.numpy() - truth)[inside].mean() < 0.3
    # left of the band where the right view holds no match: the first reliable match to the right
    assert not valid[:, :8].any()
    assert np.abs(d[:, :8].numpy() - 12.0).max() < 0.5
    # the background left of the jump that the foreground hides in the right view: the background to its left
    occluded = ~valid.numpy() & region & (np.arange(80)[None, :] < 40)
    assert occluded.any() and np.abs(d.numpy() - truth)[occluded].max() < 0.5


def test_flat_views_leave_the_prior_as_it_was():
    flat = np.full((30, 60, 3), 128, np.uint8)
    prior = torch.linspace(0, 9, 60).repeat(30, 1)
    d, valid = guided_sgm(prior, flat, flat)
    assert not valid.any()
    assert torch.equal(d, prior)


def test_an_evaluate_stage_keys_sgm_only_when_it_is_on():
    from stages.kinds_config import EvaluateConfig

    base = {"data": "k:train", "refine": 7}
    off, on = (EvaluateConfig.model_validate({**base, "sgm": v}).key_fields() for v in (False, True))
    assert "sgm" not in off and off == EvaluateConfig.model_validate(base).key_fields()  # keys from before `sgm`
    assert on["sgm"] is True


def test_after_the_sgm_the_median_works_in_the_pair_s_own_px():
    from esnet.refine import weighted_median
    from stages.evaluation import sharpen

    truth = np.full((40, 80), 12.0)
    truth[:, 40:] = 20.0
    left, right = _views(truth)
    prior = torch.from_numpy(truth + 1.0).float()
    guide = torch.from_numpy(left).float() / 255
    matched = guided_sgm(prior, left, right)[0]
    # predicted at half size: without the SGM the radius would be 3 / 0.5 = 6 px of the pair
    got = sharpen(prior, left, right, 3, scale=0.5, sgm=True)
    assert torch.allclose(got, weighted_median(matched, guide, 3), atol=1e-5)
    assert not torch.allclose(got, weighted_median(matched, guide, 6), atol=1e-3)
