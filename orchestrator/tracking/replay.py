"""Replay of the spool: its records sent to MLflow in order, a cursor persisted after each, and back online once
the spool is empty. A record that keeps failing while MLflow answers is dropped rather than block the rest."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from . import operations
from .common import SyncReport, describe, error_code, flock, is_permanent, reject
from .spool import BLANK

if TYPE_CHECKING:
    from .sender import Sender

_POISON_STRIKES = 3  # a spooled record that keeps failing while the server answers is dropped after this many drains


class Replayer:
    """Drains the spool of one tracker; at most one drain at a time per process (and per workspace: a flock)."""

    def __init__(self, sender: Sender) -> None:
        self.sender = sender
        self.mutex = threading.Lock()
        self.poison: dict[int, int] = {}  # spool offset -> failed drains
        self.replayed = SyncReport()  # what drains did since the last take()

    def take(self, last: SyncReport) -> SyncReport:
        """Everything replayed since the previous call, with ``last``'s remaining records and error."""
        total, self.replayed = self.replayed, SyncReport()
        total.remaining, total.error = last.remaining, last.error
        return total

    def drain(self, *, wait: bool) -> SyncReport:
        """Replay the spool in order, persisting a cursor after each record; go online when it is empty."""
        sender, spool = self.sender, self.sender.spool
        report = self.replayed  # counts accumulate until take() hands them out
        report.remaining, report.error = 0, None
        if not self.mutex.acquire(blocking=wait):
            report.remaining = spool.pending()
            return report
        try:
            with flock(spool.replay_lock, blocking=wait) as got:
                if not got:
                    report.remaining = spool.pending()
                    return report
                cursor = spool.read_cursor()
                while True:
                    for start, end, record in spool.records(cursor):
                        if record is BLANK:
                            pass
                        elif record is None:
                            report.ops_dropped += 1
                            sender.warnings.once("spool-bad", f"tracking: unreadable record in {spool.ops} skipped")
                        else:
                            try:
                                operations.apply(sender.remote, record, report, replay=True)
                                report.ops_replayed += 1
                                self.poison.pop(start, None)
                            except Exception as exc:  # noqa: BLE001
                                if not (is_permanent(exc) or self._poisoned(start, exc)):
                                    report.error = describe(exc)
                                    report.remaining = spool.count_from(start)
                                    with sender.lock:
                                        sender.go_offline(exc)
                                    return report
                                report.ops_dropped += 1
                                reject(sender.warnings, record, exc)
                        spool.write_cursor(end)
                        cursor = end
                    with sender.lock:
                        if spool.truncate_if_consumed(cursor):
                            self.poison.clear()  # offsets start again at 0
                            sender.go_online(report)
                            return report
        finally:
            self.mutex.release()

    def _poisoned(self, offset: int, exc: BaseException) -> bool:
        """True when a record keeps failing although the server answers: drop it rather than block the spool."""
        remote = self.sender.remote
        if error_code(exc) == "TEMPORARILY_UNAVAILABLE" or not remote.reachable():
            return False
        try:
            remote.client().search_experiments(max_results=1)  # the store works, so the record itself is at fault
        except Exception:  # noqa: BLE001
            return False
        self.poison[offset] = self.poison.get(offset, 0) + 1
        return self.poison[offset] >= _POISON_STRIKES
