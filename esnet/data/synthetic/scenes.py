"""Scene builders: FlyingThings3D/Monkaa-like flying objects and KITTI/DrivingStereo-like road scenes."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from esnet.data.synthetic.rendering import _Surface
from esnet.data.synthetic.shapes import _Below, _Ellipse, _Everywhere, _Polygon, _Profile
from esnet.data.synthetic.textures import (
    Painter,
    _affine1,
    _affine3,
    _c3,
    _colour,
    _field,
    _noise_texture,
    _paste,
    _style_painter,
)

_F32 = np.float32
_BASELINE = 0.54  # m, KITTI's; sizes in metres convert to pixels as metres * d / baseline


def _pick(rng: np.random.Generator, probs: dict[str, float]) -> str:
    keys = list(probs)
    p = np.array([probs[k] for k in keys], np.float64)
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


# ============================================================================================ flying scenes


def _flying_scene(
    rng: np.random.Generator, W: int, H: int, monkaa: bool = False, floor: bool = False
) -> list[_Surface]:
    """FlyingThings3D-like (or Monkaa-like: fewer, bigger, weaker-textured objects) scene; ``floor`` adds a ground
    plane that meets the background at a random row and slants towards the camera below it."""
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
    bg_style = _pick(rng, {"leaves": 0.45, "noise": 0.35, "stripes": 0.1, "checker": 0.1})
    surfaces = [_Surface((a, b, c), _Everywhere(), _style_painter(bg_style, s), role="background")]

    n = int(rng.integers(3, 7)) if monkaa else int(rng.integers(6, 13))
    styles = (
        {"leaves": 0.3, "noise": 0.3, "weak": 0.25, "stripes": 0.1, "checker": 0.05}
        if monkaa
        else {"leaves": 0.4, "noise": 0.3, "weak": 0.1, "stripes": 0.12, "checker": 0.08}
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
    if floor:  # drawn last, so a scene without a floor keeps every draw it had
        objects.append(_floor(rng, (a, b, c), W, H, s, d_hi))
    return surfaces + objects


def _floor(rng: np.random.Generator, background: tuple, W: int, H: int, s: float, d_hi: float) -> _Surface:
    """A floor or ground plane: equal to the background along row y_f, nearer below it, reaching a disparity
    between the background's + 8 px and 0.75 d_hi (at 960 px wide) on the bottom row. Its vertical slant (0.05 to
    0.6 px of disparity per row) is what flying scenes lack and every street or room has (KITTI's road: ~0.33)."""
    a, b, c = background
    y_f = H * rng.uniform(0.3, 0.75)
    bg_bottom = a * W / 2 + b * H + c
    target = rng.uniform(bg_bottom + 8 * s, max(bg_bottom + 9 * s, 0.75 * d_hi))
    k = float(np.clip((target - bg_bottom) / (H - y_f), 0.05, 0.6))
    style = _pick(rng, {"leaves": 0.35, "noise": 0.35, "weak": 0.1, "stripes": 0.1, "checker": 0.1})
    return _Surface((a, b + k, c - k * y_f), _Below(y_f), _style_painter(style, s), role="floor")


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
