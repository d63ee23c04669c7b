"""Edge-aware refinement of a predicted disparity map: an image-guided weighted median.

A small network's disparity is blurred across object outlines: a band of in-between values about 10 px wide follows
every depth edge (docs/benchmarks.md, "Session 16"). A weighted median whose weights follow the left image's
colours replaces each in-between value by the foreground's or the background's, whichever the pixel's colour
belongs to; on a surface without an edge it leaves the prediction as it is. The weights are those of the colour
guided filter (He, Sun and Tang, "Guided Image Filtering", 2010), and the median is read from the guided-filtered
cumulative histogram of the disparities (Ma et al., "Constant Time Weighted Median Filtering for Stereo Matching and
Beyond", ICCV 2013), so the cost does not grow with the window: O(levels) box filters per image.
"""

from __future__ import annotations

import torch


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
    inverse of the regularised colour covariance."""

    def __init__(self, image: torch.Tensor, radius: int, eps: float) -> None:
        self.image, self.radius = image, radius
        self.mean = box_mean(image, radius)  # (3, H, W)
        outer = (image[:, None] * image[None]).flatten(0, 1)
        cov = box_mean(outer, radius).unflatten(0, (3, 3)) - self.mean[:, None] * self.mean[None]
        cov = cov + eps * torch.eye(3, dtype=image.dtype, device=image.device)[:, :, None, None]
        self.inverse = _inverse3(cov)  # (3, 3, H, W)

    def filter(self, p: torch.Tensor) -> torch.Tensor:
        """Guided filter of maps ``p`` (L, H, W): per window the best affine function of the guide's colours."""
        r, mean_i = self.radius, self.mean
        mean_p = box_mean(p, r)
        mean_ip = box_mean((self.image[None] * p[:, None]).flatten(0, 1), r).unflatten(0, (p.shape[0], 3))
        cov_ip = mean_ip - mean_i[None] * mean_p[:, None]  # (L, 3, H, W)
        inv = self.inverse
        a = torch.stack([sum(inv[i, j] * cov_ip[:, j] for j in range(3)) for i in range(3)], 1)
        b = mean_p - (a * mean_i[None]).sum(1)
        return (box_mean(a, r) * self.image[None]).sum(1) + box_mean(b, r)


def guided_filter(image: torch.Tensor, p: torch.Tensor, radius: int, eps: float) -> torch.Tensor:
    """He et al.'s colour guided filter of ``p`` (L, H, W) by ``image`` (3, H, W), windows clipped to the image.

    eps: the regulariser of the colour covariance, in the image's squared units (colours in [0, 1]: 1e-3 keeps
    edges whose contrast is above about 0.03)."""
    return _Guide(image.float(), radius, eps).filter(p.float())


def weighted_median(
    disparity: torch.Tensor, image: torch.Tensor, radius: int = 7, eps: float = 1e-3, levels: int = 64
) -> torch.Tensor:
    """The image-guided weighted median of a disparity map.

    disparity: (H, W), px. image: (3, H, W) or (H, W, 3), the left view, colours in [0, 1]. radius: the window's
    half size in px. levels: at most this many evenly spaced disparity levels (1 px apart where the map's range
    allows); the median is interpolated between two levels, so it is not quantised to them. Returns (H, W), px.
    """
    if image.ndim == 3 and image.shape[:2] == disparity.shape and image.shape[2] == 3:
        image = image.permute(2, 0, 1)
    if image.ndim != 3 or image.shape[0] != 3 or image.shape[1:] != disparity.shape:
        raise ValueError(
            f"image {tuple(image.shape)} is not the (3, H, W) or (H, W, 3) of disparity {tuple(disparity.shape)}"
        )
    d = disparity.float()
    lo, hi = float(d.min()), float(d.max())
    if hi - lo < 1e-6:
        return d.clone()
    n = int(min(levels, max(2, int(hi - lo) + 2)))
    step = (hi - lo) / (n - 1)
    values = lo + step * torch.arange(n, device=d.device, dtype=torch.float32)
    guide = _Guide(image.float().to(d.device), radius, eps)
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
