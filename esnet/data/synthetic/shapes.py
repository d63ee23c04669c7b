"""Surface outlines (shapes) in left-image coordinates: half planes, polygons, ellipses, skyline profiles."""

from __future__ import annotations

import numpy as np

_F32 = np.float32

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
