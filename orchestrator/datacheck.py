"""The data check: every sample of a real dataset read once, in parallel, and only what changed since last time.

`check(source)` reads the samples of one dataset split (`Source`: kind, root, split, options) in worker processes
(or threads in this process), with progress (esnet.progress) and a one-line summary. A manifest per dataset root,
split and options keeps, per pair, the size and mtime_ns of every file the sample reads (left, right, disparity,
masks) and the verdict; the next check, from any workspace, re-reads only pairs whose files changed or are new,
and every bad pair until it is fixed. The manifests live in a user-level cache: `$ESNET_CACHE_DIR/checked/`, else
`$XDG_CACHE_HOME/esnet/checked/`, else `~/.cache/esnet/checked/`; each is written atomically.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from esnet.machine import available_cores

# Bump when a check reads a sample differently (new rules in esnet.data): older "good" verdicts no longer count.
CHECK_VERSION = 1
PROCESS_THRESHOLD = 500  # with workers left to the default, fewer pairs to read than this are read with threads
MAX_CHUNK = 64  # pairs per task of a worker process


def cache_dir() -> Path:
    """Where esnet keeps user-level caches: $ESNET_CACHE_DIR, else $XDG_CACHE_HOME/esnet, else ~/.cache/esnet."""
    if os.environ.get("ESNET_CACHE_DIR"):
        return Path(os.environ["ESNET_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "esnet"


@dataclass(frozen=True)
class Source:
    """What a worker process needs to build the same dataset: esnet.data.build_dataset(kind, root, split, **options)."""

    kind: str
    root: str
    split: str | None = None
    options: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def of(cls, kind: str, root, split: str | None = None, options: dict | None = None) -> Source:
        return cls(kind, str(Path(root).absolute()), split, tuple(sorted((options or {}).items())))

    def build(self):
        from esnet.data import build_dataset

        return build_dataset(self.kind, self.root, self.split, **dict(self.options))


def verdict(dataset, i: int) -> str | dict:
    """Load sample i: its DataError's first line if bad, else its disparity range and valid-pixel density ({} when
    it has no ground truth or no valid pixel)."""
    from esnet.data import DataError

    try:
        s = dataset[i]
    except DataError as exc:
        return str(exc).splitlines()[0]
    if "disparity" not in s or not s["valid"].any():
        return {}
    d = s["disparity"][s["valid"]]
    return {"lo": float(d.min()), "hi": float(d.max()), "density": float(s["valid"].mean())}


# ------------------------------------------------------------------------------------------- worker processes
_BUILT: dict[Source, tuple[object, dict[str, int]]] = {}  # per worker process: the dataset it rebuilt


def read_chunk(source: Source, ids: list[str]) -> list[tuple[str, str | dict | None]]:
    """In a worker process (spawn-safe: module level, rebuilds the dataset from `source` once per process): the
    verdict of each pair id, None for an id this process's listing does not hold (removed meanwhile)."""
    if source not in _BUILT:
        from esnet.data import DataError

        try:
            dataset = source.build()
        except DataError as exc:  # the root broke after the parent listed it: every pair reports it
            line = str(exc).splitlines()[0]
            return [(i, line) for i in ids]
        _BUILT.clear()
        _BUILT[source] = dataset, {p.id: n for n, p in enumerate(dataset.pairs)}
    dataset, index = _BUILT[source]
    return [(i, verdict(dataset, index[i]) if i in index else None) for i in ids]


def _ignore_interrupts() -> None:
    """A worker leaves Ctrl-C to the parent, which cancels what is queued (no traceback per worker)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _chunk_size(n: int, workers: int) -> int:
    """About 8 tasks per worker (even progress, balanced ends), at most MAX_CHUNK pairs each."""
    return max(1, min(MAX_CHUNK, n // (workers * 8)))


def _busy_workers(todo: int, wanted: int) -> int:
    """No more workers than chunks to read."""
    return min(wanted, -(-todo // _chunk_size(todo, wanted)))


def _chunks(ids: list[str], workers: int) -> list[list[str]]:
    size = _chunk_size(len(ids), workers)
    return [ids[k : k + size] for k in range(0, len(ids), size)]


def _read_in_processes(source, ids, workers, done: Callable[[int], None]) -> dict[str, str | dict | None]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    out: dict[str, str | dict | None] = {}
    chunks = _chunks(ids, workers)
    spawn = multiprocessing.get_context("spawn")  # no fork of a process holding threads (torch, tqdm)
    pool = ProcessPoolExecutor(min(workers, len(chunks)), mp_context=spawn, initializer=_ignore_interrupts)
    try:
        for future in as_completed([pool.submit(read_chunk, source, c) for c in chunks]):
            part = future.result()
            out.update(part)
            done(len(part))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return out


def _read_on_ray(source, ids, workers, done: Callable[[int], None]) -> dict[str, str | dict | None]:
    """The chunks as Ray tasks (one CPU each) on the cluster the process is connected to."""
    import ray

    task = ray.remote(read_chunk).options(num_cpus=1, max_retries=3)  # reading is idempotent: Ray may retry it
    pending, out = [task.remote(source, c) for c in _chunks(ids, workers)], {}
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        part = ray.get(ready[0])
        out.update(part)
        done(len(part))
    return out


def _read_in_threads(dataset, indices: list[int], threads: int, done: Callable[[int], None]) -> dict[str, Any]:
    from concurrent.futures import ThreadPoolExecutor

    out = {}
    with ThreadPoolExecutor(threads) as pool:
        for i, v in zip(indices, pool.map(lambda i: verdict(dataset, i), indices), strict=True):
            out[dataset.pairs[i].id] = v
            done(1)
    return out


# ------------------------------------------------------------------------------------------- the manifest
def manifest_path(dataset) -> Path:
    """One manifest per dataset root (resolved), kind and resolved parameters (split, pass, resolution)."""
    key = json.dumps(
        {"kind": dataset.name, "root": str(Path(dataset.root).resolve()), **getattr(dataset, "_params", {})},
        sort_keys=True,
    )
    return cache_dir() / "checked" / f"{hashlib.sha256(key.encode()).hexdigest()[:24]}.json"


def _signature(dataset, pair) -> dict[str, list[int]] | None:
    """{path relative to root: [size, mtime_ns]} of every file the pair's sample reads; None if one cannot be
    stat'ed (the read then names it)."""
    files = {}
    for f in (pair.left, pair.right, *pair.sources.values()):
        try:
            st = f.stat()
        except OSError:
            return None
        files[Path(f).relative_to(dataset.root).as_posix()] = [st.st_size, st.st_mtime_ns]
    return files


def _read_manifest(path: Path) -> dict[str, dict]:
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}  # absent or damaged: everything is read, and a good one written
    if not isinstance(m, dict) or m.get("version") != CHECK_VERSION or not isinstance(m.get("pairs"), dict):
        return {}
    return m["pairs"]


def _write_manifest(path: Path, dataset, pairs: dict[str, dict]) -> None:
    from esnet.fileio import atomic_write_bytes

    payload = {"version": CHECK_VERSION, "kind": dataset.name, "root": str(Path(dataset.root).resolve()),
               "params": getattr(dataset, "_params", {}), "pairs": pairs}  # fmt: skip
    try:
        atomic_write_bytes(path, json.dumps(payload, separators=(",", ":")).encode(), durable=False)
    except OSError as exc:  # a read-only home: the check stands, the next one reads everything again
        from .console import warn

        warn(f"could not write the data-check manifest {path} ({exc.strerror or exc}); the next check reads all")


# ------------------------------------------------------------------------------------------- the check
@dataclass
class CheckReport:
    """One dataset split checked: `bad` holds the one-line problem of each bad pair and `stats` each good pair's
    disparity range and density ({} without ground truth), both in index order."""

    pairs: int
    unchanged: int
    read: int
    gone: int
    seconds: float
    how: str  # "2 processes", "2 threads", "1 thread" or "nothing read"
    bad: list[str] = field(default_factory=list)
    stats: list[dict] = field(default_factory=list)

    def summary(self) -> str:
        extra = "".join(
            f", {n} {what}" for n, what in ((len(self.bad), "bad"), (self.gone, "gone since the last check")) if n
        )
        return (
            f"checked {self.pairs} pairs ({self.unchanged} unchanged, {self.read} read{extra}) "
            f"in {self.seconds:.2f} s, {self.how}"
        )


def check(
    source: Source,
    *,
    dataset=None,
    workers: int | None = None,
    cache: bool = True,
    progress: bool = True,
    out: Callable[[str], None] | None = None,
    announce_over: int = PROCESS_THRESHOLD,
    ray: bool = False,
) -> CheckReport:
    """Check every sample of `source` (built here unless `dataset` is that dataset already; DataError if the root
    is missing, empty or inconsistent, e.g. a deleted right image or disparity file).

    workers: processes reading samples (default: the available cores; 1 = one thread in this process; with the
    default, fewer than PROCESS_THRESHOLD pairs to read are read by threads here). cache: use and update the
    manifest. out: where to say, when at least `announce_over` pairs are to be read, what is read and then the
    summary line. ray: read as Ray tasks on the cluster this process is connected to (workers: default its CPUs)."""
    t0 = time.perf_counter()
    dataset = source.build() if dataset is None else dataset
    path = manifest_path(dataset)
    known = _read_manifest(path) if cache else {}
    signatures = {p.id: _signature(dataset, p) for p in dataset.pairs}
    verdicts: dict[str, Any] = {}
    for pid, sig in signatures.items():
        entry = known.get(pid)
        if sig is not None and entry is not None and entry.get("bad") is None and entry.get("files") == sig:
            verdicts[pid] = entry.get("stats") or {}
    todo = [n for n, p in enumerate(dataset.pairs) if p.id not in verdicts]
    gone = len(set(known) - set(signatures))
    cores = available_cores()
    if ray and todo:
        import ray as ray_

        procs = _busy_workers(len(todo), workers or int(ray_.cluster_resources().get("CPU", 1)))
        how, threads = f"{procs} Ray task{'s' * (procs > 1)} at a time", 0
    elif workers == 1 or not todo:
        how, procs, threads = "1 thread", 0, 1
    elif workers is None and len(todo) < PROCESS_THRESHOLD:
        threads = min(8, cores, len(todo))
        how, procs = f"{threads} thread{'s' * (threads > 1)}", 0
    else:
        procs = _busy_workers(len(todo), workers or cores)
        how, threads = f"{procs} process{'es' * (procs > 1)}", 0
    if not todo:
        how = "nothing read"
    loud = out is not None and len(todo) >= announce_over
    if loud:
        rest = f", {len(verdicts)} unchanged since the last check" if verdicts else ""
        out(f"checking {dataset.name} {source.split or 'default'} split at {dataset.root}: {len(dataset)} pairs "
            f"({len(todo)} to read{rest}; {how})")  # fmt: skip
    if todo:
        from esnet.progress import Progress

        with Progress(len(dataset), f"reading {dataset.name}", initial=len(verdicts), unit="pair",
                      enabled=progress) as bar:  # fmt: skip
            ids = [dataset.pairs[n].id for n in todo]
            if ray:
                read = _read_on_ray(source, ids, procs, bar.update)
            elif procs:
                read = _read_in_processes(source, ids, procs, bar.update)
            else:
                read = _read_in_threads(dataset, todo, threads, bar.update)
        for n in todo:
            pair = dataset.pairs[n]
            v = read.get(pair.id)
            verdicts[pair.id] = v if v is not None else f"{pair.left}: removed while the dataset was checked"
    report = CheckReport(len(dataset), len(dataset) - len(todo), len(todo), gone, 0.0, how)
    entries = {}
    for pair in dataset.pairs:
        v = verdicts[pair.id]
        if isinstance(v, str):
            report.bad.append(v)
        else:
            report.stats.append(v)
        if signatures[pair.id] is not None:
            bad = v if isinstance(v, str) else None
            entries[pair.id] = {"files": signatures[pair.id], "bad": bad, "stats": None if bad else v}
    if cache and (todo or gone):
        _write_manifest(path, dataset, entries)
    report.seconds = time.perf_counter() - t0
    if loud:
        out(report.summary())
    return report
