"""What the refinement of esnet.refine (the local match, then the guided weighted median) does to a checkpoint's
predictions: the devkit scores of the same predictions unrefined and at each (match, radius, passes), the seconds
per pair, and a picture.

    python benchmarks/refine.py --checkpoint STAGE/final.pt --data KIND=ROOT[:SPLIT] [--radius 3 7 11 21]
        [--match 0 8] [--passes 1 2] [--sgm 0 1] [--scale 1|auto] [--max-pairs N] [--figure PATH --pair I]
        [--json F]

The network runs once per pair; every row refines the same predictions, so the rows differ only by the
refinement. Radius and match are in px of the views the network saw (at `--scale auto` both run at the pair's size,
divided by the factor), as `orchestrate evaluate --refine R --match M --passes N [--sgm]` takes them; `--sgm 1`
runs esnet.sgm's semi-global matching around the prediction first.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from esnet.data import build_dataset
from esnet.models import load_model
from esnet.visualize import colorize_disparity, error_map, panel
from orchestrator.evaluate import parse_data
from stages.evaluation import PairResult, predictions, refined, score


def scores(results: list[PairResult]) -> dict[str, float]:
    out = score(results)
    return {k: round(out[k], 3) for k in ("epe", "d1_all", "bad2")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--data", required=True, metavar="KIND=ROOT[:SPLIT]")
    p.add_argument("--radius", type=int, nargs="+", default=[3, 7, 11, 21], help="0: the match alone")
    p.add_argument("--match", type=int, nargs="+", default=[0], help="0: the median alone")
    p.add_argument("--passes", type=int, nargs="+", default=[1], help="match and median this many times")
    p.add_argument("--sgm", type=int, nargs="+", default=[0], choices=[0, 1], help="1: semi-global matching first")
    p.add_argument("--scale", default="1")
    p.add_argument("--max-pairs", type=int)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--figure", type=Path, help="prediction and error of --pair, unrefined and at each radius")
    p.add_argument("--pair", type=int, default=0)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    kind, root, split = parse_data(args.data)
    dataset = build_dataset(kind, root, split)
    model = load_model(args.checkpoint).eval()
    scale = args.scale if args.scale == "auto" else float(args.scale)
    t0 = time.perf_counter()
    with torch.no_grad():
        raw = list(predictions(model, dataset, torch.device("cpu"), args.max_pairs, scale=scale))
    seconds = round((time.perf_counter() - t0) / len(raw), 3)
    rows = [{"sgm": 0, "match": 0, "radius": 0, "passes": 0, **scores(raw), "s_per_pair": seconds}]
    print(json.dumps(rows[-1]), flush=True)
    by_setting = {(0, 0, 0, 0): raw}
    settings = [(g, m, r, n) for g in args.sgm for m in args.match for r in args.radius for n in args.passes]
    for sgm, match, radius, passes in settings:
        if not (match or radius or sgm) or (passes > 1 and not (match or radius)):
            continue
        t0 = time.perf_counter()
        done = by_setting[sgm, match, radius, passes] = list(refined(iter(raw), radius, match, passes, bool(sgm)))
        rows.append({"sgm": sgm, "match": match, "radius": radius, "passes": passes, **scores(done),
                     "s_per_pair": round((time.perf_counter() - t0) / len(raw), 3)})  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"checkpoint": str(args.checkpoint), "data": args.data, "rows": rows}))
    if args.figure:
        gt = raw[args.pair].sample["disparity"]
        valid = raw[args.pair].sample["valid"]
        top = float(np.percentile(gt[valid], 99)) if valid.any() else None
        columns = [panel([raw[args.pair].sample["left"], colorize_disparity(gt, top, valid)], ["left view", "truth"])]
        for (sgm, match, radius, passes), results in by_setting.items():
            d = results[args.pair].disparity
            epe = float(np.abs(d - gt)[valid].mean())
            repeat = passes if passes > 1 else 0
            shown = (("sgm", "" if sgm else 0), ("match", match), ("refine", radius), ("x", repeat))
            name = "network" if not passes else " ".join(f"{k} {v}".strip() for k, v in shown if v != 0)
            columns.append(
                panel([colorize_disparity(d, top), error_map(d, gt, valid)], [f"{name}: {epe:.2f} px", "error"])
            )
        picture = np.concatenate(columns, axis=1)
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        import cv2

        cv2.imwrite(str(args.figure), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))


if __name__ == "__main__":
    main()
