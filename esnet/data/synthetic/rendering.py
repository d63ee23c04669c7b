"""Exact rendering of a scene: surfaces and their textures, the z-buffer of either view, the texture atlas,
shading and true occlusion masks (see the package docstring)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from esnet.data.synthetic.shapes import _Everywhere
from esnet.data.synthetic.textures import Painter

_F32 = np.float32
_OCC_TOL = 0.01  # px: a surface in front must be nearer by more than this to occlude (float32 round-off)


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
