"""What the parts of tracking share: MLflow's names and limits, key cleaning, error classes, warnings, file locks."""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PLACEHOLDER_PREFIX = "local-"
LOCAL_ID_TAG = "orchestrator.local_id"  # on every run we create, so a replay can find a run whose create reply was lost
PARENT_TAG = "mlflow.parentRunId"
END_STATUSES = ("FINISHED", "FAILED", "KILLED")
# MLflow 3's UI opens an experiment by this tag: training runs, not GenAI traces (set on experiments we create or use).
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
DATASET_CONTEXT_TAG = "mlflow.data.context"  # MLflow's input tag for a dataset's role: training, validation, ...

# MLflow's request limits (mlflow.utils.validation); repeated here so importing this package stays cheap.
MAX_METRICS_PER_BATCH = 1000
MAX_PARAMS_TAGS_PER_BATCH = 100
MAX_PARAM_VAL_LENGTH = 6000
MAX_TAG_VAL_LENGTH = 8000
MAX_KEY_LENGTH = 250

# Errors that will fail the same way on every retry: drop the operation (with a warning) instead of spooling it.
_PERMANENT_CODES = frozenset(
    {"INVALID_PARAMETER_VALUE", "RESOURCE_DOES_NOT_EXIST", "RESOURCE_ALREADY_EXISTS", "INVALID_STATE", "BAD_REQUEST"}
)
# What SQLite says about a damaged file (a truncated or overwritten mlflow.db); "database is locked" is not damage.
_DAMAGE_TEXT = ("database disk image is malformed", "file is not a database", "file is encrypted or is not a database")
_KEY_BAD = re.compile(r"[^\w\-. :/]")


class Unresolved(Exception):
    """An operation names a placeholder run whose creation never reached MLflow."""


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


def print_to_stderr(message: str) -> None:
    """Default warning sink."""
    print(message, file=sys.stderr, flush=True)


class Warnings:
    """A tracker's warning sink: a broken sink never breaks tracking, and keyed warnings are given once."""

    def __init__(self, sink: Callable[[str], None] = print_to_stderr) -> None:
        self.sink = sink
        self.given: set[str] = set()

    def __call__(self, message: str) -> None:
        try:
            self.sink(message)
        except Exception:  # noqa: BLE001 - a broken sink must not break tracking
            pass

    def once(self, key: str, message: str) -> None:
        if key not in self.given:
            self.given.add(key)
            self(message)

    def internal(self, exc: BaseException) -> None:
        self.once(f"internal:{type(exc).__name__}", f"tracking: internal error ignored: {describe(exc)}")


def clean_key(key: Any) -> str:
    """Make a key MLflow accepts (a bad key would make the whole batch fail)."""
    key = _KEY_BAD.sub("_", str(key)).strip("/")[:MAX_KEY_LENGTH] or "_"
    parts = [p for p in key.split("/") if p not in ("", ".", "..")]
    return "/".join(parts) or "_"


def clean_map(values: Mapping | None, limit: int) -> dict[str, str]:
    return {clean_key(k): str(v)[:limit] for k, v in (values or {}).items()}


def now_ms() -> int:
    return int(time.time() * 1000)


def chunks(items: list, size: int) -> Iterator[list]:
    for i in range(0, len(items), size):
        yield items[i : i + size]


def error_code(exc: BaseException) -> str | None:
    return getattr(exc, "error_code", None)


def is_store_damage(exc: BaseException) -> bool:
    """True when ``exc`` (or what it wraps) says the SQLite file itself is damaged."""
    seen = 0
    while exc is not None and seen < 8:
        if any(text in str(exc).lower() for text in _DAMAGE_TEXT):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def is_permanent(exc: BaseException) -> bool:
    """True for an error that will fail the same way on every retry (the operation is dropped, not spooled)."""
    if is_store_damage(exc):  # MLflow reports it as a bad request; spooled, it replays into the recovered store
        return False
    if isinstance(exc, Unresolved | FileNotFoundError | NotADirectoryError | ValueError | TypeError):
        return error_code(exc) is None or error_code(exc) in _PERMANENT_CODES
    return error_code(exc) in _PERMANENT_CODES


def describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def reject(warnings: Warnings, record: dict, exc: BaseException, *, live: bool = False):
    """An operation MLflow refused for good: warn once per kind and drop it (False); a live resume of a run the
    store does not know gives "missing", so start_stage_run creates a new run instead."""
    if live and record.get("op") == "resume" and error_code(exc) == "RESOURCE_DOES_NOT_EXIST":
        return "missing"
    warnings.once(
        f"drop:{record.get('op')}:{error_code(exc)}",
        f"tracking: {record.get('op')} on run {record.get('run') or record.get('local')} rejected by MLflow "
        f"({describe(exc)}); dropped",
    )
    return False


@contextlib.contextmanager
def flock(path: Path, *, blocking: bool = True) -> Iterator[bool]:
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
