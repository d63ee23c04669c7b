"""The MLflow store of a workspace: its URI, its creation under a file lock, and the check for a damaged SQLite file."""

from __future__ import annotations

import os
import threading
from pathlib import Path

from .common import flock, is_store_damage

_ready_stores: set[str] = set()
_ready_lock = threading.Lock()


def tracking_uri(workspace: Path) -> str:
    """MLFLOW_TRACKING_URI if set, else the workspace's SQLite store (absolute path, hence four slashes)."""
    env = os.environ.get("MLFLOW_TRACKING_URI", "").strip()
    if env:
        return env
    return "sqlite:///" + str((Path(workspace) / "mlflow.db").resolve())


def artifact_root(workspace: Path) -> Path:
    """Where artifacts of a local store live: ``<workspace>/mlartifacts``."""
    return (Path(workspace) / "mlartifacts").resolve()


def is_http(uri: str) -> bool:
    return uri.startswith(("http://", "https://"))


def sqlite_path(uri: str) -> Path | None:
    if not uri.startswith("sqlite:///"):
        return None
    rest = uri[len("sqlite:///") :].split("?", 1)[0]
    return Path(rest) if rest and rest != ":memory:" else None


def ensure_store(workspace: Path, uri: str | None = None) -> str:
    """Create the SQLite store once, under a file lock; return the URI. Non-SQLite URIs are returned untouched.

    MLflow migrates a fresh SQLite file on first open and creates the default experiment; two processes doing that
    at once race, so the first one does it under ``<workspace>/.mlflow-init.lock`` and the others then just open it.
    """
    uri = uri or tracking_uri(workspace)
    db = sqlite_path(uri)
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
        with flock(lock):
            from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

            store = SqlAlchemyStore(uri, artifact_root(workspace).as_uri())
            store.engine.dispose()
        _ready_stores.add(uri)
    return uri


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

    db = sqlite_path(uri or tracking_uri(workspace))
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
