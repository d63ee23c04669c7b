"""Readers and writers for the stereo file formats (PFM, uint16 disparity PNG, RGB images, masks).

Every reader raises :class:`DataError` naming the path and the problem; every writer creates parent
directories and writes atomically (temp file in the target directory, then ``os.replace``), so a writer
killed mid-way never leaves a half-written file under the final name. Writers do not fsync: atomic
naming protects against a killed process, which is the failure mode that matters for data generation.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from esnet.errors import DataError
from esnet.fileio import atomic_write_bytes

__all__ = [
    "DataError",
    "read_pfm",
    "write_pfm",
    "read_disparity_png",
    "write_disparity_png",
    "read_image",
    "write_image",
    "read_mask_png",
    "write_mask_png",
]

# PFM dimensions above this are treated as a corrupt header rather than attempted.
_MAX_PFM_DIM = 1 << 16
# Magic, width, height, scale, then exactly one whitespace byte before the binary data.
_PFM_HEADER = re.compile(rb"\A\s*(P[Ff])\s+(\S+)\s+(\S+)\s+(\S+)\s")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"


# --------------------------------------------------------------------------------------------- helpers


def _read_bytes(path: str | os.PathLike) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    # Data files are regenerable: atomic (a killed writer leaves no half file) but not fsynced.
    atomic_write_bytes(path, data, durable=False)


def _decode(path: str | os.PathLike, flags: int) -> np.ndarray:
    """Decode a PNG/JPEG through OpenCV, with truncation detected explicitly for PNG."""
    data = _read_bytes(path)
    if not data:
        raise DataError(f"{path}: empty file")
    # OpenCV 5 returns None on truncated PNGs, older builds may return a partial image with only a
    # warning; a PNG always ends with the IEND chunk, so check for it ourselves.
    if data.startswith(_PNG_SIGNATURE) and _PNG_IEND not in data[-1024:]:
        raise DataError(f"{path}: truncated PNG (no IEND chunk at the end)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise DataError(f"{path}: not a decodable image (corrupt, truncated or unsupported format)")
    return img


def _encode(path: str | os.PathLike, img: np.ndarray, params: list[int] | None = None) -> bytes:
    suffix = Path(path).suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"{path}: unsupported image suffix {suffix!r} (use .png, .jpg or .jpeg)")
    ok, buf = cv2.imencode(suffix, img, params or [])
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode an array of shape {img.shape} dtype {img.dtype}")
    return buf.tobytes()


# --------------------------------------------------------------------------------------------- PFM


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file: float32 (H, W) for ``Pf`` or (H, W, 3) for ``PF``, top row first.

    The scale's sign gives the byte order (negative = little-endian); its magnitude is ignored.
    """
    data = _read_bytes(path)
    m = _PFM_HEADER.match(data[:512])
    if m is None:
        if data.lstrip()[:2] not in (b"PF", b"Pf"):
            raise DataError(f"{path}: not a PFM file (magic must be 'PF' or 'Pf')")
        raise DataError(f"{path}: malformed PFM header (expected 'PF|Pf W H scale')")
    magic, w_tok, h_tok, s_tok = m.groups()
    try:
        width, height = int(w_tok), int(h_tok)
        scale = float(s_tok)
    except ValueError:
        raise DataError(
            f"{path}: non-numeric PFM header fields (width={w_tok!r}, height={h_tok!r}, scale={s_tok!r})"
        ) from None
    if not (0 < width <= _MAX_PFM_DIM and 0 < height <= _MAX_PFM_DIM):
        raise DataError(f"{path}: absurd PFM dimensions {width}x{height}")
    if scale == 0 or not np.isfinite(scale):
        raise DataError(f"{path}: invalid PFM scale {s_tok!r} (must be a non-zero number)")
    channels = 3 if magic == b"PF" else 1
    expected = width * height * channels * 4
    start = m.end()
    available = len(data) - start
    if available < expected:
        raise DataError(
            f"{path}: truncated PFM: header says {width}x{height}x{channels} float32 "
            f"({expected} bytes) but only {available} bytes follow the header"
        )
    if available > expected:
        # Tolerate extra header whitespace (e.g. '\r\n' line ends) but nothing else.
        extra = data[start : len(data) - expected]
        if extra.strip():
            raise DataError(
                f"{path}: PFM holds {available} data bytes, header says {expected} ({width}x{height}x{channels})"
            )
        start = len(data) - expected
    dtype = "<f4" if scale < 0 else ">f4"
    arr = np.frombuffer(data, dtype=dtype, count=width * height * channels, offset=start)
    shape = (height, width, 3) if channels == 3 else (height, width)
    # Rows are stored bottom-to-top; flip and convert to native-endian contiguous float32.
    return np.ascontiguousarray(arr.reshape(shape)[::-1], dtype=np.float32)


def write_pfm(path: str | os.PathLike, array: np.ndarray, little_endian: bool = True) -> None:
    """Write float32 (H, W) as ``Pf`` or (H, W, 3) as ``PF``, rows bottom-to-top."""
    a = np.asarray(array)
    if a.ndim == 2:
        magic = "Pf"
    elif a.ndim == 3 and a.shape[2] == 3:
        magic = "PF"
    else:
        raise ValueError(f"{path}: PFM needs an (H, W) or (H, W, 3) array, got shape {a.shape}")
    height, width = a.shape[:2]
    if height == 0 or width == 0:
        raise ValueError(f"{path}: cannot write an empty PFM of shape {a.shape}")
    header = f"{magic}\n{width} {height}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    body = np.ascontiguousarray(a[::-1], dtype="<f4" if little_endian else ">f4").tobytes()
    _atomic_write_bytes(path, header + body)


# --------------------------------------------------------------------------------------------- disparity PNG


def read_disparity_png(path: str | os.PathLike, scale: float = 256.0) -> tuple[np.ndarray, np.ndarray]:
    """Read a uint16 disparity PNG (KITTI/DrivingStereo style).

    Returns ``(disparity, valid)``: float32 (H, W) in pixels (raw / scale, 0 where invalid) and
    bool (H, W), False where the raw value is 0.
    """
    raw = _decode(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise DataError(f"{path}: disparity PNG must be single-channel, got shape {raw.shape}")
    if raw.dtype != np.uint16:
        raise DataError(f"{path}: disparity PNG must be 16-bit (uint16), got {raw.dtype}")
    valid = raw > 0
    disparity = raw.astype(np.float32) * np.float32(1.0 / scale)
    return disparity, valid


def write_disparity_png(
    path: str | os.PathLike,
    disparity: np.ndarray,
    scale: float = 256.0,
    valid: np.ndarray | None = None,
) -> None:
    """Write float (H, W) disparity in pixels as uint16 ``round(d * scale)``, 0 = invalid.

    A pixel is written as invalid (0) where ``valid`` is False, the value is non-finite or <= 0.
    A pixel marked valid (``valid`` True, or ``valid`` None) holding a negative finite value raises
    ValueError. Valid positive values that would round to 0 are stored as 1 so they stay valid;
    values above 65535 / scale are clipped to 65535.
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"{path}: disparity must be (H, W), got shape {d.shape}")
    marked = np.ones(d.shape, bool) if valid is None else np.asarray(valid, dtype=bool)
    if marked.shape != d.shape:
        raise ValueError(f"{path}: valid mask shape {marked.shape} != disparity shape {d.shape}")
    finite = np.isfinite(d)
    negative = marked & finite & (d < 0)
    if negative.any():
        raise ValueError(f"{path}: {int(negative.sum())} valid pixels have negative disparity")
    keep = marked & finite & (d > 0)
    raw = np.zeros(d.shape, np.uint16)
    raw[keep] = np.clip(np.rint(d[keep] * scale), 1, 65535).astype(np.uint16)
    _atomic_write_bytes(path, _encode(path, raw))


# --------------------------------------------------------------------------------------------- images


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit image as uint8 (H, W, 3) RGB.

    Grayscale images are replicated to three channels and an alpha channel is dropped; non-8-bit
    images raise DataError.
    """
    img = _decode(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint8:
        raise DataError(f"{path}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2RGB)
    raise DataError(f"{path}: unsupported channel count {img.shape[2]}")


def write_image(path: str | os.PathLike, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write uint8 (H, W, 3) RGB as PNG or JPEG, chosen by the path's suffix."""
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{path}: write_image needs uint8 (H, W, 3), got {a.dtype} {a.shape}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if Path(path).suffix.lower() != ".png" else None
    _atomic_write_bytes(path, _encode(path, cv2.cvtColor(a, cv2.COLOR_RGB2BGR), params))


# --------------------------------------------------------------------------------------------- masks


def read_mask_png(path: str | os.PathLike) -> np.ndarray:
    """Read a single-channel uint8 or uint16 PNG as bool (H, W): True where the value is > 0.

    Used for our occlusion masks (uint8 0/255) and KITTI ``obj_map`` (0 = background).
    """
    img = _decode(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        raise DataError(f"{path}: mask PNG must be single-channel, got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16):
        raise DataError(f"{path}: mask PNG must be uint8 or uint16, got {img.dtype}")
    return img > 0


def write_mask_png(path: str | os.PathLike, mask: np.ndarray) -> None:
    """Write a bool (H, W) mask as a uint8 PNG, 255 = True, 0 = False."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"{path}: mask must be (H, W), got shape {m.shape}")
    _atomic_write_bytes(path, _encode(path, np.where(m.astype(bool), 255, 0).astype(np.uint8)))
