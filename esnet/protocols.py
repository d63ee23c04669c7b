"""The authors' evaluation protocol (``protocol: authors``), as read from their public code, beside our devkit one.

The devkit protocol (:mod:`esnet.metrics`, the default everywhere) scores every valid pixel at the image's own size
and pools counts over all images. The authors' code (macrohuang1993/ESNet, built on HKBU-HPML/FADNet) differs in
what it counts, in what the network sees and in how it averages; ``docs/protocols.md`` cites the file and function
behind each rule. Per dataset kind:

- ``sceneflow`` and ``drivingstereo`` (their ``dltrainer.py``, ``DisparityTrainer.validate``): both views are
  resized bilinearly to the network size (each side rounded up to a multiple of 64: 540x960 -> 576x960,
  400x881 -> 448x896, their loaders' ``scale_size``), the finest prediction is resized back to the image size
  (bilinear, ``align_corners=False``) and multiplied by the width ratio (their ``utils/preprocess.py``,
  ``scale_disp``), and scored against the native ground truth.
- ``kitti2015`` (their ``kitti_finetune.py``, ``test``, with FADNet's ``dataloader/KITTILoader.py``): both views are
  padded with black at the top and the left to the network size (375x1242 -> 384x1280), the prediction is scored at
  the padded size, where the padded ground truth is 0 and so invalid; that is the same as cropping the padding off.

Metrics (all in pixels or percent):

- EPE: mean ``|d - gt|`` over ``0 < gt < 192`` (both strict; their ``losses/multiscaleloss.py``, ``EPE``), pooled
  within a batch; the epoch value is the mean of the batch values weighted by the number of images in each batch
  (their ``AverageMeter``), and a batch whose value is NaN (no such pixel, or a NaN prediction) is left out.
- D1: a pixel with ``gt > 0`` (no upper bound) is an outlier unless ``|d - gt| < 3`` or ``|d - gt| < 0.05 gt``
  (so the thresholds are inclusive, where the devkit's are strict), pooled within a batch; the value is the plain
  mean of the batch rates (a last, smaller batch weighs as much as a full one).
- Batches are consecutive pairs in dataset order (no shuffle, last partial batch kept): 4 for Scene Flow and
  DrivingStereo (their test loader's ``batch_size // 4`` with batch 16), 8 for KITTI.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "AUTHORS_BATCH",
    "AUTHORS_D1_ABS_PX",
    "AUTHORS_D1_REL",
    "AUTHORS_GEOMETRY",
    "AUTHORS_KINDS",
    "AUTHORS_MAX_DISP",
    "AUTHORS_MULTIPLE",
    "AuthorsGeometry",
    "AuthorsMetrics",
    "authors_d1_outliers",
    "authors_d1_valid",
    "authors_epe_valid",
    "authors_geometry",
    "authors_network_size",
    "crop_top_left_padding",
    "pad_top_left",
    "resize_disparity",
    "resize_views",
]

AUTHORS_MAX_DISP = 192.0  # EPE counts 0 < gt < 192 only
AUTHORS_D1_ABS_PX = 3.0
AUTHORS_D1_REL = 0.05
AUTHORS_MULTIPLE = 64
# dataset kind -> how the views reach the network size; and the evaluation batch their loaders use.
AUTHORS_GEOMETRY = {"sceneflow": "resize", "drivingstereo": "resize", "kitti2015": "pad"}
AUTHORS_BATCH = {"sceneflow": 4, "drivingstereo": 4, "kitti2015": 8}
AUTHORS_KINDS = tuple(AUTHORS_GEOMETRY)


def _check_kind(kind: str) -> None:
    if kind not in AUTHORS_GEOMETRY:
        raise ValueError(
            f"the authors' protocol is defined for {', '.join(AUTHORS_KINDS)} only, not {kind!r} (use protocol: devkit)"
        )


def authors_network_size(height: int, width: int, multiple: int = AUTHORS_MULTIPLE) -> tuple[int, int]:
    """Each side rounded up to a multiple of 64: their fixed sizes at the datasets' native sizes
    (540x960 -> 576x960 Scene Flow, 400x881 -> 448x896 DrivingStereo, 375x1242 -> 384x1280 KITTI)."""
    return -(-height // multiple) * multiple, -(-width // multiple) * multiple


def _mirror_linear_axis(x: torch.Tensor, out: int, dim: int) -> torch.Tensor:
    """Linear interpolation of ``x`` along ``dim`` to ``out`` samples, pixel centres aligned (half-pixel
    convention) and out-of-range sample positions mirrored about the edge pixel: scikit-image's
    ``resize(order=1, mode='reflect')`` without anti-aliasing (it has none when enlarging)."""
    n = x.shape[dim]
    if n == out:
        return x
    pos = (torch.arange(out, dtype=torch.float64) + 0.5) * (n / out) - 0.5
    if n > 1:
        pos = pos.abs()  # mirror below 0
        pos = torch.where(pos > n - 1, 2 * (n - 1) - pos, pos)  # and above n - 1
    pos = pos.clamp(0, n - 1)
    lo = pos.floor().long().clamp(max=n - 1)
    hi = (lo + 1).clamp(max=n - 1)
    frac = (pos - lo).to(x.dtype)
    shape = [1] * x.ndim
    shape[dim] = out
    a, b = x.index_select(dim, lo.to(x.device)), x.index_select(dim, hi.to(x.device))
    frac = frac.to(x.device).view(shape)
    return a + (b - a) * frac


def resize_views(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize (B, C, H, W) images to ``size`` (h, w) as their loaders do (``skimage.transform.resize`` with
    ``preserve_range``, order 1: bilinear, half-pixel centres, mirrored border). Linear, so resizing the
    normalised views equals normalising resized uint8 views."""
    h, w = size
    return _mirror_linear_axis(_mirror_linear_axis(image, h, -2), w, -1)


def resize_disparity(disparity: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Their ``scale_disp``: (B, 1, h, w) disparity in px of the network's input -> (B, 1, H, W) px of the image:
    bilinear (``align_corners=False``), then multiplied by the width ratio W / w."""
    h_out, w_out = size
    w_in = disparity.shape[-1]
    out = F.interpolate(disparity, size=(h_out, w_out), mode="bilinear", align_corners=False)
    return out * (w_out * 1.0 / w_in)


def pad_top_left(image: torch.Tensor, size: tuple[int, int], fill: Sequence[float] | float = 0.0) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, h, w) with the image in the bottom-right corner and ``fill`` (one value, or one per
    channel) above and to the left: FADNet's ``KITTILoader`` crops a PIL image with the box (W - 1280, H - 384,
    W, H), which fills the outside with black before normalisation."""
    b, c, h, w = image.shape
    top, left = size[0] - h, size[1] - w
    if top < 0 or left < 0:
        raise ValueError(f"cannot pad {h}x{w} to the smaller {size[0]}x{size[1]}")
    values = torch.as_tensor(fill, dtype=image.dtype, device=image.device).reshape(-1)
    out = values.view(1, -1, 1, 1).expand(b, c, size[0], size[1]).clone()
    out[..., top:, left:] = image
    return out


def crop_top_left_padding(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Undo :func:`pad_top_left`: the bottom-right (H, W) of (..., h, w)."""
    h, w = size
    return x[..., x.shape[-2] - h :, x.shape[-1] - w :]


@dataclass(frozen=True)
class AuthorsGeometry:
    """How one image of ``size`` (H, W) reaches the network (``net_size``) and how predictions come back."""

    kind: str
    size: tuple[int, int]
    net_size: tuple[int, int]
    mode: str  # "resize" | "pad"

    def to_network(self, image: torch.Tensor, black: Sequence[float] | float = 0.0) -> torch.Tensor:
        """(B, 3, H, W) normalised views -> (B, 3, h, w). ``black``: the normalised value of a black pixel (per
        channel), the padding of the ``pad`` mode."""
        if self.mode == "resize":
            return resize_views(image, self.net_size)
        return pad_top_left(image, self.net_size, black)

    def disparity_back(self, disparity: torch.Tensor) -> torch.Tensor:
        """(B, 1, h, w) px at the network size -> (B, 1, H, W) px at the image size."""
        if self.mode == "resize":
            return resize_disparity(disparity, self.size)
        return crop_top_left_padding(disparity, self.size)

    def mask_back(self, mask: torch.Tensor) -> torch.Tensor:
        """(B, 1, h, w) soft mask -> (B, 1, H, W): resized without any scaling, or cropped."""
        if self.mode == "resize":
            return F.interpolate(mask, size=self.size, mode="bilinear", align_corners=False)
        return crop_top_left_padding(mask, self.size)


def authors_geometry(kind: str, height: int, width: int) -> AuthorsGeometry:
    """The authors' geometry for an image of ``kind`` (a dataset kind name) and size (height, width)."""
    _check_kind(kind)
    return AuthorsGeometry(kind, (height, width), authors_network_size(height, width), AUTHORS_GEOMETRY[kind])


def authors_epe_valid(gt: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Pixels their EPE counts: ``0 < gt < 192`` (and ``valid`` where given)."""
    g = np.nan_to_num(np.asarray(gt, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    v = (g > 0) & (g < AUTHORS_MAX_DISP)
    return v if valid is None else v & np.asarray(valid, dtype=bool)


def authors_d1_valid(gt: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Pixels their KITTI 3-px error counts: ``gt > 0`` (no upper bound; and ``valid`` where given)."""
    g = np.nan_to_num(np.asarray(gt, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    v = g > 0
    return v if valid is None else v & np.asarray(valid, dtype=bool)


def authors_d1_outliers(err: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Their outlier: not (``err < 3`` or ``err < 0.05 gt``), i.e. ``err >= 3`` and ``err >= 0.05 gt``; a NaN error
    is an outlier."""
    return ~((err < AUTHORS_D1_ABS_PX) | (err < AUTHORS_D1_REL * gt))


def _as_image(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(f"expected one image (H, W), got shape {np.shape(x)}")
    return a.astype(np.float64, copy=False)


class AuthorsMetrics:
    """EPE and D1 as the authors compute and average them: images are grouped into consecutive batches of
    ``batch_size`` (the last one may be smaller), each batch pools its pixels, and the batch values are averaged
    (EPE weighted by images per batch, NaN batches left out; D1 plain over batches that have a valid pixel).

    ``compute()`` keys: ``epe`` (px), ``d1_all`` (percent), ``count`` (images), ``pixels`` (pixels the EPE
    counted), ``batches``; a key without a defined value is absent.
    """

    def __init__(self, batch_size: int) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self._count = 0
        self._pixels = 0
        self._batches = 0
        self._epe_sum = 0.0  # sum of batch EPE x images in the batch
        self._epe_images = 0
        self._d1_sum = 0.0  # sum of batch D1 rates
        self._d1_batches = 0
        self._open = [0, 0.0, 0, 0, 0]  # images, |err| sum, EPE pixels, D1 outliers, D1 pixels

    def update(self, pred: Any, gt: Any, valid: Any = None) -> None:
        """One image: ``pred``, ``gt`` in px, (H, W) (or with leading 1s); ``valid`` an optional bool mask."""
        p, g = _as_image(pred), _as_image(gt)
        if p.shape != g.shape:
            raise ValueError(f"pred shape {p.shape} does not match gt shape {g.shape}")
        v = None if valid is None else _as_image(valid).astype(bool)
        ev = authors_epe_valid(g, v)
        dv = authors_d1_valid(g, v)
        o = self._open
        o[0] += 1
        o[1] += float(np.abs(p[ev] - g[ev]).sum())
        o[2] += int(ev.sum())
        o[3] += int(authors_d1_outliers(np.abs(p[dv] - g[dv]), g[dv]).sum())
        o[4] += int(dv.sum())
        self._count += 1
        self._pixels += int(ev.sum())
        if o[0] == self.batch_size:
            self._close()

    def _close(self) -> None:
        images, abs_sum, n_epe, outliers, n_d1 = self._open
        if images:
            self._batches += 1
            epe = abs_sum / n_epe if n_epe else math.nan
            if epe == epe:  # their `loss == loss`: a NaN batch is not recorded
                self._epe_sum += epe * images
                self._epe_images += images
            if n_d1:
                self._d1_sum += outliers / n_d1
                self._d1_batches += 1
        self._open = [0, 0.0, 0, 0, 0]

    def compute(self) -> dict[str, float]:
        """The averages so far, the last partial batch included (the state is not changed)."""
        saved = (list(self._open), self._batches, self._epe_sum, self._epe_images, self._d1_sum, self._d1_batches)
        self._close()
        out: dict[str, float] = {"count": float(self._count), "pixels": float(self._pixels)}
        out["batches"] = float(self._batches)
        if self._epe_images:
            out["epe"] = self._epe_sum / self._epe_images
        if self._d1_batches:
            out["d1_all"] = 100.0 * self._d1_sum / self._d1_batches
        self._open, self._batches, self._epe_sum, self._epe_images, self._d1_sum, self._d1_batches = saved
        return out
