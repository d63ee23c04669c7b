"""`orchestrate evaluate`, `predict` and `data check`: a checkpoint or a dataset, outside any pipeline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from esnet.allocator import retain_freed_memory
from esnet.data import DataError, build_dataset, normalize, read_image, write_disparity_png, write_pfm
from esnet.data.kinds import DATASET_KINDS
from esnet.metrics import DisparityMetrics
from esnet.models import auto_scale, load_model, predict
from esnet.progress import Progress
from esnet.protocols import AUTHORS_KINDS, AuthorsMetrics
from stages.evaluation import predictions, refined, score, sgbm_predictions, sharpen, visualize_pair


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


DEVICES = ("auto", "cpu", "cuda")
PREDICTION_FORMATS = ("pfm", "kitti")


def resolve_device(name: str) -> torch.device:
    """`auto` (CUDA when available, else the CPU), `cpu` or `cuda`; ValueError (one line) for CUDA without one."""
    if name not in DEVICES:
        raise ValueError(f"--device {name!r}: expected one of {', '.join(DEVICES)}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here (use --device cpu or auto)")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def kitti_submission_path(root: Path, sample_id: str, index: int, kind: str) -> Path:
    """`root/disp_0/NNNNNN_10.png`: the KITTI sample's own name for kitti2015 data, else the pair's index."""
    name = Path(sample_id).name if kind == "kitti2015" else f"{index:06d}_10"
    return root / "disp_0" / f"{name}.png"


def save_prediction(root: Path, sample_id: str, index: int, kind: str, disparity: np.ndarray, fmt: str) -> Path:
    """One prediction as `fmt`: `pfm` (float32, `root/<id>.pfm`) or `kitti` (the submission layout, uint16
    round(d x 256) clipped to 1..65535, 0 = no prediction where d <= 0)."""
    if fmt == "kitti":
        path = kitti_submission_path(root, sample_id, index, kind)
        write_disparity_png(path, np.clip(np.nan_to_num(disparity, nan=0.0), 0.0, None), scale=256.0)
        return path
    path = root / f"{sample_id}.pfm"
    write_pfm(path, disparity.astype(np.float32))
    return path


def evaluate_checkpoint(
    checkpoint: Path | None,
    data: str,
    save_predictions: Path | None,
    max_pairs: int | None,
    visualize: Path | None = None,
    method: str = "network",
    protocol: str = "devkit",
    device: str = "cpu",
    prediction_format: str = "pfm",
    scale: float | str = 1.0,
    refine: int = 0,
    match: int = 0,
    passes: int = 1,
    sgm: bool = False,
) -> dict:
    """Devkit metrics of `checkpoint` on `data`, or (method `sgbm`, no checkpoint) of OpenCV's StereoSGBM with
    esnet.classical's reference parameters; `protocol: authors` scores as the authors' code does (per pair: the
    pair as a batch of one). The network runs on `device` (`auto`, `cpu`, `cuda`); `--save-predictions` files
    are `prediction_format` (`pfm`, or `kitti`: the submission layout `disp_0/NNNNNN_10.png`). `scale`: the views'
    resize factor for the network, or "auto" (esnet.models.predict); the scores are at the pairs' own size.
    `refine`, `match`, `passes`: the radius of the guided weighted median and the half-width of the local match on
    each prediction (0: none), and how many times both run; `sgm`: semi-global matching first
    (stages.evaluation.sharpen)."""
    if prediction_format not in PREDICTION_FORMATS:
        raise ValueError(f"--format {prediction_format!r}: expected one of {', '.join(PREDICTION_FORMATS)}")
    if scale != 1.0 and (method == "sgbm" or protocol == "authors"):
        raise DataError("--scale applies to a network under the devkit protocol only (remove it)")
    dev = resolve_device(device)
    kind, root, split = parse_data(data)
    if protocol == "authors" and kind not in AUTHORS_KINDS:
        raise DataError(f"--protocol authors is defined for {', '.join(AUTHORS_KINDS)} only, not {kind}")
    dataset = build_dataset(kind, root, split)
    if method == "sgbm":
        produced = sgbm_predictions(dataset, None, max_pairs)
    else:
        retain_freed_memory()
        model = load_model(checkpoint, map_location=dev)
        if scale == "auto" and model.reference_disparity is None:
            raise DataError(f"{checkpoint}: records no training disparity range for --scale auto; give a factor")
        produced = predictions(model, dataset, dev, max_pairs, protocol, scale)
    if refine or match or sgm:
        produced = refined(produced, refine, match, passes, sgm)
    pairs, results = [], []
    total = len(dataset) if max_pairs is None else min(max_pairs, len(dataset))
    with Progress(total, f"evaluating {kind}", unit="pair") as bar:
        for i, r in enumerate(produced):
            bar.update()
            results.append(r)
            if visualize is not None:
                visualize_pair(r, visualize, i)
            entry = {"id": r.sample["id"]} if scale == 1.0 else {"id": r.sample["id"], "scale": r.scale}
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
                save_prediction(save_predictions, r.sample["id"], i, kind, r.disparity, prediction_format)
    metrics = score(results, protocol=protocol, kind=kind)
    shown = None if checkpoint is None else str(checkpoint)
    report = {"checkpoint": shown, "method": method, "data": data, "metrics": metrics, "pairs": pairs}
    return report if protocol == "devkit" else {**report, "protocol": protocol}


def predict_pair(
    checkpoint: Path,
    left: Path,
    right: Path,
    out: Path,
    device: str = "cpu",
    scale: float | str = "auto",
    refine: int = 0,
    match: int = 0,
    passes: int = 1,
    sgm: bool = False,
) -> tuple[np.ndarray, float]:
    """The disparity of one pair, written to `out`, and the resize factor used. `scale` "auto" falls back to the
    native size for a checkpoint that records no training disparity range; `refine`, `match`, `passes`, `sgm` as
    in evaluate_checkpoint."""
    dev = resolve_device(device)
    retain_freed_memory()
    model = load_model(checkpoint, map_location=dev)
    views = [read_image(p) for p in (left, right)]
    lt, rt = (torch.from_numpy(normalize(v)).permute(2, 0, 1)[None] for v in views)
    if lt.shape != rt.shape:
        raise DataError(f"{left} is {tuple(lt.shape[-2:])} but {right} is {tuple(rt.shape[-2:])}: sizes must match")
    lt, rt = lt.float().to(dev), rt.float().to(dev)
    if scale == "auto":
        scale = 1.0 if model.reference_disparity is None else auto_scale(model, lt, rt)
    d = predict(model, lt, rt, scale).disparity[0, 0].float().cpu()
    if refine or match or sgm:
        d = sharpen(d, *views, refine, match, scale, passes, sgm)
    d = d.numpy()
    if out.suffix.lower() == ".png":
        write_disparity_png(out, d)
    else:
        write_pfm(out, d.astype(np.float32))
    return d, scale


def check_dataset(
    kind: str, root: Path, split: str | None, workers: int | None = None, ray=None
) -> tuple[str, list[str]]:
    """`orchestrate data check`: the report (pairs, bad count, disparity range, the check's summary line) and the
    one-line problem of each bad sample. Only samples whose files changed since the last check are read; with
    `ray` (a RayExecutor, connected to here) as Ray tasks."""
    from .datacheck import Source, check

    dataset = build_dataset(kind, root, split)
    if ray is not None:
        ray.start()
    report = check(Source.of(kind, root, split), dataset=dataset, workers=workers, ray=ray is not None)
    bad = report.bad
    lines = [f"{kind} at {root} (split {split or 'default'}): {len(dataset)} pairs, {len(bad)} bad"]
    good = [g for g in report.stats if g]  # {}: a pair without ground truth, or with no valid pixel
    if not dataset.has_ground_truth:
        lines.append("no ground truth (no disparity files): fit for pretrain and predictions, not for scores")
    elif good:
        lo, hi = min(g["lo"] for g in good), max(g["hi"] for g in good)
        density = np.mean([g["density"] for g in good])
        lines.append(f"disparity {lo:.2f}..{hi:.2f} px, valid pixels {100 * density:.1f}% on average")
    lines.append(report.summary())
    return "\n".join(lines), bad
