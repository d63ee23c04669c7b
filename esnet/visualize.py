"""Pictures for people: colourised disparity, the KITTI devkit's error map, masks. All return RGB uint8 (H, W, 3)."""

from __future__ import annotations

import cv2
import numpy as np

# KITTI devkit error colours: bands of the normalised error min(err / 3 px, (err / gt) / 5 %), blue (good) to red.
_ERROR_BANDS = [
    (0.0, 0.0625, (49, 54, 149)),
    (0.0625, 0.125, (69, 117, 180)),
    (0.125, 0.25, (116, 173, 209)),
    (0.25, 0.5, (171, 217, 233)),
    (0.5, 1.0, (224, 243, 248)),
    (1.0, 2.0, (254, 224, 144)),
    (2.0, 4.0, (253, 174, 97)),
    (4.0, 8.0, (244, 109, 67)),
    (8.0, 16.0, (215, 48, 39)),
    (16.0, np.inf, (165, 0, 38)),
]


def colorize_disparity(
    disparity: np.ndarray, max_disp: float | None = None, valid: np.ndarray | None = None
) -> np.ndarray:
    """(H, W) disparity in px -> RGB, magma colour map over [0, max_disp] (default: the 99th percentile); invalid
    pixels black. Give prediction and ground truth the same max_disp so their colours compare."""
    d = np.nan_to_num(np.asarray(disparity, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if max_disp is None:
        max_disp = float(np.percentile(d, 99)) if d.size else 1.0
    scaled = np.clip(d / max(max_disp, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_MAGMA), cv2.COLOR_BGR2RGB)
    if valid is not None:
        rgb[~np.asarray(valid, bool)] = 0
    return rgb


def error_map(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """The devkit's error image: colour bands of min(err / 3, (err / gt) / 0.05) (1.0 = the D1 outlier limit);
    pixels without ground truth black."""
    pred, gt = np.asarray(pred, np.float32), np.asarray(gt, np.float32)
    v = (gt > 0) & np.isfinite(gt) if valid is None else np.asarray(valid, bool) & np.isfinite(gt)
    err = np.abs(pred - gt)
    norm = np.minimum(err / 3.0, err / np.maximum(gt, 1e-6) / 0.05)
    out = np.zeros((*gt.shape, 3), np.uint8)
    for lo, hi, colour in _ERROR_BANDS:
        out[v & (norm >= lo) & (norm < hi)] = colour
    return out


def gray(mask: np.ndarray) -> np.ndarray:
    """(H, W) values in [0, 1] (or bool) -> grey RGB."""
    m = np.clip(np.asarray(mask, np.float32), 0, 1)
    return np.repeat((m * 255).astype(np.uint8)[..., None], 3, axis=2)


def panel(tiles: list[np.ndarray], labels: list[str] | None = None) -> np.ndarray:
    """Stack equally wide RGB tiles vertically, each with an optional label in its corner."""
    rows = []
    for i, t in enumerate(tiles):
        t = np.ascontiguousarray(t)
        if labels:
            # White on a dark box: readable on any tile, the white of a mask included.
            (w, h), base = cv2.getTextSize(labels[i], cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
            cv2.rectangle(t, (2, 2), (10 + w, 10 + h + base), (0, 0, 0), thickness=-1)
            cv2.putText(t, labels[i], (6, 6 + h), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(t)
    return np.concatenate(rows, axis=0)
