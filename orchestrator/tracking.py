"""MLflow tracking for the orchestrator: batched metrics, short timeouts, and an offline spool.

Training must never wait on, or die from, the tracking server. Every MLflow call goes through one wrapper: when
the server cannot be reached the operation is appended to a JSON-lines spool in the workspace
(``<workspace>/tracking/spool``), one warning is printed per outage, and the spool is replayed later: by the
tracker itself once the server answers again (probed every ``retry_after_s``), or by ``orchestrate sync``.

Invariants the runner can rely on:

- Every public method returns promptly and never raises.
- A run that could not be created gets a ``local-<hex>`` placeholder id; replay creates the real run and records
  placeholder -> real id in the spool folder, so the placeholder stays usable (also as ``resume_run_id``).
- A (metric key, step) reaches MLflow at most once per run: points whose step is not above the highest step already
  recorded for that key (in MLflow or in the spool) are dropped, so re-logging the steps after a checkpoint on
  resume is harmless. Call :meth:`Tracker.flush` before writing a checkpoint so no point older than the
  checkpoint is only in memory when the process dies.

Only the orchestrator imports this module (``esnet/`` and ``stages/`` never import mlflow).
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import hashlib
import json
import math
import os
import re
import sys
import threading
import time
import uuid
import weakref
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stages import faults

PLACEHOLDER_PREFIX = "local-"
LOCAL_ID_TAG = "orchestrator.local_id"  # on every run we create, so a replay can find a run whose create reply was lost
PARENT_TAG = "mlflow.parentRunId"
END_STATUSES = ("FINISHED", "FAILED", "KILLED")
# MLflow 3's UI opens an experiment by this tag: training runs, not GenAI traces (set on experiments we create or use).
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
DATASET_CONTEXT_TAG = "mlflow.data.context"  # MLflow's input tag for a dataset's role: training, validation, ...
# MLflow's HTTP settings we give short defaults; a value the user exported is kept.
HTTP_DEFAULTS = ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR",
                 "MLFLOW_HTTP_REQUEST_BACKOFF_JITTER")  # fmt: skip
# What SQLite says about a damaged file (a truncated or overwritten mlflow.db); "database is locked" is not damage.
_DAMAGE_TEXT = ("database disk image is malformed", "file is not a database", "file is encrypted or is not a database")

# MLflow's request limits (mlflow.utils.validation); repeated here so importing this module stays cheap.
MAX_METRICS_PER_BATCH = 1000
MAX_PARAMS_TAGS_PER_BATCH = 100
MAX_PARAM_VAL_LENGTH = 6000
MAX_TAG_VAL_LENGTH = 8000
MAX_KEY_LENGTH = 250

# Errors that will fail the same way on every retry: drop the operation (with a warning) instead of spooling it.
_PERMANENT_CODES = frozenset(
    {"INVALID_PARAMETER_VALUE", "RESOURCE_DOES_NOT_EXIST", "RESOURCE_ALREADY_EXISTS", "INVALID_STATE", "BAD_REQUEST"}
)
_POISON_STRIKES = 3  # a spooled record that keeps failing while the server answers is dropped after this many drains

_BLANK: dict = {"op": "blank"}  # what the spool reader yields for an empty line

_ready_stores: set[str] = set()
_ready_lock = threading.Lock()


def print_to_stderr(message: str) -> None:
    """Default warning sink."""
    print(message, file=sys.stderr, flush=True)


def tracking_uri(workspace: Path) -> str:
    """MLFLOW_TRACKING_URI if set, else the workspace's SQLite store (absolute path, hence four slashes)."""
    env = os.environ.get("MLFLOW_TRACKING_URI", "").strip()
    if env:
        return env
    return "sqlite:///" + str((Path(workspace) / "mlflow.db").resolve())


def artifact_root(workspace: Path) -> Path:
    """Where artifacts of a local store live: ``<workspace>/mlartifacts``."""
    return (Path(workspace) / "mlartifacts").resolve()


_env_set_by_us: dict[str, str] = {}  # MLFLOW_HTTP_REQUEST_* values this process wrote (not the user's)


def _env_default(name: str, value: str) -> None:
    """Set an environment variable unless the user set it (a value we wrote earlier may be replaced)."""
    current = os.environ.get(name)
    if current is not None and _env_set_by_us.get(name) != current:
        return
    os.environ[name] = value
    _env_set_by_us[name] = value


def _is_http(uri: str) -> bool:
    return uri.startswith(("http://", "https://"))


def _sqlite_path(uri: str) -> Path | None:
    if not uri.startswith("sqlite:///"):
        return None
    rest = uri[len("sqlite:///") :].split("?", 1)[0]
    return Path(rest) if rest and rest != ":memory:" else None


@contextlib.contextmanager
def _flock(path: Path, *, blocking: bool = True) -> Iterator[bool]:
    """An exclusive fcntl.flock on ``path``; yields False when non-blocking and held elsewhere."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def ensure_store(workspace: Path, uri: str | None = None) -> str:
    """Create the SQLite store once, under a file lock; return the URI. Non-SQLite URIs are returned untouched.

    MLflow migrates a fresh SQLite file on first open and creates the default experiment; two processes doing that
    at once race, so the first one does it under ``<workspace>/.mlflow-init.lock`` and the others then just open it.
    """
    uri = uri or tracking_uri(workspace)
    db = _sqlite_path(uri)
    if db is None:
        return uri
    with _ready_lock:
        if uri in _ready_stores:
            return uri
        workspace = Path(workspace).resolve()
        db = db if db.is_absolute() else Path.cwd() / db
        db.parent.mkdir(parents=True, exist_ok=True)
        inside = db.resolve().is_relative_to(workspace)
        lock = workspace / ".mlflow-init.lock" if inside else db.with_name(db.name + ".init.lock")
        with _flock(lock):
            from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

            store = SqlAlchemyStore(uri, artifact_root(workspace).as_uri())
            store.engine.dispose()
        _ready_stores.add(uri)
    return uri


def is_store_damage(exc: BaseException) -> bool:
    """True when ``exc`` (or what it wraps) says the SQLite file itself is damaged."""
    seen = 0
    while exc is not None and seen < 8:
        if any(text in str(exc).lower() for text in _DAMAGE_TEXT):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def damaged_store_message(db: Path, detail: str) -> str:
    """One line: which file, what SQLite says, and the recovery (README, "MLflow": a damaged store)."""
    return (
        f"MLflow store {db} is damaged ({detail}): move it aside (`mv {db} {db}.damaged`), then `orchestrate sync` "
        "creates a fresh store and replays the spooled tracking; runs logged before stay in the moved file"
    )


def store_damage(workspace: Path, uri: str | None = None) -> str | None:
    """For a SQLite store whose file exists: the one-line message of :func:`damaged_store_message` when SQLite finds
    the file damaged (``PRAGMA quick_check``, read-only), else None. Other URIs, and a missing file: None."""
    import sqlite3

    db = _sqlite_path(uri or tracking_uri(workspace))
    if db is None or not db.is_file():
        return None
    try:
        con = sqlite3.connect(db.resolve().as_uri() + "?mode=ro", uri=True, timeout=5)
        try:
            rows = con.execute("PRAGMA quick_check(1)").fetchall()
        finally:
            con.close()
        detail = None if rows == [("ok",)] else str(rows[0][0] if rows else "quick_check gave no answer")
    except sqlite3.DatabaseError as exc:
        if not is_store_damage(exc):
            return None  # locked or unreadable for another reason: not ours to call damaged
        detail = str(exc)
    return damaged_store_message(db, detail) if detail else None


def source_tags(pipeline_file: Path | None = None) -> dict[str, str]:
    """The source tags MLflow's fluent API puts on a run (``mlflow.user``, ``mlflow.source.name``/``type``,
    ``mlflow.source.git.commit``...), from its run-context registry, so our client-made parent runs carry them too.
    Without a git commit there (the entry point is not in a checkout), the commit of the pipeline file's checkout.
    Never raises; falls back to the user and the command when the registry is not there."""
    tags: dict[str, str] = {}
    try:
        from mlflow.tracking.context.registry import resolve_tags

        tags = {str(k): str(v) for k, v in resolve_tags().items()}
    except Exception:  # noqa: BLE001 - moved in another MLflow version: the fallback below
        import getpass

        with contextlib.suppress(Exception):
            tags["mlflow.user"] = getpass.getuser()
        tags.setdefault("mlflow.source.name", sys.argv[0] if sys.argv and sys.argv[0] else "orchestrate")
        tags.setdefault("mlflow.source.type", "LOCAL")
    if "mlflow.source.git.commit" not in tags and pipeline_file is not None:
        import subprocess

        with contextlib.suppress(Exception):
            out = subprocess.run(
                ["git", "-C", str(Path(pipeline_file).resolve().parent), "rev-parse", "HEAD"],
                capture_output=True, text=True, timeout=5, check=True,
            )  # fmt: skip
            if re.fullmatch(r"[0-9a-f]{40,64}", out.stdout.strip()):
                tags["mlflow.source.git.commit"] = out.stdout.strip()
    return tags


@dataclass
class SyncReport:
    """What a replay of the spool did."""

    runs_created: int = 0
    runs_reused: int = 0  # created by an interrupted earlier replay (found by tag), not created again
    metrics_sent: int = 0
    metrics_skipped: int = 0  # steps MLflow already had
    ops_replayed: int = 0
    ops_dropped: int = 0  # permanently failing or unreadable records
    remaining: int = 0  # records still spooled (the target was unreachable or busy)
    error: str | None = None

    def __str__(self) -> str:
        text = (
            f"replayed {self.ops_replayed} operations: {self.runs_created} runs created, {self.runs_reused} reused, "
            f"{self.metrics_sent} metric points sent, {self.metrics_skipped} already present, "
            f"{self.ops_dropped} dropped; {self.remaining} still spooled"
        )
        return text + (f" ({self.error})" if self.error else "")


@dataclass
class RunSummary:
    """A run as find_runs reports it (plain values, no MLflow entities)."""

    run_id: str
    run_name: str
    experiment_id: str
    status: str
    start_time: int | None
    end_time: int | None
    tags: dict[str, str] = field(default_factory=dict)
    params: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)


class _Unresolved(Exception):
    """An operation names a placeholder run whose creation never reached MLflow."""


class _Spool:
    """Append-only JSON-lines journal of operations not yet sent, a replay cursor, and the placeholder map.

    Several processes may share a workspace: appends take a short flock (never held across network I/O), a replay
    takes a second flock for its whole run, and truncation happens under the append lock once the cursor reached
    the end, so no record appended meanwhile is lost.
    """

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.ops = folder / "ops.jsonl"
        self.cursor_file = folder / "cursor"
        self.map_file = folder / "runs.jsonl"
        self.append_lock = folder / ".append.lock"
        self.replay_lock = folder / ".replay.lock"
        self._map_size = -1
        self._map: dict[tuple[str, str], str] = {}

    @staticmethod
    def _append_line(path: Path, line: bytes) -> None:
        with open(path, "a+b") as f:
            # A writer killed mid-line leaves a torn tail; start on a fresh line so only that record is lost.
            if f.seek(0, os.SEEK_END) > 0:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    line = b"\n" + line
            f.write(line)  # append mode: always at the end, whatever the read position
            f.flush()
            os.fsync(f.fileno())

    def append(self, record: dict) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        line = json.dumps(record, separators=(",", ":")).encode() + b"\n"
        with _flock(self.append_lock):
            self._append_line(self.ops, line)

    def size(self) -> int:
        try:
            return self.ops.stat().st_size
        except FileNotFoundError:
            return 0

    def read_cursor(self) -> int:
        try:
            lines = self.cursor_file.read_bytes().split(b"\n")
        except FileNotFoundError:
            return 0
        for line in reversed(lines):
            if line.strip().isdigit():
                cursor = int(line)
                # A cursor past the end means the journal was truncated after it was written: start over.
                return cursor if cursor <= self.size() else 0
        return 0

    def write_cursor(self, offset: int) -> None:
        self._append_line(self.cursor_file, b"%d\n" % offset)

    def records(self, start: int) -> Iterator[tuple[int, int, dict | None]]:
        """(start, end, record) for each complete line from ``start``; record is None for an unreadable line."""
        try:
            with open(self.ops, "rb") as f:
                f.seek(start)
                data = f.read()
        except FileNotFoundError:
            return
        pos = 0
        while True:
            nl = data.find(b"\n", pos)
            if nl < 0:
                return  # incomplete tail: a writer is mid-line (or died there)
            line = data[pos:nl]
            record: dict | None = _BLANK
            if line.strip():
                try:
                    record = json.loads(line)
                except ValueError:
                    record = None
                if not isinstance(record, dict):
                    record = None
            yield start + pos, start + nl + 1, record  # blank lines too, so the cursor moves past them
            pos = nl + 1

    def count_from(self, start: int) -> int:
        return sum(1 for _, _, record in self.records(start) if record is not _BLANK)

    def truncate_if_consumed(self, cursor: int) -> bool:
        """Empty the journal when everything up to its end was replayed; False if records were appended meanwhile."""
        with _flock(self.append_lock):
            size = self.size()
            if size > cursor:
                with open(self.ops, "rb") as f:
                    f.seek(cursor)
                    if b"\n" in f.read():
                        return False
                # Only a torn tail is left, and no writer is mid-line while we hold the lock: drop it.
            # Cursor first: a crash between the two steps replays everything again, which is idempotent.
            if self.cursor_file.exists():
                with open(self.cursor_file, "wb") as f:
                    f.write(b"0\n")
                    f.flush()
                    os.fsync(f.fileno())
            if size:
                with open(self.ops, "r+b") as f:
                    f.truncate(0)
                    os.fsync(f.fileno())
            return True

    def mapping(self, uri: str) -> dict[str, str]:
        """placeholder -> real run id for runs replayed to ``uri`` (re-read only when the file grew)."""
        try:
            size = self.map_file.stat().st_size
        except FileNotFoundError:
            size = 0
        if size != self._map_size:
            self._map = {}
            if size:
                for line in self.map_file.read_bytes().split(b"\n"):
                    try:
                        entry = json.loads(line)
                        self._map[(entry["uri"], entry["local"])] = entry["real"]
                    except (ValueError, KeyError, TypeError):
                        continue
            self._map_size = size
        return {local: real for (u, local), real in self._map.items() if u == uri}

    def add_mapping(self, uri: str, local: str, real: str) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        line = json.dumps({"uri": uri, "local": local, "real": real}).encode() + b"\n"
        with _flock(self.append_lock):
            self._append_line(self.map_file, line)


_KEY_BAD = re.compile(r"[^\w\-. :/]")


def _clean_key(key: Any) -> str:
    """Make a key MLflow accepts (a bad key would make the whole batch fail)."""
    key = _KEY_BAD.sub("_", str(key)).strip("/")[:MAX_KEY_LENGTH] or "_"
    parts = [p for p in key.split("/") if p not in ("", ".", "..")]
    return "/".join(parts) or "_"


def _clean_map(values: Mapping | None, limit: int) -> dict[str, str]:
    return {_clean_key(k): str(v)[:limit] for k, v in (values or {}).items()}


def _now_ms() -> int:
    return int(time.time() * 1000)


def _chunks(items: list, size: int) -> Iterator[list]:
    for i in range(0, len(items), size):
        yield items[i : i + size]


def _error_code(exc: BaseException) -> str | None:
    return getattr(exc, "error_code", None)


def _is_permanent(exc: BaseException) -> bool:
    if is_store_damage(exc):  # MLflow reports it as a bad request; spooled, it replays into the recovered store
        return False
    if isinstance(exc, _Unresolved | FileNotFoundError | NotADirectoryError | ValueError | TypeError):
        return _error_code(exc) is None or _error_code(exc) in _PERMANENT_CODES
    return _error_code(exc) in _PERMANENT_CODES


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def _slug(name: str) -> str:
    base = re.sub(r"[^\w.-]+", "_", name).strip("._")[:80] or "experiment"
    return f"{base}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"


class Tracker:
    """MLflow tracking for one orchestrator process; see the module docstring for the guarantees.

    ``uri`` picks the target (also of :meth:`sync`): default MLFLOW_TRACKING_URI, else the workspace's SQLite
    store. ``timeout_s``/``retries`` bound one HTTP request (MLflow's own defaults block ~4 minutes on a dead
    server). Metrics are buffered and sent with ``log_batch`` by a background thread every ``flush_every`` points
    or ``flush_interval_s`` seconds; after a failure the server is left alone for ``retry_after_s`` seconds.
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
        self.retries = int(retries)
        self.flush_every = max(1, int(flush_every))
        self.flush_interval_s = float(flush_interval_s)
        self.retry_after_s = float(retry_after_s)
        self._warn_sink = warn
        self.spool_dir = self.workspace / "tracking" / "spool"
        self._spool = _Spool(self.spool_dir)
        self._configure_http()

        self._send_lock = threading.RLock()  # network sends and spool appends, in order
        self._buf_lock = threading.RLock()  # the metric buffer and per-run step bookkeeping; never held over I/O
        self._replay_mutex = threading.Lock()
        self._buffer: list[tuple[str, str, float, int, int]] = []  # (run id, key, value, timestamp ms, step)
        self._logged_max: dict[str, dict[str, int]] = {}  # canonical run id -> key -> highest step accepted
        self._sent_max: dict[str, dict[str, int]] = {}  # real run id -> key -> highest step MLflow has
        self._latest: dict[str, dict[str, tuple[int, float]]] = {}  # canonical run id -> key -> (step, value)
        self._status: dict[str, str] = {}
        self._map: dict[str, str] = {}
        self._experiments: dict[str, str] = {}
        self._warned: set[str] = set()
        self._poison: dict[int, int] = {}
        self._replayed = SyncReport()  # what drains of this tracker did since the last sync() call
        self._client_obj = None
        self._probe_error: BaseException = ConnectionError("no answer")
        self._online = True
        self._outage = False
        self._retry_at = 0.0
        self._last_flush = time.monotonic()
        self._closed = False
        self._stop = threading.Event()
        self._wake = threading.Event()

        try:
            ensure_store(self.workspace, self.uri)
            if _is_http(self.uri) and not self._reachable():
                self._go_offline(self._probe_error)
            elif self._spool.size() > 0:
                # Records left by an earlier process: they go first, or their runs would see operations out of order.
                self._online = False
                report = self._drain(wait=False)
                if report.remaining and not report.error:
                    self._retry_at = time.monotonic() + 1.0  # another process is replaying; look again soon
        except Exception as exc:  # noqa: BLE001 - tracking must not stop the orchestrator from starting
            self._go_offline(exc)

        self._worker = threading.Thread(target=self._work, name="mlflow-tracker", daemon=True)
        self._worker.start()
        ref = weakref.ref(self)
        atexit.register(lambda: (t := ref()) is not None and t.close())

    # ----------------------------------------------------------------------------------------------- public API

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
        try:
            record = {
                "op": "resume",
                "run": resume_run_id,
                "parent": parent_run_id,
                "tags": _clean_map(tags, MAX_TAG_VAL_LENGTH),
                "params": _clean_map(params, MAX_PARAM_VAL_LENGTH),
            }
            outcome = self._submit(record)
            if outcome == "missing":
                # The store does not know the run (wiped, or another URI): start a fresh one rather than log nowhere.
                self._warn_once(f"missing:{resume_run_id}", f"tracking: run {resume_run_id} not found; new run")
                return self._create_run(experiment, run_name, tags, params, parent=parent_run_id)
            run_id = self._resolve(resume_run_id) or resume_run_id
            self._status[run_id] = "RUNNING"
            self._known_steps(run_id)
            return run_id
        except Exception as exc:  # noqa: BLE001
            self._internal_error(exc)
            return resume_run_id

    def log_metrics(self, run_id: str, metrics: Mapping[str, float], step: int) -> None:
        """Buffer metric points; a (key, step) at or below the highest step already recorded is dropped."""
        try:
            step = int(step)
            ts = _now_ms()
            steps = self._known_steps(run_id)
            canon = self._canonical(run_id)
            with self._buf_lock:
                latest = self._latest.setdefault(canon, {})
                for key, value in metrics.items():
                    try:
                        value = float(value)
                    except (TypeError, ValueError):
                        self._warn_once(f"value:{key}", f"tracking: metric {key!r} is not a number; dropped")
                        continue
                    key = _clean_key(key)
                    if step <= steps.get(key, -math.inf):
                        continue
                    steps[key] = step
                    latest[key] = (step, value)
                    self._buffer.append((run_id, key, value, ts, step))
                full = len(self._buffer) >= self.flush_every
            if full:
                self._wake.set()
        except Exception as exc:  # noqa: BLE001
            self._internal_error(exc)

    def log_params(self, run_id: str, params: Mapping[str, Any]) -> None:
        """Log params (values stringified, cut to MLflow's length limit)."""
        if params:
            self._guarded({"op": "params", "run": run_id, "params": _clean_map(params, MAX_PARAM_VAL_LENGTH)})

    def set_tags(self, run_id: str, tags: Mapping[str, Any]) -> None:
        """Set tags (values stringified, cut to MLflow's length limit)."""
        if tags:
            self._guarded({"op": "tags", "run": run_id, "tags": _clean_map(tags, MAX_TAG_VAL_LENGTH)})

    def log_artifact(self, run_id: str, path: Path, artifact_path: str | None = None) -> None:
        """Upload a file or a directory. Spooled by path: the file must still exist at replay."""
        record = {"op": "artifact", "run": run_id, "path": str(Path(path).resolve()), "artifact_path": artifact_path}
        self._guarded(record)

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
                "profile": d.get("profile"), "tags": _clean_map(d.get("tags"), MAX_TAG_VAL_LENGTH),
            })  # fmt: skip
        if items:
            self._guarded({"op": "inputs", "run": run_id, "datasets": items})

    def system_metrics(self, run_id: str, interval_s: float | None = None) -> _SystemMetrics:
        """Start sampling CPU, memory, disk and network (psutil) into the run's ``system/*`` metrics, MLflow's
        names, through the usual batching and spool; call ``.stop()`` on the result. Interval: ``interval_s``,
        else $MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL, else 10 s. Without psutil: one warning, nothing sampled."""
        if interval_s is None:
            try:
                interval_s = float(os.environ.get("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "10"))
            except ValueError:
                interval_s = 10.0
        sampler = _SystemMetrics(self, run_id, max(0.05, interval_s))
        sampler.start()
        return sampler

    def log_text(self, run_id: str, text: str, artifact_file: str) -> None:
        """Attach a text artifact (e.g. the resolved YAML); spooled with its content."""
        self._guarded({"op": "text", "run": run_id, "text": str(text), "artifact_file": artifact_file})

    def end_run(self, run_id: str, status: str) -> None:
        """Flush, then end the run with FINISHED, FAILED or KILLED."""
        status = str(status).upper()
        if status not in END_STATUSES:
            self._warn_once(f"status:{status}", f"tracking: unknown run status {status!r}; using FAILED")
            status = "FAILED"
        with self._send_lock:
            self.flush()
            self._guarded({"op": "end", "run": run_id, "status": status, "end_time": _now_ms()})
        self._status[self._canonical(run_id)] = status

    def close_orphans(self, run_ids, status: str = "KILLED") -> list[str]:
        """End those of ``run_ids`` that are still RUNNING (left by a dead process); returns the ones ended/queued."""
        status = str(status).upper() if str(status).upper() in END_STATUSES else "KILLED"
        closed = []
        for run_id in run_ids or ():
            outcome = self._guarded({"op": "close_orphan", "run": run_id, "status": status, "end_time": _now_ms()})
            if outcome in (True, None):  # None: spooled, decided at replay
                closed.append(run_id)
                if outcome:
                    self._status[self._canonical(run_id)] = status
        return closed

    def flush(self) -> None:
        """Send (or spool) every buffered metric point now."""
        try:
            with self._send_lock:
                with self._buf_lock:
                    points, self._buffer = self._buffer, []
                self._last_flush = time.monotonic()
                by_run: dict[str, list] = {}
                for run_id, key, value, ts, step in points:
                    by_run.setdefault(run_id, []).append([key, value, ts, step])
                for run_id, pts in by_run.items():
                    self._submit({"op": "metrics", "run": run_id, "points": pts})
        except Exception as exc:  # noqa: BLE001
            self._internal_error(exc)

    def sync(self) -> SyncReport:
        """Replay the spool to ``self.uri`` now (waits for a replay in progress); never raises.

        The report also counts what this tracker replayed on its own since the last call (e.g. at start-up).
        """
        try:
            self.flush()
            if _is_http(self.uri) and not self._reachable():
                return SyncReport(remaining=self._spool.count_from(self._spool.read_cursor()), error="unreachable")
            last = self._drain(wait=True)
            total, self._replayed = self._replayed, SyncReport()
            total.remaining, total.error = last.remaining, last.error
            return total
        except Exception as exc:  # noqa: BLE001
            self._internal_error(exc)
            return SyncReport(error=_describe(exc))

    def close(self) -> None:
        """Flush and stop the background thread; the spool stays for a later replay. Never raises."""
        if self._closed:
            return
        self._closed = True
        try:
            self._stop.set()
            self._wake.set()
            # A worker stuck on a hung server is a daemon and its replay is idempotent: don't wait for it long.
            self._worker.join(timeout=self.timeout_s + 1)
            self.flush()
        except Exception as exc:  # noqa: BLE001
            self._internal_error(exc)

    def __enter__(self) -> Tracker:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    @property
    def online(self) -> bool:
        """False while operations go to the spool."""
        return self._online

    def pending(self) -> int:
        """Spooled records not yet replayed (by any process)."""
        return self._spool.count_from(self._spool.read_cursor())

    def run_status(self, run_id: str) -> str | None:
        """MLflow's status of the run, or what this process last set when MLflow cannot be asked; None if unknown."""
        try:
            real = self._resolve(run_id)
            if self._online and real:
                return self._client().get_run(real).info.status
        except Exception as exc:  # noqa: BLE001
            self._note_failure(exc)
        return self._status.get(self._canonical(run_id))

    def latest_metrics(self, run_id: str) -> dict[str, float]:
        """Latest value per key: MLflow's, overridden by points logged in this process (sent or not)."""
        result: dict[str, float] = {}
        try:
            real = self._resolve(run_id)
            if self._online and real:
                result.update(self._client().get_run(real).data.metrics)
        except Exception as exc:  # noqa: BLE001
            self._note_failure(exc)
        with self._buf_lock:
            result.update({k: v for k, (_, v) in self._latest.get(self._canonical(run_id), {}).items()})
        return result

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
        if not self._online:
            return []
        try:
            clauses = [filter_string] if filter_string else []
            for key, value in (tags or {}).items():
                clauses.append(f"tags.`{key}` = '{str(value).replace(chr(39), '')}'")
            if status:
                clauses.append(f"attributes.status = '{status.upper()}'")
            client = self._client()
            exp = client.get_experiment_by_name(experiment)
            if exp is None:
                return []
            runs = client.search_runs(
                [exp.experiment_id],
                " AND ".join(clauses),
                max_results=max_results,
                order_by=["attributes.start_time DESC"],
            )
            return [
                RunSummary(
                    run_id=r.info.run_id,
                    run_name=r.info.run_name,
                    experiment_id=r.info.experiment_id,
                    status=r.info.status,
                    start_time=r.info.start_time,
                    end_time=r.info.end_time,
                    tags=dict(r.data.tags),
                    params=dict(r.data.params),
                    metrics=dict(r.data.metrics),
                )
                for r in runs
            ]
        except Exception as exc:  # noqa: BLE001
            self._note_failure(exc)
            return []

    # ------------------------------------------------------------------------------------------------ internals

    def _configure_http(self) -> None:
        # MLflow reads these on every request (mlflow.utils.rest_utils.http_request), so setting them here is
        # enough; they are process-wide, which is what an orchestrator process wants anyway.
        # Only defaults: a value the user exported (e.g. a longer timeout for a slow server) is kept.
        retries, timeout = str(max(0, self.retries)), str(max(1, math.ceil(self.timeout_s)))  # an int in MLflow
        for name, value in zip(HTTP_DEFAULTS, (retries, timeout, "0", "0"), strict=True):
            _env_default(name, value)
        # MLflow prints two "View run ... at" lines per ended run on stdout; the CLI's stdout is its own.
        os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")

    def _client(self):
        if self._client_obj is None:
            from mlflow import MlflowClient

            ensure_store(self.workspace, self.uri)  # never let MlflowClient migrate a fresh SQLite file unlocked
            self._client_obj = MlflowClient(tracking_uri=self.uri)
        return self._client_obj

    def _reachable(self) -> bool:
        """Cheap liveness probe (any HTTP answer counts), so a dead server costs seconds, not a request timeout."""
        if not _is_http(self.uri):
            return True
        import requests

        try:
            requests.get(self.uri.rstrip("/") + "/health", timeout=min(self.timeout_s, 2.0))
            return True
        except requests.RequestException as exc:
            self._probe_error = exc
            return False

    def _warn(self, message: str) -> None:
        try:
            self._warn_sink(message)
        except Exception:  # noqa: BLE001 - a broken sink must not break tracking
            pass

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self._warn(message)

    def _internal_error(self, exc: BaseException) -> None:
        self._warn_once(f"internal:{type(exc).__name__}", f"tracking: internal error ignored: {_describe(exc)}")

    def _go_offline(self, exc: BaseException) -> None:
        self._online = False
        self._retry_at = time.monotonic() + self.retry_after_s
        if not self._outage:
            self._outage = True
            db = _sqlite_path(self.uri)
            if db is not None and is_store_damage(exc):
                self._warn(f"tracking: {damaged_store_message(db, _describe(exc))}; spooling to {self.spool_dir}")
                return
            self._warn(
                f"tracking server unreachable at {self.uri} ({_describe(exc)}); spooling to {self.spool_dir}, "
                "replay with `orchestrate sync`"
            )

    def _note_failure(self, exc: BaseException) -> None:
        if not _is_permanent(exc):
            with self._send_lock:
                self._go_offline(exc)

    def _resolve(self, run_id: str | None) -> str | None:
        """Real MLflow id of ``run_id``; None for a placeholder whose run does not exist yet."""
        if not run_id or not run_id.startswith(PLACEHOLDER_PREFIX):
            return run_id
        real = self._map.get(run_id)
        if real is None:
            # Another process (or `orchestrate sync`) may have replayed it since: re-read the map if it grew.
            for local, other in self._spool.mapping(self.uri).items():
                if local not in self._map:
                    self._learn_mapping(local, other)
            real = self._map.get(run_id)
        return real

    def _canonical(self, run_id: str) -> str:
        """The key of a run's bookkeeping: its real id once known, else the placeholder."""
        return self._resolve(run_id) or run_id

    def _learn_mapping(self, local: str, real: str) -> None:
        self._map[local] = real
        with self._buf_lock:
            # Bookkeeping kept under the placeholder moves to the real id, so both names share one history.
            for table in (self._logged_max, self._latest):
                if local not in table:
                    continue
                if real not in table:
                    table[real] = table.pop(local)  # the same dict, so references held elsewhere stay live
                    continue
                merged = table[real]
                for key, val in table.pop(local).items():
                    if key not in merged or val > merged[key]:
                        merged[key] = val
        if local in self._status:
            self._status.setdefault(real, self._status.pop(local))

    def _known_steps(self, run_id: str) -> dict[str, int]:
        """key -> highest step recorded for the run, from MLflow (asked once) and the spool; created on first use."""
        canon = self._canonical(run_id)
        with self._buf_lock:
            steps = self._logged_max.get(canon)
        if steps is not None:
            return steps
        steps = {}
        for _, _, record in self._spool.records(0):
            if record and record.get("op") == "metrics" and self._canonical(str(record.get("run"))) == canon:
                for key, _, _, step in record.get("points", ()):
                    steps[key] = max(step, steps.get(key, step))
        real = self._resolve(run_id)
        if real and self._online:
            try:
                with self._send_lock:
                    server = self._server_steps(real)
                for key, step in server.items():
                    steps[key] = max(step, steps.get(key, step))
            except Exception as exc:  # noqa: BLE001 - unknown for now: the send-time check still drops duplicates
                self._note_failure(exc)
        with self._buf_lock:
            return self._logged_max.setdefault(self._canonical(run_id), steps)

    def _server_steps(self, real: str) -> dict[str, int]:
        """key -> highest step MLflow has for the run (get_metric_history per key, once per run)."""
        steps = self._sent_max.get(real)
        if steps is None:
            client = self._client()
            steps = {}
            for key in client.get_run(real).data.metrics:
                history = client.get_metric_history(real, key)
                if history:
                    steps[key] = max(m.step for m in history)
            self._sent_max[real] = steps
        return steps

    def _create_run(self, experiment: str, run_name: str, tags, params, parent: str | None) -> str:
        local = PLACEHOLDER_PREFIX + uuid.uuid4().hex
        record = {
            "op": "create_run",
            "local": local,
            "experiment": experiment,
            "run_name": run_name,
            "tags": _clean_map(tags, MAX_TAG_VAL_LENGTH),
            "params": _clean_map(params, MAX_PARAM_VAL_LENGTH),
            "parent": parent,
            "start_time": _now_ms(),
        }
        try:
            real = self._submit(record)
        except Exception as exc:  # noqa: BLE001
            self._internal_error(exc)
            real = None
        run_id = real if isinstance(real, str) else local
        with self._buf_lock:
            self._logged_max.setdefault(run_id, {})
        self._status[run_id] = "RUNNING"
        return run_id

    def _guarded(self, record: dict):
        try:
            return self._submit(record)
        except Exception as exc:  # noqa: BLE001
            self._internal_error(exc)
            return None

    def _refs_resolved(self, record: dict) -> bool:
        return all(
            self._resolve(record.get(ref)) is not None for ref in ("run", "parent") if record.get(ref) is not None
        )

    def _submit(self, record: dict):
        """Send ``record`` now if MLflow is reachable, else append it to the spool. Returns the operation's result."""
        with self._send_lock:
            if self._online and self._refs_resolved(record):
                try:
                    return self._apply(record, SyncReport(), replay=False)
                except Exception as exc:  # noqa: BLE001
                    if _is_permanent(exc):
                        return self._drop(record, exc, live=True)
                    self._go_offline(exc)
            elif self._online:
                # It names a run whose creation is still spooled: it must follow that record, so drain first.
                self._online = False
                self._retry_at = time.monotonic()
            try:
                self._spool.append(record)
            except OSError as exc:
                self._warn_once("spool", f"tracking: cannot write the spool in {self.spool_dir} ({exc}); dropped")
            if time.monotonic() >= self._retry_at:
                self._wake.set()
            return None

    def _drop(self, record: dict, exc: BaseException, *, live: bool = False):
        if live and record.get("op") == "resume" and _error_code(exc) == "RESOURCE_DOES_NOT_EXIST":
            return "missing"  # start_stage_run creates a new run instead
        self._warn_once(
            f"drop:{record.get('op')}:{_error_code(exc)}",
            f"tracking: {record.get('op')} on run {record.get('run') or record.get('local')} rejected by MLflow "
            f"({_describe(exc)}); dropped",
        )
        return False

    def _experiment_id(self, name: str) -> str:
        if name in self._experiments:
            return self._experiments[name]
        client = self._client()
        exp = client.get_experiment_by_name(name)
        if exp is None:
            location = None if _is_http(self.uri) else (artifact_root(self.workspace) / _slug(name)).as_uri()
            try:
                exp_id = client.create_experiment(
                    name, artifact_location=location, tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND}
                )
            except Exception as exc:
                if _error_code(exc) != "RESOURCE_ALREADY_EXISTS":  # another process created it just now
                    raise
                exp = client.get_experiment_by_name(name)
                exp_id = exp.experiment_id
        else:
            exp_id = exp.experiment_id
            if exp.lifecycle_stage == "deleted":
                client.restore_experiment(exp_id)
        if exp is not None and EXPERIMENT_KIND_TAG not in exp.tags:  # ours from before the tag; a user's kind stays
            client.set_experiment_tag(exp_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
        self._experiments[name] = exp_id
        return exp_id

    def _real(self, run_id: str) -> str:
        real = self._resolve(run_id)
        if real is None:
            raise _Unresolved(f"run {run_id} was never created")
        return real

    def _parent_tag(self, record: dict) -> dict[str, str]:
        parent = record.get("parent")
        if not parent:
            return {}
        real = self._resolve(parent)
        if real is None:  # its creation was dropped: keep the child, without the link
            self._warn_once(f"parent:{parent}", f"tracking: parent run {parent} was never created; run left unlinked")
            return {}
        return {PARENT_TAG: real}

    def _log_batch(self, run_id: str, params: dict | None = None, tags: dict | None = None) -> None:
        from mlflow.entities import Param, RunTag

        client = self._client()
        for chunk in _chunks([Param(k, v) for k, v in (params or {}).items()], MAX_PARAMS_TAGS_PER_BATCH):
            client.log_batch(run_id, params=chunk, synchronous=True)
        for chunk in _chunks([RunTag(k, v) for k, v in (tags or {}).items()], MAX_PARAMS_TAGS_PER_BATCH):
            client.log_batch(run_id, tags=chunk, synchronous=True)

    def _apply(self, record: dict, report: SyncReport, *, replay: bool):
        """Perform one operation against MLflow; raises on failure (the caller decides: spool, drop or stop)."""
        faults.point("tracking-send")
        op = record.get("op")
        client = self._client()
        if op == "create_run":
            local = record["local"]
            real = self._resolve(local)
            if real is not None:  # an interrupted replay already created and mapped it
                return real
            exp_id = self._experiment_id(record["experiment"])
            found = None
            if replay:
                found = client.search_runs([exp_id], f"tags.`{LOCAL_ID_TAG}` = '{local}'", max_results=1)
            if found:
                real = found[0].info.run_id
                report.runs_reused += 1
            else:
                tags = dict(record.get("tags") or {})
                tags[LOCAL_ID_TAG] = local
                tags.update(self._parent_tag(record))
                run = client.create_run(
                    exp_id, start_time=record.get("start_time"), tags=tags, run_name=record.get("run_name")
                )
                real = run.info.run_id
                self._sent_max[real] = {}
                report.runs_created += 1
            try:
                self._log_batch(real, params=record.get("params"))
            except Exception as exc:
                if not _is_permanent(exc):
                    raise  # spooled or retried: the run is found again by its local-id tag
                self._drop({"op": "params", "run": real}, exc)  # the run exists: keep its id
            if replay:
                self._spool.add_mapping(self.uri, local, real)
                self._learn_mapping(local, real)
            return real
        real = self._real(record["run"])
        if op == "metrics":
            from mlflow.entities import Metric

            steps = self._server_steps(real)
            todo = [p for p in record.get("points", ()) if p[3] > steps.get(p[0], -math.inf)]
            report.metrics_skipped += len(record.get("points", ())) - len(todo)
            for chunk in _chunks(todo, MAX_METRICS_PER_BATCH):
                client.log_batch(real, metrics=[Metric(k, v, ts, s) for k, v, ts, s in chunk], synchronous=True)
                for key, _, _, step in chunk:  # log_batch is atomic: on failure none of the chunk counts as sent
                    steps[key] = max(step, steps.get(key, step))
                report.metrics_sent += len(chunk)
            return True
        if op == "resume":
            client.update_run(real, status="RUNNING")
            tags = dict(record.get("tags") or {})
            tags.update(self._parent_tag(record))  # the pipeline run that continues the stage
            self._log_batch(real, params=record.get("params"), tags=tags)
            return True
        if op == "params":
            self._log_batch(real, params=record.get("params"))
        elif op == "tags":
            self._log_batch(real, tags=record.get("tags"))
        elif op == "end":
            client.set_terminated(real, status=record["status"], end_time=record.get("end_time"))
        elif op == "close_orphan":
            if client.get_run(real).info.status != "RUNNING":
                return False
            client.set_terminated(real, status=record["status"], end_time=record.get("end_time"))
        elif op == "artifact":
            path = Path(record["path"])
            if path.is_dir():
                client.log_artifacts(real, str(path), record.get("artifact_path"))
            elif path.is_file():
                client.log_artifact(real, str(path), record.get("artifact_path"))
            else:
                raise FileNotFoundError(f"artifact {path} no longer exists")
        elif op == "text":
            client.log_text(real, record["text"], record["artifact_file"])
        elif op == "inputs":
            from mlflow.entities import Dataset, DatasetInput, InputTag

            inputs = []
            for d in record.get("datasets", ()):
                tags = [InputTag(k, v) for k, v in (d.get("tags") or {}).items()]
                if d.get("context"):
                    tags.append(InputTag(DATASET_CONTEXT_TAG, str(d["context"])))
                profile = json.dumps(d["profile"], sort_keys=True) if d.get("profile") is not None else None
                source = json.dumps({"uri": d.get("source") or ""})
                dataset = Dataset(d["name"], d["digest"], d.get("source_type") or "local", source, profile=profile)
                inputs.append(DatasetInput(dataset, tags))
            client.log_inputs(real, datasets=inputs)
        else:
            raise ValueError(f"unknown spooled operation {op!r}")
        return True

    def _drain(self, *, wait: bool) -> SyncReport:
        """Replay the spool in order, persisting a cursor after each record; go online when it is empty."""
        report = self._replayed  # counts accumulate until sync() hands them out
        report.remaining, report.error = 0, None
        if not self._replay_mutex.acquire(blocking=wait):
            report.remaining = self._spool.count_from(self._spool.read_cursor())
            return report
        try:
            with _flock(self._spool.replay_lock, blocking=wait) as got:
                if not got:
                    report.remaining = self._spool.count_from(self._spool.read_cursor())
                    return report
                cursor = self._spool.read_cursor()
                while True:
                    for start, end, record in self._spool.records(cursor):
                        if record is _BLANK:
                            pass
                        elif record is None:
                            report.ops_dropped += 1
                            self._warn_once("spool-bad", f"tracking: unreadable record in {self._spool.ops} skipped")
                        else:
                            try:
                                self._apply(record, report, replay=True)
                                report.ops_replayed += 1
                                self._poison.pop(start, None)
                            except Exception as exc:  # noqa: BLE001
                                if not (_is_permanent(exc) or self._poisoned(start, exc)):
                                    report.error = _describe(exc)
                                    report.remaining = self._spool.count_from(start)
                                    with self._send_lock:
                                        self._go_offline(exc)
                                    return report
                                report.ops_dropped += 1
                                self._drop(record, exc)
                        self._spool.write_cursor(end)
                        cursor = end
                    with self._send_lock:
                        if self._spool.truncate_if_consumed(cursor):
                            self._poison.clear()  # offsets start again at 0
                            if self._outage and report.ops_replayed:
                                self._warn(f"tracking: reconnected to {self.uri}; {report}")
                            self._online = True
                            self._outage = False
                            return report
        finally:
            self._replay_mutex.release()

    def _poisoned(self, offset: int, exc: BaseException) -> bool:
        """True when a record keeps failing although the server answers: drop it rather than block the spool."""
        if _error_code(exc) == "TEMPORARILY_UNAVAILABLE" or not self._reachable():
            return False
        try:
            self._client().search_experiments(max_results=1)  # the store works, so the record itself is at fault
        except Exception:  # noqa: BLE001
            return False
        self._poison[offset] = self._poison.get(offset, 0) + 1
        return self._poison[offset] >= _POISON_STRIKES

    def _work(self) -> None:
        """Background thread: periodic metric flushes, and replay of the spool once the server is back."""
        tick = max(0.05, min(1.0, self.flush_interval_s, self.retry_after_s))
        while not self._stop.is_set():
            self._wake.wait(tick)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                due = time.monotonic() - self._last_flush >= self.flush_interval_s
                if self._buffer and (due or len(self._buffer) >= self.flush_every):
                    self.flush()
                if not self._online and time.monotonic() >= self._retry_at:
                    if self._reachable():
                        report = self._drain(wait=False)
                        if report.remaining and not report.error:
                            self._retry_at = time.monotonic() + 1.0  # another replayer holds the spool
                    else:
                        self._retry_at = time.monotonic() + self.retry_after_s
            except Exception as exc:  # noqa: BLE001 - the thread must survive anything
                self._internal_error(exc)


class _SystemMetrics(threading.Thread):
    """Samples the machine into a run's ``system/*`` metrics (MLflow's system-metric names, so its UI's System
    metrics tab shows them) until :meth:`stop`: once at start, every ``interval_s``, once at stop."""

    def __init__(self, tracker: Tracker, run_id: str, interval_s: float) -> None:
        super().__init__(name="mlflow-system-metrics", daemon=True)
        self.tracker, self.run_id, self.interval_s = tracker, run_id, interval_s
        self._halt = threading.Event()
        self._net0 = None

    def sample(self) -> dict[str, float]:
        import psutil

        mem = psutil.virtual_memory()
        disk = psutil.disk_usage(str(self.tracker.workspace))
        out = {
            "system/cpu_utilization_percentage": psutil.cpu_percent(),
            "system/system_memory_usage_megabytes": (mem.total - mem.available) / 1e6,
            "system/system_memory_usage_percentage": mem.percent,
            "system/disk_usage_percentage": disk.percent,
            "system/disk_usage_megabytes": disk.used / 1e6,
            "system/disk_available_megabytes": disk.free / 1e6,
        }
        with contextlib.suppress(Exception):
            net = psutil.net_io_counters()
            self._net0 = self._net0 or net
            out["system/network_receive_megabytes"] = (net.bytes_recv - self._net0.bytes_recv) / 1e6
            out["system/network_transmit_megabytes"] = (net.bytes_sent - self._net0.bytes_sent) / 1e6
        torch = sys.modules.get("torch")  # a GPU's memory when the stage already uses one; never imports torch
        with contextlib.suppress(Exception):
            if torch is not None and torch.cuda.is_available():
                for i in range(torch.cuda.device_count()):
                    free, total = torch.cuda.mem_get_info(i)
                    out[f"system/gpu_{i}_memory_usage_megabytes"] = (total - free) / 1e6
                    out[f"system/gpu_{i}_memory_usage_percentage"] = 100.0 * (total - free) / total
        return out

    def _log(self) -> None:
        try:
            values = self.sample()
        except ImportError:
            self.tracker._warn_once("psutil", "tracking: runtime.system_metrics needs psutil (pip install psutil)")
            self._halt.set()
            return
        except Exception as exc:  # noqa: BLE001 - sampling must never stop a stage
            self.tracker._internal_error(exc)
            return
        # Steps continue after those already recorded (a resumed stage), so no sample is dropped as a repeat.
        steps = self.tracker._known_steps(self.run_id)
        step = max((steps.get(k, -1) for k in values), default=-1) + 1
        self.tracker.log_metrics(self.run_id, values, step)

    def run(self) -> None:
        self._log()
        while not self._halt.wait(self.interval_s):
            self._log()

    def stop(self) -> None:
        """Take a last sample and stop; never raises."""
        if self._halt.is_set():
            return
        self._halt.set()
        self.join(timeout=5)
        self._log()


def sync_workspace(
    workspace: Path, uri: str | None = None, *, warn: Callable[[str], None] = print_to_stderr
) -> SyncReport:
    """Replay a workspace's spool to ``uri`` (default: its tracking URI); what `orchestrate sync` runs."""
    tracker = Tracker(workspace, uri, warn=warn)
    try:
        return tracker.sync()
    finally:
        tracker.close()
