"""A fork server for `orchestrate` runs in the reliability tests.

Every `orchestrate run` pays ~5 s of interpreter start-up (torch, MLflow, SQLAlchemy) before it does anything; the
fault tests start dozens. This server imports all that once, then forks one child per request: a real process
running the real CLI from `main()` on, which a test can SIGKILL or SIGTERM like any other. Only the start-up is
shared. Protocol, one JSON line per request on stdin: {"args", "env", "cwd", "log"}; the child's stdout and
stderr go to <log>.out / <log>.err, its pid to <log>.pid once started and its exit code (negative for a signal,
as subprocess reports it) to <log>.rc once it ended.

    python tests/helpers/zygote.py
"""

from __future__ import annotations

import atexit
import json
import os
import select
import signal
import sys
import traceback


def _write(path: str, text: str) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _child(req: dict) -> None:
    code = 1
    try:
        os.chdir(req["cwd"])
        os.environ.clear()
        os.environ.update(req["env"])
        for fd, suffix in ((1, ".out"), (2, ".err")):
            target = os.open(req["log"] + suffix, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(target, fd)
            os.close(target)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)
        from stages import faults

        faults._PLAN = faults._parse(os.environ.get("ORCHESTRATE_FAULT", ""))  # read at import, in the server
        from orchestrator.cli import main

        sys.argv = ["orchestrate", *req["args"]]
        main(req["args"], prog_name="orchestrate")
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - report it like an uncaught exception would
        traceback.print_exc()
    try:
        atexit._run_exitfuncs()  # what a normal exit runs; the slow teardown of the imported modules is skipped
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


def serve() -> None:
    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    import mlflow  # noqa: F401
    import mlflow.store.tracking.sqlalchemy_store  # noqa: F401

    import orchestrator.cli  # noqa: F401
    import orchestrator.runner  # noqa: F401
    import orchestrator.tracking  # noqa: F401
    import stages.kinds  # noqa: F401

    print("ready", flush=True)
    children: dict[int, str] = {}
    while True:
        readable, _, _ = select.select([sys.stdin], [], [], 0.01)
        if readable:
            line = sys.stdin.readline()
            if not line:
                break
            req = json.loads(line)
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _child(req)
            children[pid] = req["log"]
            _write(req["log"] + ".pid", str(pid))
        while children:
            pid, status = os.waitpid(-1, os.WNOHANG)
            if pid == 0:
                break
            _write(children.pop(pid) + ".rc", str(os.waitstatus_to_exitcode(status)))
    for pid in children:
        os.kill(pid, signal.SIGKILL)


if __name__ == "__main__":
    serve()
