"""`orchestrate ui`: the console script serves MLflow from a bare PATH, a busy port is one line and exit 2, a remote
MLFLOW_TRACKING_URI is printed instead of served, and headless Chromium sees the pipeline's parent run."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import requests
from helpers.net import free_port

ROOT = Path(__file__).resolve().parents[1]
ORCHESTRATE = Path(sys.executable).with_name("orchestrate")
SMOKE_SF_K = ROOT / "pipelines" / "smoke" / "sf_k.yaml"
CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)


def bare_env(**extra: str) -> dict:
    """No venv on PATH, no MLflow settings from the caller: what a user gets running .venv/bin/orchestrate."""
    env = {"PATH": "/usr/bin:/bin", "HOME": os.environ.get("HOME", "/tmp"), "LANG": "C.UTF-8", "OMP_NUM_THREADS": "1"}
    return env | extra


@contextlib.contextmanager
def serving(ws: Path, port: int, timeout_s: float = 180):
    """`orchestrate ui` in its own session until /health answers; SIGTERM (what the UI shuts down on) at the end."""
    log = ws.parent / f"ui-{port}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [str(ORCHESTRATE), "ui", "--workspace", str(ws), "--port", str(port)],
            env=bare_env(), cwd=ws.parent, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise AssertionError(f"orchestrate ui exited {proc.returncode}:\n{log.read_text()[-3000:]}")
            with contextlib.suppress(requests.RequestException):
                if requests.get(url + "/health", timeout=2).ok:
                    break
            if time.monotonic() > deadline:
                raise AssertionError(f"no /health within {timeout_s:.0f} s:\n{log.read_text()[-3000:]}")
            time.sleep(0.5)
        yield url, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # mlflow stops its uvicorn child and exits
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


@pytest.mark.slow
def test_console_script_from_a_bare_path_serves_health_then_stops_on_sigterm(tmp_path):
    port = free_port()
    with serving(tmp_path / "ws", port) as (url, proc):
        assert requests.get(url + "/health", timeout=5).text.strip() == "OK"
    assert proc.returncode == 0
    with socket.socket() as s:  # the uvicorn child went with it
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_port_in_use_is_one_line_and_exit_2(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run(
            [str(ORCHESTRATE), "ui", "--workspace", str(tmp_path / "ws"), "--port", str(port)],
            env=bare_env(), capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert out.returncode == 2, out
    expected = f"error: port {port} on 127.0.0.1 is already in use: stop what serves it or pick --port"
    assert out.stderr.strip() == expected
    assert "Traceback" not in out.stdout + out.stderr


def test_remote_tracking_uri_is_printed_not_served(tmp_path):
    out = subprocess.run(
        [str(ORCHESTRATE), "ui", "--workspace", str(tmp_path / "ws"), "--workers", "2"],
        env=bare_env(MLFLOW_TRACKING_URI="http://tracking.example:5000"), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out
    assert out.stdout.startswith("MLflow UI on http://tracking.example:5000 ")
    assert "not used: --workers 2" in out.stderr
    assert not (tmp_path / "ws" / "mlflow.db").exists()


def test_extra_options_reach_mlflow_after_ours(tmp_path, monkeypatch):
    """Options the command does not know go to `mlflow ui` last, so they win (click keeps an option's last value)."""
    from click.testing import CliRunner

    from orchestrator.cli import main

    calls = []
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setattr(os, "execv", lambda path, argv: calls.append((path, argv)))
    port = free_port()
    result = CliRunner().invoke(main, ["ui", "-w", str(tmp_path / "ws"), "--port", str(port), "--workers", "3"])
    assert result.exit_code == 0, result.output
    ((path, argv),) = calls
    assert path == sys.executable and argv[:4] == [sys.executable, "-m", "mlflow", "ui"]
    assert argv[argv.index("--host") + 1] == "127.0.0.1" and argv[argv.index("--port") + 1] == str(port)
    assert argv[-2:] == ["--workers", "3"]
    assert argv[argv.index("--backend-store-uri") + 1] == "sqlite:///" + str((tmp_path / "ws" / "mlflow.db").resolve())


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on PATH (Debian: apt-get install -y chromium)")
def test_headless_chromium_lists_the_pipelines_parent_run(tmp_path):
    ws = tmp_path / "ws"
    subprocess.run(
        [str(ORCHESTRATE), "run", str(SMOKE_SF_K), "--workspace", str(ws)],
        env=bare_env(), check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    from mlflow.tracking import MlflowClient

    exp = MlflowClient(tracking_uri=f"sqlite:///{ws / 'mlflow.db'}").get_experiment_by_name("smoke")
    with serving(ws, free_port()) as (url, _):
        # The UI is a single-page app: the runs table is a hash route, filled in by JS after the page loads.
        page = f"{url}/#/experiments/{exp.experiment_id}/runs"
        dom = ""
        for budget_ms in (20_000, 60_000):  # a busy machine renders slowly: one longer try
            dom = subprocess.run(
                [CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run",
                 f"--user-data-dir={tmp_path / 'chromium'}", f"--virtual-time-budget={budget_ms}", "--dump-dom", page],
                capture_output=True, text=True, timeout=180,
            ).stdout  # fmt: skip
            if "smoke_sf_k-seed0" in dom:
                break
    assert "Runs - Experiment" in dom or "smoke" in dom, dom[:2000]
    assert "smoke_sf_k-seed0" in dom, dom[-3000:]
