"""Training-state checkpoints: atomic, checksummed, the newest `keep` kept, damaged ones skipped with a warning.

File format: an 8-byte magic, the 32-byte sha256 of the payload, then the payload (a `torch.save` of the state).
The checksum lives inside the file, so one atomic rename publishes both; a truncated or bit-flipped file fails
the check and the previous checkpoint is used instead. Payloads load with `weights_only=True` (no pickled code).
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import torch

from esnet.fileio import DiskFullError, atomic_write_bytes, temp_path

from . import faults

MAGIC = b"ESNCKPT1"
_NAME = re.compile(r"^state-(\d{10})\.ckpt$")


class CheckpointError(Exception):
    """A checkpoint could not be written or none could be read."""


def encode(state: dict) -> bytes:
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    return MAGIC + hashlib.sha256(payload).digest() + payload


def decode(data: bytes, path: Path) -> dict:
    """Verify and unpickle (weights_only) a checkpoint's bytes; CheckpointError says what is wrong."""
    if len(data) < len(MAGIC) + 32 or not data.startswith(MAGIC):
        raise CheckpointError(f"{path}: not a training checkpoint or truncated header")
    digest, payload = data[len(MAGIC) : len(MAGIC) + 32], data[len(MAGIC) + 32 :]
    if hashlib.sha256(payload).digest() != digest:
        raise CheckpointError(f"{path}: checksum mismatch (truncated or corrupted)")
    try:
        return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except Exception as exc:  # weights_only refuses pickled code: never run it
        raise CheckpointError(f"{path}: refused to load ({type(exc).__name__}: {str(exc).splitlines()[0]})") from exc


class CheckpointStore:
    """Numbered training states `state-<step>.ckpt` in one folder."""

    def __init__(self, folder: Path, keep: int = 2, warn: Callable[[str], None] | None = None) -> None:
        if keep < 2:
            raise ValueError("keep at least the two newest checkpoints, so a damaged newest one has a fallback")
        self.folder, self.keep = Path(folder), keep
        self.warn = warn or (lambda message: None)

    def steps(self) -> list[int]:
        """Steps of the checkpoints on disk, oldest first (intact or not)."""
        if not self.folder.is_dir():
            return []
        found = (_NAME.match(p.name) for p in self.folder.iterdir())
        return sorted(int(m.group(1)) for m in found if m)

    def path(self, step: int) -> Path:
        return self.folder / f"state-{step:010d}.ckpt"

    def save(self, state: dict, step: int) -> Path:
        path = self.path(step)
        try:
            atomic_write_bytes(path, encode(state), before_rename=_checkpoint_written)
        except DiskFullError as exc:
            raise CheckpointError(f"{exc.strerror}; the stage stops here, rerun once space is free") from exc
        for old in self.steps()[: -self.keep]:
            self.path(old).unlink(missing_ok=True)
        return path

    def load_latest(self) -> dict | None:
        """The newest intact state; damaged newer ones are reported through `warn` and skipped."""
        steps = self.steps()
        for i, step in enumerate(reversed(steps)):
            path = self.path(step)
            try:
                state = decode(path.read_bytes(), path)
            except (CheckpointError, OSError) as exc:
                older = steps[-i - 2] if i + 1 < len(steps) else None
                fallback = f"falling back to step {older}" if older is not None else "no older checkpoint left"
                self.warn(f"checkpoint {path.name} is damaged ({exc}); {fallback}")
                continue
            return state
        if steps:
            raise CheckpointError(
                f"every checkpoint in {self.folder} is damaged; refusing to restart the stage from scratch silently "
                f"(move the folder away to start over)"
            )
        return None

    def prune(self) -> None:
        """Remove every training state (the stage is done and its final checkpoint recorded)."""
        for step in self.steps():
            self.path(step).unlink(missing_ok=True)
        # Temp files of writes that a kill interrupted before their rename: never read, only disk space.
        for tmp in self.folder.glob(".state-*.ckpt.tmp-*") if self.folder.is_dir() else ():
            tmp.unlink(missing_ok=True)


def keep_copy(path: Path | None, dest: Path) -> None:
    """Publish `path` (a checkpoint, never rewritten in place: saves replace files) also as `dest`, atomically: a
    hard link where the file system has them, else a copy. Nothing for None (a DDP rank that saves nothing)."""
    if path is None:
        return
    tmp = temp_path(dest)
    tmp.unlink(missing_ok=True)
    try:
        os.link(path, tmp)
    except OSError:
        shutil.copyfile(path, tmp)
    os.replace(tmp, dest)


def _checkpoint_written() -> None:
    faults.point("checkpoint-write")
