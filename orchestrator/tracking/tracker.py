"""The Tracker: what the runner calls. It builds the operation records and hands them to the sender; see the
package docstring for its guarantees."""

from __future__ import annotations

import atexit
import threading
import time
import uuid
import weakref
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from .common import (
    END_STATUSES,
    MAX_METRICS_PER_BATCH,
    MAX_PARAM_VAL_LENGTH,
    MAX_TAG_VAL_LENGTH,
    PLACEHOLDER_PREFIX,
    SyncReport,
    Warnings,
    clean_map,
    describe,
    now_ms,
    print_to_stderr,
)
from .queries import RunSummary, find_runs, run_filter
from .remote import Remote
from .sender import Sender
from .spool import Spool
from .store import ensure_store, is_http, tracking_uri
from .system_metrics import SystemMetrics, sampling_interval


class Tracker:
    """MLflow tracking for one orchestrator process.

    ``uri`` picks the target (also of :meth:`sync`): default MLFLOW_TRACKING_URI, else the workspace's SQLite
    store. ``timeout_s``/``retries`` bound one HTTP request (MLflow's own defaults block ~4 minutes on a dead
    server). Metrics are buffered and sent with ``log_batch`` by a background thread every ``flush_every`` points
    or ``flush_interval_s`` seconds; after a failure the server is left alone for ``retry_after_s`` seconds.

    The constructor touches neither the network nor the disk: :meth:`open` (called by the runner, else by the
    first operation) sets MLflow's HTTP defaults, creates the store, replays what an earlier process left in the
    spool and starts the background thread.
    """

    def __init__(
        self,
        workspace: Path,
        uri: str | None = None,
        *,
        timeout_s: float = 5.0,
        retries: int = 1,
        warn: Callable[[str], None] = print_to_stderr,
        flush_every: int = MAX_METRICS_PER_BATCH,
        flush_interval_s: float = 5.0,
        retry_after_s: float = 30.0,
    ) -> None:
        self.workspace = Path(workspace).resolve()
        self.uri = uri or tracking_uri(self.workspace)
        self.timeout_s = float(timeout_s)
        self.warnings = Warnings(warn)
        self.spool_dir = self.workspace / "tracking" / "spool"
        self.spool = Spool(self.spool_dir)
        self.remote = Remote(
            self.workspace, self.uri, self.spool, self.warnings, timeout_s=self.timeout_s, retries=int(retries)
        )
        self.sender = Sender(
            self.remote,
            self.spool,
            self.warnings,
            flush_every=flush_every,
            flush_interval_s=flush_interval_s,
            retry_after_s=retry_after_s,
        )
        self._open_lock = threading.RLock()
        self._opened = False
        self._closed = False

    # ------------------------------------------------------------------------------------------- open and close

    def open(self) -> Tracker:
        """Connect: HTTP defaults, the store, a replay of what an earlier process spooled, the background thread.
        Idempotent, never raises; returns the tracker."""
        if self._opened:
            return self
        with self._open_lock:
            if self._opened or self._closed:
                return self
            sender = self.sender
            try:
                self.remote.configure_http()
                ensure_store(self.workspace, self.uri)
                if is_http(self.uri) and not self.remote.reachable():
                    sender.go_offline(self.remote.probe_error)
                elif self.spool.size() > 0:
                    # Records left by an earlier process go first, or their runs would see operations out of order.
                    sender.online = False
                    report = sender.replay.drain(wait=False)
                    if report.remaining and not report.error:
                        sender.retry_at = time.monotonic() + 1.0  # another process is replaying; look again soon
            except Exception as exc:  # noqa: BLE001 - tracking must not stop the orchestrator from starting
                sender.go_offline(exc)
            sender.start()
            ref = weakref.ref(self)
            atexit.register(lambda: (t := ref()) is not None and t.close())
            self._opened = True
        return self

    def close(self) -> None:
        """Flush and stop the background thread; the spool stays for a later replay. Never raises."""
        with self._open_lock:
            if self._closed:
                return
            self._closed = True
        if not self._opened:
            return  # nothing was logged
        try:
            # A worker stuck on a hung server is a daemon and its replay is idempotent: don't wait for it long.
            self.sender.stop(self.timeout_s + 1)
            self.sender.flush()
        except Exception as exc:  # noqa: BLE001
            self.warnings.internal(exc)

    # ---------------------------------------------------------------------------------------------------- runs

    def start_pipeline_run(
        self,
        experiment: str,
        run_name: str,
        tags: dict[str, str],
        params: dict[str, str],
        resume_run_id: str | None = None,
    ) -> str:
        """Create the parent run of one pipeline run, or continue ``resume_run_id`` (an interrupted pipeline run);
        returns its id (a placeholder when offline)."""
        if resume_run_id:
            return self.start_stage_run("", experiment, run_name, tags, params, resume_run_id=resume_run_id)
        return self._create_run(experiment, run_name, tags, params, parent=None)

    def start_stage_run(
        self,
        parent_run_id: str,
        experiment: str,
        run_name: str,
        tags: dict,
        params: dict,
        resume_run_id: str | None = None,
    ) -> str:
        """Create a child run of ``parent_run_id``, or continue ``resume_run_id`` (set RUNNING again)."""
        if not resume_run_id:
            return self._create_run(experiment, run_name, tags, params, parent=parent_run_id)
        self.open()
        try:
            record = {
                "op": "resume",
                "run": resume_run_id,
                "parent": parent_run_id,
                "tags": clean_map(tags, MAX_TAG_VAL_LENGTH),
                "params": clean_map(params, MAX_PARAM_VAL_LENGTH),
            }
            outcome = self.sender.submit(record)
            if outcome == "missing":
                # The store does not know the run (wiped, or another URI): start a fresh one rather than log nowhere.
                self.warnings.once(f"missing:{resume_run_id}", f"tracking: run {resume_run_id} not found; new run")
                return self._create_run(experiment, run_name, tags, params, parent=parent_run_id)
            run_id = self.remote.resolve(resume_run_id) or resume_run_id
            self.sender.known_steps(run_id)
            return run_id
        except Exception as exc:  # noqa: BLE001
            self.warnings.internal(exc)
            return resume_run_id

    def end_run(self, run_id: str, status: str) -> None:
        """Flush, then end the run with FINISHED, FAILED or KILLED."""
        status = str(status).upper()
        if status not in END_STATUSES:
            self.warnings.once(f"status:{status}", f"tracking: unknown run status {status!r}; using FAILED")
            status = "FAILED"
        self.open()
        with self.sender.lock:
            self.flush()
            self.sender.send({"op": "end", "run": run_id, "status": status, "end_time": now_ms()})

    def close_orphans(self, run_ids, status: str = "KILLED") -> list[str]:
        """End those of ``run_ids`` that are still RUNNING (left by a dead process); returns the ones ended/queued."""
        status = str(status).upper() if str(status).upper() in END_STATUSES else "KILLED"
        self.open()
        closed = []
        for run_id in run_ids or ():
            outcome = self.sender.send({"op": "close_orphan", "run": run_id, "status": status, "end_time": now_ms()})
            if outcome in (True, None):  # None: spooled, decided at replay
                closed.append(run_id)
        return closed

    # ------------------------------------------------------------------------------------------------- logging

    def log_metrics(self, run_id: str, metrics: Mapping[str, float], step: int) -> None:
        """Buffer metric points; a (key, step) at or below the highest step already recorded is dropped."""
        self.open()
        try:
            self.sender.log_metrics(run_id, metrics, step)
        except Exception as exc:  # noqa: BLE001
            self.warnings.internal(exc)

    def set_tags(self, run_id: str, tags: Mapping[str, Any]) -> None:
        """Set tags (values stringified, cut to MLflow's length limit)."""
        if tags:
            self._send({"op": "tags", "run": run_id, "tags": clean_map(tags, MAX_TAG_VAL_LENGTH)})

    def log_artifact(self, run_id: str, path: Path, artifact_path: str | None = None) -> None:
        """Upload a file or a directory. Spooled by path: the file must still exist at replay."""
        self._send({"op": "artifact", "run": run_id, "path": str(Path(path).resolve()), "artifact_path": artifact_path})

    def log_text(self, run_id: str, text: str, artifact_file: str) -> None:
        """Attach a text artifact (e.g. the resolved YAML); spooled with its content."""
        self._send({"op": "text", "run": run_id, "text": str(text), "artifact_file": artifact_file})

    def log_inputs(self, run_id: str, datasets: list[Mapping[str, Any]]) -> None:
        """Record datasets as MLflow inputs of the run; spooled like every other operation.

        Each item: ``name``, ``digest`` (the dataset's fingerprint), ``source`` (its root), optional ``context``
        (training, validation, evaluation: MLflow's ``mlflow.data.context`` input tag), ``profile`` and ``tags``.
        """
        items = []
        for d in datasets or ():
            items.append({
                "name": str(d["name"])[:500], "digest": str(d["digest"])[:36], "source": str(d.get("source") or ""),
                "source_type": str(d.get("source_type") or "local"), "context": d.get("context"),
                "profile": d.get("profile"), "tags": clean_map(d.get("tags"), MAX_TAG_VAL_LENGTH),
            })  # fmt: skip
        if items:
            self._send({"op": "inputs", "run": run_id, "datasets": items})

    def system_metrics(self, run_id: str, interval_s: float | None = None) -> SystemMetrics:
        """Start sampling CPU, memory, disk and network (psutil) into the run's ``system/*`` metrics, MLflow's
        names, through the usual batching and spool; call ``.stop()`` on the result. Interval: ``interval_s``,
        else $MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL, else 10 s. Without psutil: one warning, nothing sampled."""
        self.open()
        sampler = SystemMetrics(self, run_id, sampling_interval(interval_s))
        sampler.start()
        return sampler

    def flush(self) -> None:
        """Send (or spool) every buffered metric point now."""
        self.open()
        try:
            self.sender.flush()
        except Exception as exc:  # noqa: BLE001
            self.warnings.internal(exc)

    # ---------------------------------------------------------------------------------------- replay and reads

    def sync(self) -> SyncReport:
        """Replay the spool to ``self.uri`` now (waits for a replay in progress); never raises.

        The report also counts what this tracker replayed on its own since the last call (e.g. at start-up).
        """
        self.open()
        try:
            self.flush()
            if is_http(self.uri) and not self.remote.reachable():
                return SyncReport(remaining=self.spool.pending(), error="unreachable")
            return self.sender.replay.take(self.sender.replay.drain(wait=True))
        except Exception as exc:  # noqa: BLE001
            self.warnings.internal(exc)
            return SyncReport(error=describe(exc))

    def find_runs(
        self,
        experiment: str,
        *,
        tags: Mapping[str, str] | None = None,
        status: str | None = None,
        filter_string: str = "",
        max_results: int = 1000,
    ) -> list[RunSummary]:
        """Runs of ``experiment`` with the given tags/status (newest first); [] when MLflow cannot be asked."""
        self.open()
        if not self.sender.online:
            return []
        try:
            return find_runs(self.remote.client(), experiment, run_filter(tags, status, filter_string), max_results)
        except Exception as exc:  # noqa: BLE001
            self.sender.note_failure(exc)
            return []

    # ------------------------------------------------------------------------------------------------ internals

    def _create_run(self, experiment: str, run_name: str, tags, params, parent: str | None) -> str:
        self.open()
        local = PLACEHOLDER_PREFIX + uuid.uuid4().hex
        record = {
            "op": "create_run",
            "local": local,
            "experiment": experiment,
            "run_name": run_name,
            "tags": clean_map(tags, MAX_TAG_VAL_LENGTH),
            "params": clean_map(params, MAX_PARAM_VAL_LENGTH),
            "parent": parent,
            "start_time": now_ms(),
        }
        real = self.sender.send(record)
        run_id = real if isinstance(real, str) else local
        self.sender.new_run(run_id)
        return run_id

    def _send(self, record: dict):
        self.open()
        return self.sender.send(record)
