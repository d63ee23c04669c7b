"""Semi-global matching with a network's answer as its prior.

A small network trained for minutes on synthetic scenes is often several pixels off on a camera it has not seen
(a road near the camera, weak texture; docs/benchmarks.md "Session 18"), while classical semi-global matching
(Hirschmueller, "Stereo Processing by Semiglobal Matching and Mutual Information", PAMI 2008) finds those matches
from the views alone. Here the two meet: every candidate disparity's matching cost (census transform, Zabih and
Woodfill 1994: robust to gain and offset between the cameras) pays a truncated penalty for its distance from the
network's answer, the costs are aggregated along 8 paths with the usual smoothness penalties, and the winner is
kept only where it is unique, passes the left-right check and is no speckle. A pixel without a reliable match
takes the nearest reliable one to its left on the row, as StereoSGBM's map is made dense (most such pixels are
occluded, and an occluded pixel belongs to the background, which lies to its left); a row without any keeps the
network's answer. On four synthetic cameras this fill beat keeping the network's answer there (and a
network-shaped offset fill) in every metric but one EPE (docs/benchmarks.md "Session 19"), and a light prior
(0.25 bit per px) beat none and stronger ones: where the network is poor, a strong prior drags good matches to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from esnet.classical import fill_holes
from esnet.refine import box_mean


@dataclass(frozen=True)
class SGMParams:
    """The matcher's settings (costs in bits of the census code, which has census_h * census_w - 1 bits).

    p1, p2: the smoothness penalties for a disparity change of 1 px and of more between neighbours on a path; p2
    falls towards p1 across an intensity edge: p2 / (1 + |dI| / edge) (dI in grey levels 0-255), where depth
    edges are likely. prior: bits per px of distance from the network's answer, up to prior_reach px (beyond it
    the penalty stays prior * prior_reach). uniqueness: the runner-up (more than 1 px away) must cost this
    fraction more than the winner. lr_max: the left-right check's tolerance, px. min_texture: the left view's
    standard deviation over a census_h-sided square window (grey levels) below which a pixel is flat: nothing to match.
    speckle_size, speckle_range: matches in a patch of fewer than speckle_size px whose neighbours differ by at most
    speckle_range px are dropped (OpenCV's filterSpeckles, as StereoSGBM does): small islands are false matches.
    """

    census_h: int = 7
    census_w: int = 9
    p1: float = 8.0
    p2: float = 80.0
    edge: float = 16.0
    prior: float = 0.25
    prior_reach: float = 8.0
    uniqueness: float = 0.05
    lr_max: float = 1.0
    min_texture: float = 0.5
    speckle_size: int = 100
    speckle_range: float = 2.0


def census(grey: np.ndarray, height: int = 7, width: int = 9) -> np.ndarray:
    """The census code of each pixel of ``grey`` (H, W): one bit per neighbour in the height x width window,
    set where the neighbour is darker than the centre (outside the image: the border pixel repeated). (H, W)
    uint64; at most 64 bits, so height * width <= 65."""
    if height * width > 65 or height % 2 == 0 or width % 2 == 0:
        raise ValueError(f"the census window {height}x{width} must be odd-sided with at most 64 neighbours")
    ry, rx = height // 2, width // 2
    g = np.asarray(grey, np.float32)
    padded = np.pad(g, ((ry, ry), (rx, rx)), mode="edge")
    h, w = g.shape
    code = np.zeros((h, w), np.uint64)
    for dy in range(height):
        for dx in range(width):
            if dy == ry and dx == rx:
                continue
            code = (code << np.uint64(1)) | (padded[dy : dy + h, dx : dx + w] < g).astype(np.uint64)
    return code


def census_cost(left: np.ndarray, right: np.ndarray, disparities: int) -> np.ndarray:
    """The Hamming distance between each left pixel's code and that of the right pixel ``d`` to its left, for d
    in [0, disparities). left, right: (H, W) uint64 census codes. Returns (H, W, D) float32; where x - d falls
    outside the right view, the row's mean cost for that d (no evidence either way)."""
    h, w = left.shape
    cost = np.empty((h, w, disparities), np.float32)
    for d in range(disparities):
        if d >= w:
            cost[:, :, d] = cost[:, :, d - 1]
            continue
        c = np.bitwise_count(left[:, d:] ^ right[:, : w - d]).astype(np.float32)
        cost[:, d:, d] = c
        cost[:, :d, d] = c.mean(axis=1, keepdims=True) if d else 0
    return cost


def _sweep(cost: torch.Tensor, grey: torch.Tensor, total: torch.Tensor, p: SGMParams, down: bool, dx: int) -> None:
    """Adds to ``total`` the costs aggregated along one path that runs over the rows (down or up), each step
    also moving dx (-1, 0, 1) columns. cost, total: (H, W, D); grey: (H, W)."""
    rows = range(cost.shape[0]) if down else range(cost.shape[0] - 1, -1, -1)
    prev, prev_grey = cost[rows[0]].clone(), grey[rows[0]]  # a path's first pixel has no predecessor
    total[rows[0]] += prev
    for y in rows[1:]:
        before, g_before = prev, prev_grey
        if dx:  # the predecessor of column x is x - dx on the last row; the first column has none
            before, g_before = torch.zeros_like(prev), grey[y].clone()
            if dx == 1:
                before[1:], g_before[1:] = prev[:-1], prev_grey[:-1]
            else:
                before[:-1], g_before[:-1] = prev[1:], prev_grey[1:]
        low = before.amin(1, keepdim=True)
        p2 = (p.p2 / (1 + (grey[y] - g_before).abs() / p.edge)).clamp(min=p.p1)[:, None]
        step = before + p.p1
        best = before.clone()
        best[:, 1:] = torch.minimum(best[:, 1:], step[:, :-1])
        best[:, :-1] = torch.minimum(best[:, :-1], step[:, 1:])
        prev = cost[y] + torch.minimum(best, low + p2) - low
        prev_grey = grey[y]
        total[y] += prev


def aggregate(cost: torch.Tensor, grey: torch.Tensor, p: SGMParams) -> torch.Tensor:
    """The sum of the costs aggregated along 8 paths (the two along a row, the six across rows). cost: (H, W, D)
    float32, grey: (H, W) in grey levels 0-255. Returns (H, W, D)."""
    total = torch.zeros_like(cost)
    for down in (True, False):
        for dx in (-1, 0, 1):
            _sweep(cost, grey, total, p, down, dx)
    # Along a row: the same sweep over the transposed volume.
    t_cost, t_total = cost.transpose(0, 1).contiguous(), torch.zeros(cost.shape[1], cost.shape[0], cost.shape[2])
    for down in (True, False):
        _sweep(t_cost, grey.t().contiguous(), t_total, p, down, 0)
    total += t_total.transpose(0, 1)
    return total


def _winner(total: torch.Tensor, p: SGMParams) -> tuple[torch.Tensor, torch.Tensor]:
    """The sub-pixel winner of each pixel (parabola through its neighbours' costs) and where it is unique."""
    d = total.shape[-1]
    best = total.argmin(-1)
    at = total.gather(-1, best[..., None])[..., 0]
    i = best.clamp(1, d - 2) if d > 2 else best
    before = total.gather(-1, (i - 1).clamp(min=0)[..., None])[..., 0]
    after = total.gather(-1, (i + 1).clamp(max=d - 1)[..., None])[..., 0]
    curvature = before - 2 * total.gather(-1, i[..., None])[..., 0] + after
    sub = torch.where(curvature > 1e-6, 0.5 * (before - after) / curvature, torch.zeros_like(at)).clamp(-0.5, 0.5)
    sub = torch.where((best == i), sub, torch.zeros_like(sub))
    ids = torch.arange(d)
    far = (ids - best[..., None]).abs() > 1
    runner_up = torch.where(far, total, torch.full_like(total, float("inf"))).amin(-1)
    unique = runner_up >= at * (1 + p.uniqueness)
    return best.float() + sub, unique


def _right_winner(total: torch.Tensor) -> torch.Tensor:
    """The right view's whole-pixel disparities read from the left view's aggregated costs: right pixel x
    matches left pixel x + d at cost total[x + d, d] (Hirschmueller's shortcut, no second aggregation)."""
    h, w, d = total.shape
    x = torch.arange(w)[:, None] + torch.arange(d)[None, :]  # (W, D): the left column of right x at d
    inside = x < w
    picked = total[:, x.clamp(max=w - 1), torch.arange(d)[None, :]]  # (H, W, D)
    picked = torch.where(inside[None], picked, torch.full_like(picked, float("inf")))
    return picked.argmin(-1)


def guided_sgm(
    prior: torch.Tensor, left: np.ndarray, right: np.ndarray, params: SGMParams | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Semi-global matching of the uint8 (H, W, 3) views around the (H, W) prior disparity (px, the network's).

    The search runs over whole disparities 0 .. D-1 with D the prior's 99.5th percentile x 1.25 + 16 (at most the
    width): the prior says how far to look. Returns the disparity (H, W) px, the matcher's where its winner is
    reliable (unique, left-right consistent, no speckle, textured) and filled from the left elsewhere (the module
    docstring), and the mask of reliable pixels (H, W) bool.
    """
    p = params or SGMParams()
    weights = np.array([0.299, 0.587, 0.114], np.float32)
    gl, gr = (np.asarray(v, np.float32) @ weights for v in (left, right))
    w = gl.shape[1]
    d0 = prior.float().clamp(min=0)
    top = float(torch.quantile(d0.flatten()[:: max(1, d0.numel() // 100_000)], 0.995))
    disparities = int(min(w, top * 1.25 + 16))
    cost = census_cost(census(gl, p.census_h, p.census_w), census(gr, p.census_h, p.census_w), disparities)
    cost = torch.from_numpy(cost)
    if p.prior:
        distance = (torch.arange(disparities, dtype=torch.float32) - d0[..., None]).abs_()
        cost += distance.clamp_(max=p.prior_reach).mul_(p.prior)  # in place: each volume is H x W x D floats
    total = aggregate(cost, torch.from_numpy(gl), p)
    disparity, unique = _winner(total, p)
    right_d = _right_winner(total)
    xr = (torch.arange(w)[None, :] - disparity.round().long()).clamp(0, w - 1)
    agree = (disparity - right_d.gather(1, xr).float()).abs() <= p.lr_max
    g = torch.from_numpy(gl)
    mean, r = box_mean(g, p.census_h // 2), p.census_h // 2
    textured = (box_mean(g * g, r) - mean * mean).clamp(min=0) >= p.min_texture**2
    valid = unique & agree & textured & (torch.arange(w)[None, :] >= disparity.round().long())
    if p.speckle_size:
        fixed = np.where(valid.numpy(), np.round(disparity.numpy() * 16), -16).astype(np.int16)
        cv2.filterSpeckles(fixed, -16, p.speckle_size, int(round(p.speckle_range * 16)))
        valid &= torch.from_numpy(fixed != -16)
    filled = torch.from_numpy(fill_holes(disparity.numpy(), ~valid.numpy()))
    return torch.where(valid.any(1, keepdim=True), filled, d0), valid
