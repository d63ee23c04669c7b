"""Orchestration under load: a schedule sweep of many small pipelines over one workspace and one SQLite store.

    python benchmarks/sweep.py [--pipelines 40] [--reusing 10] [--procs 4] [--json out.json]

Generates `--pipelines` pipelines (seed i: a one-iteration `train` stage on a shared tiny synthetic world, then a
`benchmark` stage from it) plus `--reusing` pipelines that share the train stage of the first ones (so it is
reused, not retrained), and starts `--procs` `orchestrate run FILE...` processes at once on a fresh workspace: they
race for the SQLite store's creation, the world's generation and the shared stages. Then it checks with
MlflowClient that every pipeline has one parent run and every stage one child run, all FINISHED; that the store
was created (migrated) once; and measures the orchestration overhead per stage: process wall time minus the
stages' own compute (`spent_s` in the pipeline records) minus interpreter start-up, divided by the stages run.
Finally one process re-runs every file (all up to date). Prints a Markdown summary.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PIPELINE = """\
name: {name}
experiment: sweep
seed: {seed}
model: {{arch: esnet, width: 0.0625}}
runtime: {{num_workers: 0, log_every: 1, checkpoint_every: 100, progress: false}}
datasets:
  sf: {{kind: sceneflow, synthetic: {{pairs: 4, seed: 0, size: [128, 64], test_pairs: 1}}}}
stages:
  t: {{kind: train, data: "sf:train", batch_size: 2, crop: [64, 128],
      rounds: [{{weights: [1, 0, 0, 0, 0, 0, 0], iterations: 1}}]}}
  {bench}: {{kind: benchmark, from: t, size: [1, 3, 64, 128], repeats: 1, warmup: 0}}
"""


def env() -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "ORCHESTRATE_"))}
    e.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return e


def startup_seconds() -> float:
    """Interpreter start-up plus the imports of an `orchestrate run` (torch, MLflow, the stage kinds)."""
    code = "import orchestrator.cli, orchestrator.runner, orchestrator.tracking, stages.kinds, mlflow.store.tracking"
    code += ".sqlalchemy_store"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], env=env(), check=True)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pipelines", type=int, default=40)
    p.add_argument("--reusing", type=int, default=10)
    p.add_argument("--procs", type=int, default=4)
    p.add_argument("--workdir", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()

    work = args.workdir or Path(tempfile.mkdtemp(prefix="sweep-"))
    files = []
    for i in range(args.pipelines):
        files.append(work / f"p{i:02d}.yaml")
        files[-1].write_text(PIPELINE.format(name=f"p{i:02d}", seed=i, bench="b"))
    for i in range(args.reusing):  # same seed and train stage as p<i>: that stage is reused
        files.append(work / f"r{i:02d}.yaml")
        files[-1].write_text(PIPELINE.format(name=f"r{i:02d}", seed=i, bench="b_again"))
    ws = work / "ws"
    startup = startup_seconds()

    groups = [files[k :: args.procs] for k in range(args.procs)]
    procs = []
    t0 = time.perf_counter()
    for k, group in enumerate(groups):
        log = work / f"proc{k}"
        cmd = [sys.executable, "-m", "orchestrator.cli", "run", *map(str, group), "--workspace", str(ws), "--wait"]
        with open(log.with_suffix(".out"), "w") as out, open(log.with_suffix(".err"), "w") as err:
            procs.append((subprocess.Popen(cmd, env=env(), stdout=out, stderr=err), log, group))
    walls = []
    for proc, log, _ in procs:
        rc = proc.wait()
        walls.append(time.perf_counter() - t0)
        if rc != 0:
            sys.exit(f"{log} exited {rc}:\n{log.with_suffix('.err').read_text()[-3000:]}")
    total = time.perf_counter() - t0

    from mlflow import MlflowClient

    c = MlflowClient(f"sqlite:///{ws / 'mlflow.db'}")
    runs = c.search_runs([c.get_experiment_by_name("sweep").experiment_id], max_results=10_000)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    by_pipeline = sorted(r.data.tags["pipeline"] for r in parents)
    assert by_pipeline == sorted(f.stem for f in files), "not one parent run per pipeline"
    assert len(children) == 2 * len(files), len(children)
    for parent in parents:
        mine = [r.data.tags["stage"] for r in children if r.data.tags["mlflow.parentRunId"] == parent.info.run_id]
        assert len(mine) == len(set(mine)) == 2, (parent.data.tags["pipeline"], mine)
    assert all(r.info.status == "FINISHED" for r in runs), "a run is not FINISHED"
    trained = [r for r in children if r.data.tags["stage"] == "t" and "reused_from" not in r.data.tags]
    assert len(trained) == args.pipelines, f"{len(trained)} trainings of {args.pipelines} distinct train stages"
    stderr = "".join(log.with_suffix(".err").read_text() for _, log, _ in procs)
    migrations = stderr.count("Creating initial MLflow database tables")
    assert migrations == 1, f"the store was migrated {migrations} times"
    assert "Traceback" not in stderr and "database is locked" not in stderr
    with sqlite3.connect(ws / "mlflow.db") as db:  # one schema version: no half-applied or doubled migration
        assert len(db.execute("SELECT version_num FROM alembic_version").fetchall()) == 1

    # Overhead without contention: one process runs every file in a second fresh workspace, then again.
    seq = work / "ws-sequential"
    cmd = [sys.executable, "-m", "orchestrator.cli", "run", *map(str, files), "--workspace", str(seq)]
    t1 = time.perf_counter()
    subprocess.run(cmd, env=env(), capture_output=True, text=True, check=True)
    sequential = time.perf_counter() - t1
    compute, stages = 0.0, 0
    for f in files:
        rec = json.loads((seq / "pipelines" / f.stem / f"seed-{int(f.stem[1:])}.json").read_text())
        compute += sum(s["spent_s"] for s in rec["stages"].values())
        stages += len(rec["stages"])
    per_stage = (sequential - startup - compute) / stages
    t2 = time.perf_counter()
    again = subprocess.run(cmd, env=env(), capture_output=True, text=True, check=True)
    up_to_date = time.perf_counter() - t2
    assert again.stdout.count("up to date") == len(files)

    result = {
        "machine": f"{os.cpu_count()} CPUs, {platform.machine()}, Python {platform.python_version()}, "
        f"load average {os.getloadavg()[0]:.1f}",
        "pipelines": len(files),
        "stages": stages,
        "processes": args.procs,
        "concurrent_wall_s": round(total, 1),
        "sequential_wall_s": round(sequential, 1),
        "sequential_stage_compute_s": round(compute, 1),
        "startup_s": round(startup, 2),
        "overhead_per_stage_s": round(per_stage, 3),
        "mlflow_runs": len(runs),
        "store_migrations": migrations,
        "rerun_up_to_date_s": round(up_to_date, 1),
    }
    command = f"python benchmarks/sweep.py --pipelines {args.pipelines} --reusing {args.reusing} --procs {args.procs}"
    orchestration = sequential - startup - compute
    rows = [
        ("pipelines / stages", f"{len(files)} / {stages} ({args.reusing} train stages reused)"),
        (f"{args.procs} processes at once, fresh workspace",
         f"{total:.1f} s wall; every run recorded once ({len(runs)} MLflow runs, all FINISHED); "
         f"SQLite store migrated {migrations} time"),
        ("one process, every file, fresh workspace",
         f"{sequential:.1f} s wall = {startup:.1f} s start-up + {compute:.1f} s stage compute + "
         f"{orchestration:.1f} s orchestration"),
        ("orchestration overhead per stage", f"{per_stage * 1000:.0f} ms"),
        ("re-run of every file, all up to date (one process)", f"{up_to_date:.1f} s"),
    ]  # fmt: skip
    print(f"## Orchestration load\n\n`{command}` ({result['machine']})\n\n| | |\n|---|---|")
    for name, value in rows:
        print(f"| {name} | {value} |")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
