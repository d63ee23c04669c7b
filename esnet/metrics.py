"""Disparity metrics with the KITTI stereo devkit definitions (DESIGN section 7).

All disparities are in pixels. Counts are pooled over all images, as the devkit does: a pooled rate is
``sum(outliers) / sum(valid pixels)`` over every image seen, so large images weigh more than small ones. The
per-image averages that many public repositories report instead are returned under names ending in
``_per_image_mean``.

Unlike the devkit we do not interpolate missing predictions: every valid ground-truth pixel is scored
against the prediction as given.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["D1_ABS_PX", "D1_REL", "BAD_THRESHOLDS_PX", "DisparityMetrics", "occlusion_mask_quality"]

# Devkit tau = [3, 0.05]: an outlier is wrong by more than 3 px AND by more than 5 % of the true disparity.
D1_ABS_PX = 3.0
D1_REL = 0.05
BAD_THRESHOLDS_PX = (1, 2, 3)

_INT_FIELDS = (
    "count",
    "pixels",
    "d1",
    "bad1",
    "bad2",
    "bad3",
    "fg_images",
    "fg_pixels",
    "fg_d1",
    "bg_pixels",
    "bg_d1",
    "scored_images",
)
_FLOAT_FIELDS = ("abs_err", "img_epe", "img_d1", "img_bad1", "img_bad2", "img_bad3")


def _to_numpy(x: Any) -> np.ndarray:
    """Torch tensor (any device, with or without grad) or array-like -> numpy array."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _as_image(x: Any, name: str) -> np.ndarray:
    """(H,W), (1,H,W) or (1,1,H,W) -> (H,W); anything else is rejected, so a batch is never flattened."""
    a = _to_numpy(x)
    orig = a.shape
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(
            f"{name} must be one image of shape (H,W), (1,H,W) or (1,1,H,W), got {orig}; "
            "use update_batch for (B,1,H,W) or (B,H,W)"
        )
    return a


class DisparityMetrics:
    """Accumulates EPE, D1 and bad-N px over images; ``compute()`` returns the pooled numbers.

    ``max_disp``: if given, a pixel is scored only when additionally ``gt < max_disp`` (px). The default
    ``None`` keeps the devkit behaviour of scoring every valid pixel.

    Keys of ``compute()`` (rates in percent, ``epe`` in px):
      ``epe, d1_all, bad1, bad2, bad3`` pooled over all valid pixels of all images;
      ``d1_fg, d1_bg`` pooled over the images that were given an ``fg`` mask;
      ``epe_per_image_mean, d1_all_per_image_mean, bad{1,2,3}_per_image_mean``: mean of the per-image value
      over images that had at least one valid pixel;
      ``count`` (images seen), ``pixels`` (valid pixels scored).
    A key whose denominator is zero (no valid pixel, no fg mask, no fg or bg pixel) is absent, never 0 or NaN.

    A non-finite prediction at a valid pixel makes ``epe`` NaN and counts as an outlier for every rate: a
    broken prediction should not look good.
    """

    def __init__(self, max_disp: float | None = None) -> None:
        self.max_disp = None if max_disp is None else float(max_disp)
        self.reset()

    def reset(self) -> None:
        for f in _INT_FIELDS:
            setattr(self, f"_{f}", 0)
        for f in _FLOAT_FIELDS:
            setattr(self, f"_{f}", 0.0)

    def update(self, pred: Any, gt: Any, valid: Any = None, fg: Any = None) -> None:
        """Score one image.

        pred, gt: disparity in px, (H,W), (1,H,W) or (1,1,H,W), torch or numpy.
        valid: bool mask of the same size; default ``gt > 0`` and finite. A given mask is still intersected
            with ``isfinite(gt)`` (and ``gt < max_disp`` when set).
        fg: optional bool foreground mask (e.g. KITTI ``obj_map > 0``); enables ``d1_fg`` / ``d1_bg``.
        """
        p = _as_image(pred, "pred").astype(np.float64, copy=False)
        g = _as_image(gt, "gt").astype(np.float64, copy=False)
        if p.shape != g.shape:
            raise ValueError(
                f"pred shape {tuple(_to_numpy(pred).shape)} does not match gt shape {tuple(_to_numpy(gt).shape)}"
            )
        finite_gt = np.isfinite(g)
        if valid is None:
            v = finite_gt & (np.where(finite_gt, g, 0.0) > 0)
        else:
            v = _as_image(valid, "valid").astype(bool, copy=False)
            if v.shape != g.shape:
                raise ValueError(f"valid shape {v.shape} does not match gt shape {g.shape}")
            v = v & finite_gt
        if self.max_disp is not None:
            v = v & (np.where(finite_gt, g, np.inf) < self.max_disp)

        err = np.abs(p[v] - g[v])
        gv = g[v]
        # Written as "not within tolerance" so that NaN errors count as outliers.
        d1 = ~((err <= D1_ABS_PX) | (err <= D1_REL * np.abs(gv)))
        bad = [~(err <= t) for t in BAD_THRESHOLDS_PX]
        n = int(err.size)

        self._count += 1
        self._pixels += n
        self._abs_err += float(err.sum())
        self._d1 += int(d1.sum())
        for t, b in zip(BAD_THRESHOLDS_PX, bad, strict=True):
            setattr(self, f"_bad{t}", getattr(self, f"_bad{t}") + int(b.sum()))
        if n > 0:
            self._scored_images += 1
            self._img_epe += float(err.mean())
            self._img_d1 += 100.0 * float(d1.mean())
            for t, b in zip(BAD_THRESHOLDS_PX, bad, strict=True):
                setattr(self, f"_img_bad{t}", getattr(self, f"_img_bad{t}") + 100.0 * float(b.mean()))

        if fg is not None:
            f = _as_image(fg, "fg").astype(bool, copy=False)
            if f.shape != g.shape:
                raise ValueError(f"fg shape {f.shape} does not match gt shape {g.shape}")
            fv = f[v]
            self._fg_images += 1
            self._fg_pixels += int(fv.sum())
            self._fg_d1 += int((d1 & fv).sum())
            self._bg_pixels += int((~fv).sum())
            self._bg_d1 += int((d1 & ~fv).sum())

    def update_batch(self, pred: Any, gt: Any, valid: Any = None, fg: Any = None) -> None:
        """Score each image of a batch, (B,1,H,W) or (B,H,W): the same as ``update`` called B times."""
        p, g = _to_numpy(pred), _to_numpy(gt)
        if p.shape != g.shape:
            raise ValueError(f"pred shape {tuple(p.shape)} does not match gt shape {tuple(g.shape)}")
        if p.ndim not in (3, 4) or (p.ndim == 4 and p.shape[1] != 1):
            raise ValueError(f"update_batch expects (B,1,H,W) or (B,H,W), got {tuple(p.shape)}")
        v = None if valid is None else _to_numpy(valid)
        f = None if fg is None else _to_numpy(fg)
        for i in range(p.shape[0]):
            self.update(p[i], g[i], None if v is None else v[i], None if f is None else f[i])

    def compute(self) -> dict[str, float]:
        out: dict[str, float] = {"count": float(self._count), "pixels": float(self._pixels)}
        if self._pixels > 0:
            out["epe"] = self._abs_err / self._pixels
            out["d1_all"] = 100.0 * self._d1 / self._pixels
            for t in BAD_THRESHOLDS_PX:
                out[f"bad{t}"] = 100.0 * getattr(self, f"_bad{t}") / self._pixels
        if self._fg_pixels > 0:
            out["d1_fg"] = 100.0 * self._fg_d1 / self._fg_pixels
        if self._bg_pixels > 0:
            out["d1_bg"] = 100.0 * self._bg_d1 / self._bg_pixels
        if self._scored_images > 0:
            k = self._scored_images
            out["epe_per_image_mean"] = self._img_epe / k
            out["d1_all_per_image_mean"] = self._img_d1 / k
            for t in BAD_THRESHOLDS_PX:
                out[f"bad{t}_per_image_mean"] = getattr(self, f"_img_bad{t}") / k
        return out

    # Distributed evaluation: every field is a sum, so ranks can add their state dicts (or all_reduce a tensor
    # built from them) and load the result.
    def state_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {f: getattr(self, f"_{f}") for f in _INT_FIELDS + _FLOAT_FIELDS}
        d["max_disp"] = self.max_disp
        return d

    def load_state_dict(self, state: dict[str, Any]) -> None:
        md = state.get("max_disp")
        if (None if md is None else float(md)) != self.max_disp:
            raise ValueError(f"state max_disp {md} does not match this metric's max_disp {self.max_disp}")
        for f in _INT_FIELDS:
            setattr(self, f"_{f}", int(state[f]))
        for f in _FLOAT_FIELDS:
            setattr(self, f"_{f}", float(state[f]))

    def merge(self, other: DisparityMetrics) -> DisparityMetrics:
        """Add ``other``'s counts into this one (in place); returns self."""
        if other.max_disp != self.max_disp:
            raise ValueError(f"cannot merge max_disp {other.max_disp} into max_disp {self.max_disp}")
        for f in _INT_FIELDS + _FLOAT_FIELDS:
            setattr(self, f"_{f}", getattr(self, f"_{f}") + getattr(other, f"_{f}"))
        return self


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks of a 1-D array, ties given the mean of the ranks they span."""
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    # Boundaries of runs of equal values in sorted order.
    starts = np.flatnonzero(np.r_[True, xs[1:] != xs[:-1]])
    ends = np.r_[starts[1:], xs.size]
    run_rank = (starts + 1 + ends) / 2.0  # mean of the 1-based ranks starts+1 .. ends
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[order] = np.repeat(run_rank, ends - starts)
    return ranks


def occlusion_mask_quality(prob: Any, truth: Any, valid: Any = None, threshold: float = 0.5) -> dict[str, float]:
    """Quality of a predicted occlusion mask against a ground-truth one.

    prob: predicted probability (any shape) that a pixel belongs to the class that ``truth`` marks True (e.g.
        occluded); truth: bool mask of the same shape; valid: optional bool mask of pixels to score.
    Returns ``mask_auc``: ROC AUC by the Mann-Whitney rank statistic, i.e.
    P(prob_pos > prob_neg) + 0.5 P(tie); ``mask_iou``: IoU of ``prob >= threshold`` with ``truth``.
    Keys without a defined value are absent (AUC needs both classes; IoU needs a non-empty union).
    """
    p = _to_numpy(prob).astype(np.float64, copy=False)
    t = _to_numpy(truth).astype(bool, copy=False)
    if p.shape != t.shape:
        raise ValueError(f"prob shape {p.shape} does not match truth shape {t.shape}")
    keep = np.isfinite(p)
    if valid is not None:
        v = _to_numpy(valid).astype(bool, copy=False)
        if v.shape != t.shape:
            raise ValueError(f"valid shape {v.shape} does not match truth shape {t.shape}")
        keep &= v
    p, t = p[keep], t[keep]
    out: dict[str, float] = {}
    n_pos = int(t.sum())
    n_neg = int(t.size - n_pos)
    if n_pos > 0 and n_neg > 0:
        r = _average_ranks(p)
        out["mask_auc"] = float((r[t].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))
    pred = p >= threshold
    union = int((pred | t).sum())
    if union > 0:
        out["mask_iou"] = float((pred & t).sum() / union)
    return out
