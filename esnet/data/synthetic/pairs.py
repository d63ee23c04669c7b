"""One stereo pair in memory: scene, rendering, the per-view camera model and each kind's ground truth."""

from __future__ import annotations

import functools
import zlib

import cv2
import numpy as np

from esnet.data.kinds import DEFAULT_SIZES
from esnet.data.kinds import SYNTHETIC_KINDS as KINDS
from esnet.data.synthetic.rendering import _lookup, _prepare, _render, _Surface, _table
from esnet.data.synthetic.scenes import _flying_scene, _road_scene
from esnet.data.synthetic.textures import _uniform01, _white

_F32 = np.float32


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
    """Per-view photometric model: gain/bias per channel, mild vignetting, defocus, sensor noise; uint8 (H, W, 3).

    Real rigs differ between their two cameras in exposure, white balance and focus; each is drawn per view.
    """
    H, W = img.shape[:2]
    gain = rng.uniform(0.97, 1.03) * rng.uniform(0.99, 1.01, 3)
    bias = rng.uniform(-2, 2) + rng.uniform(-0.5, 0.5, 3)
    strength = rng.uniform(0.0, 0.03)
    out = cv2.scaleAdd(img * _radius2(H, W), -strength, img)  # img * (1 - strength * r^2)
    blur = rng.uniform(0.0, 0.6)
    if blur > 0.3:
        out = cv2.GaussianBlur(out, (0, 0), blur)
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
    floors: float = 0.0,
) -> dict:
    """Render one synthetic pair in memory (what ``generate`` writes for that pair).

    subset: sceneflow ``FlyingThings3D`` (default), ``Monkaa`` or ``Driving``; ignored otherwise.
    right_occlusion: also compute ``occlusion_right`` (one more visibility pass; only Scene Flow writes it).
    floors: the chance that a flying scene (FlyingThings3D, Monkaa) of the training split gets a ground plane,
    drawn from its own generator so the other pairs stay byte-identical.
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
        floor = floors > 0 and split == "train" and _seed(seed, kind, split, subset + "/floor", index).random() < floors
        surfaces = _flying_scene(rng, W, H, monkaa=subset == "Monkaa", floor=floor)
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
