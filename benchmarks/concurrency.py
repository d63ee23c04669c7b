"""Two cores, one training step: two threads in one process, or one thread in each of two processes?

    python benchmarks/concurrency.py                       # ESNet width 0.25, batch 8 of 64x256 (the quick preset)
    python benchmarks/concurrency.py --steps 60 --json out.json

A bare step (forward, the supervised loss, backward, fused AdamW) on random tensors, no data, timed over --steps
after 5 warm-up steps, in fresh processes:
(a) one process, 2 threads, batch B: what one stage does;
(b) one process, 1 thread, batch B;
(c) two processes at once, 1 thread each, batch B each: two independent stages (`--executor ray` with
    `runtime.threads: 1`), throughput is their sum;
(d) DDP, 2 ranks (gloo, 127.0.0.1) of 1 thread, batch B/2 each: one stage under `--nproc 2`.
Samples per second is what a training stage turns into learning; (c) and (d) are read against (a).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def worker(batch: int, threads: int, steps: int, crop: tuple[int, int], arch: str, width: float) -> None:
    import torch

    sys.path.insert(0, str(ROOT))
    from esnet.losses import supervised_loss
    from esnet.models import build_model
    from stages.schedule import ROUND_WEIGHTS

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = build_model(arch, width).train()
    model = net
    if "RANK" in os.environ:
        torch.distributed.init_process_group("gloo")
        model = torch.nn.parallel.DistributedDataParallel(net)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, fused=True)
    h, w = crop
    left, right = torch.rand(batch, 3, h, w), torch.rand(batch, 3, h, w)
    disp = torch.rand(batch, 1, h, w) * 40
    valid = torch.ones_like(disp, dtype=torch.bool)

    def step() -> None:
        out = model(left, right)
        loss = supervised_loss(out.disparities, disp, valid, weights=ROUND_WEIGHTS[0], max_disp=192)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(5):
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    print(json.dumps({"s_per_step": (time.perf_counter() - t0) / steps}), flush=True)


def _spawn(args, batch: int, threads: int, env: dict | None = None) -> subprocess.Popen:
    cmd = [sys.executable, __file__, "--worker", str(batch), str(threads), "--steps", str(args.steps),
           "--crop", *map(str, args.crop), "--arch", args.arch, "--width", str(args.width)]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": str(threads), **(env or {})})  # fmt: skip


def _wait(procs: list[subprocess.Popen]) -> list[float]:
    out = []
    for p in procs:
        text, _ = p.communicate()
        if p.returncode:
            raise SystemExit(f"a worker failed (exit {p.returncode})")
        out.append(json.loads(text.strip().splitlines()[-1])["s_per_step"])
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", type=int, nargs=2, default=[64, 256], metavar=("H", "W"))
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--arch", default="esnet")
    p.add_argument("--width", type=float, default=0.25)
    p.add_argument("--json", type=Path)
    p.add_argument("--worker", type=int, nargs=2, metavar=("BATCH", "THREADS"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(*args.worker, args.steps, tuple(args.crop), args.arch, args.width)
        return {}
    b = args.batch
    rows = {}
    (s,) = _wait([_spawn(args, b, 2)])
    rows["a: 1 process x 2 threads"] = {"s_per_step": [s], "samples_per_s": b / s}
    (s,) = _wait([_spawn(args, b, 1)])
    rows["b: 1 process x 1 thread"] = {"s_per_step": [s], "samples_per_s": b / s}
    both = _wait([_spawn(args, b, 1), _spawn(args, b, 1)])
    rows["c: 2 processes x 1 thread, at once"] = {"s_per_step": both, "samples_per_s": sum(b / s for s in both)}
    port = str(_free_port())
    rank_env = [{"RANK": str(r), "LOCAL_RANK": str(r), "WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1",
                 "MASTER_PORT": port} for r in range(2)]  # fmt: skip
    ddp = _wait([_spawn(args, b // 2, 1, env) for env in rank_env])
    rows["d: DDP 2 ranks x 1 thread, batch/2 each"] = {"s_per_step": ddp, "samples_per_s": b / max(ddp)}
    base = rows["a: 1 process x 2 threads"]["samples_per_s"]
    print(f"{args.arch} width {args.width}, batch {b} of {args.crop[0]}x{args.crop[1]}, {args.steps} steps")
    print("| run | ms per step | samples/s | x (a) |\n|---|---|---|---|")
    for name, r in rows.items():
        ms = " / ".join(f"{s * 1e3:.0f}" for s in r["s_per_step"])
        print(f"| {name} | {ms} | {r['samples_per_s']:.1f} | {r['samples_per_s'] / base:.2f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
