"""The on-disk spool: operations not yet sent to MLflow, in the order they must be replayed.

``<workspace>/tracking/spool`` holds ``ops.jsonl`` (one JSON record per line, appended in the order the tracker
performed them), ``cursor`` (the byte offset a replay got to) and ``runs.jsonl`` (placeholder -> real run id of the
runs a replay created, per target URI).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

from .common import flock

BLANK: dict = {"op": "blank"}  # what the spool reader yields for an empty line


class Spool:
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
        with flock(self.append_lock):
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
            record: dict | None = BLANK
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
        return sum(1 for _, _, record in self.records(start) if record is not BLANK)

    def pending(self) -> int:
        """Records not yet replayed (by any process)."""
        return self.count_from(self.read_cursor())

    def truncate_if_consumed(self, cursor: int) -> bool:
        """Empty the journal when everything up to its end was replayed; False if records were appended meanwhile."""
        with flock(self.append_lock):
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
        with flock(self.append_lock):
            self._append_line(self.map_file, line)
