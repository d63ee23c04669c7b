"""The optimiser's share of a training step: Adam(W) with torch's foreach kernels against its fused kernel, on the
same network and batch, interleaved in one process (the machine's drift falls on both alike).

    python benchmarks/optimizer_step.py [--arch esnet] [--width 0.25] [--batch 4] [--crop 128 256] [--repeats 4]

Prints the median whole step (forward, loss, backward, optimiser) and the median optimiser step of each kind.
The stage uses the fused kernel on CPU and CUDA (stages/training.py, `_optimiser`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from esnet.allocator import retain_freed_memory  # noqa: E402
from esnet.losses import supervised_loss  # noqa: E402
from esnet.models import build_model  # noqa: E402
from stages.schedule import ROUND_WEIGHTS  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", default="esnet")
    p.add_argument("--width", type=float, default=0.25)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--crop", type=int, nargs=2, default=[128, 256], metavar=("H", "W"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=10, help="timed steps per kind and repeat (after 2 untimed)")
    p.add_argument("--repeats", type=int, default=4)
    args = p.parse_args()
    retain_freed_memory()
    torch.set_num_threads(args.threads)
    b, (h, w) = args.batch, args.crop
    left, right = torch.randn(b, 3, h, w), torch.randn(b, 3, h, w)
    gt, valid = torch.rand(b, 1, h, w) * 40, torch.ones(b, 1, h, w, dtype=torch.bool)
    runs = {}
    for kind in ("foreach", "fused"):
        torch.manual_seed(0)
        net = build_model(args.arch, args.width).train()
        opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4, fused=kind == "fused")
        runs[kind] = (net, opt)
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in runs}
    for _ in range(args.repeats):
        for kind, (net, opt) in runs.items():
            for i in range(args.steps + 2):
                t0 = time.perf_counter()
                out = net(left, right)
                loss = supervised_loss(list(out.disparities), gt, valid, weights=ROUND_WEIGHTS[0])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                t1 = time.perf_counter()
                opt.step()
                t2 = time.perf_counter()
                if i >= 2:
                    times[kind].append((t2 - t0, t2 - t1))
    result = {"machine": machine(), "args": vars(args)}
    for kind, ts in times.items():
        step = statistics.median(t for t, _ in ts)
        optimiser = statistics.median(o for _, o in ts)
        result[kind] = {"step_s": round(step, 4), "optimiser_s": round(optimiser, 4)}
    result["step_ratio"] = round(result["foreach"]["step_s"] / result["fused"]["step_s"], 3)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
