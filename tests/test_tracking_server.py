"""Tracker against a real `mlflow server` subprocess (killed and restarted mid-run) and against hung servers."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import requests
from helpers.net import free_port
from mlflow import MlflowClient

from orchestrator.tracking import PLACEHOLDER_PREFIX, Tracker

pytestmark = pytest.mark.slow

MLFLOW_BIN = Path(sys.executable).with_name("mlflow")


class Server:
    """`mlflow server` on 127.0.0.1:port with a SQLite store and proxied artifacts under ``root``."""

    def __init__(self, root: Path, port: int) -> None:
        self.root, self.port = root, port
        self.url = f"http://127.0.0.1:{port}"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 90) -> None:
        cmd = [
            str(MLFLOW_BIN),
            "server",
            "--backend-store-uri",
            "sqlite:///" + str(self.root / "server.db"),
            "--artifacts-destination",
            str(self.root / "server-artifacts"),
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            "1",
        ]
        log = open(self.root / "server.log", "ab")  # noqa: SIM115 - lives as long as the process
        self.proc = subprocess.Popen(cmd, cwd=self.root, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError("mlflow server exited:\n" + (self.root / "server.log").read_text()[-3000:])
            with contextlib.suppress(requests.RequestException):
                if requests.get(self.url + "/health", timeout=1).ok:
                    return
            time.sleep(0.2)
        raise RuntimeError("mlflow server did not answer /health in time")

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # the whole group: uvicorn's worker too
        self.proc.wait(timeout=30)
        deadline = time.monotonic() + 10  # until the port refuses connections
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) != 0:
                    return
            time.sleep(0.1)


@pytest.fixture
def server(tmp_path):
    root = tmp_path / "server"
    root.mkdir()
    srv = Server(root, free_port())
    try:
        srv.start()
        yield srv
    finally:
        srv.stop()


class Hung:
    """A socket server that accepts connections and never answers (optionally answering /health)."""

    def __init__(self, answer_health: bool = False) -> None:
        self.answer_health = answer_health
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.sock.settimeout(0.1)
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        self.conns: list[socket.socket] = []
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self.stopping.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.conns.append(conn)
            if self.answer_health:
                conn.settimeout(2)
                with contextlib.suppress(OSError):
                    if conn.recv(4096).startswith(b"GET /health"):
                        conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: 2\r\nConnection: close\r\n\r\nOK")
                        conn.close()

    def close(self) -> None:
        self.stopping.set()
        self.thread.join(timeout=5)
        for conn in self.conns:
            conn.close()
        self.sock.close()


@pytest.fixture
def hung():
    servers: list[Hung] = []

    def make(answer_health: bool = False) -> Hung:
        servers.append(Hung(answer_health))
        return servers[-1]

    try:
        yield make
    finally:
        for srv in servers:
            srv.close()


def history(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    return sorted((m.step, m.value) for m in client.get_metric_history(run_id, key))


def test_server_killed_mid_run_then_sync(server, tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", server.url)
    ws, warnings = tmp_path / "ws", []
    tr = Tracker(ws, warn=warnings.append)
    assert tr.uri == server.url
    parent = tr.start_pipeline_run("esnet", "pipe", {"pipeline": "p"}, {"seed": "0"})
    child = tr.start_stage_run(parent, "esnet", "train", {"stage": "train"}, {"lr": "0.1"})
    for step in range(50):
        tr.log_metrics(child, {"loss": float(step)}, step)
    tr.flush()
    client = MlflowClient(server.url)
    assert client.get_run(child).data.tags["mlflow.parentRunId"] == parent
    assert history(client, child, "loss") == [(s, float(s)) for s in range(50)]

    server.stop()
    t0 = time.perf_counter()
    for step in range(50, 100):
        tr.log_metrics(child, {"loss": float(step)}, step)
    tr.flush()
    tr.set_tags(child, {"during": "outage"})
    tr.log_text(child, "model: esnet\n", "config/resolved.yaml")
    evaluate = tr.start_stage_run(parent, "esnet", "evaluate", {"stage": "evaluate"}, {})
    tr.log_metrics(evaluate, {"kitti/epe": 1.25}, 0)
    tr.end_run(evaluate, "FINISHED")
    outage_s = time.perf_counter() - t0
    assert outage_s < 10, outage_s
    assert evaluate.startswith(PLACEHOLDER_PREFIX)
    assert [w for w in warnings if "unreachable" in w] == warnings[:1] and len(warnings) == 1
    assert tr.spool.pending() > 0

    server.start()
    report = tr.sync()
    assert (report.remaining, report.error, report.runs_created) == (0, None, 1)
    assert report.metrics_sent == 51
    for step in range(100, 120):
        tr.log_metrics(child, {"loss": float(step)}, step)
    tr.end_run(child, "FINISHED")
    tr.end_run(parent, "FINISHED")
    tr.close()
    print(f"outage handling: {outage_s:.2f} s; {report}")

    c = client.get_run(child)
    assert history(client, child, "loss") == [(s, float(s)) for s in range(120)]
    assert c.data.tags["during"] == "outage" and c.info.status == "FINISHED"
    assert client.get_run(parent).info.status == "FINISHED"
    [ev] = [r for r in client.search_runs([c.info.experiment_id]) if r.info.run_name == "evaluate"]
    assert ev.data.tags["mlflow.parentRunId"] == parent and ev.info.status == "FINISHED"
    assert history(client, ev.info.run_id, "kitti/epe") == [(0, 1.25)]
    text = Path(client.download_artifacts(child, "config/resolved.yaml", str(tmp_path)))
    assert text.read_text() == "model: esnet\n"


def run_pipeline(tr: Tracker, n_logs: int) -> tuple[str, str]:
    parent = tr.start_pipeline_run("esnet", "pipe", {}, {})
    child = tr.start_stage_run(parent, "esnet", "train", {}, {})
    for step in range(n_logs):
        tr.log_metrics(child, {"loss": float(step), "epe": 1.0}, step)
    tr.end_run(child, "FINISHED")
    tr.end_run(parent, "FINISHED")
    tr.close()
    return parent, child


def test_black_hole_server_is_bounded(hung, tmp_path):
    srv, warnings = hung(), []
    t0 = time.perf_counter()
    parent, child = run_pipeline(Tracker(tmp_path / "ws", srv.url, warn=warnings.append), 50)
    elapsed = time.perf_counter() - t0
    print(f"black hole: {elapsed:.2f} s")
    assert elapsed < 15
    assert len(warnings) == 1 and "unreachable" in warnings[0]
    assert parent.startswith(PLACEHOLDER_PREFIX) and child.startswith(PLACEHOLDER_PREFIX)


def test_server_that_hangs_on_api_calls_is_bounded(hung, tmp_path):
    # /health answers, so the tracker starts online; the first real request then times out (timeout x retries).
    srv, warnings = hung(answer_health=True), []
    t0 = time.perf_counter()
    parent, child = run_pipeline(Tracker(tmp_path / "ws", srv.url, warn=warnings.append), 50)
    elapsed = time.perf_counter() - t0
    print(f"hung API: {elapsed:.2f} s")
    assert elapsed < 15
    assert len(warnings) == 1 and "unreachable" in warnings[0]
    assert child.startswith(PLACEHOLDER_PREFIX)
