"""Stage machinery overhead: iterations/s of the `train` stage against a bare hand-written PyTorch loop on the same
model, data, batch, crop and worker count.

    python benchmarks/train_step.py                          # ESNet width 0.25, batch 4, crop 256x512, 40 iterations
    python benchmarks/train_step.py --iterations 20 --repeats 3 --checkpoint-every 100 20 --json out.json

(a) bare: a plain DataLoader (shuffle, drop_last) over TrainTransform'ed samples, the model, Adam(amsgrad), the
    supervised loss, backward, step; nothing else.
(b) stage: the real `train` kind run in-process with a stages.local.LocalContext, runtime defaults (log_every 10,
    progress on, which tqdm disables when stderr is not a terminal) and each --checkpoint-every value.

Both run warmup + iterations + 1 iterations and are timed from the end of iteration `warmup` to the end of
iteration `warmup + iterations` (the stage through its per-iteration should_stop() call, which comes after logging
and checkpointing), so set-up, worker start-up, the end-of-round checkpoint and the final save are outside the
window; the stage's set-up and wind-down are reported separately. The pairs are listed enough times over that one
epoch outlasts the run, as on the real Scene Flow (2,215 iterations per epoch at batch 16), so no end-of-epoch
checkpoint falls in the window (--real-epochs lets them in, as on a small world); the cost of one checkpoint is
measured on its own. The runs are interleaved
(bare, stage..., then the reverse order) because this machine is shared and noisy; overhead = median over repeats of
stage time / bare time - 1.
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402
from data import load_average, synthetic_sceneflow  # noqa: E402

from esnet.data import SceneFlow, TrainTransform  # noqa: E402
from esnet.losses import supervised_loss  # noqa: E402
from esnet.models import build_model  # noqa: E402
from stages import get_kind  # noqa: E402
from stages.checkpoint import CheckpointStore  # noqa: E402
from stages.config import ModelConfig, Runtime  # noqa: E402
from stages.local import LocalContext  # noqa: E402
from stages.runtime import rng_state, set_up  # noqa: E402
from stages.schedule import ROUND_WEIGHTS  # noqa: E402

WEIGHTS = ROUND_WEIGHTS[0]


class Repeated(Dataset):
    """A raw dataset's pairs listed over and over up to `length` (one long epoch over the same files)."""

    def __init__(self, raw, length: int) -> None:
        self.raw, self.length = raw, length
        self.name, self.has_ground_truth = raw.name, raw.has_ground_truth

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict:
        return self.raw[i % len(self.raw)]


class _BareSamples(Dataset):
    def __init__(self, raw, transform) -> None:
        self.raw, self.transform = raw, transform

    def __len__(self) -> int:
        return len(self.raw)

    def __getitem__(self, i: int) -> dict:
        return self.transform(self.raw[i], np.random.default_rng(i))


def bare_run(raw, args) -> list[float]:
    """The hand-written loop; returns perf_counter() at the end of every iteration."""
    torch.manual_seed(0)
    samples = _BareSamples(raw, TrainTransform(tuple(args.crop)))
    batches = DataLoader(
        samples,
        batch_size=args.batch,
        shuffle=True,
        drop_last=True,
        num_workers=args.workers,
        generator=torch.Generator().manual_seed(0),
    )
    model = build_model("esnet", args.width).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, betas=(0.9, 0.999), amsgrad=True)
    stamps = []
    for batch in batches:
        out = model(batch["left"], batch["right"])
        loss = supervised_loss(out.disparities, batch["disparity"], batch["valid"], weights=WEIGHTS, max_disp=192)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        stamps.append(time.perf_counter())
    return stamps


def stage_run(raw, total: int, args, checkpoint_every: int, work: Path) -> tuple[list[float], float, float]:
    """The real `train` stage for `total` iterations; returns per-iteration stamps and its start and end times."""
    cfg = get_kind("train").Config.model_validate(
        {
            "data": "sf:train",
            "rounds": [{"weights": WEIGHTS, "iterations": total}],
            "batch_size": args.batch,
            "crop": list(args.crop),
            "runtime": {"num_workers": args.workers, "checkpoint_every": checkpoint_every},
        }
    )
    stamps: list[float] = []

    def stop() -> bool:  # called once per iteration, after the log and checkpoint of that iteration
        stamps.append(time.perf_counter())
        return False

    ctx = LocalContext("bench", cfg, ModelConfig(arch="esnet", width=args.width), work, {"sf": raw}, stop=stop)
    t0 = time.perf_counter()
    get_kind("train").run(ctx)
    return stamps, t0, time.perf_counter()


def window(stamps: list[float], warmup: int, iterations: int) -> float:
    return stamps[warmup + iterations - 1] - stamps[warmup - 1]


def checkpoint_cost(args, work: Path, repeats: int = 3) -> dict:
    """ms to write one training state as the stage does (model, amsgrad Adam after a step, RNG states)."""
    model = build_model("esnet", args.width)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, amsgrad=True)
    sum(p.sum() for p in model.parameters()).backward()
    opt.step()
    state = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "seconds": 0.0,
        "skipped": 0,
        "position": {"round": 0, "iteration": 1, "step": 1},
        "rng": rng_state(),
    }
    store = CheckpointStore(work)
    times = []
    for step in range(repeats):
        t0 = time.perf_counter()
        path = store.save(state, step)
        times.append(time.perf_counter() - t0)
    return {"ms": statistics.median(times) * 1e3, "mib": path.stat().st_size / 2**20}


def tqdm_update_us(n: int = 20000) -> float:
    """µs per update of an enabled bar writing to a buffer (the stage calls update(1) once per iteration)."""
    with tqdm(total=n, file=io.StringIO(), dynamic_ncols=True) as bar:
        t0 = time.perf_counter()
        for _ in range(n):
            bar.update(1)
        return (time.perf_counter() - t0) / n * 1e6


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--width", type=float, default=0.25)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--crop", type=int, nargs=2, default=[256, 512], metavar=("H", "W"))
    p.add_argument("--iterations", type=int, default=40, help="timed iterations per run")
    p.add_argument("--warmup", type=int, default=3, help="untimed iterations before them")
    p.add_argument("--repeats", type=int, default=2, help="interleaved repeats of every variant")
    p.add_argument("--checkpoint-every", type=int, nargs="+", default=[100, 20])
    p.add_argument("--workers", type=int, default=Runtime().num_workers)
    p.add_argument("--pairs", type=int, default=16)
    p.add_argument("--size", type=int, nargs=2, default=[960, 540], metavar=("W", "H"), help="synthetic image size")
    p.add_argument(
        "--real-epochs",
        action="store_true",
        help="give the stage the pairs as they are, so its end-of-epoch checkpoints (every pairs // batch "
        "iterations) fall in the window, as on a small synthetic world; the bare loop never checkpoints",
    )
    p.add_argument("--root", type=Path, help="synthetic Scene Flow folder (created or reused); default a temp dir")
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args(argv)
    if args.warmup < 1:
        p.error("--warmup must be >= 1 (the first iteration pays the worker start-up)")
    set_up(Runtime(), seed=0)  # the stage's determinism switches, for the bare loop too

    tmp = tempfile.TemporaryDirectory(prefix="bench_train_")
    scratch = Path(tmp.name)
    root = synthetic_sceneflow(args.root or scratch / "sf", args.pairs, size=tuple(args.size))
    total = args.warmup + args.iterations + 1  # the +1 keeps the end-of-round checkpoint out of the window
    pairs = SceneFlow(root, "train")
    raw = Repeated(pairs, total * args.batch)
    stage_data = pairs if args.real_epochs else raw
    epoch = len(stage_data) // args.batch
    variants = ["bare"] + [f"stage_ckpt{c}" for c in args.checkpoint_every]
    print(f"machine: {machine()}")
    print(
        f"ESNet width {args.width}, batch {args.batch}, crop {args.crop[0]}x{args.crop[1]}, {args.workers} workers, "
        f"{args.iterations} timed iterations after {args.warmup}; {len(pairs)} pairs of {args.size[0]}x{args.size[1]}, "
        f"the stage's epoch {epoch} iterations; load average {load_average()}"
    )

    runs: dict[str, list[dict]] = {v: [] for v in variants}
    for r in range(args.repeats):
        for v in variants if r % 2 == 0 else variants[::-1]:
            before = load_average()
            if v == "bare":
                stamps = bare_run(raw, args)
                extra = {}
            else:
                every = int(v.removeprefix("stage_ckpt"))
                stamps, t0, t1 = stage_run(stage_data, total, args, every, scratch / f"{v}_{r}")
                end = stamps[args.warmup + args.iterations - 1]
                extra = {"setup_s": stamps[args.warmup - 1] - t0, "winddown_s": t1 - end}
            assert len(stamps) == total, (v, len(stamps), total)
            seconds = window(stamps, args.warmup, args.iterations)
            runs[v].append({"seconds": seconds, "it_per_s": args.iterations / seconds, "load": before, **extra})
            print(f"  repeat {r + 1} {v:<14} {args.iterations / seconds:.3f} it/s ({seconds:.1f} s), load {before}")

    summary = {}
    for v in variants[1:]:
        ratios = [s["seconds"] / b["seconds"] for s, b in zip(runs[v], runs["bare"], strict=True)]
        summary[v] = {
            "ratios": ratios,
            "overhead": statistics.median(ratios) - 1,
            "it_per_s": statistics.median(x["it_per_s"] for x in runs[v]),
        }
    summary["bare"] = {"it_per_s": statistics.median(x["it_per_s"] for x in runs["bare"])}
    ckpt = checkpoint_cost(args, scratch / "ckpt")
    tq = tqdm_update_us()
    print(f"\n{'variant':<14} {'it/s':>7} {'overhead':>9}  per-repeat stage/bare")
    print(f"{'bare':<14} {summary['bare']['it_per_s']:>7.3f} {'':>9}")
    for v in variants[1:]:
        s = summary[v]
        print(f"{v:<14} {s['it_per_s']:>7.3f} {s['overhead']:>+9.1%}  {', '.join(f'{x:.3f}' for x in s['ratios'])}")
    setup = statistics.median(x["setup_s"] for v in variants[1:] for x in runs[v])
    wind = statistics.median(x["winddown_s"] for v in variants[1:] for x in runs[v])
    print(
        f"stage outside the window (median): set-up + {args.warmup} warm-up iterations {setup:.1f} s, "
        f"last iteration + end-of-round checkpoint + final save {wind:.1f} s"
    )
    print(f"one checkpoint: {ckpt['ms']:.0f} ms ({ckpt['mib']:.0f} MiB); progress bar update: {tq:.1f} µs")
    results = {
        "machine": machine(),
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "runs": runs,
        "summary": summary,
        "checkpoint": ckpt,
        "tqdm_update_us": tq,
        "load_after": load_average(),
    }
    print(f"load average after: {results['load_after']}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    tmp.cleanup()
    return results


if __name__ == "__main__":
    main()
