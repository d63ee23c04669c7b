"""DisparityMetrics and occlusion_mask_quality against hand-computed numbers."""

import itertools

import numpy as np
import pytest
import torch

from esnet.metrics import DisparityMetrics, occlusion_mask_quality


def test_single_image_hand_computed():
    gt = np.array([[10.0, 20.0], [50.0, 100.0]])
    # errors: 0.5, 1.5, 4 (gt 50 -> 5% is 2.5 -> outlier), 4 (gt 100 -> 5% is 5 -> NOT an outlier)
    pred = gt + np.array([[0.5, -1.5], [4.0, -4.0]])
    m = DisparityMetrics()
    m.update(pred, gt)
    r = m.compute()
    assert r["epe"] == pytest.approx((0.5 + 1.5 + 4 + 4) / 4)
    assert r["d1_all"] == pytest.approx(25.0)  # only the gt-50 pixel
    assert r["bad1"] == pytest.approx(75.0)
    assert r["bad2"] == pytest.approx(50.0)
    assert r["bad3"] == pytest.approx(50.0)
    assert r["count"] == 1 and r["pixels"] == 4
    assert "d1_fg" not in r and "d1_bg" not in r


def test_five_percent_rule_exact_boundaries():
    m = DisparityMetrics()
    m.update(np.array([[104.0]]), np.array([[100.0]]))
    assert m.compute()["d1_all"] == 0.0
    m.reset()
    m.update(np.array([[54.0]]), np.array([[50.0]]))
    assert m.compute()["d1_all"] == 100.0
    m.reset()
    # 3 px exactly is not "more than 3 px"
    m.update(np.array([[13.0]]), np.array([[10.0]]))
    assert m.compute()["d1_all"] == 0.0
    assert m.compute()["bad3"] == 0.0 and m.compute()["bad2"] == 100.0


def test_pooled_vs_per_image_mean_differ():
    m = DisparityMetrics()
    # image A: 1 valid pixel, an outlier (err 10 on gt 10); the 0 gt pixels are invalid by default
    m.update(np.array([[20.0, 5.0, 5.0, 5.0]]), np.array([[10.0, 0.0, 0.0, 0.0]]))
    # image B: 4 valid pixels, none an outlier
    m.update(np.full((2, 2), 10.0), np.full((2, 2), 10.0))
    r = m.compute()
    assert r["pixels"] == 5 and r["count"] == 2
    assert r["d1_all"] == pytest.approx(100.0 * 1 / 5)
    assert r["d1_all_per_image_mean"] == pytest.approx((100.0 + 0.0) / 2)
    assert r["epe"] == pytest.approx(10.0 / 5)
    assert r["epe_per_image_mean"] == pytest.approx((10.0 + 0.0) / 2)
    assert r["bad1_per_image_mean"] == pytest.approx(50.0)


def test_fg_bg_split_and_valid_mask():
    gt = np.array([[10.0, 10.0, 10.0], [10.0, 10.0, 10.0]])
    pred = np.array([[20.0, 10.0, 20.0], [10.0, 10.0, 99.0]])
    fg = np.array([[1, 1, 0], [0, 0, 0]], dtype=bool)
    valid = np.array([[1, 1, 1], [1, 1, 0]], dtype=bool)  # drop the last outlier
    m = DisparityMetrics()
    m.update(pred, gt, valid=valid, fg=fg)
    r = m.compute()
    assert r["pixels"] == 5
    assert r["d1_all"] == pytest.approx(40.0)
    assert r["d1_fg"] == pytest.approx(50.0)  # 1 of 2 fg pixels
    assert r["d1_bg"] == pytest.approx(100.0 / 3)  # 1 of 3 valid bg pixels


def test_no_valid_pixels_keys_absent():
    m = DisparityMetrics()
    r = m.compute()
    assert "epe" not in r and "d1_all" not in r and "epe_per_image_mean" not in r
    m.update(np.ones((2, 2)), np.zeros((2, 2)))
    r = m.compute()
    assert r["count"] == 1 and r["pixels"] == 0
    for k in ("epe", "d1_all", "bad1", "bad2", "bad3", "d1_fg", "d1_bg", "epe_per_image_mean"):
        assert k not in r
    # an image with no valid pixel does not drag the per-image mean down
    m.update(np.full((1, 2), 7.0), np.full((1, 2), 3.0))
    assert m.compute()["epe_per_image_mean"] == pytest.approx(4.0)


def test_nonfinite_gt_invalid_and_nonfinite_pred_is_outlier():
    gt = np.array([[10.0, np.nan, np.inf, 10.0]])
    pred = np.array([[10.0, 1.0, 1.0, np.nan]])
    m = DisparityMetrics()
    m.update(pred, gt, valid=np.ones((1, 4), dtype=bool))
    r = m.compute()
    assert r["pixels"] == 2
    assert r["d1_all"] == pytest.approx(50.0)
    assert np.isnan(r["epe"])


def test_numpy_and_torch_and_shapes_agree():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0, 80, size=(6, 7))
    gt[0, :3] = 0
    pred = gt + rng.normal(0, 4, size=gt.shape)
    fg = rng.random(gt.shape) > 0.5
    a, b, c = DisparityMetrics(), DisparityMetrics(), DisparityMetrics()
    a.update(pred, gt, fg=fg)
    b.update(
        torch.from_numpy(pred).float()[None, None],
        torch.from_numpy(gt).float()[None],
        fg=torch.from_numpy(fg),
    )
    c.update_batch(pred[None, None], gt[None, None], fg=fg[None, None])
    ra, rb, rc = a.compute(), b.compute(), c.compute()
    assert ra.keys() == rb.keys() == rc.keys()
    for k in ra:
        assert rb[k] == pytest.approx(ra[k], rel=1e-5, abs=1e-5)
        assert rc[k] == pytest.approx(ra[k])


def test_shape_mismatch_raises_naming_shapes():
    m = DisparityMetrics()
    with pytest.raises(ValueError, match=r"\(4, 5\).*\(4, 6\)"):
        m.update(np.zeros((4, 5)), np.zeros((4, 6)))
    with pytest.raises(ValueError, match="one image"):
        m.update(np.zeros((2, 1, 4, 5)), np.zeros((2, 1, 4, 5)))


def test_max_disp_filters_gt():
    m = DisparityMetrics(max_disp=192)
    m.update(np.array([[10.0, 0.0]]), np.array([[10.0, 200.0]]))
    r = m.compute()
    assert r["pixels"] == 1 and r["epe"] == 0.0


def test_merge_and_state_dict_equal_single_pass():
    rng = np.random.default_rng(1)
    imgs = [(rng.uniform(1, 60, (3, 4)), rng.uniform(1, 60, (3, 4)), rng.random((3, 4)) > 0.3) for _ in range(4)]
    full, r0, r1 = DisparityMetrics(), DisparityMetrics(), DisparityMetrics()
    for i, (p, g, f) in enumerate(imgs):
        full.update(p, g, fg=f)
        (r0 if i % 2 else r1).update(p, g, fg=f)
    merged = DisparityMetrics().merge(r0).merge(r1)
    loaded = DisparityMetrics()
    loaded.load_state_dict({k: r0.state_dict()[k] + r1.state_dict()[k] for k in r0.state_dict() if k != "max_disp"})
    for other in (merged, loaded):
        ro, rf = other.compute(), full.compute()
        assert ro.keys() == rf.keys()
        for k in rf:
            assert ro[k] == pytest.approx(rf[k])
    with pytest.raises(ValueError):
        DisparityMetrics(max_disp=192).merge(r0)


def _auc_brute(p, t):
    pos, neg = p[t], p[~t]
    s = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(pos, neg))
    return s / (len(pos) * len(neg))


def test_mask_auc_iou_hand_and_brute_force():
    prob = np.array([0.9, 0.8, 0.4, 0.4, 0.3, 0.1])
    truth = np.array([1, 0, 1, 0, 0, 0], dtype=bool)
    r = occlusion_mask_quality(prob, truth)
    # pos 0.9 beats all 4 negatives; pos 0.4 beats 0.3, 0.1, ties 0.4, loses to 0.8 -> (4 + 2.5) / 8
    assert r["mask_auc"] == pytest.approx(6.5 / 8)
    # predicted {0.9, 0.8}, truth {0.9, 0.4}: intersection 1, union 3
    assert r["mask_iou"] == pytest.approx(1 / 3)

    rng = np.random.default_rng(2)
    for _ in range(20):
        p = rng.integers(0, 4, size=12) / 4.0  # many ties
        t = rng.random(12) > 0.5
        if t.all() or not t.any():
            continue
        assert occlusion_mask_quality(torch.from_numpy(p), torch.from_numpy(t))["mask_auc"] == pytest.approx(
            _auc_brute(p, t)
        )


def test_mask_quality_valid_and_absent_keys():
    prob = np.array([[0.9, 0.1], [0.2, 0.7]])
    truth = np.array([[True, False], [False, False]])
    valid = np.array([[True, True], [True, False]])
    r = occlusion_mask_quality(prob, truth, valid=valid)
    assert r["mask_auc"] == 1.0 and r["mask_iou"] == 1.0
    r = occlusion_mask_quality(np.array([0.1, 0.2]), np.array([False, False]))
    assert r == {}
