"""Tracking overhead during training: the same `train` stage logged to MLflow (the orchestrator's Tracker on a
SQLite store) and to nothing, interleaved A/B/A/B; overhead = tracked time / untracked time - 1.

    python benchmarks/tracking_overhead.py --iterations 60 --log-every 1 --repeats 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from esnet.data import SceneFlow  # noqa: E402
from esnet.data.synthetic import generate  # noqa: E402
from orchestrator.tracking import Tracker  # noqa: E402
from stages import get_kind  # noqa: E402
from stages.config import ModelConfig  # noqa: E402
from stages.local import LocalContext  # noqa: E402


class TrackedContext(LocalContext):
    tracker: Tracker | None = None
    run_id: str = ""

    def log_metrics(self, metrics, step):
        self.tracker.log_metrics(self.run_id, metrics, step)


def run_once(root: Path, work: Path, args, tracker: Tracker | None) -> float:
    cfg = get_kind("train").Config.model_validate({
        "data": "sf:train", "batch_size": 4, "crop": [128, 256],
        "rounds": [{"weights": [1, 0.5, 0.25, 0, 0, 0, 0], "iterations": args.iterations}],
        "runtime": {"num_workers": 1, "log_every": args.log_every, "checkpoint_every": 10**6, "progress": False,
                    "threads": args.threads},
    })  # fmt: skip
    cls = TrackedContext if tracker else LocalContext
    ctx = cls("bench", cfg, ModelConfig(arch="esnet", width=args.width), work, {"sf": lambda s: SceneFlow(root, s)})
    if tracker:
        ctx.tracker = tracker
        parent = tracker.start_pipeline_run("overhead", "p", {}, {})
        ctx.run_id = tracker.start_stage_run(parent, "overhead", "train", {}, {})
    t0 = time.perf_counter()
    get_kind("train").run(ctx)
    if tracker:
        tracker.flush()  # the cost of sending everything counts
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=60)
    p.add_argument("--log-every", type=int, default=1, help="1 = the worst case: a log call every step")
    p.add_argument("--width", type=float, default=0.25)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument(
        "--threads", type=int, default=0, help="torch threads (0 = default); 1 is steadier on a busy machine"
    )
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        generate("sceneflow", tmp / "sf", pairs=16, seed=0, size=(384, 192))
        tracker = Tracker(tmp / "ws")
        times = {"untracked": [], "tracked": []}
        run_once(tmp / "sf", tmp / "warm", args, None)  # warm caches and kernels before timing either side
        for i in range(args.repeats):
            times["untracked"].append(run_once(tmp / "sf", tmp / f"u{i}", args, None))
            times["tracked"].append(run_once(tmp / "sf", tmp / f"t{i}", args, tracker))
        tracker.close()
    ratios = [t / u for t, u in zip(times["tracked"], times["untracked"], strict=True)]
    out = {"machine": machine(), "args": vars(args), "seconds": times,
           "overhead_pct": 100 * (statistics.median(ratios) - 1)}  # fmt: skip
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
