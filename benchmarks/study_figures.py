"""The figures of docs/results.md, from the panels the study's evaluate stages attached (left view, prediction,
truth, error in the devkit's colours), side by side:

    python benchmarks/study_figures.py --workspace /tmp/study5 --out docs/figures [--seed 0] [--only schedule]

- study_esnet_sf_ds_k_kitti.png: ESNet after SF+DS+K on synthetic KITTI's first three validation pairs;
- study_adaptation_kitti.png: the third pair, from the Scene Flow network zero-shot, after the adapting
  `pretrain`, and from StereoSGBM.

It reads the workspace's records only (the pipelines must have run with that seed); nothing is recomputed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2


def panels(workspace: Path, pipeline: str, seed: int) -> list[Path]:
    """The panel files of the pipeline's validation stage (the one named `*val`), in pair order."""
    record = workspace / "pipelines" / pipeline / f"seed-{seed}.json"
    keys = json.loads(record.read_text())["keys"]
    stage = next(name for name in keys if name.endswith("val"))
    found = sorted((workspace / "stages" / keys[stage] / "visualizations").glob("*.png"))
    if not found:
        raise SystemExit(f"{record}: stage {stage} attached no panels (run it with `visualize:`)")
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workspace", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0)
    # A workspace that reran Table III alone (docs/results.md "Session 22") has no adaptation rows.
    ap.add_argument("--only", choices=("schedule", "adaptation"), help="write one of the two figures")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.only != "adaptation":
        first = [cv2.imread(str(p)) for p in panels(args.workspace, "study_esnet_sf_ds_k", args.seed)[:3]]
        cv2.imwrite(str(args.out / "study_esnet_sf_ds_k_kitti.png"), cv2.hconcat(first))
        print(f"wrote {args.out / 'study_esnet_sf_ds_k_kitti.png'}")
    if args.only == "schedule":
        return
    rows = ("study_esnet_sf_k0", "study_esnet_sf_kstar", "study_sgbm_k")
    third = [cv2.imread(str(panels(args.workspace, p, args.seed)[2])) for p in rows]
    cv2.imwrite(str(args.out / "study_adaptation_kitti.png"), cv2.hconcat(third))
    print(f"wrote {args.out / 'study_adaptation_kitti.png'}")


if __name__ == "__main__":
    main()
