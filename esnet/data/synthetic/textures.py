"""Textures: cheap random noise, band-limited pyramids and fields, colour helpers and the style painters."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

_F32 = np.float32

# paint(rng, u (1, w), v (h, 1)) -> texture (h, w, 3) float32 at left-image coordinates.
Painter = Callable[[np.random.Generator, np.ndarray, np.ndarray], np.ndarray]


def _uniform01(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Uniform [0, 1) on 256 levels, float32, drawn as random bytes (several times cheaper than floats)."""
    n = np.frombuffer(rng.bytes(int(np.prod(shape))), np.uint8).reshape(shape)
    return cv2.addWeighted(n, 1 / 256, n, 0.0, 0.5 / 256, dtype=cv2.CV_32F).reshape(shape)


def _white(rng: np.random.Generator, shape: tuple[int, ...], std: float) -> np.ndarray:
    """Zero-mean uniform white noise of the given std, float32 (256 levels; once smoothed into textures or
    added to a rendered image, as good as Gaussian noise for matching purposes, and much cheaper)."""
    n = np.frombuffer(rng.bytes(int(np.prod(shape))), np.uint8).reshape(shape)
    scale = std / np.sqrt((256**2 - 1) / 12)  # uniform on {0..255}: mean 127.5, std sqrt((256^2 - 1) / 12)
    return cv2.addWeighted(n, scale, n, 0.0, -127.5 * scale, dtype=cv2.CV_32F).reshape(shape)


def _pyramid(rng: np.random.Generator, h: int, w: int, amps: tuple[float, ...], ch: int = 1) -> np.ndarray:
    """Sum of smooth random octaves (h, w, ch) float32; amps[l - 1] = std of the octave with ~2**l px features.

    Built coarse to fine with Gaussian pyramid up-sampling (fast, smooth and band-limited, so resampling it
    by linear interpolation in the other view is faithful).
    """
    sizes = [(h, w)]
    for _ in amps:
        sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
    acc = None
    for lev in range(len(amps), 0, -1):
        hh, ww = sizes[lev]
        if amps[lev - 1] > 0:
            # One pyrUp of white noise leaves std ~0.5 whatever follows, hence the factor 2.
            n = _white(rng, (hh, ww, ch), 2.0 * amps[lev - 1])
            acc = n if acc is None else acc + n
        elif acc is None:
            continue
        acc = cv2.pyrUp(acc, dstsize=(sizes[lev - 1][1], sizes[lev - 1][0])).reshape(sizes[lev - 1] + (ch,))
    return np.zeros((h, w, ch), _F32) if acc is None else acc


def _field(rng: np.random.Generator, h: int, w: int, cell: float, ch: int = 1) -> np.ndarray:
    """Smooth zero-mean, unit-std random field (h, w, ch) float32 with features about `cell` px wide."""
    lev = max(1, int(round(np.log2(max(cell, 2.0)))))
    return _pyramid(rng, h, w, (0.0,) * (lev - 1) + (1.0,), ch)


def _colour(rng: np.random.Generator, lo: float = 25, hi: float = 230) -> np.ndarray:
    return rng.uniform(lo, hi, 3).astype(_F32)


# numpy is slow at broadcasting over a trailing axis of 3; OpenCV handles channels natively, so the helpers
# below build and combine colour images with cv2 calls.


def _affine3(planes: np.ndarray, M) -> np.ndarray:
    """Colour image (h, w, 3): out_k = sum_j M[k, j] * planes_j + M[k, 3] for planes (h, w, 3), M (3, 4)."""
    return cv2.transform(planes, np.asarray(M, _F32))


def _affine1(m: np.ndarray, scale, offset) -> np.ndarray:
    """Colour image (h, w, 3) = scale (3,) * m (h, w) + offset (3,)."""
    # cv2.transform is only fast for square channel maps, hence 3 -> 3 on a replicated plane.
    return _affine3(_c3(m), np.hstack([np.diag(np.broadcast_to(scale, 3)), np.reshape(offset, (3, 1))]))


def _c3(m: np.ndarray) -> np.ndarray:
    """(h, w) float32 -> (h, w, 3) contiguous copy per channel."""
    m = np.ascontiguousarray(m, _F32)
    return cv2.merge([m, m, m])


def _paste(dst: np.ndarray, src: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """dst with src copied in where mask (h, w) bool is True (in place)."""
    return cv2.copyTo(src, mask.astype(np.uint8), dst)


def _noise_texture(rng, u, v, base=None, amp: float = 12.0, levels: int = 6, chroma: float = 0.35, tilt=None):
    """Multi-octave coloured noise around a base colour (natural-looking texture); amp ~ std per octave.

    tilt: log-slope of the octave stds per octave (< 0: grainy, > 0: blotchy); random in +-0.25 by default.
    """
    h, w = v.shape[0], u.shape[1]
    base = _colour(rng) if base is None else np.asarray(base, _F32)
    tilt = rng.uniform(-0.25, 0.25) if tilt is None else tilt
    amps = tuple(amp * float(np.exp(tilt * (lev - levels / 2))) for lev in range(1, levels + 1))
    n = _pyramid(rng, h, w, amps, 3)
    # Mostly luminance (all channels together, tinted) plus some independent chroma.
    tint = rng.uniform(0.6, 1.4, 3)
    mix = np.outer(tint, np.ones(3)) / np.sqrt(3) * (1 - chroma) + np.eye(3) * chroma
    return _affine3(n, np.hstack([mix, base[:, None]]))


def _weak_texture(rng, u, v):
    """Nearly uniform colour with a faint smooth variation (weakly textured, hard to match)."""
    h, w = v.shape[0], u.shape[1]
    lum = _pyramid(rng, h, w, (0.6, 0.4, 0.3, 0.5, 1.0, 1.5))
    amp = rng.uniform(0.7, 2.0)
    return _affine1(lum[..., 0], amp, _colour(rng))


def _periodic(rng, u, v, checker: bool, scale: float):
    """Smoothed stripes or checkerboard of two colours (repetitive pattern), period ~5-24 px * scale."""
    period = rng.uniform(5, 24) * max(scale, 0.4)
    th = rng.uniform(0, np.pi)
    cu, su = np.cos(th), np.sin(th)
    p = (u * cu + v * su) * _F32(2 * np.pi / period)
    wave = np.sin(p + _F32(rng.uniform(0, 6.3)))
    if checker:
        q = (v * cu - u * su) * _F32(2 * np.pi / (period * rng.uniform(0.7, 1.4)))
        wave *= np.sin(q + _F32(rng.uniform(0, 6.3)))
    sharp = rng.uniform(1.5, 4.0)
    # A clipped sine: soft-edged (a few px ramps), so both views resample it faithfully.
    m = np.clip(wave * _F32(sharp), -1, 1) * _F32(0.5) + _F32(0.5)
    c1, c2 = _colour(rng), _colour(rng)
    tex = _affine1(m, c2 - c1, c1)
    return tex + _F32(3.0) * _field(rng, m.shape[0], m.shape[1], 2, 3)


def _leaves(rng, u, v, scale: float):
    """Dead-leaves texture: overlapping discs, ellipses and quads of random colours whose radii follow a
    density ~ r^-3 (scale invariant: about equal contrast per octave, the 1/f amplitude spectrum of natural
    images), with sharp anti-aliased edges, plus faint grain inside each leaf.

    Colours are drawn around a palette of a few hues, so a texture reads as one material, not confetti.
    """
    h, w = v.shape[0], u.shape[1]
    r_min = max(1.5, 2.5 * scale)
    r_max = max(4.0 * r_min, 0.35 * min(max(h, 8), max(w, 8)), 6.0)
    # Inverse CDF of p(r) ~ r^-3 on [r_min, r_max]; leaves of mean aspect 0.65 over the canvas grown by r_max,
    # enough to cover it about four times (little of the base colour stays visible).
    a, b = r_min**-2, r_max**-2
    mean_area = 0.65 * np.pi * 2 * np.log(r_max / r_min) / (a - b)
    n = int(np.clip(4.0 * (h + 2 * r_max) * (w + 2 * r_max) / mean_area, 8, 100_000))
    radius = (a - rng.random(n) * (a - b)) ** -0.5
    cx, cy = rng.uniform(-r_max, w + r_max, n), rng.uniform(-r_max, h + r_max, n)
    palette = np.stack([_colour(rng, 10, 245) for _ in range(int(rng.integers(2, 6)))])
    pick = rng.integers(0, len(palette), n)
    colour = np.clip(palette[pick] + rng.normal(0, rng.uniform(8, 30), (n, 3)), 0, 255)
    aspect = rng.uniform(0.3, 1.0, n)
    angle = rng.uniform(0, 180, n)
    kind = rng.random(n)
    canvas = np.empty((h, w, 3), _F32)
    canvas[:] = palette[0]
    shift = 4  # cv2 draws with 1/16 px sub-pixel positions
    S = 1 << shift
    for i in range(n):  # random depth order: big leaves cover small ones as often as the reverse
        c = tuple(float(x) for x in colour[i])
        centre = (int(cx[i] * S), int(cy[i] * S))
        axes = (max(1, int(radius[i] * S)), max(1, int(radius[i] * aspect[i] * S)))
        if kind[i] < 0.7:
            cv2.ellipse(canvas, centre, axes, angle[i], 0, 360, c, -1, cv2.LINE_AA, shift)
        else:
            box = cv2.boxPoints(((cx[i], cy[i]), (2 * radius[i], 2 * radius[i] * aspect[i]), angle[i]))
            cv2.fillConvexPoly(canvas, np.round(box * S).astype(np.int32), c, cv2.LINE_AA, shift)
    grain = _pyramid(rng, h, w, (rng.uniform(1, 4), rng.uniform(1, 3)), 1)[..., 0]
    return canvas + _c3(grain)


def _shading(rng, tex, u, v):
    """A smooth brightness gradient (lighting baked into the texture: identical in both views)."""
    h, w = tex.shape[:2]
    gx, gy = rng.uniform(-0.3, 0.3, 2)
    un = (u - u.mean()) * _F32(gx / max(w, 1))
    vn = (v - v.mean()) * _F32(gy / max(h, 1))
    return tex * _c3(1 + un + vn)


def _style_painter(style: str, scale: float) -> Painter:
    def paint(rng, u, v):
        if style == "noise":
            tex = _noise_texture(rng, u, v, amp=rng.uniform(6, 16))
        elif style == "weak":
            tex = _weak_texture(rng, u, v)
        elif style == "leaves":
            tex = _leaves(rng, u, v, scale)
        else:
            tex = _periodic(rng, u, v, checker=style == "checker", scale=scale)
        return _shading(rng, tex, u, v)

    return paint
