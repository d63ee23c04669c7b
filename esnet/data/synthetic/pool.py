"""Generation: a world's pairs rendered in this process or in a pool of worker processes, and ``generate``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from esnet.data.kinds import DEFAULT_SIZES, GENERATOR_VERSION
from esnet.data.kinds import SYNTHETIC_KINDS as KINDS
from esnet.data.synthetic.layouts import (
    _clear,
    _drivingstereo_tasks,
    _kitti_tasks,
    _run_task,
    _sceneflow_tasks,
    _Task,
    _write_manifest,
)
from esnet.machine import available_cores
from esnet.progress import Progress

# Worker processes are fresh interpreters started with subprocess, not multiprocessing: fork deadlocks in
# OpenCV when the parent has used its thread pool, and spawn/forkserver re-import the caller's __main__ (which
# breaks unguarded scripts). The bootstrap registers the esnet and esnet.data packages without running their
# __init__ (which imports torch: seconds per worker), then reads the task list as JSON from stdin.
_BOOTSTRAP = """
import sys, types
for name in ("esnet", "esnet.data"):
    mod = types.ModuleType(name)
    mod.__path__ = [sys.argv[1] + "/" + name.replace(".", "/")]
    sys.modules[name] = mod
from esnet.data.synthetic.pool import _worker_main
_worker_main()
"""


def _claim_and_run(tasks: list[_Task], claims: str, done=None) -> None:
    """Run every task this process manages to claim first (an O_EXCL file per task): dynamic load balancing
    between processes, without any shared state beyond the claims folder. `done()` after each task run here."""
    for i, task in enumerate(tasks):
        try:
            os.close(os.open(os.path.join(claims, str(i)), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue
        _run_task(task)
        if done is not None:
            done()


def _worker_main() -> None:
    cv2.setNumThreads(1)  # one process per core already
    job = json.load(sys.stdin)
    tasks = [
        _Task(
            t["kind"],
            t["split"],
            t["subset"],
            t["index"],
            tuple(t["size"]),
            t["seed"],
            tuple(map(tuple, t["paths"])),
            t["floors"],
        )
        for t in job["tasks"]
    ]
    _claim_and_run(tasks, job["claims"])


def _run_parallel(tasks: list[_Task], workers: int, bar: Progress) -> None:
    """Run tasks on `workers` processes: this one plus workers - 1 subprocesses."""
    procs = []
    package_parent = str(Path(__file__).resolve().parents[3])
    with tempfile.TemporaryDirectory(prefix="esnet-synthetic-claims-") as claims:
        job = json.dumps({"claims": claims, "tasks": [t.__dict__ for t in tasks]}).encode()
        try:
            for _ in range(workers - 1):
                err = tempfile.TemporaryFile()
                proc = subprocess.Popen(
                    [sys.executable, "-c", _BOOTSTRAP, package_parent], stdin=subprocess.PIPE, stderr=err
                )
                procs.append((proc, err))
                proc.stdin.write(job)
                proc.stdin.close()
            threads = cv2.getNumThreads()
            cv2.setNumThreads(1)
            try:
                # Claims count as progress: every claimed task is being written by some process.
                _claim_and_run(tasks, claims, lambda: bar.update(len(os.listdir(claims)) - bar.n))
            finally:
                cv2.setNumThreads(threads)
            for proc, err in procs:
                if proc.wait() != 0:
                    err.seek(0)
                    msg = err.read().decode(errors="replace")[-4000:]
                    raise RuntimeError(f"synthetic data worker failed (exit {proc.returncode}):\n{msg}")
        finally:
            for proc, err in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                err.close()


def generate(
    kind: str,
    root: str | os.PathLike,
    pairs: int,
    seed: int = 0,
    size: tuple[int, int] | None = None,
    test_pairs: int | None = None,
    workers: int | None = None,
    progress: bool = False,
    floors: float = 0.0,
) -> dict:
    """Write a synthetic dataset of `kind` (sceneflow, drivingstereo, kitti2015) under `root`.

    pairs: training pairs; test_pairs: test pairs (default max(2, pairs // 10)); size: (W, H) px, default
    the real dataset's (DEFAULT_SIZES); workers: processes (default: one per available core for large
    jobs, 1 = in this process); progress: a bar or progress lines on stderr (esnet.progress); floors (sceneflow):
    the chance that a flying training scene gets a ground plane (0 = the world as before it existed). Regenerating
    over an earlier synthetic run (root holds synthetic.json)
    replaces its folders; other existing data under those folder names raises FileExistsError.
    Returns {kind, root, pairs, test_pairs, size, seconds, files}.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    W, H = (int(v) for v in (size or DEFAULT_SIZES[kind]))
    if W < 32 or H < 32:
        raise ValueError(f"size must be at least 32x32, got {W}x{H}")
    if not 0.0 <= floors <= 1.0 or (floors and kind != "sceneflow"):
        raise ValueError(f"floors must be in [0, 1] and only for sceneflow worlds, got {floors} for {kind}")
    test_pairs = max(2, pairs // 10) if test_pairs is None else int(test_pairs)
    t0 = time.perf_counter()
    root = Path(root)
    _clear(root, kind)
    root.mkdir(parents=True, exist_ok=True)
    manifest = {
        "generator": "esnet.data.synthetic",
        "version": GENERATOR_VERSION,
        "kind": kind,
        "pairs": int(pairs),
        "test_pairs": test_pairs,
        "seed": int(seed),
        "size": [W, H],
    }
    if floors:
        manifest["floors"] = float(floors)
    # Written first (incomplete) so an interrupted run is recognised as ours and may be replaced.
    _write_manifest(root, manifest, complete=False)
    make = {"sceneflow": _sceneflow_tasks, "drivingstereo": _drivingstereo_tasks, "kitti2015": _kitti_tasks}[kind]
    extra = {"floors": float(floors)} if floors else {}  # only Scene Flow has flying scenes (checked above)
    tasks = make(root, int(pairs), test_pairs, (W, H), int(seed), **extra)
    if workers is None:
        workers = min(available_cores(), len(tasks)) if len(tasks) * W * H > 20 * 256 * 256 else 1
    with Progress(len(tasks), f"generating {kind} world", enabled=progress, unit="task") as bar:
        if workers > 1 and sys.executable:  # no interpreter to start (embedded Python): run serially
            _run_parallel(tasks, workers, bar)
        else:
            for task in tasks:
                _run_task(task)
                bar.update()
    _write_manifest(root, manifest, complete=True)
    return {
        "kind": kind,
        "root": str(root),
        "pairs": int(pairs),
        "test_pairs": test_pairs,
        "size": (W, H),
        "seconds": round(time.perf_counter() - t0, 3),
        "files": sum(len(t.paths) for t in tasks),
    }
