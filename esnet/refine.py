"""Edge-aware refinement of a predicted disparity map: an image-guided weighted median.

A small network's disparity is blurred across object outlines: a band of in-between values about 10 px wide follows
every depth edge (docs/benchmarks.md, "Session 16"). A weighted median whose weights follow the left image's
colours replaces each in-between value by the foreground's or the background's, whichever the pixel's colour
belongs to; on a surface without an edge it leaves the prediction as it is. The weights are those of the colour
guided filter (He, Sun and Tang, "Guided Image Filtering", 2010), and the median is read from the guided-filtered
cumulative histogram of the disparities (Ma et al., "Constant Time Weighted Median Filtering for Stereo Matching and
Beyond", ICCV 2013), so the cost does not grow with the window: O(levels) box filters per image.

Inside a surface the network's answer is often a pixel or two off (its remaining 2-px outliers, docs/benchmarks.md
"Session 17"), where the views themselves say exactly where the match is. `local_match` searches a few pixels
around the prediction for the offset whose window of the right view, warped by the prediction plus that offset,
correlates best with the left view's (zero-mean normalised cross-correlation, so a gain or an offset between the
cameras does not matter), and keeps the prediction where the views are flat or disagree with every offset.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def box_mean(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean of ``x`` (..., H, W) over the (2r+1) x (2r+1) window around each pixel, clipped to the image (a
    border pixel averages the pixels that exist). Cumulative sums, so any radius costs the same."""
    r = radius
    for dim in (-2, -1):
        n = x.shape[dim]
        c = x.cumsum(dim)
        # c padded so that window i is c[i + 2r + 1] - c[i]: r + 1 zeros before, r copies of the total after.
        edge = c.narrow(dim, n - 1, 1)
        c = torch.cat([torch.zeros_like(edge).repeat_interleave(r + 1, dim), c, edge.repeat_interleave(r, dim)], dim)
        i = torch.arange(n, device=x.device)
        inv = 1.0 / ((i + r + 1).clamp(max=n) - (i - r).clamp(min=0)).to(x.dtype)
        x = (c.narrow(dim, 2 * r + 1, n) - c.narrow(dim, 0, n)) * (inv if dim == -1 else inv[:, None])
    return x


def _inverse3(m: torch.Tensor) -> torch.Tensor:
    """Inverses of symmetric positive definite 3x3 matrices (3, 3, H, W), by the adjugate: one pass of
    elementwise products where a batched solver loops over the pixels."""
    adj = torch.empty_like(m)
    for i in range(3):
        for j in range(3):
            r0, r1 = [k for k in range(3) if k != j]  # the minor of (j, i), transposed into (i, j)
            c0, c1 = [k for k in range(3) if k != i]
            adj[i, j] = (-1) ** (i + j) * (m[r0, c0] * m[r1, c1] - m[r0, c1] * m[r1, c0])
    det = (m[0] * adj[:, 0]).sum(0)
    return adj / det


class _Guide:
    """The per-pixel statistics of a (3, H, W) colour guide that every filtered map shares: window means and the
    inverse of the regularised colour covariance. With `subsample` s > 1 they are those of the guide shrunk s
    times (He and Sun's fast guided filter, 2015): the affine coefficients are fitted there, over windows of
    radius / s, and brought back to full size before they meet the full-size guide, so edges stay sharp."""

    def __init__(self, image: torch.Tensor, radius: int, eps: float, subsample: int = 1) -> None:
        self.full, self.subsample = image, subsample
        self.image = _shrink(image, subsample)
        self.radius = max(1, round(radius / subsample))
        self.mean = box_mean(self.image, self.radius)  # (3, h, w)
        outer = (self.image[:, None] * self.image[None]).flatten(0, 1)
        cov = box_mean(outer, self.radius).unflatten(0, (3, 3)) - self.mean[:, None] * self.mean[None]
        cov = cov + eps * torch.eye(3, dtype=image.dtype, device=image.device)[:, :, None, None]
        self.inverse = _inverse3(cov)  # (3, 3, h, w)

    def filter(self, p: torch.Tensor) -> torch.Tensor:
        """Guided filter of maps ``p`` (L, H, W): per window the best affine function of the guide's colours."""
        r, mean_i, image = self.radius, self.mean, self.image
        p = _shrink(p, self.subsample)
        mean_p = box_mean(p, r)
        mean_ip = box_mean((image[None] * p[:, None]).flatten(0, 1), r).unflatten(0, (p.shape[0], 3))
        cov_ip = mean_ip - mean_i[None] * mean_p[:, None]  # (L, 3, h, w)
        inv = self.inverse
        a = torch.stack([sum(inv[i, j] * cov_ip[:, j] for j in range(3)) for i in range(3)], 1)
        b = mean_p - (a * mean_i[None]).sum(1)
        mean_a, mean_b = box_mean(a, r), box_mean(b, r)
        if self.subsample > 1:
            size = self.full.shape[-2:]
            mean_a = F.interpolate(mean_a, size=size, mode="bilinear", align_corners=False)
            mean_b = F.interpolate(mean_b[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]
        return (mean_a * self.full[None]).sum(1) + mean_b


def _shrink(x: torch.Tensor, s: int) -> torch.Tensor:
    """(C, H, W) maps averaged over s x s blocks (the last ones partial), or `x` itself for s = 1."""
    if s == 1:
        return x
    h, w = x.shape[-2:]
    return F.interpolate(x[None], size=(-(-h // s), -(-w // s)), mode="area")[0]


def guided_filter(image: torch.Tensor, p: torch.Tensor, radius: int, eps: float, subsample: int = 1) -> torch.Tensor:
    """He et al.'s colour guided filter of ``p`` (L, H, W) by ``image`` (3, H, W), windows clipped to the image.

    eps: the regulariser of the colour covariance, in the image's squared units (colours in [0, 1]: 1e-3 keeps
    edges whose contrast is above about 0.03). subsample: fit the filter on a guide shrunk this many times."""
    return _Guide(image.float(), radius, eps, subsample).filter(p.float())


def weighted_median(
    disparity: torch.Tensor,
    image: torch.Tensor,
    radius: int = 7,
    eps: float = 1e-3,
    levels: int = 64,
    subsample: int | None = None,
) -> torch.Tensor:
    """The image-guided weighted median of a disparity map.

    disparity: (H, W), px. image: (3, H, W) or (H, W, 3), the left view, colours in [0, 1]. radius: the window's
    half size in px. subsample: fit the guided filter on a guide shrunk this many times (default radius // 4, at
    least 1). levels: at most this many evenly spaced disparity levels (1 px apart where the map's range
    allows); the median is interpolated between two levels, so it is not quantised to them. Returns (H, W), px.
    """
    image = _channels_first(image, disparity.shape, "image", "(3, H, W) or (H, W, 3) of disparity")
    d = disparity.float()
    lo, hi = float(d.min()), float(d.max())
    if hi - lo < 1e-6:
        return d.clone()
    n = int(min(levels, max(2, int(hi - lo) + 2)))
    step = (hi - lo) / (n - 1)
    values = lo + step * torch.arange(n, device=d.device, dtype=torch.float32)
    # Windows of radius 8 or more are fitted on a guide shrunk radius // 4 times: s^2 less work, and within 0.02 px
    # of the full fit where measured (docs/benchmarks.md, "Session 16").
    if subsample is None:
        subsample = max(1, radius // 4)
    guide = _Guide(image.float().to(d.device), radius, eps, subsample)
    h, w = d.shape
    chunk = max(1, int(4e6 // (h * w)))  # a chunk's tensors stay about 50 MB each
    cdf = torch.cat([guide.filter((d[None] <= values[k : k + chunk, None, None]).float())
                     for k in range(0, n, chunk)])  # fmt: skip
    # The guided filter's weights can be negative: keep the distribution a distribution.
    cdf = cdf.clamp(0, 1).cummax(0).values
    k = (cdf < 0.5).sum(0).clamp(max=n - 1)  # the first level at which half the weight lies at or below
    above = cdf.gather(0, k[None])[0]
    below = torch.where(k > 0, cdf.gather(0, (k - 1).clamp(min=0)[None])[0], torch.zeros_like(above))
    frac = ((0.5 - below) / (above - below).clamp(min=1e-6)).clamp(0, 1)
    return torch.where(k > 0, values[k] - step + frac * step, values[0].expand_as(above))


def shift_rows(image: torch.Tensor, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The right view brought onto the left one's pixels: ``out[y, x] = image[y, x - disparity[y, x]]``, linearly
    interpolated along the row. image, disparity: (H, W). Returns the warped image and where its sample lies
    inside the view (H, W) bool."""
    h, w = image.shape
    x = torch.arange(w, device=image.device, dtype=torch.float32) - disparity.float()
    inside = (x >= 0) & (x <= w - 1)
    x = x.clamp(0, w - 1)
    x0 = x.floor().long().clamp(max=w - 2) if w > 1 else x.floor().long()
    frac = x - x0
    left = image.gather(1, x0)
    right = image.gather(1, (x0 + 1).clamp(max=w - 1))
    return left + frac * (right - left), inside


def zncc(a: torch.Tensor, b: torch.Tensor, window: int) -> torch.Tensor:
    """Zero-mean normalised cross-correlation of ``a`` and ``b`` (..., H, W) over the (2 window + 1)^2 window
    around each pixel (clipped to the image), in [-1, 1]; 0 where either window is flat."""
    return _zncc(a, _window_moments(a, window), b, window)


def _window_moments(a: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean and the (non-negative) variance of ``a`` over each window."""
    mean = box_mean(a, window)
    return mean, (box_mean(a * a, window) - mean * mean).clamp(min=0)


def _zncc(a: torch.Tensor, moments: tuple[torch.Tensor, torch.Tensor], b: torch.Tensor, window: int) -> torch.Tensor:
    """`zncc` with ``a``'s window moments given: a search compares one view with many warps of the other."""
    ma, va = moments
    mb, vb = _window_moments(b, window)
    cov = box_mean(a * b, window) - ma * mb
    return cov / torch.sqrt(va * vb).clamp(min=1e-8)


def local_match(
    disparity: torch.Tensor,
    left: torch.Tensor,
    right: torch.Tensor,
    radius: int = 8,
    window: int = 3,
    min_zncc: float = 0.5,
    min_texture: float = 1e-4,
) -> torch.Tensor:
    """A prediction corrected by matching the views within ``radius`` px of it.

    disparity: (H, W), px, of the left view. left, right: (H, W) grey (or (3, H, W) / (H, W, 3) colour, made grey),
    values in [0, 1]. For each whole offset o in [-radius, radius] the right view is warped by disparity + o and
    compared with the left over (2 window + 1)^2 windows by `zncc`; each pixel takes its best offset, refined by a
    parabola through its neighbours' scores. Because the offset is relative to every pixel's own prediction, a
    slanted surface that the network has right needs no slanted window. A pixel keeps its prediction where its best
    score is below ``min_zncc``, its left window's variance is below ``min_texture`` (flat: nothing to match), or
    its best offset is ``radius`` itself (the match may lie beyond the search). Offsets that would make the
    disparity negative are not searched. Returns (H, W), px, never below 0.
    """
    left, right = _grey(left, disparity.shape), _grey(right, disparity.shape)
    d = disparity.float()
    moments = _window_moments(left, window)  # the left view's, shared by every offset
    flat = moments[1] < min_texture
    offsets = range(-radius, radius + 1)
    scores = []
    for o in offsets:
        warped, inside = shift_rows(right, d + o)
        possible = inside & (d + o >= 0)  # a left pixel's match never lies to its right
        scores.append(torch.where(possible, _zncc(left, moments, warped, window), torch.full_like(d, -1.0)))
    score = torch.stack(scores)  # (2 radius + 1, H, W)
    best = score.argmax(0)
    n = len(offsets)
    i = best.clamp(1, n - 2)
    before, at, after = (score.gather(0, (i + k)[None])[0] for k in (-1, 0, 1))
    curvature = before - 2 * at + after
    sub = torch.where(curvature < -1e-6, 0.5 * (before - after) / curvature, torch.zeros_like(at)).clamp(-0.5, 0.5)
    corrected = (d + (i - radius).float() + sub).clamp(min=0)
    keep = flat | (score.gather(0, best[None])[0] < min_zncc) | (best == 0) | (best == n - 1)
    return torch.where(keep, d, corrected)


def _channels_first(image: torch.Tensor, shape: torch.Size, what: str, forms: str) -> torch.Tensor:
    """A colour image of `shape` as (3, H, W), from (3, H, W) or (H, W, 3); anything else is a ValueError."""
    if image.ndim == 3 and image.shape[:2] == shape and image.shape[2] == 3:
        image = image.permute(2, 0, 1)
    if image.ndim != 3 or image.shape[0] != 3 or image.shape[1:] != shape:
        raise ValueError(f"{what} {tuple(image.shape)} is not the {forms} {tuple(shape)}")
    return image


def _grey(image: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    if image.shape == shape:
        return image.float()
    image = _channels_first(image, shape, "view", "(H, W), (3, H, W) or (H, W, 3) of")
    weights = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float32, device=image.device)
    return (image.float() * weights[:, None, None]).sum(0)
