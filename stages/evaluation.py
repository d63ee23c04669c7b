"""Scoring a model on a dataset: the metrics loop shared by validation during training and the `evaluate` kind
(networks, and the classical SGBM baseline)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from esnet.data import EvalTransform, normalize, write_image
from esnet.metrics import DisparityMetrics, occlusion_mask_quality
from esnet.models import auto_scale, predict
from esnet.protocols import AUTHORS_BATCH, AuthorsMetrics, authors_geometry
from esnet.refine import local_match, weighted_median
from esnet.sgm import guided_sgm
from esnet.visualize import colorize_disparity, error_map, gray, panel


@dataclass
class PairResult:
    """One evaluated pair: the raw sample (numpy), the prediction (H, W) and ESNet-M's visibility (H, W) or None."""

    sample: dict
    disparity: np.ndarray
    visibility: np.ndarray | None
    scale: float = 1.0  # the factor the views were resized by for the network


PROTOCOLS = ("devkit", "authors")


# A black pixel after ImageNet normalisation: the authors pad KITTI's raw images with black.
_BLACK = normalize(np.zeros((1, 1, 3), np.uint8))[0, 0].tolist()


def predictions(
    model: nn.Module,
    dataset,
    device: torch.device,
    max_pairs: int | None = None,
    protocol: str = "devkit",
    scale: float | str = 1.0,
) -> Iterator[PairResult]:
    """Predict every pair (the first `max_pairs`), one at a time, at full size or resized by `scale` (a factor, or
    "auto" per pair: esnet.models.predict), always scored at the pair's own size. `protocol: authors` brings the
    views to the network size and the prediction (and ESNet-M's visibility) back as the authors' code does
    (esnet.protocols: resize for Scene Flow / DrivingStereo, black top/left padding for KITTI)."""
    if protocol == "authors" and scale != 1.0:
        raise ValueError("the authors' protocol fixes the network's input size: use scale 1 with it")
    transform = EvalTransform()
    n = len(dataset) if max_pairs is None else min(max_pairs, len(dataset))
    for i in range(n):
        raw = dataset[i]
        t = transform(raw)
        left, right = t["left"][None].to(device), t["right"][None].to(device)
        if protocol == "authors":
            geo = authors_geometry(dataset.name, *left.shape[-2:])
            pred = predict(model, geo.to_network(left, _BLACK), geo.to_network(right, _BLACK))
            disparity = geo.disparity_back(pred.disparity.float())
            vis = None if pred.visibility is None else geo.mask_back(pred.visibility.float())
        else:
            factor = auto_scale(model, left, right) if scale == "auto" else scale
            pred = predict(model, left, right, factor)
            disparity, vis = pred.disparity, pred.visibility
        vis = None if vis is None else vis[0, 0].float().cpu().numpy()
        yield PairResult(raw, disparity[0, 0].float().cpu().numpy(), vis, 1.0 if protocol == "authors" else factor)


def sharpen(
    disparity: torch.Tensor,
    left: np.ndarray,
    right: np.ndarray,
    radius: int,
    match: int = 0,
    scale: float = 1.0,
    passes: int = 1,
    sgm: bool = False,
) -> torch.Tensor:
    """A (H, W) prediction of the uint8 (H, W, 3) views refined (esnet.refine): first matched within `match` px
    of itself (`local_match`; 0: not), then through the weighted median guided by the left view over windows of
    `radius` (0: not), the two `passes` times over (each pass starts from the last one's result, so a pixel
    can move up to passes x match). Both are in px of the views the network saw: a pair predicted at a factor f
    is refined at its own size with match / f and radius / f. The median comes second because it also removes
    the matcher's few false matches (docs/benchmarks.md, "Session 17"). With `sgm`, semi-global matching of the
    views at the pair's size comes first (esnet.sgm.guided_sgm; "Session 19"), and the radius is then in the
    pair's own px."""
    d, guide = disparity, torch.from_numpy(left).float() / 255
    if sgm:
        d = guided_sgm(d, left, right)[0]
    other = torch.from_numpy(right).float() / 255 if match else None
    # The SGM's map has the pair's own detail, so the median after it works in the pair's px (768x384 stand-in,
    # factor about 0.45: radius 7 there 0.790 px / bad-2 2.6 % against 1.019 / 6.1 at 7 / factor; "Session 19").
    reach, window = max(1, round(match / scale)), radius if sgm else max(1, round(radius / scale))
    for _ in range(passes):
        if match:
            d = local_match(d, guide, other, reach)
        if radius:
            d = weighted_median(d, guide, window)
    return d


def refined(
    results: Iterator[PairResult], radius: int, match: int = 0, passes: int = 1, sgm: bool = False
) -> Iterator[PairResult]:
    """Each result's disparity through `sharpen`."""
    for r in results:
        d = torch.from_numpy(r.disparity)
        d = sharpen(d, r.sample["left"], r.sample["right"], radius, match, r.scale, passes, sgm)
        yield PairResult(r.sample, d.numpy(), r.visibility, r.scale)


def sgbm_predictions(dataset, params=None, max_pairs: int | None = None) -> Iterator[PairResult]:
    """OpenCV StereoSGBM (esnet.classical, holes filled) on every pair (the first `max_pairs`), from the raw
    uint8 images; scored by `score` exactly as a network's predictions are."""
    from esnet.classical import sgbm_disparity

    n = len(dataset) if max_pairs is None else min(max_pairs, len(dataset))
    for i in range(n):
        raw = dataset[i]
        yield PairResult(raw, sgbm_disparity(raw["left"], raw["right"], params), None)


def score(
    results, max_disp: float | None = None, protocol: str = "devkit", kind: str | None = None
) -> dict[str, float]:
    """DisparityMetrics over PairResults; with ESNet-M and a true occlusion mask, also the mask's quality.
    `protocol: authors` scores EPE and D1 by the authors' rules and batch averaging for dataset `kind`
    (esnet.protocols.AuthorsMetrics) instead; the mask's quality is the same under both."""
    if protocol == "authors":
        return _score_authors(results, kind)
    metrics = DisparityMetrics(max_disp=max_disp)
    probs, truths = [], []
    for r in results:
        s = r.sample
        if "disparity" in s:
            metrics.update(r.disparity, s["disparity"], s["valid"], s.get("fg"))
        if r.visibility is not None and "occlusion" in s:
            probs.append(1.0 - r.visibility.ravel())  # occlusion probability
            truths.append(s["occlusion"].ravel())
    out = metrics.compute()
    if probs:
        out.update(occlusion_mask_quality(np.concatenate(probs), np.concatenate(truths)))
    return out


def _score_authors(results, kind: str | None) -> dict[str, float]:
    if kind not in AUTHORS_BATCH:
        raise ValueError(f"the authors' protocol is defined for {', '.join(AUTHORS_BATCH)} only, not {kind!r}")
    metrics = AuthorsMetrics(AUTHORS_BATCH[kind])
    probs, truths = [], []
    for r in results:
        s = r.sample
        if "disparity" in s:
            metrics.update(r.disparity, s["disparity"], s["valid"])
        if r.visibility is not None and "occlusion" in s:
            probs.append(1.0 - r.visibility.ravel())
            truths.append(s["occlusion"].ravel())
    out = metrics.compute()
    if probs:
        out.update(occlusion_mask_quality(np.concatenate(probs), np.concatenate(truths)))
    return out


def validate(model: nn.Module, dataset, device: torch.device, max_pairs: int | None = None) -> dict[str, float]:
    """Metrics of `model` on `dataset` (eval mode, no gradients; the train/eval mode is restored)."""
    return score(predictions(model, dataset, device, max_pairs))


def _safe(sample_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", sample_id).strip("_")[:80]


def visualize_pair(r: PairResult, folder: Path, index: int) -> Path:
    """One PNG panel for a pair: left view, prediction, truth and error (with ground truth), ESNet-M's learned
    occlusion next to the true one (where the data has it). Named by index and sample id."""
    s = r.sample
    gt = s.get("disparity")
    max_disp = float(gt[s["valid"]].max()) if gt is not None and s["valid"].any() else None
    tiles = [s["left"], colorize_disparity(r.disparity, max_disp)]
    labels = ["left", "prediction"]
    if gt is not None:
        tiles += [colorize_disparity(gt, max_disp, s["valid"]), error_map(r.disparity, gt, s["valid"])]
        labels += ["ground truth", "error (KITTI devkit colours)"]
    if r.visibility is not None:
        tiles.append(gray(1.0 - r.visibility))
        labels.append("learned occlusion (1 - mask)")
        if "occlusion" in s:
            tiles.append(gray(s["occlusion"]))
            labels.append("true occlusion")
    path = folder / f"{index:03d}_{_safe(s['id'])}.png"
    write_image(path, panel(tiles, labels))
    return path
