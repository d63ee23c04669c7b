"""Crash-safe file writes shared by every floor: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import errno
import os
import threading
from collections.abc import Callable
from pathlib import Path


class DiskFullError(OSError):
    """No space left while writing; the previous version of the file is intact."""


def temp_path(path: Path) -> Path:
    """A temp name beside `path`, unique to this process and thread (the Ray executor's runner writes from threads)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")


def fsync_dir(path: str | os.PathLike) -> None:
    """Persist a rename: fsync the folder that holds the renamed entry."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(
    path: str | os.PathLike, data: bytes, durable: bool = True, before_rename: Callable[[], None] | None = None
) -> None:
    """Write `data` to `path` via a temp file in the same folder and a rename.

    durable=True also fsyncs the file and its folder, so the write survives a power cut, not only a kill. On any
    failure the temp file is removed and whatever `path` held before is untouched; ENOSPC becomes DiskFullError.
    `before_rename` is called once the temp file is complete (a fault-injection point for tests).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        if before_rename is not None:
            before_rename()
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            raise DiskFullError(
                errno.ENOSPC, f"no space left on device while writing {path}; earlier files are intact"
            ) from exc
        raise
    if durable:
        fsync_dir(path.parent)
