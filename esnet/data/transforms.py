"""Training/evaluation transforms for raw stereo samples.

All randomness comes from an explicit ``np.random.Generator`` argument (never the global RNG), and
each call draws a fixed number of values in a fixed order, so a resumed run that restores the
generator state reproduces the same augmentation exactly.

Conventions: raw samples hold numpy (H, W, 3) uint8 images and (H, W) float32/bool maps (see
``esnet.data.datasets``); transform outputs hold torch tensors, images (3, h, w) and maps (1, h, w).
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np
import torch

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "EvalTransform",
    "TrainTransform",
    "authors_color_jitter",
    "color_jitter",
    "denormalize",
    "normalize",
    "pad_to_multiple",
    "random_crop",
    "random_scaled_crop",
    "unpad",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_MEAN = np.asarray(IMAGENET_MEAN, np.float32)
_STD = np.asarray(IMAGENET_STD, np.float32)
_MASK_KEYS = ("valid", "valid_noc", "occlusion", "fg", "proxy_valid")
_LUMA = (0.299, 0.587, 0.114)  # the weights cv2's RGB2GRAY uses
# ImageNet's RGB principal components (AlexNet's lighting noise): eigenvalues, eigenvectors as columns.
_PCA_EIGVAL = np.asarray([0.2175, 0.0188, 0.0045], np.float32)
_PCA_EIGVEC = np.asarray(
    [[-0.5675, 0.7192, 0.4009], [-0.5808, -0.0045, -0.8140], [-0.5836, -0.6948, 0.4203]], np.float32
)


def _spatial_keys(sample: Mapping) -> list[str]:
    hw = sample["left"].shape[:2]
    return [k for k, v in sample.items() if isinstance(v, np.ndarray) and v.ndim >= 2 and v.shape[:2] == hw]


def _crop_origin(
    image: tuple[int, int], crop: tuple[int, int], rng: np.random.Generator, kitti_rule: bool, top: int
) -> tuple[int, int]:
    """The crop's top-left (y, x): y uniform in [top, H - h] (KITTI rule: [H // 4, H - h]; either lower bound falls
    back towards 0 on a short image), then x uniform in [0, W - w]; both always drawn."""
    (H, W), (h, w) = image, crop
    lo_y = min(max(H // 4 if kitti_rule else 0, top), max(H - h, 0))
    return int(rng.integers(lo_y, max(H - h, 0) + 1)), int(rng.integers(0, max(W - w, 0) + 1))


def random_crop(
    sample: Mapping, size: tuple[int, int], rng: np.random.Generator, kitti_rule: bool = False, top: int = 0
) -> dict:
    """Crop every (H, W[, C]) array of ``sample`` to ``size = (h, w)`` at the same random offset.

    The offset is y uniform in [top, H - h] (KITTI rule: [H // 4, H - h]; either lower bound falls back
    towards 0 when the image is too short for it) and x uniform in [0, W - w]; y then x are always drawn.
    An image smaller than the crop is zero-padded at the bottom/right (images 0 = black, disparity 0,
    masks False, so padded pixels are invalid); zeros rather than edge replication so that no fake
    texture is created for the photometric loss to match. Non-array entries are copied unchanged.
    """
    h, w = int(size[0]), int(size[1])
    H, W = sample["left"].shape[:2]
    y, x = _crop_origin((H, W), (h, w), rng, kitti_rule, top)
    out = dict(sample)
    for key in _spatial_keys(sample):
        v = sample[key][y : y + h, x : x + w]
        if v.shape[0] < h or v.shape[1] < w:
            padded = np.zeros((h, w) + v.shape[2:], v.dtype)
            padded[: v.shape[0], : v.shape[1]] = v
            v = padded
        out[key] = v
    return out


_SCALED_KEYS = ("disparity", "proxy")  # maps in px of disparity: their values scale with the image


def random_scaled_crop(
    sample: Mapping,
    size: tuple[int, int],
    rng: np.random.Generator,
    scale: tuple[float, float],
    kitti_rule: bool = False,
    top: int = 0,
) -> dict:
    """Zoom the whole pair by a random factor ``s``, then crop ``size = (h, w)`` as :func:`random_crop` does.

    ``s`` is log-uniform in ``scale = (lo, hi)``, raised where needed so the zoomed image still holds the crop (a
    crop never reaches past the image). Both axes zoom by ``s`` and disparity maps (``disparity``, ``proxy``) are
    multiplied by it, so the pair stays a rectified pair of a camera ``s`` times finer: the network sees
    disparities ``s`` times larger than the dataset holds. Only the crop is resampled (one affine warp per map,
    pixel centres mapped exactly): views bilinear, disparities and masks nearest, so no disparity is invented
    across an edge and masks stay masks. RNG draws: the factor, then the crop's y and x (in zoomed pixels).
    """
    h, w = int(size[0]), int(size[1])
    H, W = sample["left"].shape[:2]
    lo, hi = float(scale[0]), float(scale[1])
    s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    s = max(s, h / H, w / W)
    # max(): H * (h / H) may round to just under h, and the crop must fit the zoomed image.
    zh, zw = max(h, int(H * s)), max(w, int(W * s))
    y, x = _crop_origin((zh, zw), (h, w), rng, kitti_rule, top)
    # Output pixel (u, v) of the crop samples the source at ((u + x + 0.5) / s - 0.5, (v + y + 0.5) / s - 0.5).
    m = np.asarray([[1 / s, 0, (x + 0.5) / s - 0.5], [0, 1 / s, (y + 0.5) / s - 0.5]], np.float64)
    flags = cv2.WARP_INVERSE_MAP
    out = dict(sample)
    for key in _spatial_keys(sample):
        v = sample[key]
        if v.dtype == bool:
            warped = cv2.warpAffine(
                v.view(np.uint8), m, (w, h), flags=flags | cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE
            ).astype(bool)
        else:
            interp = cv2.INTER_LINEAR if v.ndim == 3 else cv2.INTER_NEAREST
            warped = cv2.warpAffine(v, m, (w, h), flags=flags | interp, borderMode=cv2.BORDER_REPLICATE)
            if key in _SCALED_KEYS:
                warped = warped * np.float32(s)
        out[key] = warped
    return out


def color_jitter(
    image: np.ndarray,
    rng: np.random.Generator,
    brightness: float = 0.4,
    contrast: float = 0.4,
    saturation: float = 0.4,
) -> np.ndarray:
    """Random brightness, contrast and saturation on one (H, W, 3) RGB image.

    Input uint8 (0..255) or float in [0, 1]; returns float32 (H, W, 3) in [0, 1]. Factors are drawn
    uniform in [max(0, 1 - b), 1 + b] (three draws, always, in this order) and applied in the fixed
    order brightness, contrast, saturation (torchvision randomises the order; we do not), clipping
    to [0, 1] after each step. Contrast blends with the mean luminance of the image, saturation with
    the per-pixel luminance (0.299 R + 0.587 G + 0.114 B). Call once per view for independent jitter.
    """
    fb, fc, fs = (float(rng.uniform(max(0.0, 1.0 - s), 1.0 + s)) for s in (brightness, contrast, saturation))
    # One float32 copy; the uint8 -> [0, 1] scaling is folded into the brightness factor.
    img = np.array(image, dtype=np.float32, copy=True)
    img *= fb / 255.0 if image.dtype == np.uint8 else fb
    np.clip(img, 0.0, 1.0, out=img)
    # contrast: blend with the mean grey level (luminance is linear, so it is the weighted channel mean)
    mean = float(np.dot(cv2.mean(img)[:3], _LUMA))
    img *= fc
    img += (1.0 - fc) * mean
    np.clip(img, 0.0, 1.0, out=img)
    # saturation: blend with the per-pixel grey image (cv2 does the 3-channel blend in one SIMD pass)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    img = cv2.addWeighted(img, fs, cv2.merge((grey, grey, grey)), 1.0 - fs, 0.0)
    np.clip(img, 0.0, 1.0, out=img)
    return img


def authors_color_jitter(
    image: np.ndarray,
    rng: np.random.Generator,
    strength: float = 0.4,
    lighting: float = 0.1,
    mean_luma: float | None = None,
) -> np.ndarray:
    """The authors' colour augmentation (ESNet's utils/preprocess.py) on one (H, W, 3) RGB view.

    Input uint8 (0..255) or float in [0, 1]; returns float32 (H, W, 3), not clipped (theirs is not). Brightness
    (towards black), contrast (towards the mean luminance) and saturation (towards the per-pixel luminance) each
    blend by alpha ~ U(0, strength), so every factor lies in [1 - strength, 1], in a random order; then
    AlexNet's PCA lighting noise adds eigvec @ (N(0, lighting) * eigval) to each channel. Draws, always: the
    order (a permutation of 3), three alphas, three normals.

    ``mean_luma``: the mean luminance in [0, 1] of the uncropped view. Theirs augments the whole image and then
    crops; every step but contrast is per pixel, and contrast's mean only scales with brightness, so augmenting
    the crop with the full image's mean gives their result at a fraction of the cost.
    """
    order = rng.permutation(3)
    alphas = rng.uniform(0.0, strength, 3) if strength > 0 else np.zeros(3)
    noise = rng.normal(0.0, lighting, 3) if lighting > 0 else np.zeros(3)
    img = _to_unit_float(image, copy=True)
    mean = float(np.dot(cv2.mean(img)[:3], _LUMA)) if mean_luma is None else float(mean_luma)
    for op in order:
        a = float(alphas[op])
        if op == 0:  # brightness: blend with black
            img *= 1.0 - a
            mean *= 1.0 - a
        elif op == 1:  # contrast: blend with the mean grey level
            img *= 1.0 - a
            img += a * mean
        else:  # saturation: blend with the per-pixel grey image (luminance, hence the mean, unchanged)
            grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
            img = cv2.addWeighted(img, 1.0 - a, cv2.merge((grey, grey, grey)), a, 0.0)
    img += _PCA_EIGVEC @ (noise.astype(np.float32) * _PCA_EIGVAL)
    return img


def _to_unit_float(image: np.ndarray, copy: bool = False) -> np.ndarray:
    if image.dtype == np.uint8:
        return image.astype(np.float32) * np.float32(1.0 / 255.0)
    return np.array(image, dtype=np.float32, copy=copy or image.dtype != np.float32)


def normalize(image):
    """ImageNet normalisation of RGB in [0, 1] (uint8 input is divided by 255 first).

    numpy: (..., H, W, 3) channel-last; torch: (..., 3, H, W) channel-first. Returns float32.
    """
    if isinstance(image, torch.Tensor):
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(3, 1, 1)
        return (x - mean) / std
    x = _to_unit_float(np.asarray(image))
    return (x - _MEAN) / _STD


def denormalize(image):
    """Inverse of :func:`normalize`: back to RGB in [0, 1] (not clipped), same layout as the input."""
    if isinstance(image, torch.Tensor):
        mean = torch.tensor(IMAGENET_MEAN, dtype=image.dtype, device=image.device).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=image.dtype, device=image.device).view(3, 1, 1)
        return image * std + mean
    x = np.asarray(image, dtype=np.float32)
    return x * _STD + _MEAN


def pad_to_multiple(
    tensor: torch.Tensor, multiple: int = 64, mode: str = "replicate"
) -> tuple[torch.Tensor, tuple[int, int]]:
    """Pad the last two dims (H, W) at the bottom/right up to multiples of ``multiple``.

    ``mode="replicate"`` repeats the last row/column (avoids a hard artificial edge the network would
    respond to), ``"constant"`` pads with zeros; any dtype and leading dims work. Returns
    ``(padded, (pad_bottom, pad_right))``; :func:`unpad` crops back.
    """
    if mode not in ("replicate", "constant"):
        raise ValueError(f"mode must be 'replicate' or 'constant', got {mode!r}")
    H, W = tensor.shape[-2:]
    ph, pw = (-H) % multiple, (-W) % multiple
    if ph == 0 and pw == 0:
        return tensor, (0, 0)
    if mode == "constant":
        out = tensor.new_zeros(*tensor.shape[:-2], H + ph, W + pw)
        out[..., :H, :W] = tensor
        return out, (ph, pw)
    dev = tensor.device
    rows = torch.arange(H + ph, device=dev).clamp_(max=H - 1)
    cols = torch.arange(W + pw, device=dev).clamp_(max=W - 1)
    return tensor.index_select(-2, rows).index_select(-1, cols), (ph, pw)


def unpad(tensor: torch.Tensor, padding: tuple[int, int]) -> torch.Tensor:
    """Crop the bottom/right ``padding = (pad_bottom, pad_right)`` added by :func:`pad_to_multiple`."""
    ph, pw = padding
    H, W = tensor.shape[-2:]
    return tensor[..., : H - ph, : W - pw]


def _chw(img: np.ndarray, scale, offset) -> torch.Tensor:
    """(H, W, 3) uint8/float -> contiguous float32 (3, H, W) holding ``img[..., c] * scale[c] + offset[c]``.

    Writes through a transposed view with (3, 1, 1) factors: numpy broadcasting over a size-3 last
    axis (the obvious ``(x - mean) / std`` on HWC) is several times slower at Scene Flow crop sizes.
    """
    out = np.empty((3, *img.shape[:2]), np.float32)
    np.multiply(img.transpose(2, 0, 1), np.asarray(scale, np.float32)[:, None, None], out=out, dtype=np.float32)
    if any(offset):
        out += np.asarray(offset, np.float32)[:, None, None]
    return torch.from_numpy(out)


_UNIT = (1.0 / 255.0,) * 3
_NO_OFFSET = (0.0, 0.0, 0.0)
_NORM_SCALE = tuple(1.0 / s for s in IMAGENET_STD)
_NORM_OFFSET = tuple(-m / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD, strict=True))


def _normalized_chw(img: np.ndarray) -> torch.Tensor:
    """ImageNet-normalised (3, H, W) float32 from (H, W, 3) uint8 or [0, 1] float."""
    k = 1.0 / 255.0 if img.dtype == np.uint8 else 1.0
    return _chw(img, tuple(k * s for s in _NORM_SCALE), _NORM_OFFSET)


def _map_tensor(m: np.ndarray, dtype) -> torch.Tensor:
    """(H, W) -> contiguous (1, H, W)."""
    return torch.from_numpy(np.ascontiguousarray(m, dtype=dtype)[None])


def _to_tensors(sample: Mapping, left: np.ndarray, right: np.ndarray) -> dict:
    """Common output packing; ``left``/``right`` are the (jittered) views to normalise, (H, W, 3)."""
    out = {
        "id": sample["id"],
        "left": _normalized_chw(left),
        "right": _normalized_chw(right),
        "left_img": _chw(sample["left"], _UNIT, _NO_OFFSET),
        "right_img": _chw(sample["right"], _UNIT, _NO_OFFSET),
    }
    for key in ("disparity", "proxy"):  # proxy: a classical matcher's labels, never ground truth
        if key in sample:
            out[key] = _map_tensor(sample[key], np.float32)
    for key in _MASK_KEYS:
        if key in sample:
            out[key] = _map_tensor(sample[key], bool)
    return out


class TrainTransform:
    """Random crop (optionally of the pair zoomed by a random factor in ``scale``, :func:`random_scaled_crop`),
    per-view colour jitter, ImageNet normalisation; ``(raw_sample, rng) -> tensors``.

    Output: ``left``/``right`` float32 (3, h, w) jittered + normalised (network input);
    ``left_img``/``right_img`` float32 (3, h, w) in [0, 1], cropped but not jittered (photometric loss);
    ``disparity`` float32 (1, h, w) and ``valid`` bool (1, h, w) when present; ``valid_noc``,
    ``occlusion``, ``fg`` bool (1, h, w) when present; ``proxy`` float32 / ``proxy_valid`` bool (1, h, w) when
    present (sparse labels of a classical matcher, stages.batches.WithProxies); ``id`` str. RNG draws: the zoom
    factor (with ``scale`` only), crop y, x, then three jitter factors for the left view, then three for the right.
    """

    def __init__(
        self,
        crop: tuple[int, int],
        jitter: float = 0.4,
        kitti_rule: bool = False,
        style: str = "symmetric",
        lighting: float = 0.1,
        crop_top: int = 0,
        scale: tuple[float, float] | None = None,
    ) -> None:
        if style not in ("authors", "symmetric"):
            raise ValueError(f"unknown jitter style {style!r}: expected 'authors' or 'symmetric'")
        self.crop = (int(crop[0]), int(crop[1]))
        self.jitter = float(jitter)
        self.kitti_rule = bool(kitti_rule)
        self.style = style
        self.lighting = float(lighting) if style == "authors" else 0.0
        self.crop_top = int(crop_top)
        self.scale = None if scale is None or tuple(scale) == (1.0, 1.0) else (float(scale[0]), float(scale[1]))

    def __call__(self, sample: Mapping, rng: np.random.Generator) -> dict:
        authors = self.style == "authors" and self.jitter > 0  # jitter 0: no colour augmentation at all
        # The authors' contrast uses the whole image's mean, taken before the crop.
        means = [np.dot(cv2.mean(sample[k])[:3], _LUMA) / 255.0 for k in ("left", "right")] if authors else None
        if self.scale is None:
            s = random_crop(sample, self.crop, rng, kitti_rule=self.kitti_rule, top=self.crop_top)
        else:
            s = random_scaled_crop(sample, self.crop, rng, self.scale, kitti_rule=self.kitti_rule, top=self.crop_top)
        views = []
        for i, key in enumerate(("left", "right")):
            if authors:
                img = authors_color_jitter(s[key], rng, self.jitter, self.lighting, means[i])
            elif self.jitter > 0:
                img = color_jitter(s[key], rng, self.jitter, self.jitter, self.jitter)
            else:
                img = s[key]
            views.append(img)
        return _to_tensors(s, *views)

    def __repr__(self) -> str:
        return (
            f"TrainTransform(crop={self.crop}, jitter={self.jitter}, kitti_rule={self.kitti_rule}, "
            f"style={self.style!r}, lighting={self.lighting}, crop_top={self.crop_top}, scale={self.scale})"
        )


class EvalTransform:
    """Like :class:`TrainTransform` without crop or jitter (full-size tensors, no randomness).

    ``rng`` is accepted and ignored so both transforms share one call signature. Padding to a
    multiple of 64 is left to the evaluator (:func:`pad_to_multiple`), which knows the network.
    """

    def __call__(self, sample: Mapping, rng: np.random.Generator | None = None) -> dict:
        return _to_tensors(sample, sample["left"], sample["right"])

    def __repr__(self) -> str:
        return "EvalTransform()"
