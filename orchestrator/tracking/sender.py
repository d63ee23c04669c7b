"""Sending: each operation goes to MLflow now while it answers, else to the spool (online/offline state); metric
points are buffered and sent in batches by a background thread, which also replays the spool once MLflow is back."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping

from . import operations
from .common import (
    MAX_METRICS_PER_BATCH,
    SyncReport,
    Warnings,
    clean_key,
    describe,
    is_permanent,
    is_store_damage,
    now_ms,
    reject,
)
from .remote import Remote
from .replay import Replayer
from .spool import Spool
from .store import damaged_store_message, sqlite_path


class Sender:
    """The online/offline state, the metric buffer and the background thread of one tracker.

    Metrics are sent with ``log_batch`` every ``flush_every`` points or ``flush_interval_s`` seconds; after a
    failure the server is left alone for ``retry_after_s`` seconds. Nothing starts before :meth:`start`.
    """

    def __init__(
        self,
        remote: Remote,
        spool: Spool,
        warnings: Warnings,
        *,
        flush_every: int = MAX_METRICS_PER_BATCH,
        flush_interval_s: float = 5.0,
        retry_after_s: float = 30.0,
    ) -> None:
        self.remote, self.spool, self.warnings = remote, spool, warnings
        self.flush_every = max(1, int(flush_every))
        self.flush_interval_s = float(flush_interval_s)
        self.retry_after_s = float(retry_after_s)
        self.lock = threading.RLock()  # network sends and spool appends, in order
        self.buf_lock = threading.RLock()  # the metric buffer and per-run step bookkeeping; never held over I/O
        self.buffer: list[tuple[str, str, float, int, int]] = []  # (run id, key, value, timestamp ms, step)
        self.logged_max: dict[str, dict[str, int]] = {}  # canonical run id -> key -> highest step accepted
        self.online = True  # False while operations go to the spool
        self.outage = False  # one warning per outage
        self.retry_at = 0.0
        self.last_flush = time.monotonic()
        self.replay = Replayer(self)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        remote.on_mapping = self._rename_steps

    # -------------------------------------------------------------------------------------- online and offline

    def go_offline(self, exc: BaseException) -> None:
        self.online = False
        self.retry_at = time.monotonic() + self.retry_after_s
        if not self.outage:
            self.outage = True
            db = sqlite_path(self.remote.uri)
            if db is not None and is_store_damage(exc):
                self.warnings(f"tracking: {damaged_store_message(db, describe(exc))}; spooling to {self.spool.folder}")
                return
            self.warnings(
                f"tracking server unreachable at {self.remote.uri} ({describe(exc)}); spooling to {self.spool.folder}, "
                "replay with `orchestrate sync`"
            )

    def go_online(self, report: SyncReport) -> None:
        """The spool was replayed to its end (called under :attr:`lock`)."""
        if self.outage and report.ops_replayed:
            self.warnings(f"tracking: reconnected to {self.remote.uri}; {report}")
        self.online = True
        self.outage = False

    def note_failure(self, exc: BaseException) -> None:
        if not is_permanent(exc):
            with self.lock:
                self.go_offline(exc)

    def submit(self, record: dict):
        """Send ``record`` now if MLflow is reachable, else append it to the spool. Returns the operation's result."""
        with self.lock:
            if self.online and self.remote.refs_resolved(record):
                try:
                    return operations.apply(self.remote, record, SyncReport(), replay=False)
                except Exception as exc:  # noqa: BLE001
                    if is_permanent(exc):
                        return reject(self.warnings, record, exc, live=True)
                    self.go_offline(exc)
            elif self.online:
                # It names a run whose creation is still spooled: it must follow that record, so drain first.
                self.online = False
                self.retry_at = time.monotonic()
            try:
                self.spool.append(record)
            except OSError as exc:
                self.warnings.once("spool", f"tracking: cannot write the spool in {self.spool.folder} ({exc}); dropped")
            if time.monotonic() >= self.retry_at:
                self._wake.set()
            return None

    def send(self, record: dict):
        """:meth:`submit` that never raises (None on an internal error)."""
        try:
            return self.submit(record)
        except Exception as exc:  # noqa: BLE001
            self.warnings.internal(exc)
            return None

    # ------------------------------------------------------------------------------------------------- metrics

    def log_metrics(self, run_id: str, metrics: Mapping[str, float], step: int) -> None:
        """Buffer metric points; a (key, step) at or below the highest step already recorded is dropped."""
        step = int(step)
        ts = now_ms()
        steps = self.known_steps(run_id)
        with self.buf_lock:
            for key, value in metrics.items():
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    self.warnings.once(f"value:{key}", f"tracking: metric {key!r} is not a number; dropped")
                    continue
                key = clean_key(key)
                if step <= steps.get(key, -math.inf):
                    continue
                steps[key] = step
                self.buffer.append((run_id, key, value, ts, step))
            full = len(self.buffer) >= self.flush_every
        if full:
            self._wake.set()

    def known_steps(self, run_id: str) -> dict[str, int]:
        """key -> highest step recorded for the run, from MLflow (asked once) and the spool; created on first use."""
        canon = self.remote.canonical(run_id)
        with self.buf_lock:
            steps = self.logged_max.get(canon)
        if steps is not None:
            return steps
        steps = {}
        for _, _, record in self.spool.records(0):
            if record and record.get("op") == "metrics" and self.remote.canonical(str(record.get("run"))) == canon:
                for key, _, _, step in record.get("points", ()):
                    steps[key] = max(step, steps.get(key, step))
        real = self.remote.resolve(run_id)
        if real and self.online:
            try:
                with self.lock:
                    server = self.remote.server_steps(real)
                for key, step in server.items():
                    steps[key] = max(step, steps.get(key, step))
            except Exception as exc:  # noqa: BLE001 - unknown for now: the send-time check still drops duplicates
                self.note_failure(exc)
        with self.buf_lock:
            return self.logged_max.setdefault(self.remote.canonical(run_id), steps)

    def new_run(self, run_id: str) -> None:
        """A run this process created: no step recorded yet."""
        with self.buf_lock:
            self.logged_max.setdefault(run_id, {})

    def _rename_steps(self, local: str, real: str) -> None:
        with self.buf_lock:
            # Bookkeeping kept under the placeholder moves to the real id, so both names share one history.
            if local not in self.logged_max:
                return
            if real not in self.logged_max:
                self.logged_max[real] = self.logged_max.pop(local)  # the same dict: references held elsewhere live
                return
            merged = self.logged_max[real]
            for key, val in self.logged_max.pop(local).items():
                if key not in merged or val > merged[key]:
                    merged[key] = val

    def flush(self) -> None:
        """Send (or spool) every buffered metric point now."""
        with self.lock:
            with self.buf_lock:
                points, self.buffer = self.buffer, []
            self.last_flush = time.monotonic()
            by_run: dict[str, list] = {}
            for run_id, key, value, ts, step in points:
                by_run.setdefault(run_id, []).append([key, value, ts, step])
            for run_id, pts in by_run.items():
                self.submit({"op": "metrics", "run": run_id, "points": pts})

    # ------------------------------------------------------------------------------------------------ the thread

    def start(self) -> None:
        """Start the background thread (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="mlflow-tracker", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float) -> None:
        """Stop the background thread, waiting at most ``timeout_s`` for it."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def _work(self) -> None:
        """Background thread: periodic metric flushes, and replay of the spool once the server is back."""
        tick = max(0.05, min(1.0, self.flush_interval_s, self.retry_after_s))
        while not self._stop.is_set():
            self._wake.wait(tick)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                due = time.monotonic() - self.last_flush >= self.flush_interval_s
                if self.buffer and (due or len(self.buffer) >= self.flush_every):
                    self.flush()
                if not self.online and time.monotonic() >= self.retry_at:
                    if self.remote.reachable():
                        report = self.replay.drain(wait=False)
                        if report.remaining and not report.error:
                            self.retry_at = time.monotonic() + 1.0  # another replayer holds the spool
                    else:
                        self.retry_at = time.monotonic() + self.retry_after_s
            except Exception as exc:  # noqa: BLE001 - the thread must survive anything
                self.warnings.internal(exc)
