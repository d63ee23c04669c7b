"""End to end on the smoke pipelines through the real CLI: MLflow structure, reuse, up-to-date runs, kill -9
and resume, bad pipeline files, plan without data."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from orchestrator.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMOKE_SF_K = ROOT / "pipelines" / "smoke" / "sf_k.yaml"
SMOKE_SF_DS_K = ROOT / "pipelines" / "smoke" / "sf_ds_k.yaml"
BAD = Path(__file__).parent / "data" / "bad"


def env() -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    e["PYTHONPATH"] = str(ROOT)
    return e


def orchestrate(*args, check=True, timeout=300) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "orchestrator.cli", *map(str, args)]
    out = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=timeout)
    if check and out.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {out.returncode}:\n{out.stdout}\n{out.stderr}")
    return out


def client(ws: Path):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=f"sqlite:///{ws / 'mlflow.db'}")


def runs_of(ws: Path, experiment: str = "smoke"):
    c = client(ws)
    exp = c.get_experiment_by_name(experiment)
    return c, c.search_runs([exp.experiment_id], max_results=1000)


def final_weights(ws: Path, pipeline: str, stage: str) -> dict:
    record = json.loads((ws / "pipelines" / pipeline / "seed-0.json").read_text())
    key = record["keys"][stage]
    return torch.load(ws / "stages" / key / "final.pt", weights_only=True)["state_dict"]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    ws = tmp_path_factory.mktemp("ws")
    first = orchestrate("run", SMOKE_SF_K, "--workspace", ws)
    second = orchestrate("run", SMOKE_SF_DS_K, "--workspace", ws)
    return ws, first, second


@pytest.mark.slow
def test_mlflow_holds_one_parent_per_pipeline_and_one_child_per_stage(smoke):
    ws, _, _ = smoke
    c, runs = runs_of(ws)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert sorted(r.data.tags["pipeline"] for r in parents) == ["smoke_sf_ds_k", "smoke_sf_k"]
    by_pipeline = {r.data.tags["pipeline"]: r for r in parents}
    p = by_pipeline["smoke_sf_ds_k"]
    assert p.data.tags["schedule"] == "SF+DS+K" and p.data.tags["model"] == "esnet" and p.data.tags["seed"] == "0"
    assert p.data.params["model.width"] == "0.0625"
    assert "eval/epe" in p.data.metrics and "eval/d1_all" in p.data.metrics  # final evaluation copied up
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == p.info.run_id]
    assert sorted(r.data.tags["stage"] for r in children) == ["ds", "k", "k_val", "sf"]
    assert all(r.info.status == "FINISHED" for r in runs)
    trained = {r.data.tags["stage"]: r for r in children}
    assert "checkpoint_sha256" in trained["k"].data.tags
    artifacts = [a.path for a in c.list_artifacts(p.info.run_id)]
    assert "pipeline.resolved.yaml" in artifacts
    assert c.list_artifacts(trained["k_val"].info.run_id, "visualizations")


@pytest.mark.slow
def test_second_schedule_reuses_the_shared_stage_without_training(smoke):
    ws, _, second = smoke
    assert "sf: reused" in second.stdout
    _, runs = runs_of(ws)
    sf_runs = [r for r in runs if r.data.tags.get("stage") == "sf"]
    original = [r for r in sf_runs if "reused_from" not in r.data.tags]
    reused = [r for r in sf_runs if "reused_from" in r.data.tags]
    assert len(original) == 1 and len(reused) == 1
    assert reused[0].data.tags["reused_from"] == original[0].info.run_id
    assert "train/loss" not in reused[0].data.metrics  # nothing was trained again
    record = json.loads((ws / "pipelines" / "smoke_sf_ds_k" / "seed-0.json").read_text())
    assert record["stages"]["sf"]["state"] == "reuse" and record["metrics"]["saved_by_reuse_s"] > 0


@pytest.mark.slow
def test_rerunning_a_finished_pipeline_is_fast_and_trains_nothing(smoke):
    ws, _, _ = smoke
    _, before = runs_of(ws)
    start = time.perf_counter()
    out = orchestrate("run", SMOKE_SF_K, "--workspace", ws)
    elapsed = time.perf_counter() - start
    assert "up to date" in out.stdout
    assert elapsed < 3.0, f"took {elapsed:.1f} s"
    _, after = runs_of(ws)
    assert len(after) == len(before)


@pytest.mark.slow
def test_status_and_compare_read_the_workspace(smoke):
    ws, _, _ = smoke
    out = orchestrate("status", SMOKE_SF_K, SMOKE_SF_DS_K, "--workspace", ws, "--json")
    rows = json.loads(out.stdout)
    assert {(r["pipeline"], r["stage"]) for r in rows} >= {("smoke_sf_k", "sf"), ("smoke_sf_ds_k", "k_val")}
    for r in rows:
        assert set(r) >= {"pipeline", "stage", "key", "state", "checkpoint", "run_id", "metrics"}
        assert r["state"] == "done" and r["run_id"]
    csv_out = orchestrate("compare", SMOKE_SF_K, SMOKE_SF_DS_K, "--workspace", ws, "--format", "csv").stdout
    header, *lines = csv_out.strip().splitlines()
    assert "eval/epe" in header and len(lines) == 2
    data = json.loads(orchestrate("compare", SMOKE_SF_K, SMOKE_SF_DS_K, "--workspace", ws, "--format", "json").stdout)
    assert {d["schedule"] for d in data} == {"SF+K", "SF+DS+K"}
    assert all(d["eval/epe"]["n"] == 1 for d in data)


@pytest.mark.slow
def test_kill_9_then_run_again_gives_the_same_weights_and_clean_mlflow(tmp_path, smoke):
    ws_ref, _, _ = smoke
    ws = tmp_path / "ws"
    cmd = [sys.executable, "-m", "orchestrator.cli", "run", str(SMOKE_SF_K), "--workspace", str(ws)]
    proc = subprocess.Popen(cmd, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not list((ws / "stages").glob("*/checkpoints/state-0000000004.ckpt")):
        assert proc.poll() is None and time.time() < deadline, "the run ended before its first checkpoint"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    out = orchestrate("run", SMOKE_SF_K, "--workspace", ws)
    assert "sf: resuming" in out.stdout
    for stage in ("sf", "k"):
        a, b = final_weights(ws_ref, "smoke_sf_k", stage), final_weights(ws, "smoke_sf_k", stage)
        assert all(torch.equal(a[k], b[k]) for k in a), f"{stage} weights differ after kill -9 + resume"
    c, runs = runs_of(ws)
    stages = [r.data.tags["stage"] for r in runs if "stage" in r.data.tags]
    assert sorted(stages) == ["k", "k_val", "sf"]  # one run per stage: the resumed stage continued its run
    assert len([r for r in runs if "stage" not in r.data.tags]) == 1  # and one parent
    assert all(r.info.status == "FINISHED" for r in runs)
    sf = next(r for r in runs if r.data.tags.get("stage") == "sf")
    steps = [m.step for m in c.get_metric_history(sf.info.run_id, "train/loss")]
    assert steps == sorted(set(steps)) and steps[-1] == 10


@pytest.mark.parametrize("name", sorted(p.name for p in BAD.glob("*.yaml")))
def test_bad_pipeline_files_exit_2_with_one_line_and_create_nothing(tmp_path, name):
    ws = tmp_path / "ws"
    result = CliRunner().invoke(main, ["run", str(BAD / name), "--workspace", str(ws)])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(BAD) in lines[0], result.output
    assert "Traceback" not in result.output
    assert not ws.exists()


def test_missing_real_dataset_root_exits_2_and_creates_nothing(tmp_path):
    ws = tmp_path / "ws"
    result = CliRunner().invoke(
        main,
        ["run", str(ROOT / "pipelines" / "sf_k.yaml"), "--workspace", str(ws)],
        env={"SCENEFLOW_ROOT": str(tmp_path)},
    )
    assert result.exit_code == 2, result.output
    assert "sceneflow" in result.output and "expected" in result.output
    assert not ws.exists()


def test_plan_works_without_the_real_datasets(tmp_path):
    result = CliRunner().invoke(
        main, ["plan", str(ROOT / "pipelines" / "sf_ds_k.yaml"), "--workspace", str(tmp_path / "w")]
    )
    assert result.exit_code == 0, result.output
    assert "SF*+SF+DS+K" in result.output
    for stage in ("sf_pre", "sf", "ds", "k", "k_val"):
        assert f"\n  {stage} " in result.output
    assert not (tmp_path / "w").exists()


def test_plan_of_several_pipelines_shows_what_they_share(tmp_path):
    """Given together, the second pipeline's shared prefix is reused from the first, before anything exists."""
    ws = tmp_path / "w"
    result = CliRunner().invoke(main, ["plan", str(SMOKE_SF_K), str(SMOKE_SF_DS_K), "--workspace", str(ws)])
    assert result.exit_code == 0, result.output
    second = result.output.split("smoke_sf_ds_k")[1]
    shared = [line for line in second.splitlines() if line.startswith("  sf ")]
    assert len(shared) == 1 and "reuse  from smoke_sf_k:sf, computed earlier in this run" in shared[0], second
    assert "reuse" not in result.output.split("smoke_sf_ds_k")[0]
    last = result.output.strip().splitlines()[-1]
    runs = sum(1 for line in result.output.splitlines() if line.rstrip().endswith("  run"))
    assert last == f"in all: 1 reuse, {runs} run", last
    assert not ws.exists()


def keys_of(path: Path, seed: int, overrides=()) -> dict[str, str | None]:
    """The stage keys `run path --seed seed --set ...` would use (for records written by hand)."""
    from orchestrator import __version__
    from orchestrator.data import Datasets
    from orchestrator.graph import stage_keys
    from orchestrator.spec import load_pipeline

    spec = load_pipeline(path, overrides).with_seed(seed)
    return stage_keys(spec, Datasets(None).identity_or_none, __version__)


def test_compare_baseline_pairs_the_seeds(tmp_path):
    """Δ is computed seed by seed over the seeds both pipelines ran (hand-computed here), not from the means."""
    from orchestrator.records import PipelineRecord, RunStatus
    from orchestrator.store import Workspace

    ws = Workspace(tmp_path / "w").create()
    base = {0: 10.0, 1: 14.0, 2: 12.0}
    other = {0: 9.0, 1: 13.5, 3: 1.0}  # seed 3 has no partner; seed 2 is missing here
    for name, path, values in (("smoke_sf_k", SMOKE_SF_K, base), ("smoke_sf_ds_k", SMOKE_SF_DS_K, other)):
        for seed, v in values.items():
            saved = 2.5 if name == "smoke_sf_ds_k" else 0.0
            metrics = {"eval/epe": v, "compute_s": 10.0, "saved_by_reuse_s": saved}
            record = PipelineRecord(status=RunStatus.FINISHED, seed=seed, keys=keys_of(path, seed), metrics=metrics)
            ws.write_pipeline_record(name, seed, record)
    args = ["compare", str(SMOKE_SF_K), str(SMOKE_SF_DS_K), "--workspace", str(ws.root), "--metric", "eval/epe"]
    data = json.loads(CliRunner().invoke(main, [*args, "--baseline", str(SMOKE_SF_K), "--format", "json"]).output)
    delta = {d["pipeline"]: d["delta"] for d in data}
    assert delta["smoke_sf_ds_k"]["n"] == 2 and delta["smoke_sf_ds_k"]["mean"] == pytest.approx(-0.75)
    assert delta["smoke_sf_ds_k"]["std"] == pytest.approx(0.3535534, rel=1e-6)  # stdev of (-1.0, -0.5)
    assert delta["smoke_sf_k"]["mean"] == 0.0
    by_seed = {d["pipeline"]: d["eval/epe"]["by_seed"] for d in data}
    assert by_seed == {
        "smoke_sf_k": {"0": 10.0, "1": 14.0, "2": 12.0},
        "smoke_sf_ds_k": {"0": 9.0, "1": 13.5, "3": 1.0},
    }
    table = CliRunner().invoke(main, [*args, "--baseline", "smoke_sf_k"]).output
    assert "Δ eval/epe vs smoke_sf_k" in table and "baseline" in table and "-0.750 ± 0.354" in table
    # 6 runs at 10 s each; 3 of them saved 2.5 s each: 7.5 / (60 + 7.5) = 11 %
    assert table.strip().splitlines()[-1] == (
        "in all: 6 pipeline runs, compute spent 60.0 s, saved by reuse 7.5 s (11 % of running each alone)"
    )
    # The workspace may also come before the command, as with most CLIs.
    before = ["-w", str(ws.root), "compare", str(SMOKE_SF_K), str(SMOKE_SF_DS_K), "--metric", "eval/epe"]
    assert CliRunner().invoke(main, [*before, "--baseline", "smoke_sf_k"]).output == table
    bad = CliRunner().invoke(main, [*args, "--baseline", "nope"])
    assert bad.exit_code == 2 and "--baseline nope: not among the compared pipelines" in bad.output


def test_compare_shows_the_runs_of_the_file_as_it_reads_and_of_each_set_variant(tmp_path):
    """The pipeline record keeps a seed's last run only: `compare --set` still finds an earlier variant by its
    evaluate stage's key, and plain `compare` flags a last run that is not of the file as it reads now."""
    from orchestrator.records import PipelineRecord, RunStatus, StageRecord
    from orchestrator.store import Workspace

    ws = Workspace(tmp_path / "w").create()
    variant = ("stages.k.iterations_per_round=5",)
    for seed, epe in ((0, 3.0), (1, 5.0)):  # the variant ran first: only its stage records remain
        key = keys_of(SMOKE_SF_K, seed, variant)["k_val"]
        ws.stage(key).write_record(StageRecord(key=key, kind="evaluate", metrics={"epe": epe}))
    for seed, epe in ((0, 4.0), (1, 6.0)):  # then the file as it reads: its runs are the pipeline records
        metrics = {"eval/epe": epe, "compute_s": 7.0, "saved_by_reuse_s": 0.0}
        record = PipelineRecord(status=RunStatus.FINISHED, seed=seed, keys=keys_of(SMOKE_SF_K, seed), metrics=metrics)
        ws.write_pipeline_record("smoke_sf_k", seed, record)

    def compare(*extra):
        args = ["compare", str(SMOKE_SF_K), "-w", str(ws.root), "--metric", "eval/epe", "--format", "json", *extra]
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0, result.output
        return json.loads(result.output)[0]

    plain = compare()
    assert plain["eval/epe"]["by_seed"] == {"0": 4.0, "1": 6.0} and plain["compute_s"]["n"] == 2
    mine = compare("--set", variant[0])
    assert mine["eval/epe"]["by_seed"] == {"0": 3.0, "1": 5.0} and mine["compute_s"]["n"] == 0
    assert compare("--set", variant[0], "--seed", "1")["eval/epe"]["by_seed"] == {"1": 5.0}
    assert plain["other_variant"] == [] and compare("--set", "stages.k.iterations_per_round=9")["seeds"] == []
    # Plain `compare` shows each seed's last run, and says so when that run is not of the file as it reads now.
    edited = tmp_path / "edited"
    shutil.copytree(SMOKE_SF_K.parents[1], edited)
    path = edited / "smoke" / "sf_k.yaml"
    path.write_text(path.read_text().replace("iterations_per_round: 3", "iterations_per_round: 4"))
    table = CliRunner().invoke(main, ["compare", str(path), "-w", str(ws.root)]).output
    assert "(smoke_sf_k: the runs of seed 0, 1 are of another variant of the file" in table, table
    assert "(smoke_sf_k:" not in CliRunner().invoke(main, ["compare", str(SMOKE_SF_K), "-w", str(ws.root)]).output
    markdown = CliRunner().invoke(main, ["compare", str(path), "-w", str(ws.root), "--format", "markdown"]).output
    assert "(smoke_sf_k: the runs of seed 0, 1 are of another variant of the file" in markdown, markdown


def test_a_set_run_after_the_file_leaves_the_files_row_as_it_was(tmp_path):
    """`run --set` replaces the seed's pipeline record; plain `compare` still shows the file's own run, read from
    its evaluate stage, and does not average the variant's figure into the file's row."""
    from orchestrator.records import PipelineRecord, RunStatus, StageRecord
    from orchestrator.store import Workspace

    ws = Workspace(tmp_path / "w").create()
    variant = ("stages.k.iterations_per_round=5",)
    for seed, own in ((0, 4.0), (1, 6.0)):
        key = keys_of(SMOKE_SF_K, seed)["k_val"]  # the file's run: its stage record stays
        ws.stage(key).write_record(StageRecord(key=key, kind="evaluate", metrics={"epe": own}))
        metrics = {"eval/epe": own, "compute_s": 7.0, "saved_by_reuse_s": 0.0}
        record = PipelineRecord(status=RunStatus.FINISHED, seed=seed, keys=keys_of(SMOKE_SF_K, seed), metrics=metrics)
        ws.write_pipeline_record("smoke_sf_k", seed, record)
    # then seed 1 with --set: its record replaces the file's run of seed 1
    metrics = {"eval/epe": 9.5, "compute_s": 3.0, "saved_by_reuse_s": 0.0}
    keys = keys_of(SMOKE_SF_K, 1, variant)
    ws.write_pipeline_record(
        "smoke_sf_k", 1, PipelineRecord(status=RunStatus.FINISHED, seed=1, keys=keys, metrics=metrics)
    )

    args = ["compare", str(SMOKE_SF_K), "-w", str(ws.root), "--metric", "eval/epe", "--format", "json"]
    row = json.loads(CliRunner().invoke(main, args).output)[0]
    assert row["eval/epe"]["by_seed"] == {"0": 4.0, "1": 6.0} and row["other_variant"] == []
    assert row["compute_s"]["by_seed"] == {"0": 7.0}  # compute belongs to a pipeline run: seed 1's was the variant's


def test_cli_evaluate_scores_a_checkpoint_and_writes_what_was_asked(tmp_path, sf_root):
    """`orchestrate evaluate` agrees with the evaluate stage's scoring and writes predictions and panels."""
    import cv2

    from esnet.data import read_pfm
    from esnet.models import build_model, save_model

    torch.manual_seed(0)
    ckpt = save_model(build_model("esnet_m", width=0.0625), tmp_path / "m.pt", stage="t", seed=0, steps=0)
    out = tmp_path / "report.json"
    args = ["evaluate", "--checkpoint", str(ckpt), "--data", f"sceneflow={sf_root}:test", "--max-pairs", "2",
            "--json", str(out), "--save-predictions", str(tmp_path / "pfm"),
            "--visualize", str(tmp_path / "png")]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert len(report["pairs"]) == 2 and {"epe", "d1_all", "mask_auc", "mask_iou"} <= report["metrics"].keys()
    # pooled over the two pairs of equal size: the mean of the per-pair EPEs
    assert report["metrics"]["epe"] == pytest.approx(sum(p["epe"] for p in report["pairs"]) / 2, rel=1e-6)
    pfms = sorted((tmp_path / "pfm").rglob("*.pfm"))  # named by sample id, which may hold folders
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert len(pfms) == 2 and len(pngs) == 2
    first = read_pfm(pfms[0])
    panel = cv2.imread(str(pngs[0]))
    assert panel.shape[1] == first.shape[1] and panel.shape[0] == 6 * first.shape[0]  # 6 tiles for esnet_m + truth


def test_every_shipped_pipeline_plans_and_the_study_shares_its_prefixes(tmp_path):
    """All of pipelines/ loads; the study's schedules reuse its ablation's stages (docs/results.md counts on it).
    pipelines/search/*.yaml are search files (`orchestrate search`, tests/test_search.py); their candidates plan."""
    shipped = sorted(p for p in (ROOT / "pipelines").rglob("*.yaml")
                     if "base" not in p.parts and p.name != "base.yaml" and p.parent.name != "search")  # fmt: skip
    result = CliRunner().invoke(main, ["plan", *map(str, shipped), "--workspace", str(tmp_path / "w")])
    assert result.exit_code == 0, result.output
    study = sorted((ROOT / "pipelines" / "study").rglob("*/*.yaml"))
    assert len(study) == 29
    result = CliRunner().invoke(main, ["plan", *map(str, study), "--seed", "0", "--workspace", str(tmp_path / "w")])
    assert result.exit_code == 0, result.output
    assert result.output.strip().splitlines()[-1] == "in all: 16 reuse, 65 run"
    assert "study_esnet_pre_sf_ds_k" in result.output and not (tmp_path / "w").exists()
