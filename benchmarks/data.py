"""Data loading cost: load + augment throughput at Scene Flow size, per worker and through the training DataLoader,
against an ESNet training step per sample at the same crop on the same machine.

    python benchmarks/data.py                                    # widths 1.0 and 0.25 (batch 2, 4), crop 384x768
    python benchmarks/data.py --width 0.25 --batch 4 --workers 0 1 --json out.json

A synthetic Scene Flow world (esnet.data.synthetic, 960x540 unless --size) is written to --root (a temp dir by
default) and read back by esnet.data.SceneFlow; the augmentation is the training one (TrainTransform: crop, colour
jitter, ImageNet normalisation). Reported:

- in one process (= one DataLoader worker): ms per sample of load alone and of load + augment;
- through stages.batches (Augmented + loader, as stages.training uses them) with 0, 1, 2 and the default
  worker count (stages.config.Runtime().num_workers): samples/s after the first batch, and the start-up time;
- per width: an ESNet training step (forward, supervised loss, backward, Adam amsgrad step) on a fixed batch, in
  ms per sample, and `data / step` = (load + augment per sample in one process) / (step per sample);
- per width: the same steps fed by the real loader with the default worker count and with none: ms per sample
  and the share of the loop spent waiting for the next batch (0 = data never stalls the step).

The training steps run under stages.runtime.set_up, so the same determinism switches as a real stage apply.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, sync  # noqa: E402

from esnet.data import SceneFlow, TrainTransform  # noqa: E402
from esnet.data.synthetic import generate  # noqa: E402
from esnet.losses import supervised_loss  # noqa: E402
from esnet.models import build_model  # noqa: E402
from stages.batches import Augmented, Plan, collate, derive_seed, loader  # noqa: E402
from stages.config import Runtime  # noqa: E402
from stages.runtime import set_up  # noqa: E402
from stages.schedule import ROUND_WEIGHTS  # noqa: E402

SCENEFLOW_SIZE = (960, 540)


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def synthetic_sceneflow(root: Path, pairs: int, seed: int = 0, size: tuple[int, int] = SCENEFLOW_SIZE) -> Path:
    """A synthetic Scene Flow world of `pairs` training pairs of `size` (W, H) under root, reused when it matches."""
    manifest = root / "synthetic.json"
    if manifest.exists():
        m = json.loads(manifest.read_text())
        if (m.get("kind"), m.get("pairs"), m.get("seed"), list(m.get("size", []))) == (
            "sceneflow",
            pairs,
            seed,
            list(size),
        ):
            return root
    generate("sceneflow", root, pairs=pairs, seed=seed, size=tuple(size), test_pairs=2)
    return root


def time_in_process(raw, transform, samples: int) -> dict:
    """Mean ms per sample of load alone and load + augment, one process, after one warm pass over a few pairs."""
    n = len(raw)
    for i in range(min(n, 2)):
        transform(raw[i], np.random.default_rng(i))
    t0 = time.perf_counter()
    for i in range(samples):
        raw[i % n]
    load = (time.perf_counter() - t0) / samples
    t0 = time.perf_counter()
    for i in range(samples):
        transform(raw[i % n], np.random.default_rng(derive_seed(0, 0, 0, i)))
    both = (time.perf_counter() - t0) / samples
    return {
        "load_ms": load * 1e3,
        "load_augment_ms": both * 1e3,
        "augment_ms": (both - load) * 1e3,
        "samples_per_s": 1.0 / both,
    }


def time_loader(data: Augmented, batch: int, batches: int, workers: int) -> dict:
    """samples/s of stages.batches.loader after its first batch, and the seconds until the first batch."""
    plan = Plan(seed=0, round=0, n=len(data), batch_size=batch, total=batches)
    t0 = time.perf_counter()
    it = iter(loader(data, plan, 0, workers))
    next(it)
    t_first = time.perf_counter()
    count = sum(len(b["id"]) for b in it)
    t_end = time.perf_counter()
    return {"workers": workers, "startup_s": t_first - t0, "samples_per_s": count / (t_end - t_first)}


def _step_fn(width: float, device: torch.device):
    model = build_model("esnet", width).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, betas=(0.9, 0.999), amsgrad=True)
    weights = ROUND_WEIGHTS[0]  # every scale has a weight, so the whole decoder trains, as in round 1

    def step(batch: dict) -> None:
        out = model(batch["left"].to(device), batch["right"].to(device))
        loss = supervised_loss(
            out.disparities, batch["disparity"].to(device), batch["valid"].to(device), weights=weights, max_disp=192
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync(device)

    return step


def time_steps(data: Augmented, width: float, batch: int, steps: int, warmup: int, fed_workers, device) -> dict:
    """Training step ms per sample on a fixed real batch, then `steps` steps fed by the loader per worker count."""
    step = _step_fn(width, device)
    fixed = collate([data[(i % len(data), derive_seed(1, i))] for i in range(batch)])
    for _ in range(warmup):
        step(fixed)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step(fixed)
        times.append(time.perf_counter() - t0)
    step_ms = statistics.median(times) * 1e3
    fed = [time_fed(step, data, batch, steps, w) for w in fed_workers]
    return {
        "width": width,
        "batch": batch,
        "step_ms": step_ms,
        "step_ms_per_sample": step_ms / batch,
        "step_times_s": times,
        "fed": fed,
    }


def time_fed(step, data: Augmented, batch: int, steps: int, workers: int) -> dict:
    """`steps` training steps fed by stages.batches.loader: ms per sample and the share spent waiting for data.

    The first batch (worker start-up) is not timed; a wait share near 0 means data never stalls the loop, and the
    ms per sample against the fixed-batch step shows what loading costs the step (CPU shared with the workers).
    """
    plan = Plan(seed=0, round=0, n=len(data), batch_size=batch, total=steps + 1)
    it = iter(loader(data, plan, 0, workers))
    step(next(it))
    wait = compute = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        b = next(it)
        t1 = time.perf_counter()
        step(b)
        wait, compute = wait + t1 - t0, compute + time.perf_counter() - t1
    return {
        "workers": workers,
        "ms_per_sample": (wait + compute) / steps / batch * 1e3,
        "wait_share": wait / (wait + compute),
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--width", type=float, nargs="+", default=[1.0, 0.25])
    p.add_argument("--batch", type=int, nargs="+", default=[2, 4], help="one per width, or one for all")
    p.add_argument("--crop", type=int, nargs=2, default=[384, 768], metavar=("H", "W"))
    p.add_argument("--pairs", type=int, default=16)
    p.add_argument("--size", type=int, nargs=2, default=list(SCENEFLOW_SIZE), metavar=("W", "H"), help="image size")
    p.add_argument("--samples", type=int, default=48, help="samples per data-path measurement")
    p.add_argument("--loader-batch", type=int, default=4)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=3, help="timed training steps per width (after --warmup)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--fed-workers", type=int, nargs="+", help="worker counts of the fed steps (default: default, 0)")
    p.add_argument("--root", type=Path, help="synthetic Scene Flow folder (created or reused); default a temp dir")
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args(argv)
    if len(args.batch) not in (1, len(args.width)):
        p.error("--batch takes one value or one per --width")
    batches = args.batch * len(args.width) if len(args.batch) == 1 else args.batch
    default_workers = Runtime().num_workers
    device = set_up(Runtime(), seed=0)

    tmp = None
    if args.root is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_sf_")
        args.root = Path(tmp.name)
    t0 = time.perf_counter()
    synthetic_sceneflow(args.root, args.pairs, size=tuple(args.size))
    raw = SceneFlow(args.root, "train")
    data = Augmented(raw, TrainTransform(tuple(args.crop)))
    crop = "x".join(map(str, args.crop))
    print(f"machine: {machine()}; device {device}")
    print(
        f"{len(raw)} synthetic Scene Flow pairs at {args.size[0]}x{args.size[1]} in {args.root} "
        f"({time.perf_counter() - t0:.1f} s); crop {crop}; load average {load_average()}"
    )
    results: dict = {
        "machine": machine(),
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "default_workers": default_workers,
        "load_before": load_average(),
    }

    one = time_in_process(raw, data.transform, args.samples)
    results["in_process"] = one
    print(
        f"\none process (= per worker): load {one['load_ms']:.1f} ms + augment {one['augment_ms']:.1f} ms "
        f"= {one['load_augment_ms']:.1f} ms per sample, {one['samples_per_s']:.1f} samples/s"
    )

    results["loader"] = []
    print(
        f"\nstages.batches.loader, batch {args.loader_batch}, {args.samples} samples (default workers: "
        f"{default_workers}):"
    )
    for w in sorted(set(args.workers) | {default_workers}):
        r = time_loader(data, args.loader_batch, max(2, args.samples // args.loader_batch), w)
        results["loader"].append(r)
        mark = "  (default)" if w == default_workers else ""
        print(f"  {w} workers: {r['samples_per_s']:6.1f} samples/s, first batch after {r['startup_s']:.2f} s{mark}")

    results["steps"] = []
    fed_workers = list(dict.fromkeys(args.fed_workers or [default_workers, 0]))
    print(f"\nESNet training step at {crop}; fed = the same steps fed by the loader, ms per sample (data wait share):")
    head = " ".join(f"{f'fed {w} workers':>20}" for w in fed_workers)
    print(f"{'width':>6} {'batch':>5} {'step ms':>9} {'ms/sample':>9} {'data/step':>9} {head}")
    for width, batch in zip(args.width, batches, strict=True):
        r = time_steps(data, width, batch, args.steps, args.warmup, fed_workers, device)
        r["data_over_step"] = one["load_augment_ms"] / r["step_ms_per_sample"]
        r["load"] = load_average()
        results["steps"].append(r)
        fed = " ".join(f"{f['ms_per_sample']:>12.0f} ({f['wait_share']:>4.1%})" for f in r["fed"])
        print(
            f"{width:>6g} {batch:>5} {r['step_ms']:>9.0f} {r['step_ms_per_sample']:>9.0f} "
            f"{r['data_over_step']:>9.1%} {fed}"
        )
    results["load_after"] = load_average()
    print(f"\nload average after: {results['load_after']}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    if tmp is not None:
        tmp.cleanup()
    return results


if __name__ == "__main__":
    main()
