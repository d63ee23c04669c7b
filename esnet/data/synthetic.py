"""Synthetic stereo worlds written in the exact on-disk layouts of Scene Flow, DrivingStereo and KITTI 2015.

No real dataset can be downloaded here, so demos and tests train on scenes rendered by this module and read
back, unchanged, by :mod:`esnet.data.datasets`. ``generate(kind, root, pairs, seed)`` writes one dataset.

Rendering (exact, vectorised). A scene is a list of surfaces. Each surface has a disparity that is affine in
left-image coordinates, ``d = a*x + b*y + c`` (pixels; ``|a| < 0.5``), a shape (polygon, ellipse, skyline
profile, half plane or everything) and a texture defined in left-image coordinates. A view with offset
``t`` (0 = left, 1 = right) sees, at column ``x`` of row ``y``, the surface point whose left position ``xl``
solves ``xl - t*d(xl, y) = x``, i.e. ``xl = (x + t*(b*y + c)) / (1 - t*a)``. Both views are rendered by
sampling each surface there and keeping, per pixel, the largest disparity (nearest surface; a z-buffer), so
occlusions are true ones. Occlusion ground truth is computed analytically at the exact sub-pixel position:
a left pixel at ``x`` with disparity ``d`` is *visible* in the right view iff ``x - d >= 0`` and no surface
at right position ``x - d`` has a disparity above ``d + 0.01`` (symmetrically for right pixels, with
``x + d <= W - 1``). Pixels that leave the other image are labelled occluded (255) too: they have no match.

Kinds:

- ``sceneflow``: flying textured polygons/ellipses/rods on random slanted planes in front of a slanted
  textured background plane, disparities up to ~150 px at 960 px width (scaled with width); dense PFM ground
  truth for both views; finalpass = cleanpass + per-view gain/bias/vignetting/noise. FlyingThings3D TRAIN/A
  gets most training pairs, Monkaa (fewer, larger, weaker-textured objects) and Driving (a road scene) a
  tenth each; test pairs go to FlyingThings3D TEST/A.
- ``drivingstereo`` / ``kitti2015``: road geometry. A ground plane with ``d = k*(y - y_h)`` (zero at the
  horizon ``y_h``, ``k = baseline / camera height``), side building walls (vertical planes, disparity linear
  in x, meeting the road along their base line), upright fronto-parallel obstacles (cars, poles,
  pedestrians) standing on the road (constant disparity equal to the road's at their base row), a far
  skyline layer at 1-5 px and sky at 0 px. Images carry photometric differences between the views.
  DrivingStereo ground truth is dense-ish: sky, the far layer and anything beyond ~the LiDAR range
  (``d < 0.004*W``) are invalid, rows more than 0.1*H above the horizon are invalid, 8% random drop-outs.
  KITTI ground truth is sparse LiDAR-like: 64 beam scanlines (thicker lower down, as accumulated scans
  are), 15% drop-outs, none above the top beam (about 0.07*H above the horizon), dense on cars (KITTI fits
  CAD models there); typically ~20-30% of the pixels. Occluded pixels keep their LiDAR ground truth in
  ``disp_occ_0``/``*-disparity-map`` and are removed in ``disp_noc_0``.

Side folders (ours, not in the real datasets), uint8 0/255 with 255 = pixel not visible in the other view:
Scene Flow ``occlusion/`` (``frames_*pass`` -> ``occlusion``, same relative path, left and right views),
DrivingStereo ``{split}-occlusion-map/<seq>/<stem>.png``, KITTI ``training/occlusion_0/NNNNNN_10.png``.
``synthetic.json`` at the root records kind, pairs, test_pairs, seed, size and generator version.

Determinism: every pair draws from ``numpy.random.default_rng((seed, kind, split, subset, index))`` and no
output depends on time or scheduling, so the same arguments give byte-identical files whether the pairs are
rendered serially or in a process pool.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np

from esnet.data.io import write_disparity_png, write_image, write_mask_png, write_pfm

__all__ = ["DEFAULT_SIZES", "GENERATOR_VERSION", "KINDS", "generate", "make_pair"]

GENERATOR_VERSION = "1"
KINDS = ("sceneflow", "drivingstereo", "kitti2015")
# (W, H) of the real datasets; DrivingStereo at half resolution (its uint16 / 256 maps).
DEFAULT_SIZES: dict[str, tuple[int, int]] = {
    "sceneflow": (960, 540),
    "drivingstereo": (881, 400),
    "kitti2015": (1242, 375),
}
# Top-level folders each kind writes under root (cleared when regenerating over an earlier synthetic run).
_TOP_LEVEL = {
    "sceneflow": ("FlyingThings3D", "Monkaa", "Driving"),
    "drivingstereo": tuple(
        f"{s}-{p}" for s in ("train", "test") for p in ("left-image", "right-image", "disparity-map", "occlusion-map")
    ),
    "kitti2015": ("training", "testing"),
}
_MANIFEST = "synthetic.json"
_OCC_TOL = 0.01  # px: a surface in front must be nearer by more than this to occlude (float32 round-off)
_BASELINE = 0.54  # m, KITTI's; sizes in metres convert to pixels as metres * d / baseline
_DS_TRAIN_SEQS = ("2018-07-09-16-11-56", "2018-07-10-09-54-03")
_DS_TEST_SEQS = ("2018-07-11-14-48-52",)
_MONKAA_SCENES = ("a_rain_of_stones_x2", "eating_x2")
_DRIVING_DIR = ("15mm_focallength", "scene_forwards", "fast")

_F32 = np.float32


# ============================================================================================ shapes
# A shape answers "does left-image point (u, v) lie on the surface?" for u (nr, nc) float32 and v (nr, 1)
# float32 row coordinates, and gives its bounding box in left coordinates (may be infinite).


class _Everywhere:
    x_range = (-np.inf, np.inf)
    y_range = (-np.inf, np.inf)

    def contains(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.ones(u.shape, bool)


class _Below:
    """The half plane v > y0 (the road below the horizon)."""

    def __init__(self, y0: float) -> None:
        self.y0 = float(y0)
        self.x_range = (-np.inf, np.inf)
        self.y_range = (self.y0, np.inf)

    def contains(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.broadcast_to(v > self.y0, u.shape)


class _Crossing:
    """Shapes tested by the even-odd rule on the crossings of each row with the outline."""

    def crossings(self, v: np.ndarray) -> np.ndarray:
        """Sorted x of the outline crossings on rows v (nr,), +inf padded: (nr, K) float32."""
        raise NotImplementedError

    def contains(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        xc = self.crossings(v[:, 0])
        if xc.shape[1] == 0:
            return np.zeros(u.shape, bool)
        count = np.zeros(u.shape, np.uint8)
        for k in range(xc.shape[1]):
            count += u >= xc[:, k : k + 1]
        return (count & 1).astype(bool)


class _Polygon(_Crossing):
    """Any simple polygon, vertices (N, 2) as (x, y) in left-image pixels."""

    def __init__(self, points: np.ndarray) -> None:
        self.p = np.asarray(points, np.float64)
        self.x_range = (float(self.p[:, 0].min()), float(self.p[:, 0].max()))
        self.y_range = (float(self.p[:, 1].min()), float(self.p[:, 1].max()))

    def crossings(self, v: np.ndarray) -> np.ndarray:
        x0, y0 = self.p[:, 0], self.p[:, 1]
        q = np.roll(self.p, -1, axis=0)
        x1, y1 = q[:, 0], q[:, 1]
        vv = v.astype(np.float64)[:, None]
        # Half-open rule so that a vertex on a row is counted once.
        hit = ((y0 <= vv) & (vv < y1)) | ((y1 <= vv) & (vv < y0))
        dy = np.where(y1 == y0, 1.0, y1 - y0)
        xc = np.where(hit, x0 + (vv - y0) * (x1 - x0) / dy, np.inf)
        xc.sort(axis=1)
        return xc[:, np.isfinite(xc).any(axis=0)].astype(_F32)


class _Ellipse(_Crossing):
    """Rotated ellipse: centre (cx, cy), semi-axes rx, ry (px), rotation theta (rad)."""

    def __init__(self, cx: float, cy: float, rx: float, ry: float, theta: float) -> None:
        c, s = np.cos(theta), np.sin(theta)
        self.cx, self.cy = cx, cy
        # Quadratic form A X^2 + B X Y + C Y^2 = 1 in centred coordinates.
        self.A = c * c / rx**2 + s * s / ry**2
        self.B = 2 * c * s * (1 / rx**2 - 1 / ry**2)
        self.C = s * s / rx**2 + c * c / ry**2
        det = 4 * self.A * self.C - self.B**2
        hy = np.sqrt(4 * self.A / det)
        hx = np.sqrt(4 * self.C / det)
        self.x_range = (cx - hx, cx + hx)
        self.y_range = (cy - hy, cy + hy)

    def crossings(self, v: np.ndarray) -> np.ndarray:
        Y = v.astype(np.float64) - self.cy
        disc = (self.B * Y) ** 2 - 4 * self.A * (self.C * Y * Y - 1)
        root = np.sqrt(np.maximum(disc, 0))
        lo = self.cx + (-self.B * Y - root) / (2 * self.A)
        hi = self.cx + (-self.B * Y + root) / (2 * self.A)
        xc = np.stack([lo, hi], axis=1)
        xc[disc <= 0] = np.inf
        return xc.astype(_F32)


class _Profile:
    """Region between a piecewise-linear top outline top(u) and a bottom row (the far skyline layer)."""

    def __init__(self, xs: np.ndarray, tops: np.ndarray, bottom: float) -> None:
        self.xs, self.tops, self.bottom = np.asarray(xs, np.float64), np.asarray(tops, np.float64), float(bottom)
        self.x_range = (float(self.xs[0]), float(self.xs[-1]))
        self.y_range = (float(self.tops.min()), self.bottom)

    def contains(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        top = np.interp(u, self.xs, self.tops, left=np.inf, right=np.inf)
        return (v >= top) & (v <= self.bottom)


# ============================================================================================ surfaces

Painter = Callable[[np.random.Generator, np.ndarray, np.ndarray], np.ndarray]


@dataclass
class _Surface:
    """One scene surface. plane = (a, b, c): left disparity d = a*x + b*y + c in px at left pixel (x, y).

    paint(rng, u (1, w), v (h, 1)) returns its texture (h, w, 3) float32 in [0, 255] at left coordinates.
    label > 0 marks a KITTI foreground object (a car); lidar says whether a LiDAR would return from it.
    """

    plane: tuple[float, float, float]
    shape: object
    paint: Painter
    label: int = 0
    lidar: bool = True
    role: str = "object"
    tex: np.ndarray | None = None  # filled by _prepare: texel (i, j) lies at left (u0 + j, v0 + i)
    u0: float = 0.0
    v0: int = 0

    def rows(self, H: int) -> tuple[int, int]:
        y0, y1 = self.shape.y_range
        r0 = max(0, int(np.ceil(y0))) if np.isfinite(y0) else 0
        r1 = min(H, int(np.floor(y1)) + 1) if np.isfinite(y1) else H
        return r0, r1

    def disparity_range(self, x0: float, x1: float, y0: float, y1: float) -> tuple[float, float]:
        a, b, c = self.plane
        d = [a * x + b * y + c for x in (x0, x1) for y in (y0, y1)]
        return min(d), max(d)


def _prepare(surfaces: list[_Surface], rng: np.random.Generator, W: int, H: int) -> None:
    """Paint every surface's texture over the left-coordinate domain that either view can sample."""
    for s in surfaces:
        r0, r1 = s.rows(H)
        if r0 >= r1:
            s.tex = np.zeros((1, 1, 3), _F32)
            continue
        a, b, c = s.plane
        xs = [0.0, W - 1.0]
        for y in (r0, r1 - 1):
            for xr in (0.0, W - 1.0):
                xs.append((xr + b * y + c) / (1 - a))  # right view (t = 1)
        lo, hi = min(xs), max(xs)
        lo, hi = max(lo, s.shape.x_range[0]), min(hi, s.shape.x_range[1])
        if not hi >= lo:
            lo = hi = 0.0
        # A random sub-pixel origin, so that neither view samples texel centres exactly (no view is sharper).
        s.u0 = float(np.floor(lo) - 3 + rng.random())
        w = int(np.ceil(hi - s.u0)) + 5
        s.v0 = r0
        u = (s.u0 + np.arange(w, dtype=np.float64))[None, :].astype(_F32)
        v = np.arange(r0, r1, dtype=_F32)[:, None]
        s.tex = np.ascontiguousarray(np.clip(s.paint(rng, u, v), 0, 255).astype(_F32))


# ============================================================================================ rendering


def _zbuffer(
    surfaces: list[_Surface], W: int, H: int, t: int, X: np.ndarray | None = None, slack: tuple = (0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Nearest surface seen by view t (0 left, 1 right) at view columns X (H, W) float32, or the pixel grid.

    slack = (s0, s1) promises X - x in [s0, s1] for every pixel column x, so that each surface is evaluated
    only on the columns that can see it. Returns disparity (H, W) float32 px (-inf where nothing) and, for
    the pixel grid only, the surface index (H, W) int16 (-1 where nothing) and the left-image x of the seen
    surface point (H, W) float32.
    """
    grid = X is None
    disp = np.full((H, W), -np.inf, _F32)
    sid = np.full((H, W), -1, np.int16) if grid else None
    xl_out = np.zeros((H, W), _F32) if grid else None
    for i, s in enumerate(surfaces):
        r0, r1 = s.rows(H)
        if r0 >= r1:
            continue
        a, b, c = s.plane
        y = np.arange(r0, r1, dtype=_F32)[:, None]
        # The surface's column range in view t, then the pixel columns whose query may fall in it.
        xa, xb = s.shape.x_range
        if t and np.isfinite(xa) and np.isfinite(xb):
            dmin, dmax = s.disparity_range(xa, xb, r0, r1 - 1)
            xa, xb = xa - dmax, xb - dmin
        c0 = max(0, int(np.floor(xa - slack[1]))) if np.isfinite(xa) else 0
        c1 = min(W, int(np.ceil(xb - slack[0])) + 1) if np.isfinite(xb) else W
        if c0 >= c1:
            continue
        xq = np.arange(c0, c1, dtype=_F32)[None, :] if grid else X[r0:r1, c0:c1]
        xl = (xq + (_F32(b) * y + _F32(c))) / _F32(1 - a) if t else np.broadcast_to(xq, (r1 - r0, c1 - c0))
        d = _F32(a) * xl + _F32(b) * y + _F32(c)
        if i == 0 and isinstance(s.shape, _Everywhere) and d.shape == disp.shape:
            # The first surface covers everything (background plane, sky): no comparisons needed.
            disp[:] = d
            if grid:
                sid[:] = 0
                xl_out[:] = xl
            continue
        cur = disp[r0:r1, c0:c1]
        better = s.shape.contains(xl, y) & (d > cur)
        np.copyto(cur, d, where=better)
        if grid:
            np.copyto(sid[r0:r1, c0:c1], np.int16(i), where=better)
            np.copyto(xl_out[r0:r1, c0:c1], xl, where=better)
    return disp, sid, xl_out


def _atlas(surfaces: list[_Surface]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pack all textures into one image (shelves, tallest first) so a view is shaded by a single remap.

    Returns the atlas (h, w, 3) float32 and two 256-entry lookup tables (float32, by surface index; entry
    255 = "no surface") of the offsets to add to (left x, row) to get atlas coordinates.
    """
    n = len(surfaces)
    if n >= 255:
        raise ValueError(f"at most 254 surfaces per scene, got {n}")
    width = max(32, max(s.tex.shape[1] for s in surfaces))
    order = sorted(range(n), key=lambda i: -surfaces[i].tex.shape[0])
    place = [(0, 0)] * n
    x = y = shelf = 0
    for i in order:
        h, w = surfaces[i].tex.shape[:2]
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        place[i] = (x, y)
        x, shelf = x + w, max(shelf, h)
    atlas = np.zeros((y + shelf + 1, width, 3), _F32)
    for i, s in enumerate(surfaces):
        h, w = s.tex.shape[:2]
        atlas[place[i][1] : place[i][1] + h, place[i][0] : place[i][0] + w] = s.tex
    off_u = _table([place[i][0] - s.u0 for i, s in enumerate(surfaces)], 0.0, _F32)
    off_v = _table([place[i][1] - s.v0 for i, s in enumerate(surfaces)], -1e6, _F32)
    return atlas, off_u, off_v


def _table(values: list, missing, dtype) -> np.ndarray:
    """256-entry lookup table by surface index for cv2.LUT (much faster than numpy fancy indexing)."""
    t = np.full(256, missing, dtype)
    t[: len(values)] = values
    return t


def _lookup(table: np.ndarray, sid: np.ndarray) -> np.ndarray:
    """table[sid] for surface indices (H, W) int16, -1 (no surface) mapping to entry 255."""
    return cv2.LUT(sid.astype(np.uint8), table)


def _shade(atlas: tuple, sid: np.ndarray, xl: np.ndarray) -> np.ndarray:
    """Colour (H, W, 3) float32 of a view from its z-buffer (surface index and left-image x per pixel).

    Textures are sampled bilinearly (they are band-limited, see _pyramid); rows are integers in both views,
    so only x is interpolated, and the textures' >= 3 px margins keep the taps off their atlas neighbours.
    """
    tex, off_u, off_v = atlas
    H, W = sid.shape
    mx = xl + _lookup(off_u, sid)
    my = _lookup(off_v, sid) + np.arange(H, dtype=_F32)[:, None]
    if tex.shape[0] >= 32767 or tex.shape[1] >= 32767:  # cv2.remap's limit; never reached at real sizes
        raise ValueError(f"texture atlas too large: {tex.shape}")
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _render(surfaces: list[_Surface], W: int, H: int, right_occlusion: bool = True) -> dict:
    """Both views, dense disparities of both, true occlusion masks (H, W) bool and left surface ids."""
    dl, sl, xll = _zbuffer(surfaces, W, H, 0)
    dr, sr, xlr = _zbuffer(surfaces, W, H, 1)
    cols = np.arange(W, dtype=_F32)[None, :]
    dmax = float(max(dl.max(), dr.max()))
    # Left pixel: the right view at x - d must show a surface no nearer than the pixel's own.
    xr = cols - dl
    seen_r, _, _ = _zbuffer(surfaces, W, H, 1, X=xr, slack=(-dmax, 0.0))
    out = {"disp_left": dl, "disp_right": dr, "occ_left": (xr < 0) | (seen_r > dl + _OCC_TOL), "sid_left": sl}
    if right_occlusion:
        xq = cols + dr
        seen_l, _, _ = _zbuffer(surfaces, W, H, 0, X=xq, slack=(0.0, dmax))
        out["occ_right"] = (xq > W - 1) | (seen_l > dr + _OCC_TOL)
    atlas = _atlas(surfaces)
    out["left"], out["right"] = _shade(atlas, sl, xll), _shade(atlas, sr, xlr)
    return out


# ============================================================================================ textures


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
        else:
            tex = _periodic(rng, u, v, checker=style == "checker", scale=scale)
        return _shading(rng, tex, u, v)

    return paint


def _pick(rng: np.random.Generator, probs: dict[str, float]) -> str:
    keys = list(probs)
    p = np.array([probs[k] for k in keys], np.float64)
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


# ============================================================================================ flying scenes


def _flying_scene(rng: np.random.Generator, W: int, H: int, monkaa: bool = False) -> list[_Surface]:
    """FlyingThings3D-like (or Monkaa-like: fewer, bigger, weaker-textured objects) scene."""
    s = W / 960.0
    # Background: slanted plane, 5-35 px (at 960 wide) at the centre.
    a = rng.uniform(-0.02, 0.02)
    b = rng.uniform(-0.03, 0.03)
    dc = rng.uniform(5, 35) * s
    c = dc - a * W / 2 - b * H / 2
    corners = [a * x + b * y + c for x in (0, 1.3 * W) for y in (0, H)]
    if min(corners) < 1.0:
        c += 1.0 - min(corners)
    bg_max = max(a * x + b * y + c for x in (0, 1.3 * W) for y in (0, H))
    bg_style = _pick(rng, {"noise": 0.7, "stripes": 0.15, "checker": 0.15})
    surfaces = [_Surface((a, b, c), _Everywhere(), _style_painter(bg_style, s), role="background")]

    n = int(rng.integers(3, 7)) if monkaa else int(rng.integers(6, 13))
    styles = (
        {"noise": 0.4, "weak": 0.35, "stripes": 0.15, "checker": 0.1}
        if monkaa
        else {"noise": 0.45, "weak": 0.2, "stripes": 0.2, "checker": 0.15}
    )
    d_lo, d_hi = bg_max + 3 * s, 150 * s
    objects = []
    for _ in range(n):
        cx, cy = rng.uniform(-0.1, 1.1) * W, rng.uniform(-0.1, 1.1) * H
        r = W * (rng.uniform(0.12, 0.3) if monkaa else rng.uniform(0.04, 0.2))
        kind = _pick(rng, {"ellipse": 0.3, "star": 0.45, "rod": 0.1, "box": 0.15})
        if kind == "ellipse":
            shape = _Ellipse(cx, cy, r, r * rng.uniform(0.35, 1.0), rng.uniform(0, np.pi))
        elif kind == "star":
            k = int(rng.integers(5, 11))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = r * rng.uniform(0.4, 1.0, k)
            shape = _Polygon(np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1))
        else:
            half_w = r * rng.uniform(0.4, 1.0) if kind == "box" else max(1.5, rng.uniform(1.5, 5) * s)
            half_l = r * (rng.uniform(0.5, 1.0) if kind == "box" else rng.uniform(1.5, 3.0))
            th = rng.uniform(0, np.pi)
            ex, ey = np.cos(th), np.sin(th)
            pts = [
                (cx + i * half_l * ex - j * half_w * ey, cy + i * half_l * ey + j * half_w * ex)
                for i, j in ((-1, -1), (1, -1), (1, 1), (-1, 1))
            ]
            shape = _Polygon(np.array(pts))
        d0 = d_lo + (d_hi - d_lo) * rng.random() ** 1.3
        # Slants bounded so the object never dips behind the background over its extent.
        (x0, x1), (y0, y1) = shape.x_range, shape.y_range
        ext = max(abs(x0 - cx), abs(x1 - cx), abs(y0 - cy), abs(y1 - cy), 1.0)
        smax = min(0.15, 0.4 * (d0 - d_lo + 1.0) / ext)
        oa, ob = rng.uniform(-smax, smax, 2)
        oc = d0 - oa * cx - ob * cy
        objects.append(_Surface((oa, ob, oc), shape, _style_painter(_pick(rng, styles), s)))
    return surfaces + objects


# ============================================================================================ road scenes


def _sky_painter(rng, u, v):
    """Vertical blue-to-haze gradient with faint clouds: weakly textured, at disparity 0 (or tiny)."""
    h, w = v.shape[0], u.shape[1]
    top = np.array([rng.uniform(60, 130), rng.uniform(110, 170), rng.uniform(180, 240)])
    bottom = np.array([rng.uniform(180, 225), rng.uniform(190, 230), rng.uniform(200, 240)])
    grad = np.broadcast_to(np.clip(v / max(float(v[-1, 0]), 1.0), 0, 1), (h, w))
    clouds = _field(rng, h, w, 60)[..., 0]
    M = np.stack([bottom - top, np.full(3, rng.uniform(1, 4)), np.zeros(3), top], 1)
    return _affine3(cv2.merge([np.ascontiguousarray(grad, _F32), clouds, np.zeros_like(clouds)]), M)


def _far_painter(rng, u, v):
    """Distant trees and buildings: natural greys, greens and browns."""
    base = np.array([rng.uniform(60, 160), rng.uniform(70, 165), rng.uniform(50, 150)], _F32)
    return _noise_texture(rng, u, v, base=base, amp=rng.uniform(8, 18), levels=5, chroma=0.25)


@dataclass
class _Road:
    """Road-scene geometry shared by the painters: horizon row, vanishing column, disparity slope k."""

    y_h: float
    x_vp: float
    k: float  # = baseline / camera height; road disparity = k * (y - y_h)
    cam_h: float
    f: float  # px, for dash spacing only


def _ground_painter(road: _Road) -> Painter:
    def paint(rng, u, v):
        g = rng.uniform(70, 120)
        asphalt = np.array([g, g, g * rng.uniform(0.95, 1.08)], _F32)
        # Asphalt is grainy: most of its contrast sits in the finest octaves.
        tex = _noise_texture(
            rng, u, v, base=asphalt, amp=rng.uniform(4, 8), levels=5, chroma=0.15, tilt=rng.uniform(-0.45, -0.2)
        )
        # Per row: metres to pixels, and the depth of the road there.
        rows = v[:, 0].astype(np.float64)
        dv = np.maximum(rows - road.y_h, 1e-3)
        px_per_m = dv / road.cam_h
        depth = road.f * road.cam_h / dv
        half = rng.uniform(5.5, 9.0)
        # Verge (grass, gravel or pavement) beyond the kerbs at +-half m: same plane, different texture.
        verge = np.array([rng.uniform(60, 150), rng.uniform(80, 150), rng.uniform(50, 120)], _F32)
        kerb_l = (road.x_vp - half * px_per_m).astype(_F32)[:, None]
        kerb_r = (road.x_vp + half * px_per_m).astype(_F32)[:, None]
        _paste(tex, _noise_texture(rng, u, v, base=verge, amp=rng.uniform(8, 16)), (u < kerb_l) | (u > kerb_r))
        # Lane paint 0.15 m wide: solid edge lines at +-(half - 0.3) m, dashed lines every 3.5 m between them
        # (3 m of paint every 9 m of depth). Lines are straight in the image; each row's coverage is computed
        # only in a small window around each line and ramps over one pixel (anti-aliased).
        offset = rng.uniform(-1.75, 1.75)
        dash = ((depth / 9.0 + rng.random()) % 1.0) < 0.34
        lines = [(-(half - 0.3), None), (half - 0.3, None)]
        lines += [(x, dash) for x in offset + 3.5 * np.arange(-6, 7) if abs(x) < half - 1.0]
        fade = np.clip((rows - road.y_h - 2) / 6, 0, 1)  # no paint where it would alias near the horizon
        hw = 0.075 * px_per_m  # half width, px
        k = int(np.ceil(2 * hw.max() + 4))
        u_first = float(u[0, 0])
        h, w = tex.shape[:2]
        cover = np.zeros((h, w), _F32)
        for x_line, dashed in lines:
            centre = road.x_vp + x_line * px_per_m - u_first  # texture column of the line centre, per row
            cols = np.floor(centre - hw - 1.5).astype(int)[:, None] + np.arange(k)[None, :]
            cov = np.clip(hw[:, None] - np.abs(cols - centre[:, None]) + 0.5, 0, 1) * fade[:, None]
            if dashed is not None:
                cov *= dashed[:, None]
            inside = (cols >= 0) & (cols < w) & (cov > 0)
            rr = np.broadcast_to(np.arange(h)[:, None], cols.shape)
            np.maximum.at(cover, (rr[inside], cols[inside]), cov[inside].astype(_F32))
        white = _F32(rng.uniform(190, 235))
        tex += (white - tex) * _c3(cover)
        return tex

    return paint


def _wall_painter(road: _Road, a: float) -> Painter:
    def paint(rng, u, v):
        h, w = v.shape[0], u.shape[1]
        tex = _noise_texture(rng, u, v, amp=rng.uniform(6, 14))
        d = np.maximum(_F32(a) * (u - _F32(road.x_vp)), _F32(1e-2))
        # Windows in wall coordinates (depth ~ 1/d, height ~ (y_h - v)/d): a perspective-correct repetitive grid.
        depth = _F32(_BASELINE * road.f) / d
        height = (_F32(road.y_h) - v) / d * _F32(_BASELINE)
        pz, py = rng.uniform(2.5, 5.0), rng.uniform(2.8, 3.5)
        win = ((depth / _F32(pz) + _F32(rng.random())) % 1.0 < 0.55) & (
            (height / _F32(py) + _F32(rng.random())) % 1.0 < 0.5
        )
        win &= height > 1.0
        glass = _affine1(_field(rng, h, w, 8)[..., 0], 6.0, _colour(rng, 20, 90))
        return _paste(tex, glass, win)

    return paint


def _car_painter(x0: float, x1: float, yb: float, hp: float) -> Painter:
    def paint(rng, u, v):
        h, w = v.shape[0], u.shape[1]
        body = _colour(rng, 15, 235) if rng.random() < 0.6 else np.full(3, rng.uniform(15, 235), _F32)
        tex = _affine3(_field(rng, h, w, 6, 3), np.hstack([np.eye(3) * rng.uniform(1, 4), body[:, None]]))
        rel_y = (_F32(yb) - v) / _F32(hp)  # 0 at the base, 1 at the roof
        rel_x = (u - _F32(x0)) / _F32(max(x1 - x0, 1e-3))
        glass = (rel_y > 0.58) & (rel_y < 0.95) & (rel_x > 0.1) & (rel_x < 0.9)
        reflection = _affine1(_field(rng, h, w, 10)[..., 0], 12.0, _colour(rng, 25, 70))
        _paste(tex, reflection, glass)
        lights = (rel_y > 0.35) & (rel_y < 0.5) & ((rel_x < 0.14) | (rel_x > 0.86))
        tex[lights] = (200, 30, 30)
        plate = (rel_y > 0.15) & (rel_y < 0.27) & (np.abs(rel_x - 0.5) < 0.11)
        tex[plate] = 225
        bumper = np.broadcast_to(rel_y < 0.12, (h, w))
        tex[bumper] *= _F32(0.45)
        return tex

    return paint


def _road_scene(rng: np.random.Generator, W: int, H: int, sky_disp: float = 0.0) -> list[_Surface]:
    """KITTI/DrivingStereo-like street: sky, far skyline, road plane, side walls, cars, poles, pedestrians."""
    cam_h = rng.uniform(1.5, 1.8)
    road = _Road(
        y_h=H * rng.uniform(0.38, 0.47), x_vp=W * rng.uniform(0.4, 0.6), k=_BASELINE / cam_h, cam_h=cam_h, f=1.92 * H
    )
    k, y_h = road.k, road.y_h
    surfaces = [_Surface((0.0, 0.0, sky_disp), _Everywhere(), _sky_painter, lidar=False, role="sky")]

    # Far skyline (buildings and trees) at 1-5 px, standing on the road where its disparity equals the road's.
    d_far = rng.uniform(1.0, 5.0) * min(1.0, H / 375)
    xs, tops, x = [], [], -10.0
    while x < W + 20:
        wseg = W * rng.uniform(0.02, 0.12)
        top = y_h - H * rng.uniform(0.03, 0.3)
        xs += [x, x + wseg - 1e-3]
        tops += [top, top]
        x += wseg
    base = y_h + d_far / k + 2
    surfaces.append(
        _Surface(
            (0.0, 0.0, d_far),
            _Profile(np.array(xs), np.array(tops), base),
            _far_painter,
            lidar=False,
            role="far",
        )
    )

    surfaces.append(_Surface((0.0, k, -k * y_h), _Below(y_h), _ground_painter(road), role="ground"))

    # Side walls: vertical planes at lateral offset X0 m; d = (B / X0) (x - x_vp), meeting the road at its base.
    for side in (-1, 1):
        if rng.random() < 0.55:
            X0 = side * rng.uniform(8.0, 14.0)
            a = _BASELINE / X0
            d_f = rng.uniform(d_far + 1.0, d_far + 1.0 + 12.0 * H / 375)
            d_n = 600.0  # far beyond the image: the wall runs past the camera
            top_h = rng.uniform(4.0, 15.0)  # m
            pts = []
            for d in (d_n, d_f):
                pts.append((road.x_vp + X0 * d / _BASELINE, y_h - (top_h - cam_h) * d / _BASELINE))
            for d in (d_f, d_n):
                pts.append((road.x_vp + X0 * d / _BASELINE, y_h + cam_h * d / _BASELINE + 2))
            surfaces.append(
                _Surface((a, 0.0, -a * road.x_vp), _Polygon(np.array(pts)), _wall_painter(road, a), role="wall")
            )

    # Upright obstacles on the road: base row yb, constant disparity k (yb - y_h); px per metre = d / B.
    def place(width_m, height_m, lateral):
        yb = y_h + 0.04 * (H - y_h) + (1.1 * H - y_h) * rng.random() ** 1.6
        d = k * (yb - y_h)
        m2px = d / _BASELINE
        xc = road.x_vp + lateral * m2px
        return yb, d, xc - width_m * m2px / 2, xc + width_m * m2px / 2, height_m * m2px

    label = 0
    for _ in range(int(rng.integers(2, 8))):
        sideways = rng.random() < 0.3
        width = rng.uniform(3.8, 4.6) if sideways else rng.uniform(1.6, 1.9)
        height = rng.uniform(1.9, 2.4) if rng.random() < 0.15 else rng.uniform(1.4, 1.6)
        # The first car is ahead in the ego lane or a neighbour, so (almost) every frame has one in view.
        yb, d, x0, x1, hp = place(width, height, rng.uniform(-3.0, 3.0) if label == 0 else rng.uniform(-7.0, 7.0))
        inset = (x1 - x0) * (rng.uniform(0.2, 0.35) if sideways else rng.uniform(0.08, 0.15))
        pts = [
            (x0, yb),
            (x1, yb),
            (x1, yb - 0.55 * hp),
            (x1 - inset, yb - hp),
            (x0 + inset, yb - hp),
            (x0, yb - 0.55 * hp),
        ]
        label += 1
        surfaces.append(
            _Surface((0.0, 0.0, d), _Polygon(np.array(pts)), _car_painter(x0, x1, yb, hp), label=label, role="car")
        )
    for _ in range(int(rng.integers(0, 4))):
        pole = rng.random() < 0.5
        width = rng.uniform(0.15, 0.3) if pole else rng.uniform(0.4, 0.6)
        height = rng.uniform(3.0, 6.0) if pole else rng.uniform(1.6, 1.9)
        yb, d, x0, x1, hp = place(width, height, rng.choice([-1, 1]) * rng.uniform(3.0, 7.5))
        pts = [(x0, yb), (x1, yb), (x1, yb - hp), (x0, yb - hp)]
        style = _style_painter("noise" if not pole else "weak", 0.5)
        surfaces.append(_Surface((0.0, 0.0, d), _Polygon(np.array(pts)), style, role="pole"))
    return surfaces


# ============================================================================================ cameras and gt


@functools.lru_cache(maxsize=8)
def _radius2(H: int, W: int) -> np.ndarray:
    """Squared radius from the image centre, normalised to 1 at the edge midpoints: (H, W, 3) float32."""
    x2 = ((np.arange(W) - W / 2) / (W / 2)) ** 2
    y2 = ((np.arange(H) - H / 2) / (H / 2)) ** 2
    r2 = (y2[:, None] + x2[None, :]).astype(_F32)
    out = cv2.merge([r2, r2, r2])
    out.flags.writeable = False
    return out


def _camera(rng: np.random.Generator, img: np.ndarray, noise: bool = True) -> np.ndarray:
    """Per-view photometric model: gain/bias per channel, mild vignetting, sensor noise; uint8 (H, W, 3)."""
    H, W = img.shape[:2]
    gain = rng.uniform(0.97, 1.03) * rng.uniform(0.99, 1.01, 3)
    bias = rng.uniform(-2, 2) + rng.uniform(-0.5, 0.5, 3)
    strength = rng.uniform(0.0, 0.03)
    out = cv2.scaleAdd(img * _radius2(H, W), -strength, img)  # img * (1 - strength * r^2)
    if noise:
        out += _white(rng, img.shape, rng.uniform(0.5, 1.5))
    out = cv2.transform(out, np.hstack([np.diag(gain), bias[:, None]]).astype(_F32))
    return _to_uint8(out)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    """Round and saturate float (H, W, 3) to uint8 (OpenCV rounds half to even, like np.rint)."""
    return cv2.convertScaleAbs(cv2.max(img, 0.0))


def _lidar_ok(surfaces: list[_Surface], sid: np.ndarray, disp: np.ndarray, W: int) -> np.ndarray:
    """Pixels a LiDAR would return from: not sky/far layer, and within range (d >= 0.004 W)."""
    ok_surface = _table([s.lidar for s in surfaces], False, np.uint8)
    return (_lookup(ok_surface, sid) > 0) & (disp >= 0.004 * W)


def _kitti_mask(rng: np.random.Generator, base: np.ndarray, labels: np.ndarray, y_h: float) -> np.ndarray:
    """Sparse LiDAR-like validity (H, W): 64 beam scanlines, thicker lower down, drop-outs, dense on cars."""
    H, W = base.shape
    f = 1.92 * H
    step = max(np.deg2rad(0.42), 3.0 / f)  # keep beams >= 3 px apart on small images
    mask = np.zeros((H, W), bool)
    cols = np.arange(W)
    for j in range(64):
        row = y_h - f * np.tan(np.deg2rad(2.0) - j * step)
        if row >= H:
            break
        wig = rng.uniform(0, 1.5) * np.sin(2 * np.pi * cols / (W * rng.uniform(0.5, 2.0)) + rng.uniform(0, 6.3))
        # Scans accumulated while driving hit near (low) surfaces on more rows.
        thick = 1 + int(round(2 * np.clip((row - y_h) / max(H - y_h, 1), 0, 1)))
        for dy in range(thick):
            r = np.rint(row + wig).astype(int) + dy
            ok = (r >= 0) & (r < H)
            mask[r[ok], cols[ok]] = True
    mask &= _uniform01(rng, (H, W)) > 0.15
    mask |= labels > 0
    return mask & base


def _labels(surfaces: list[_Surface], sid: np.ndarray) -> np.ndarray:
    return _lookup(_table([s.label for s in surfaces], 0, np.uint8), sid)


# ============================================================================================ pairs


def _seed(seed: int, kind: str, split: str, subset: str, index: int) -> np.random.Generator:
    key = [int(seed) & 0xFFFFFFFF, int(seed) >> 32 & 0xFFFFFFFF]
    key += [zlib.crc32(x.encode()) for x in (kind, split, subset)] + [int(index)]
    return np.random.default_rng(key)


def make_pair(
    kind: str,
    seed: int = 0,
    index: int = 0,
    size: tuple[int, int] | None = None,
    split: str = "train",
    subset: str | None = None,
    *,
    right_occlusion: bool = True,
) -> dict:
    """Render one synthetic pair in memory (what ``generate`` writes for that pair).

    subset: sceneflow ``FlyingThings3D`` (default), ``Monkaa`` or ``Driving``; ignored otherwise.
    right_occlusion: also compute ``occlusion_right`` (one more visibility pass; only Scene Flow writes it).
    Returns numpy arrays, all (H, W[, 3]): ``left``, ``right`` uint8 RGB as written (finalpass for Scene
    Flow); ``left_clean``, ``right_clean`` uint8 without photometric differences; ``disparity``,
    ``disparity_right`` float32 dense px; ``occlusion``, ``occlusion_right`` bool (True = not visible in the
    other view, including leaving it); ``valid`` bool (the ground truth the dataset kind ships: all for
    Scene Flow, dense-ish for DrivingStereo, sparse for KITTI); ``fg`` uint8 (KITTI object ids, 0 = none).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    W, H = size or DEFAULT_SIZES[kind]
    subset = subset or ("FlyingThings3D" if kind == "sceneflow" else kind)
    rng = _seed(seed, kind, split, subset, index)
    if kind == "sceneflow" and subset == "Driving":
        surfaces = _road_scene(rng, W, H, sky_disp=0.5)  # Scene Flow's sky dome has a (small) disparity
    elif kind == "sceneflow":
        surfaces = _flying_scene(rng, W, H, monkaa=subset == "Monkaa")
    else:
        surfaces = _road_scene(rng, W, H)
    _prepare(surfaces, rng, W, H)
    r = _render(surfaces, W, H, right_occlusion)
    left_clean, right_clean = _to_uint8(r["left"]), _to_uint8(r["right"])
    out = {
        "left": _camera(rng, r["left"]),
        "right": _camera(rng, r["right"]),
        "left_clean": left_clean,
        "right_clean": right_clean,
        "disparity": r["disp_left"],
        "disparity_right": r["disp_right"],
        "occlusion": r["occ_left"],
        "fg": _labels(surfaces, r["sid_left"]),
    }
    if right_occlusion:
        out["occlusion_right"] = r["occ_right"]
    if kind == "sceneflow":
        out["valid"] = r["disp_left"] > 0
    else:
        y_h = next(s for s in surfaces if s.role == "ground").shape.y0
        base = _lidar_ok(surfaces, r["sid_left"], r["disp_left"], W)
        if kind == "kitti2015":
            out["valid"] = _kitti_mask(rng, base, out["fg"], y_h)
        else:
            rows = np.arange(H)[:, None] >= y_h - 0.1 * H
            out["valid"] = base & rows & (_uniform01(rng, (H, W)) > 0.08)
    return out


# ============================================================================================ writing


@dataclass(frozen=True)
class _Task:
    kind: str
    split: str
    subset: str
    index: int
    size: tuple[int, int]
    seed: int
    paths: tuple[tuple[str, str], ...]  # (role, absolute path)


def _run_task(task: _Task) -> None:
    p = make_pair(
        task.kind, task.seed, task.index, task.size, task.split, task.subset, right_occlusion=task.kind == "sceneflow"
    )
    for role, path in task.paths:
        if role in ("left", "right", "left_clean", "right_clean"):
            write_image(path, p[role])
        elif role == "pfm_left":
            write_pfm(path, p["disparity"])
        elif role == "pfm_right":
            write_pfm(path, p["disparity_right"])
        elif role in ("occlusion", "occlusion_right"):
            write_mask_png(path, p[role])
        elif role == "disp_occ":
            write_disparity_png(path, p["disparity"], 256.0, valid=p["valid"])
        elif role == "disp_noc":
            write_disparity_png(path, p["disparity"], 256.0, valid=p["valid"] & ~p["occlusion"])
        elif role == "obj_map":
            _write_obj_map(path, p["fg"])
        else:  # pragma: no cover - programming error
            raise ValueError(role)


def _write_obj_map(path: str, labels: np.ndarray) -> None:
    # io has no label-map writer (write_mask_png forces 0/255); KITTI obj_map keeps the object ids.
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    if not cv2.imwrite(str(tmp), labels.astype(np.uint8)):
        raise OSError(f"{path}: cv2 could not write the object map")
    os.replace(tmp, path)


def _sceneflow_tasks(root: Path, pairs: int, test_pairs: int, size, seed) -> list[_Task]:
    n_sub = max(1, pairs // 10) if pairs >= 3 else 0
    plan = [("FlyingThings3D", "train", pairs - 2 * n_sub), ("Monkaa", "train", n_sub), ("Driving", "train", n_sub)]
    plan.append(("FlyingThings3D", "test", test_pairs))
    tasks = []
    for subset, split, n in plan:
        for i in range(n):
            if subset == "FlyingThings3D":
                # 10 frames (0006-0015, as in the real data) per sequence folder.
                rel = Path("TRAIN" if split == "train" else "TEST", "A", f"{i // 10:04d}")
                frame = f"{6 + i % 10:04d}"
            elif subset == "Monkaa":
                rel, frame = Path(_MONKAA_SCENES[i % len(_MONKAA_SCENES)]), f"{i // len(_MONKAA_SCENES):04d}"
            else:
                rel, frame = Path(*_DRIVING_DIR), f"{i + 1:04d}"

            def at(folder: str, view: str, suffix: str) -> str:
                return str(root / subset / folder / rel / view / (frame + suffix))  # noqa: B023

            paths = (
                ("left", at("frames_finalpass", "left", ".png")),
                ("right", at("frames_finalpass", "right", ".png")),
                ("left_clean", at("frames_cleanpass", "left", ".png")),
                ("right_clean", at("frames_cleanpass", "right", ".png")),
                ("pfm_left", at("disparity", "left", ".pfm")),
                ("pfm_right", at("disparity", "right", ".pfm")),
                ("occlusion", at("occlusion", "left", ".png")),
                ("occlusion_right", at("occlusion", "right", ".png")),
            )
            tasks.append(_Task("sceneflow", split, subset, i, size, seed, paths))
    return tasks


def _ds_stem(seq: str, i: int) -> str:
    t = datetime.strptime(seq, "%Y-%m-%d-%H-%M-%S") + timedelta(milliseconds=502 + 100 * i)
    return f"{seq}_{t.strftime('%Y-%m-%d-%H-%M-%S')}-{t.microsecond // 1000:03d}"


def _drivingstereo_tasks(root: Path, pairs: int, test_pairs: int, size, seed) -> list[_Task]:
    tasks = []
    for split, seqs, n in (("train", _DS_TRAIN_SEQS, pairs), ("test", _DS_TEST_SEQS, test_pairs)):
        per_seq = -(-n // len(seqs)) if n else 0
        for i in range(n):
            seq = seqs[i // per_seq]
            stem = _ds_stem(seq, i % per_seq)
            paths = (
                ("left", str(root / f"{split}-left-image" / seq / f"{stem}.jpg")),
                ("right", str(root / f"{split}-right-image" / seq / f"{stem}.jpg")),
                ("disp_occ", str(root / f"{split}-disparity-map" / seq / f"{stem}.png")),
                ("occlusion", str(root / f"{split}-occlusion-map" / seq / f"{stem}.png")),
            )
            tasks.append(_Task("drivingstereo", split, "drivingstereo", i, size, seed, paths))
    return tasks


def _kitti_tasks(root: Path, pairs: int, test_pairs: int, size, seed) -> list[_Task]:
    tasks = []
    for i in range(pairs):
        name = f"{i:06d}_10.png"
        folders = (
            ("left", "image_2"),
            ("right", "image_3"),
            ("disp_occ", "disp_occ_0"),
            ("disp_noc", "disp_noc_0"),
            ("obj_map", "obj_map"),
            ("occlusion", "occlusion_0"),
        )
        paths = tuple((role, str(root / "training" / f / name)) for role, f in folders)
        tasks.append(_Task("kitti2015", "train", "kitti2015", i, size, seed, paths))
    for i in range(test_pairs):
        name = f"{i:06d}_10.png"
        paths = (
            ("left", str(root / "testing" / "image_2" / name)),
            ("right", str(root / "testing" / "image_3" / name)),
        )
        tasks.append(_Task("kitti2015", "test", "kitti2015", i, size, seed, paths))
    return tasks


# Worker processes are fresh interpreters started with subprocess, not multiprocessing: fork deadlocks in
# OpenCV when the parent has used its thread pool, and spawn/forkserver re-import the caller's __main__ (which
# breaks unguarded scripts). The bootstrap registers the esnet and esnet.data packages without running their
# __init__ (which imports torch: seconds per worker), then reads the task list as JSON from stdin.
_BOOTSTRAP = """
import sys, types
for name in ("esnet", "esnet.data"):
    mod = types.ModuleType(name)
    mod.__path__ = [sys.argv[1] + "/" + name.replace(".", "/")]
    sys.modules[name] = mod
from esnet.data.synthetic import _worker_main
_worker_main()
"""


def _claim_and_run(tasks: list[_Task], claims: str) -> None:
    """Run every task this process manages to claim first (an O_EXCL file per task): dynamic load balancing
    between processes, without any shared state beyond the claims folder."""
    for i, task in enumerate(tasks):
        try:
            os.close(os.open(os.path.join(claims, str(i)), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue
        _run_task(task)


def _worker_main() -> None:
    cv2.setNumThreads(1)  # one process per core already
    job = json.load(sys.stdin)
    tasks = [
        _Task(
            t["kind"], t["split"], t["subset"], t["index"], tuple(t["size"]), t["seed"], tuple(map(tuple, t["paths"]))
        )
        for t in job["tasks"]
    ]
    _claim_and_run(tasks, job["claims"])


def _run_parallel(tasks: list[_Task], workers: int) -> None:
    """Run tasks on `workers` processes: this one plus workers - 1 subprocesses."""
    procs = []
    package_parent = str(Path(__file__).resolve().parents[2])
    with tempfile.TemporaryDirectory(prefix="esnet-synthetic-claims-") as claims:
        job = json.dumps({"claims": claims, "tasks": [t.__dict__ for t in tasks]}).encode()
        try:
            for _ in range(workers - 1):
                err = tempfile.TemporaryFile()
                proc = subprocess.Popen(
                    [sys.executable, "-c", _BOOTSTRAP, package_parent], stdin=subprocess.PIPE, stderr=err
                )
                procs.append((proc, err))
                proc.stdin.write(job)
                proc.stdin.close()
            threads = cv2.getNumThreads()
            cv2.setNumThreads(1)
            try:
                _claim_and_run(tasks, claims)
            finally:
                cv2.setNumThreads(threads)
            for proc, err in procs:
                if proc.wait() != 0:
                    err.seek(0)
                    msg = err.read().decode(errors="replace")[-4000:]
                    raise RuntimeError(f"synthetic data worker failed (exit {proc.returncode}):\n{msg}")
        finally:
            for proc, err in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                err.close()


def generate(
    kind: str,
    root: str | os.PathLike,
    pairs: int,
    seed: int = 0,
    size: tuple[int, int] | None = None,
    test_pairs: int | None = None,
    workers: int | None = None,
) -> dict:
    """Write a synthetic dataset of `kind` (sceneflow, drivingstereo, kitti2015) under `root`.

    pairs: training pairs; test_pairs: test pairs (default max(2, pairs // 10)); size: (W, H) px, default
    the real dataset's (DEFAULT_SIZES); workers: processes (default: one per available core for large
    jobs, 1 = in this process). Regenerating over an earlier synthetic run (root holds synthetic.json)
    replaces its folders; other existing data under those folder names raises FileExistsError.
    Returns {kind, root, pairs, test_pairs, size, seconds, files}.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    W, H = (int(v) for v in (size or DEFAULT_SIZES[kind]))
    if W < 32 or H < 32:
        raise ValueError(f"size must be at least 32x32, got {W}x{H}")
    test_pairs = max(2, pairs // 10) if test_pairs is None else int(test_pairs)
    t0 = time.perf_counter()
    root = Path(root)
    _clear(root, kind)
    root.mkdir(parents=True, exist_ok=True)
    manifest = {
        "generator": "esnet.data.synthetic",
        "version": GENERATOR_VERSION,
        "kind": kind,
        "pairs": int(pairs),
        "test_pairs": test_pairs,
        "seed": int(seed),
        "size": [W, H],
    }
    # Written first (incomplete) so an interrupted run is recognised as ours and may be replaced.
    (root / _MANIFEST).write_text(json.dumps({**manifest, "complete": False}, indent=2) + "\n")
    make = {"sceneflow": _sceneflow_tasks, "drivingstereo": _drivingstereo_tasks, "kitti2015": _kitti_tasks}[kind]
    tasks = make(root, int(pairs), test_pairs, (W, H), int(seed))
    if workers is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = min(cores, len(tasks)) if len(tasks) * W * H > 20 * 256 * 256 else 1
    if workers > 1 and sys.executable:  # no interpreter to start (embedded Python): run serially
        _run_parallel(tasks, workers)
    else:
        for task in tasks:
            _run_task(task)
    (root / _MANIFEST).write_text(json.dumps({**manifest, "complete": True}, indent=2) + "\n")
    return {
        "kind": kind,
        "root": str(root),
        "pairs": int(pairs),
        "test_pairs": test_pairs,
        "size": (W, H),
        "seconds": round(time.perf_counter() - t0, 3),
        "files": sum(len(t.paths) for t in tasks),
    }


def _clear(root: Path, kind: str) -> None:
    """Remove this kind's folders from an earlier synthetic run of the same kind; refuse to touch anything else."""
    present = [root / n for n in _TOP_LEVEL[kind] if (root / n).exists()]
    if not present:
        return
    try:
        earlier = json.loads((root / _MANIFEST).read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        earlier = None
    if earlier != kind:
        raise FileExistsError(
            f"{root}: already holds {present[0].name}/ and is not a synthetic {kind} root (no matching {_MANIFEST})"
        )
    for p in present:
        shutil.rmtree(p)
