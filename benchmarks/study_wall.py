"""Is a study's wall time the scheduling or the work? Replays a finished run's stages on N slots.

    python benchmarks/study_wall.py -w /tmp/m23 pipelines/study/schedules/esnet{,_m}/{sf_ds_k,sf_k,ds_k,ds_sf_k}.yaml \
        --seed 0 --seed 1 --seed 2 --set runtime.threads=1 --slots 2

The pipelines are planned as `orchestrate run` plans them (stage keys, so a stage shared by several schedules is
one job), each stage's seconds come from its record in the workspace (a finished run of the same keys), and the
jobs are list-scheduled on --slots slots (one stage per slot: `--executor ray` with `runtime.threads: 1` on a
machine of that many cores) two ways:
- fifo: a stage queues when its upstream ends, ties in the order the pipelines were given (what the runner does);
- longest chain first: of the queued stages, the one with the most seconds still behind it in its chain.
It prints the floor no scheduler can beat (the seconds of all stages / slots), both simulated walls and the
longest chain. World generation is not in the records and not in the figures.
"""

from __future__ import annotations

import argparse
import functools
import heapq
import itertools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from orchestrator.data import Datasets  # noqa: E402
from orchestrator.runner import plan  # noqa: E402
from orchestrator.spec import load_pipelines  # noqa: E402
from orchestrator.store import Workspace  # noqa: E402


def jobs(ws: Workspace, paths, overrides, seeds, overhead: float) -> tuple[list[str], dict, dict]:
    """The distinct stage keys in submission order, each key's upstream key and seconds (record + overhead)."""
    order: list[str] = []
    upstream: dict[str, str | None] = {}
    seconds: dict[str, float] = {}
    for spec in load_pipelines(paths, overrides, seeds):
        stages = plan(spec, ws, Datasets(None), strict_data=False)
        by_name = {p.name: p.key for p in stages}
        for p in stages:
            if p.key in upstream:
                continue
            if p.record is None:
                raise SystemExit(f"{spec.name} seed {spec.seed}: stage {p.name} ({p.key}) has no record in {ws.root}")
            order.append(p.key)
            upstream[p.key] = by_name[p.upstream] if p.upstream else None
            seconds[p.key] = (p.record.seconds or 0.0) + overhead
    return order, upstream, seconds


def children_of(order, upstream) -> dict[str | None, list[str]]:
    """Each key's downstream stages in submission order (None: the stages without an upstream)."""
    children: dict[str | None, list[str]] = {}
    for k in order:
        children.setdefault(upstream[k], []).append(k)
    return children


def simulate(order, upstream, seconds, slots: int, priority) -> float:
    """List scheduling: whenever a slot is free, the queued stage of lowest priority(key, seq) starts."""
    children = children_of(order, upstream)
    seq = itertools.count()
    queued = [(priority(k), next(seq), k) for k in children.get(None, [])]
    heapq.heapify(queued)
    running: list[tuple[float, str]] = []
    now = 0.0
    while queued or running:
        while queued and len(running) < slots:
            _, _, k = heapq.heappop(queued)
            heapq.heappush(running, (now + seconds[k], k))
        now, done = heapq.heappop(running)
        for k in children.get(done, []):
            heapq.heappush(queued, (priority(k), next(seq), k))
    return now


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pipelines", nargs="+", type=Path)
    ap.add_argument("-w", "--workspace", type=Path, required=True, help="a workspace holding every stage's record")
    ap.add_argument("--seed", type=int, action="append", default=[])
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE")
    ap.add_argument("--slots", type=int, default=2)
    ap.add_argument("--overhead", type=float, default=4.0, help="seconds a task adds to its record (start, imports)")
    args = ap.parse_args(argv)

    order, upstream, seconds = jobs(Workspace(args.workspace), args.pipelines, args.overrides, args.seed,
                                    args.overhead)  # fmt: skip
    children = children_of(order, upstream)

    @functools.cache
    def chain(k: str) -> float:  # this stage's seconds and the longest chain after it
        return seconds[k] + max((chain(c) for c in children.get(k, [])), default=0.0)

    fifo = simulate(order, upstream, seconds, args.slots, lambda k: 0)
    longest = simulate(order, upstream, seconds, args.slots, lambda k: -chain(k))
    out = {
        "stages": len(order),
        "work_min": sum(seconds.values()) / 60,
        "floor_min": sum(seconds.values()) / args.slots / 60,
        "fifo_min": fifo / 60,
        "longest_chain_first_min": longest / 60,
        "longest_chain_min": max(chain(k) for k in children[None]) / 60,
    }
    print(f"{out['stages']} stages, {out['work_min']:.1f} min of work on {args.slots} slots")
    print(f"floor (work / slots)        {out['floor_min']:7.1f} min")
    print(f"fifo (the runner's order)   {out['fifo_min']:7.1f} min")
    print(f"longest chain first         {out['longest_chain_first_min']:7.1f} min")
    print(f"the longest chain alone     {out['longest_chain_min']:7.1f} min")
    return out


if __name__ == "__main__":
    main()
