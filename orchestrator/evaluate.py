"""`orchestrate evaluate`, `predict` and `data check`: a checkpoint or a dataset, outside any pipeline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from esnet.allocator import retain_freed_memory
from esnet.data import DataError, build_dataset, normalize, read_image, write_disparity_png, write_pfm
from esnet.metrics import DisparityMetrics
from esnet.models import load_model, predict
from esnet.protocols import AUTHORS_KINDS, AuthorsMetrics
from stages.evaluation import predictions, score, sgbm_predictions, visualize_pair

from .spec import DATASET_KINDS


def parse_data(text: str) -> tuple[str, Path, str | None]:
    """`KIND=ROOT[:SPLIT]` -> (kind, root, split); DataError on a malformed value."""
    kind, sep, rest = text.partition("=")
    if not sep or kind not in DATASET_KINDS or not rest:
        raise DataError(f"--data {text!r}: expected KIND=ROOT[:SPLIT] with KIND one of {', '.join(DATASET_KINDS)}")
    root, split = rest, None
    head, colon, tail = rest.rpartition(":")
    if colon and tail and "/" not in tail:
        root, split = head, tail
    return kind, Path(root), split


def evaluate_checkpoint(
    checkpoint: Path | None,
    data: str,
    save_predictions: Path | None,
    max_pairs: int | None,
    visualize: Path | None = None,
    method: str = "network",
    protocol: str = "devkit",
) -> dict:
    """Devkit metrics of `checkpoint` on `data`, or (method `sgbm`, no checkpoint) of OpenCV's StereoSGBM with
    esnet.classical's reference parameters; `protocol: authors` scores as the authors' code does (per pair: the
    pair as a batch of one)."""
    kind, root, split = parse_data(data)
    if protocol == "authors" and kind not in AUTHORS_KINDS:
        raise DataError(f"--protocol authors is defined for {', '.join(AUTHORS_KINDS)} only, not {kind}")
    dataset = build_dataset(kind, root, split)
    if method == "sgbm":
        produced = sgbm_predictions(dataset, None, max_pairs)
    else:
        retain_freed_memory()
        produced = predictions(load_model(checkpoint), dataset, torch.device("cpu"), max_pairs, protocol)
    pairs, results = [], []
    for i, r in enumerate(produced):
        results.append(r)
        if visualize is not None:
            visualize_pair(r, visualize, i)
        entry = {"id": r.sample["id"]}
        if "disparity" in r.sample and protocol == "authors":
            a = AuthorsMetrics(1)
            a.update(r.disparity, r.sample["disparity"], r.sample["valid"])
            entry.update(a.compute())
        elif "disparity" in r.sample:
            m = DisparityMetrics()
            m.update(r.disparity, r.sample["disparity"], r.sample["valid"], r.sample.get("fg"))
            entry.update(m.compute())
        pairs.append(entry)
        if save_predictions is not None:
            write_pfm(save_predictions / f"{r.sample['id']}.pfm", r.disparity.astype(np.float32))
    metrics = score(results, protocol=protocol, kind=kind)
    shown = None if checkpoint is None else str(checkpoint)
    report = {"checkpoint": shown, "method": method, "data": data, "metrics": metrics, "pairs": pairs}
    return report if protocol == "devkit" else {**report, "protocol": protocol}


def predict_pair(checkpoint: Path, left: Path, right: Path, out: Path) -> np.ndarray:
    retain_freed_memory()
    model = load_model(checkpoint)
    lt, rt = (torch.from_numpy(normalize(read_image(p))).permute(2, 0, 1)[None] for p in (left, right))
    if lt.shape != rt.shape:
        raise DataError(f"{left} is {tuple(lt.shape[-2:])} but {right} is {tuple(rt.shape[-2:])}: sizes must match")
    d = predict(model, lt.float(), rt.float()).disparity[0, 0].numpy()
    if out.suffix.lower() == ".png":
        write_disparity_png(out, d)
    else:
        write_pfm(out, d.astype(np.float32))
    return d


def check_dataset(kind: str, root: Path, split: str | None) -> tuple[str, list[str]]:
    from .data import scan

    dataset = build_dataset(kind, root, split)
    bad, good = scan(dataset)
    lines = [f"{kind} at {root} (split {split or 'default'}): {len(dataset)} pairs, {len(bad)} bad"]
    good = [g for g in good if g]  # {}: a pair without ground truth, or with no valid pixel
    if not dataset.has_ground_truth:
        lines.append("no ground truth (no disparity files): fit for pretrain and predictions, not for scores")
    elif good:
        lo, hi = min(g["lo"] for g in good), max(g["hi"] for g in good)
        density = np.mean([g["density"] for g in good])
        lines.append(f"disparity {lo:.2f}..{hi:.2f} px, valid pixels {100 * density:.1f}% on average")
    return "\n".join(lines), bad
