"""A run's ``system/*`` metrics (CPU, memory, disk, network, GPU memory), sampled by a thread into the tracker."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .tracker import Tracker


def sampling_interval(interval_s: float | None = None) -> float:
    """``interval_s``, else $MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL, else 10 s (at least 0.05 s)."""
    if interval_s is None:
        try:
            interval_s = float(os.environ.get("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "10"))
        except ValueError:
            interval_s = 10.0
    return max(0.05, interval_s)


class SystemMetrics(threading.Thread):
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
            self.tracker.warnings.once("psutil", "tracking: runtime.system_metrics needs psutil (pip install psutil)")
            self._halt.set()
            return
        except Exception as exc:  # noqa: BLE001 - sampling must never stop a stage
            self.tracker.warnings.internal(exc)
            return
        # Steps continue after those already recorded (a resumed stage), so no sample is dropped as a repeat.
        steps = self.tracker.sender.known_steps(self.run_id)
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
