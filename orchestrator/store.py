"""The workspace: stages stored by key, atomic JSON records, synthetic worlds, and locks naming their holder.

<workspace>/
  stages/<key>/record.json       written last and atomically: the stage is done (records.StageRecord)
  stages/<key>/final.pt          the stage's self-describing checkpoint (its sha256 is in the record)
  stages/<key>/checkpoints/      training states while the stage runs (pruned once it is done)
  stages/<key>/run.json          the stage's MLflow run id, so a resumed stage continues its run
  pipelines/<name>/seed-<n>.json the last run of a pipeline with that seed (records.PipelineRecord)
  data/<identity>/               synthetic worlds, generated on first use
  mlflow.db, mlartifacts/        the default MLflow store
  workspace-id                   a random id, tagged on parent runs so a shared MLflow store tells workspaces apart
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from esnet.fileio import atomic_write_bytes, temp_path
from stages import faults
from stages.base import FINAL_CHECKPOINT

from .records import PipelineRecord, StageRecord

DEFAULT_WORKSPACE = "runs"


class LockHeld(Exception):
    """Another live process holds the lock; the message names it."""


def workspace_path(option: str | os.PathLike | None) -> Path:
    """--workspace, else $ORCHESTRATE_WORKSPACE, else ./runs."""
    return Path(option or os.environ.get("ORCHESTRATE_WORKSPACE") or DEFAULT_WORKSPACE).expanduser().absolute()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_json(path: Path, payload: Any) -> None:
    faults.point("record-write")
    atomic_write_bytes(path, (json.dumps(payload, indent=2, sort_keys=True) + "\n").encode())


def read_json(path: Path) -> Any:
    """The JSON at path; None if it does not exist; ValueError if it is damaged."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is damaged ({exc.msg} at line {exc.lineno})") from None


class Lock:
    """An exclusive fcntl lock on a file that records who holds it. The kernel drops the lock when its process
    dies, so a lock left by a killed process is simply taken over (the stale holder note says who it was)."""

    def __init__(self, path: Path, what: str) -> None:
        self.path, self.what = path, what
        self._fd: int | None = None
        self.stale: dict | None = None  # the holder note of a dead process we took over from

    def acquire(self, wait: bool = False, note: dict | None = None, poll_s: float = 0.5) -> Lock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait:
                    holder = _describe(self._holder(fd))
                    os.close(fd)
                    raise LockHeld(f"{self.what} is held by {holder}; wait for it, or rerun with --wait") from None
                time.sleep(poll_s)
        previous = self._holder(fd)
        if previous and previous.get("pid") != os.getpid():
            self.stale = previous
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        info.update(note or {})
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd
        return self

    @staticmethod
    def _holder(fd: int) -> dict | None:
        try:
            data = os.pread(fd, 4096, 0)
            return json.loads(data) if data else None
        except (OSError, ValueError):
            return None

    def held(self) -> bool:
        """True while another process holds the lock (a shared probe: writes nothing)."""
        if not self.path.exists():
            return False
        fd = os.open(self.path, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            fcntl.flock(fd, fcntl.LOCK_UN)
            return False
        except BlockingIOError:
            return True
        finally:
            os.close(fd)

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)  # an empty note: released cleanly, not left by a dead process
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> Lock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _describe(holder: dict | None) -> str:
    if not holder:
        return "another process"
    what = f"pid {holder.get('pid')} on {holder.get('host')}"
    if holder.get("pipeline"):
        what += f" (orchestrate run {holder['pipeline']})"
    return what + f" since {holder.get('since')}"


@dataclass
class StageDir:
    """The folder of one stage key."""

    root: Path

    @property
    def record_path(self) -> Path:
        return self.root / "record.json"

    @property
    def final(self) -> Path:
        return self.root / FINAL_CHECKPOINT

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    def record(self, verify: bool = False) -> StageRecord | None:
        """The done record, checked against the final checkpoint: its size always, its sha256 with `verify`
        (hashing a full-size model takes a while, so it is done where the checkpoint is about to be used).
        ValueError when damaged."""
        raw = read_json(self.record_path)
        if raw is None:
            return None
        try:
            rec = StageRecord.from_json(raw)
        except ValueError as exc:
            raise ValueError(f"{self.record_path} is damaged ({exc})") from None
        if rec.checkpoint:
            path = self.root / rec.checkpoint
            if not path.exists() or path.stat().st_size != rec.size:
                raise ValueError(f"{path} is missing or not the size recorded in {self.record_path.name}")
            if verify and sha256_file(path) != rec.sha256:
                raise ValueError(f"{path} does not match the sha256 in {self.record_path.name}")
        return rec

    def write_record(self, record: StageRecord) -> None:
        write_json(self.record_path, record.to_json())

    def has_checkpoints(self) -> bool:
        return self.checkpoints.is_dir() and any(self.checkpoints.glob("state-*.ckpt"))

    def run_info(self) -> dict:
        try:
            return read_json(self.root / "run.json") or {}
        except ValueError:
            return {}

    def write_run_info(self, info: dict) -> None:
        write_json(self.root / "run.json", info)

    def lock(self) -> Lock:
        return Lock(self.root / "lock", f"stage {self.root.name}")


def _pipeline_record(path: Path, raw: Any) -> PipelineRecord | None:
    if not raw:  # an empty document, as `read_json` of no file: no record
        return None
    try:
        return PipelineRecord.from_json(raw)
    except ValueError as exc:
        raise ValueError(f"{path} is damaged ({exc})") from None


class Workspace:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def create(self) -> Workspace:
        for sub in ("stages", "pipelines", "data"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        return self

    @property
    def exists(self) -> bool:
        return (self.root / "stages").is_dir()

    def identity(self) -> str:
        """The workspace's random id, created on first use (by whichever process links its file first)."""
        path = self.root / "workspace-id"
        if not path.exists():
            tmp = temp_path(path)
            tmp.write_text(uuid.uuid4().hex + "\n")
            try:
                os.link(tmp, path)  # atomic and exclusive: two processes creating it at once agree on one id
            except FileExistsError:
                pass
            finally:
                tmp.unlink(missing_ok=True)
        return path.read_text().strip()

    def stage(self, key: str) -> StageDir:
        return StageDir(self.root / "stages" / key)

    def pipeline_record_path(self, name: str, seed: int) -> Path:
        return self.root / "pipelines" / name / f"seed-{seed}.json"

    def read_pipeline_record(self, name: str, seed: int) -> PipelineRecord | None:
        """The record of the pipeline's last run with that seed; None if there is none; ValueError if damaged."""
        path = self.pipeline_record_path(name, seed)
        return _pipeline_record(path, read_json(path))

    def pipeline_record(self, name: str, seed: int) -> PipelineRecord | None:
        """As read_pipeline_record, with a damaged record taken as none."""
        try:
            return self.read_pipeline_record(name, seed)
        except ValueError:
            return None

    def pipeline_records(self, name: str) -> list[PipelineRecord]:
        """The records of every seed's last run of the pipeline; damaged ones left out."""
        folder = self.root / "pipelines" / name
        out = []
        for path in sorted(folder.glob("seed-*.json")) if folder.is_dir() else []:
            try:
                rec = _pipeline_record(path, read_json(path))
            except ValueError:
                continue
            if rec is not None:
                out.append(rec)
        return out

    def write_pipeline_record(self, name: str, seed: int, record: PipelineRecord) -> None:
        write_json(self.pipeline_record_path(name, seed), record.to_json())

    def pipeline_lock(self, name: str, seed: int) -> Lock:
        return Lock(self.root / "pipelines" / name / f"seed-{seed}.lock", f"pipeline {name} (seed {seed})")

    def synthetic_root(self, identity: str) -> Path:
        return self.root / "data" / identity

    def ensure_synthetic(self, identity: str, generate) -> Path:
        """The world's folder, generated on first use: into a temp folder, then renamed, under a lock, so a
        killed generator never leaves half a world that looks complete."""
        root = self.synthetic_root(identity)
        if root.is_dir():
            return root
        with Lock(self.root / "data" / f".{identity}.lock", f"synthetic world {identity}").acquire(wait=True):
            if root.is_dir():
                return root
            tmp = self.root / "data" / f".{identity}.tmp-{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            generate(tmp)
            os.replace(tmp, root)
        return root
