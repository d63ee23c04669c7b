"""Inference cost of FADNetS, ESNet and ESNet-M, against this machine's FLOP floor; and the correlation op.

    python benchmarks/inference.py                       # 1x3x576x960, width 1.0, fp32, CPU
    python benchmarks/inference.py --width 0.25 --size 1 3 256 512 --device cuda --dtype bf16 --json out.json

The FLOP floor of a model is its FLOPs (torch.utils.flop_counter) divided by the best throughput of a few large
dense 3x3 convolutions measured in the same run, so `ratio` = measured time / floor is comparable across machines.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import sys
from contextlib import nullcontext
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dense_conv_gflops, machine, median_ms, peak_memory_mib  # noqa: E402

from esnet.allocator import retain_freed_memory  # noqa: E402
from esnet.models import build_model  # noqa: E402
from esnet.ops import correlation, correlation_loop  # noqa: E402

DTYPES = {"fp32": None, "bf16": torch.bfloat16}


def count_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def _model_case(name, args, device):
    model = build_model(name, width=args.width).to(device).eval()
    b, c, h, w = args.size
    left = torch.randn(b, c, h, w, device=device)
    right = torch.randn(b, c, h, w, device=device)
    autocast = (
        torch.autocast(device.type, dtype=DTYPES[args.dtype]) if DTYPES[args.dtype] is not None else nullcontext()
    )

    def forward():
        with torch.no_grad(), autocast:
            return model(left, right)

    return model, forward


def _set_up(args) -> None:
    if not args.system_malloc:
        retain_freed_memory()  # as the product's stages do
    if args.threads:
        torch.set_num_threads(args.threads)


def _footprint(name, args) -> dict:
    _set_up(args)
    device = torch.device(args.device)
    model, forward = _model_case(name, args, device)
    return {
        "model": name,
        "params": sum(p.numel() for p in model.parameters()),
        "gflops": count_flops(forward) / 1e9,
        "peak_mib": peak_memory_mib(forward, device),
    }


def bench_models(args, device) -> list[dict]:
    """Each model's FLOPs, median time and peak memory. The timed forwards go round-robin over the models, so a
    slow spell of a noisy machine lands on all of them and the time ratios between models stay fair."""
    # Memory first, each model alone in a fresh process: with the others resident, their weights would count.
    with multiprocessing.get_context("spawn").Pool(1, maxtasksperchild=1) as pool:
        rows = {name: pool.apply(_footprint, (name, args)) for name in args.models}
    cases = {name: _model_case(name, args, device) for name in args.models}
    for _, forward in cases.values():
        for _ in range(args.warmup):
            forward()
    times = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, (_, forward) in cases.items():
            times[name].append(median_ms(forward, device, repeats=1, warmup=0))
    for name, row in rows.items():
        row["ms"] = statistics.median(times[name])
        row["ms_all"] = times[name]
    return list(rows.values())


def set_floor(row: dict, floor_gflops: float) -> dict:
    row["floor_ms"] = row["gflops"] / floor_gflops * 1e3
    row["ratio_to_floor"] = row["ms"] / row["floor_ms"]
    return row


def bench_correlation(device, floor_gflops, repeats):
    """The correlation op against its per-displacement loop, on NCHW maps and on channels_last maps (the layout
    the models call it with); the loop runs on NCHW."""
    b, c, h, w, d = 4, 256, 48, 96, 40
    torch.manual_seed(0)
    left = torch.randn(b, c, h, w, device=device, requires_grad=True)
    right = torch.randn(b, c, h, w, device=device, requires_grad=True)
    grad = torch.randn(b, d, h, w, device=device)

    def fwd_bwd(fn, x, y):
        out = fn(x, y, d)
        return torch.autograd.grad(out, (x, y), grad)

    with torch.no_grad():
        loop_ms = median_ms(lambda: correlation_loop(left, right, d), device, repeats)
        reference = correlation_loop(left, right, d)
    loop_fb = median_ms(lambda: fwd_bwd(correlation_loop, left, right), device, repeats)
    reference_grads = fwd_bwd(correlation_loop, left, right)
    floor_ms = 2 * b * d * c * h * w / (floor_gflops * 1e6)
    result = {"shape": [b, c, h, w, d], "loop_ms": loop_ms, "fwd_bwd_loop_ms": loop_fb, "floor_ms": floor_ms}
    nhwc = torch.channels_last
    for layout, (x, y) in {
        "nchw": (left, right),
        "nhwc": tuple(t.detach().contiguous(memory_format=nhwc).requires_grad_() for t in (left, right)),
    }.items():
        with torch.no_grad():
            fast_ms = median_ms(lambda: correlation(x, y, d), device, repeats)  # noqa: B023
            diff = (correlation(x, y, d) - reference).abs().max().item()
        grads = fwd_bwd(correlation, x, y)
        result[layout] = {
            "fast_ms": fast_ms,
            "speedup": loop_ms / fast_ms,
            "ratio_to_floor": fast_ms / floor_ms,
            "fwd_bwd_fast_ms": median_ms(lambda: fwd_bwd(correlation, x, y), device, repeats),  # noqa: B023
            "max_abs_diff": diff,
            "max_abs_grad_diff": max((g - r).abs().max().item() for g, r in zip(grads, reference_grads, strict=True)),
        }
    return result


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=["fadnets", "esnet", "esnet_m"])
    p.add_argument("--width", type=float, default=1.0)
    p.add_argument("--size", type=int, nargs=4, default=[1, 3, 576, 960], metavar=("B", "C", "H", "W"))
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", choices=sorted(DTYPES), default="fp32")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    p.add_argument("--skip-correlation", action="store_true")
    p.add_argument("--system-malloc", action="store_true", help="leave glibc's malloc as it is (see esnet.allocator)")
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    _set_up(args)
    torch.manual_seed(0)

    dtype = DTYPES[args.dtype] or torch.float32
    before = dense_conv_gflops(device, dtype)
    rows = bench_models(args, device)
    after = dense_conv_gflops(device, dtype)
    floor = max(before, after)  # the ceiling this machine showed at its best during the run
    print(f"machine: {machine()}; device {device}, {args.dtype} (the models run channels_last internally); "
          f"malloc: {'system' if args.system_malloc else 'retain freed memory'}")  # fmt: skip
    print(f"dense 3x3 conv throughput: {floor:.0f} GFLOP/s (the FLOP floor below; {before:.0f} before the models, "
          f"{after:.0f} after)")  # fmt: skip
    results = {"machine": machine(), "args": vars(args) | {"json": str(args.json)}, "dense_gflops": floor,
               "dense_gflops_before_after": [before, after]}  # fmt: skip
    rows = [set_floor(r, floor) for r in rows]
    results["models"] = rows
    print(f"\nmodels at {'x'.join(map(str, args.size))}, width {args.width}:")
    print(f"{'model':<8} {'params':>11} {'GFLOPs':>8} {'ms':>9} {'floor ms':>9} {'ratio':>6} {'peak MiB':>9}")
    for r in rows:
        print(
            f"{r['model']:<8} {r['params']:>11,} {r['gflops']:>8.1f} {r['ms']:>9.1f} {r['floor_ms']:>9.1f} "
            f"{r['ratio_to_floor']:>6.2f} {r['peak_mib']:>9.0f}"
        )
    by = {r["model"]: r for r in rows}
    if {"fadnets", "esnet"} <= by.keys():
        print(f"esnet / fadnets time: {by['esnet']['ms'] / by['fadnets']['ms']:.2f}")
    if {"esnet", "esnet_m"} <= by.keys():
        print(f"esnet_m / esnet time: {by['esnet_m']['ms'] / by['esnet']['ms']:.2f}")
    if not args.skip_correlation:
        c = bench_correlation(device, floor, args.repeats)
        results["correlation"] = c
        print(
            f"\ncorrelation {c['shape']} (B, C, H, W, D): loop {c['loop_ms']:.2f} ms "
            f"(fwd+bwd {c['fwd_bwd_loop_ms']:.1f}), floor {c['floor_ms']:.2f} ms"
        )
        for layout in ("nchw", "nhwc"):
            r = c[layout]
            print(
                f"  {layout}: {r['fast_ms']:.2f} ms ({r['speedup']:.1f}x the loop, {r['ratio_to_floor']:.2f}x the "
                f"floor); fwd+bwd {r['fwd_bwd_fast_ms']:.2f} ms; max |diff| {r['max_abs_diff']:.1e}, "
                f"grads {r['max_abs_grad_diff']:.1e}"
            )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
