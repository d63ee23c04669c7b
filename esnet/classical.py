"""The classical baseline: OpenCV's semi-global block matching (StereoSGBM), made dense. No torch.

Reference parameters (the team's measured baseline; OpenCV's own stereo sample uses the same values):

- ``mode``: ``MODE_HH``, the full-scale two-pass dynamic programming over 8 directions (more memory, better
  than the 5-direction default);
- ``block_size`` 3 (matched block side, odd);
- ``p1 = 8 * 3 * block_size**2`` (= 216 at 3x3) and ``p2 = 32 * 3 * block_size**2`` (= 864): the smoothness
  penalties for a disparity change of 1 px and of more than 1 px between neighbours (3 = colour channels);
- ``num_disparities`` 128 (the search range 0..127 px; a multiple of 16), never more than the image is wide:
  the range used is the largest multiple of 16 below the width, if that is smaller;
- ``min_disparity`` 0, ``uniqueness_ratio`` 10 (%), ``speckle_window_size`` 100 (px), ``speckle_range`` 32
  (px), ``disp12_max_diff`` 1 (px, left-right check), ``pre_filter_cap`` 63.

OpenCV returns fixed-point disparities (px x 16) with invalid pixels (failed uniqueness or left-right check,
speckles, and the left band of ``num_disparities`` columns that cannot be matched) below ``min_disparity``.
:func:`fill_holes` fills each invalid pixel from its nearest valid neighbour to the left on the same row (from
the right where the row has none to the left; 0 where the row has no valid pixel), so every map is dense and
is scored on the same pixels as a network's prediction.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = ["SGBMParams", "effective_num_disparities", "fill_holes", "sgbm_disparity", "sgbm_matches"]


@dataclass(frozen=True)
class SGBMParams:
    """StereoSGBM parameters (see the module docstring). ``p1``/``p2`` None: ``8 * 3 * b**2`` / ``32 * 3 * b**2``."""

    num_disparities: int = 128
    block_size: int = 3
    p1: int | None = None
    p2: int | None = None
    min_disparity: int = 0
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 32
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63

    def __post_init__(self) -> None:
        if self.num_disparities < 16 or self.num_disparities % 16:
            raise ValueError(f"num_disparities {self.num_disparities} must be a positive multiple of 16, e.g. 128")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size {self.block_size} must be odd and >= 1, e.g. 3")

    def penalties(self) -> tuple[int, int]:
        area = 3 * self.block_size**2
        p1 = 8 * area if self.p1 is None else self.p1
        p2 = 32 * area if self.p2 is None else self.p2
        if not 0 <= p1 < p2:
            raise ValueError(f"SGBM penalties need 0 <= p1 < p2, got p1={p1}, p2={p2}")
        return p1, p2


def effective_num_disparities(requested: int, width: int) -> int:
    """`requested`, lowered to the largest multiple of 16 below `width` when the image is narrower (at least 16)."""
    return max(16, min(requested, (width - 1) // 16 * 16))


def _as_uint8_rgb(image: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{what} must be (H, W, 3) RGB, got shape {a.shape}")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{what} must be uint8 or float in [0, 1], got {a.dtype}")
    return np.ascontiguousarray(np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8))


def fill_holes(disparity: np.ndarray, invalid: np.ndarray) -> np.ndarray:
    """A dense copy of `disparity` (H, W): each `invalid` pixel takes the value of the nearest valid pixel to its
    left on the same row, or, with none to the left, of the nearest one to its right; a row without any valid
    pixel becomes 0."""
    d = np.asarray(disparity, dtype=np.float32)
    bad = np.asarray(invalid, dtype=bool)
    if d.ndim != 2 or bad.shape != d.shape:
        raise ValueError(f"fill_holes needs (H, W) disparity and mask of one shape, got {d.shape} and {bad.shape}")
    h, w = d.shape
    cols = np.broadcast_to(np.arange(w), (h, w))
    left = np.maximum.accumulate(np.where(bad, -1, cols), axis=1)  # index of the nearest valid pixel at or left
    right = np.minimum.accumulate(np.where(bad, w, cols)[:, ::-1], axis=1)[:, ::-1]  # ... at or to the right
    source = np.where(left >= 0, left, right)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    out = d[rows, np.minimum(source, w - 1)]
    return np.where(source < w, out, np.float32(0)).astype(np.float32)


def sgbm_matches(
    left: np.ndarray, right: np.ndarray, params: SGBMParams | None = None, **overrides
) -> tuple[np.ndarray, np.ndarray]:
    """StereoSGBM's own matches of a rectified pair (MODE_HH), holes left open: the confident pixels only.

    left, right: (H, W, 3) RGB, uint8 or float in [0, 1]. params / `overrides`: as :func:`sgbm_disparity`.
    Returns ``(disparity, valid)``: float32 (H, W) in pixels (0 where invalid) and bool (H, W), False where
    OpenCV rejected the match (uniqueness, left-right check, speckle filter) or could not search (the left band).
    Used as sparse proxy labels for unsupervised adaptation (``pretrain``'s ``proxy_loss``).
    """
    p = params or SGBMParams()
    if overrides:
        p = SGBMParams(**{**asdict(p), **overrides})
    lt, rt = _as_uint8_rgb(left, "left"), _as_uint8_rgb(right, "right")
    if lt.shape != rt.shape:
        raise ValueError(f"left is {lt.shape[:2]} but right is {rt.shape[:2]}: sizes must match")
    p1, p2 = p.penalties()
    matcher = cv2.StereoSGBM_create(
        minDisparity=p.min_disparity,
        numDisparities=effective_num_disparities(p.num_disparities, lt.shape[1]),
        blockSize=p.block_size,
        P1=p1,
        P2=p2,
        disp12MaxDiff=p.disp12_max_diff,
        preFilterCap=p.pre_filter_cap,
        uniquenessRatio=p.uniqueness_ratio,
        speckleWindowSize=p.speckle_window_size,
        speckleRange=p.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )
    raw = matcher.compute(lt, rt)  # int16, px x 16; invalid: (min_disparity - 1) x 16
    disparity = raw.astype(np.float32) / 16.0
    valid = disparity >= p.min_disparity
    return np.where(valid, disparity, np.float32(0)).astype(np.float32), valid


def sgbm_disparity(left: np.ndarray, right: np.ndarray, params: SGBMParams | None = None, **overrides) -> np.ndarray:
    """Dense left disparity of a rectified pair by OpenCV's StereoSGBM (MODE_HH), holes filled.

    left, right: (H, W, 3) RGB, uint8 or float in [0, 1] (raw images, not ImageNet-normalised).
    params: SGBMParams (defaults: the module docstring's reference); keyword `overrides` replace its fields.
    Returns float32 (H, W) disparity in pixels (>= ``min_disparity``, finite everywhere).
    """
    disparity, valid = sgbm_matches(left, right, params, **overrides)
    return fill_holes(disparity, ~valid)
