"""`orchestrate search` (successive halving over schedules) and `stop_at` (a budget that cuts a training stage) on
the smoke world: the stage keys that exist stay what they are, a cut stage continued from its kept state is
bitwise the longer stage run from scratch, the rungs keep the best ceil(n / eta) by the metric and are visible in
MLflow and `compare`, bad search files are one line at their place, and a killed search continues."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from helpers.searches import SMOKE_SEARCH
from helpers.tracking import workspace_with_store

from orchestrator.cli import main
from orchestrator.graph import plan_identity, stage_keys
from orchestrator.search import SEEDED
from orchestrator.spec import SpecError, load_pipeline
from stages.base import STOP_STATE

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "pipelines" / "smoke"

# Stage keys before `stop_at` existed (computed with version "pinned"): `stop_at` must never move them. (The
# keys of preset stages moved on purpose since: the quick preset's `amp` became `auto`, then its batch 8 of 64x256
# crops; the time-to-accuracy run is 2500 iterations since decoded samples are kept in memory; then every preset
# stage's key took in the schedule its preset resolves to, when quick's loss weights became the paper's four
# rounds in turn: the sf stages of the smoke pipelines, with explicit rounds, kept theirs; then the time-to-accuracy
# world took `floors: 0.5`, and with `floors: 0` its keys are the ones before; then a `finetune` stage's quick
# preset took batch 4 of 128x256 crops: the demo's `k` stages and their evaluations moved.)
PINNED = {
    "pipelines/bench/time_to_accuracy.yaml": {"sf": "01e585adad2ea5f0", "sf_test": "5745e86f4211b211",
                                              "sf_test_refined": "d9575ae9e913c22f",  # session 18: + passes 2
                                              "sf_test_sgm": "2ae769d6ec8cf0bb"},  # session 19
    "pipelines/demo/ds_k.yaml": {"ds": "ef3302df25185952", "k": "23c0d6a945e72791", "k_val": "f559f2c4b1bf609d"},
    "pipelines/demo/ds_sf_k.yaml": {"ds": "ef3302df25185952", "sf": "de35f17a5c3d140e", "k": "ba19d0b16579af96",
                                    "k_val": "fbf29adabec72d9e"},
    "pipelines/demo/sf_ds_k.yaml": {"sf_pre": "9e4c5973fa7d5ace", "sf": "9f6ee15fb78d1a6f", "ds": "3d7512af50a2ceac",
                                    "k": "f753632c0d3362d6", "k_val": "8b10daa1bcfc92d5"},
    "pipelines/demo/sf_k.yaml": {"sf": "95a85bf1082e00af", "k": "75036d436afa80b0", "k_val": "8f6841c0b7e17544"},
    "pipelines/demo/sgbm.yaml": {"k_val": "53af1b11c5da6ca9"},
    "pipelines/smoke/sf_ds_k.yaml": {"sf": "e261c3c60d5f158b", "ds": "d741e2448d35c695", "k": "28838dcfbf2d7a23",
                                     "k_val": "05eae5b9f43a07cc"},
    "pipelines/smoke/sf_k.yaml": {"sf": "e261c3c60d5f158b", "k": "1198edf709b15466", "k_val": "2b3146d3d6c3bbf4"},
}  # fmt: skip

SEARCH = SMOKE_SEARCH


def env(**extra) -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "ORCHESTRATE_"))}
    e.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", **extra)
    return e


def weights(ws: Path, key: str) -> dict:
    return torch.load(ws / "stages" / key / "final.pt", weights_only=True)["state_dict"]


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def search_file(folder: Path, text: str = SEARCH) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "search.yaml"
    path.write_text(text.format(smoke=SMOKE))
    return path


def records(ws: Path, name: str) -> dict:
    return json.loads((ws / "pipelines" / name / "seed-0.json").read_text())


@pytest.fixture(scope="module")
def searched(tmp_path_factory, store):
    """The three-candidate smoke search with --full, in this process (one thread), and its report."""
    from orchestrator.search import search_command

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        tmp = tmp_path_factory.mktemp("search")
        ws = workspace_with_store(tmp / "ws", store)
        lines: list[str] = []
        report = search_command(search_file(tmp), ws, True, False, False, "local", None, lines.append)
    finally:
        torch.set_num_threads(threads)
    return ws, report, "\n".join(lines)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory, store):
    """pipelines/smoke/sf_k.yaml run whole in a fresh workspace: the stages an extension must equal."""
    from orchestrator.runner import Runner
    from orchestrator.store import Workspace
    from orchestrator.tracking import Tracker

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ws = Workspace(workspace_with_store(tmp_path_factory.mktemp("scratch") / "ws", store)).create()
        [rec] = Runner(ws, lambda: Tracker(ws.root).open(), ["test"], out=lambda s: None).run(
            [load_pipeline(SMOKE / "sf_k.yaml")]
        )
    finally:
        torch.set_num_threads(threads)
    return ws.root, rec


# ------------------------------------------------------------------------------------------------ stop_at, keys
def test_existing_stage_keys_are_unchanged_and_stop_at_enters_a_key_only_when_set():
    for path, keys in PINNED.items():
        assert stage_keys(load_pipeline(ROOT / path), plan_identity, "pinned") == keys, path
    no_floors = load_pipeline(ROOT / "pipelines/bench/time_to_accuracy.yaml", ["datasets.sf.synthetic.floors=0"])
    no_floors_keys = stage_keys(no_floors, plan_identity, "pinned")
    assert {k: no_floors_keys[k] for k in ("sf", "sf_test")} == {
        "sf": "66febf35e140f0d3",
        "sf_test": "4a5bc203e8af2d97",
    }
    cut = load_pipeline(SMOKE / "sf_k.yaml", ["stages.sf.stop_at=5"])
    keys = stage_keys(cut, plan_identity, "pinned")
    assert keys["sf"] != PINNED["pipelines/smoke/sf_k.yaml"]["sf"]
    assert keys["k"] != PINNED["pipelines/smoke/sf_k.yaml"]["k"]  # downstream of a cut stage: another upstream
    whole = load_pipeline(SMOKE / "sf_k.yaml", ["stages.sf.stop_at=10"])  # a cut at the end is another key
    assert stage_keys(whole, plan_identity, "pinned")["sf"] not in (
        keys["sf"],
        PINNED["pipelines/smoke/sf_k.yaml"]["sf"],
    )
    for path in sorted((ROOT / "pipelines").rglob("*.yaml")):  # no shipped stage carries the field in its key
        try:
            spec = load_pipeline(path)
        except SpecError:
            continue  # base files (no name) and pipelines of real data whose variables are unset
        assert not any("stop_at" in st.config.key_fields() for st in spec.stages.values()), path


def test_stop_at_beyond_the_stage_is_a_spec_error_at_its_line(tmp_path):
    bad = tmp_path / "cut.yaml"
    bad.write_text(f"extends: {SMOKE}/sf_k.yaml\nname: cut\nstages:\n  sf:\n    stop_at: 11\n")
    with pytest.raises(SpecError) as err:
        load_pipeline(bad)
    assert str(err.value).startswith(f"{bad}:5:")
    assert "stop_at 11 is beyond the stage's 10 iterations" in str(err.value)
    with pytest.raises(SpecError, match="stop_at.*greater than or equal to 1"):
        load_pipeline(SMOKE / "sf_k.yaml", ["stages.sf.stop_at=0"])


def test_a_stage_continued_from_its_stop_state_is_bitwise_the_uninterrupted_stage(tmp_path, sf_root, one_thread):
    """Cut mid-round and at a round's end, with precise BN and best-validation selection (what a stop must not
    leak into the state it keeps)."""
    from esnet.data.datasets import build_dataset
    from stages.base import BEST_CHECKPOINT
    from stages.checkpoint import CheckpointStore, keep_copy
    from stages.config import ModelConfig
    from stages.kinds_config import TrainConfig
    from stages.local import LocalContext
    from stages.registry import get_kind

    def run(folder: str, stop_at=None, seed: tuple[str, int] | None = None):
        cfg = TrainConfig(data="sf:train", val="sf:test", batch_size=2, crop=[64, 128], bn_recalibrate=2,
                          select="best_val", stop_at=stop_at,
                          rounds=[{"weights": [0.6, 0.3, 0.1, 0, 0, 0, 0], "iterations": 6,
                                   "lr_rule": {"rule": "cosine"}}, {"weights": [1, 0, 0, 0, 0, 0, 0], "iterations": 4}],
                          runtime={"num_workers": 0, "progress": False, "checkpoint_every": 4,
                                   "log_every": 1})  # fmt: skip
        ctx = LocalContext("sf", cfg, ModelConfig(width=0.0625), tmp_path / folder,
                           {"sf": lambda split: build_dataset("sceneflow", sf_root, split or "train")})  # fmt: skip
        if seed is not None:
            src = tmp_path / seed[0]
            if (src / BEST_CHECKPOINT).exists():  # an epoch ended before the cut
                keep_copy(src / BEST_CHECKPOINT, ctx.work_dir / BEST_CHECKPOINT)
            ctx.checkpoints.folder.mkdir(parents=True)
            keep_copy(src / STOP_STATE, CheckpointStore(ctx.checkpoints.folder).path(seed[1]))
        result = get_kind("train").run(ctx)
        return torch.load(result.checkpoint, weights_only=True)["state_dict"], result, ctx

    whole, whole_result, whole_ctx = run("whole")
    assert not (tmp_path / "whole" / STOP_STATE).exists()  # a whole stage keeps nothing
    for stop in (3, 6):
        cut, cut_result, _ = run(f"cut{stop}", stop)
        assert cut_result.metrics["steps"] == stop and (tmp_path / f"cut{stop}" / STOP_STATE).is_file()
        continued, result, ctx = run(f"continued{stop}", None, (f"cut{stop}", stop))
        assert same(continued, whole) and result.metrics == whole_result.metrics
        trained = sorted({s for s, name, _ in ctx.metrics if name == "train/loss"})
        assert trained and min(trained) > stop  # only the iterations after the cut were trained
        assert [m for m in ctx.metrics if m[0] > stop and m[1] == "val/epe"] == [
            m for m in whole_ctx.metrics if m[0] > stop and m[1] == "val/epe"
        ]


# ------------------------------------------------------------------------------------------------ the search
def test_successive_halving_keeps_the_best_ceil_n_over_eta_by_the_metric(searched):
    ws, report, output = searched
    first, last = report.rungs
    values = [row.value for row in first.rows]
    assert len(values) == 3 and values == sorted(values)  # ranked by eval/epe, lower first
    kept = [row.candidate.name for row in first.rows if row.verdict == "kept"]
    assert len(kept) == math.ceil(3 / 2) == 2 and kept == [row.candidate.name for row in first.rows[:2]]
    assert sorted(row.candidate.name for row in last.rows) == sorted(kept)
    assert report.winner is last.rows[0] and report.winner.value == min(row.value for row in last.rows)
    for row in first.rows:  # budget 0.5: every training stage cut at ceil(0.5 x its iterations)
        cuts = {n: st.config.stop_at for n, st in row.spec.stages.items() if st.trains}
        assert cuts == {"sf": 5, "k": 5, **({"ds": 4} if "ds" in row.spec.stages else {})}
    assert all(st.config.stop_at is None for row in last.rows for st in row.spec.stages.values() if st.trains)
    # --full: every candidate whole, the same winner here; compute of both counted from the stage records
    assert report.full is not None and len(report.full.rows) == 3 and report.full_measured
    assert report.full_winner.candidate.name == report.winner.candidate.name
    assert report.spent_s > 0 and report.full_s > 0
    assert "winner: " in output and "the same as the search's" in output and "% saved" in output
    assert "rung 0, budget 0.5, ranked by eval/epe:" in output and "rung 1, budget 1, ranked by eval/epe:" in output


def test_shared_prefixes_run_once_and_survivors_continue_their_first_stage(searched):
    ws, report, _ = searched
    first, last = report.rungs
    sf_keys = {row.record.keys["sf"] for row in first.rows}
    assert len(sf_keys) == 1  # the three candidates share one cut `sf` stage
    [cut] = sf_keys
    assert (ws / "stages" / cut / STOP_STATE).is_file() and not list((ws / "stages" / cut / "checkpoints").glob("*"))
    for row in last.rows:
        assert row.extended == ["sf from 5"]  # their `k` starts from another upstream: it trains again
    seeded = json.loads((ws / "stages" / last.rows[0].record.keys["sf"] / SEEDED).read_text())
    assert seeded["from"] == cut and seeded["step"] == 5 and seeded["seconds"] > 0


def test_every_rung_is_tagged_in_mlflow_and_readable_by_compare(searched):
    from mlflow.tracking import MlflowClient

    ws, report, _ = searched
    client = MlflowClient(tracking_uri=f"sqlite:///{ws / 'mlflow.db'}")
    exp = client.get_experiment_by_name("smoke")
    parents = [r for r in client.search_runs([exp.experiment_id], max_results=500) if r.data.tags.get("search")]
    got = sorted((r.data.tags["candidate"], r.data.tags["rung"], r.data.tags["budget"]) for r in parents)
    want = sorted([(row.candidate.name, "0", "0.5") for row in report.rungs[0].rows]
                  + [(row.candidate.name, "1", "1") for row in report.rungs[1].rows]
                  + [(row.candidate.name, "full", "1") for row in report.full.rows])  # fmt: skip
    assert got == want and all("mlflow.parentRunId" not in r.data.tags for r in parents)
    files = sorted((ws / "search" / "t" / "rung-0").glob("*.yaml"))
    assert [f.stem for f in files] == sorted(row.candidate.name for row in report.rungs[0].rows)
    out = CliRunner().invoke(main, ["compare", *map(str, files), "--workspace", str(ws), "--metric", "eval/epe"])
    assert out.exit_code == 0, out.output
    for row in report.rungs[0].rows:
        assert row.spec.name in out.output and f"{row.value:.3f}" in out.output


def test_extension_gives_the_weights_of_the_full_budget_from_scratch(searched, scratch):
    ws, report, _ = searched
    fresh_ws, fresh = scratch
    row = next(r for r in report.rungs[1].rows if r.candidate.name == "smoke_sf_k")
    key = row.record.keys["sf"]
    assert key == fresh.keys["sf"]  # the last rung's stage is the candidate's own whole stage
    assert same(weights(ws, key), weights(fresh_ws, key))
    assert row.record.stages["sf"].state == "resume"  # continued from the cut's state, not run from 0
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{ws / 'mlflow.db'}")
    steps = [m.step for m in client.get_metric_history(row.record.stages["sf"].run_id, "train/loss")]
    assert steps and min(steps) > 5  # it trained iterations 6..10 only
    assert row.record.metrics["eval/epe"] == fresh.metrics["eval/epe"]


def test_the_shipped_demo_search_has_six_candidates_that_share_prefixes():
    from orchestrator.spec.search import load_search

    search = load_search(ROOT / "pipelines" / "search" / "demo.yaml")
    assert len(search.candidates) == 6 and search.budgets == (0.25, 1.0) and search.eta == 3
    keys = [stage_keys(c.spec, plan_identity, "v") for c in search.candidates]
    assert len({k for ks in keys for k in ks.values()}) < sum(len(ks) for ks in keys)  # shared prefixes
    assert {n: st.config.stop_at for n, st in search.derive(search.candidates[0], 0.25, 0).stages.items()
            if st.trains} == {"sf": 50, "k": 25}  # fmt: skip


# ------------------------------------------------------------------------------------------------ bad files
BAD = {
    "unknown key": ("name: s\nmetric: eval/epe\nbudgets: [0.5, 1.0]\netta: 2\ncandidates: [{smoke}/sf_k.yaml, "
                    "{smoke}/sf_ds_k.yaml]\n", 4, "unknown key 'etta' in the search file (did you mean 'eta'?)"),
    "eta 1": ("name: s\nmetric: eval/epe\neta: 1\nbudgets: [0.5, 1.0]\ncandidates: [{smoke}/sf_k.yaml, "
              "{smoke}/sf_ds_k.yaml]\n", 3, "'eta': input should be greater than or equal to 2"),
    "budgets down": ("name: s\nmetric: eval/epe\nbudgets: [0.5, 0.25, 1.0]\ncandidates: [{smoke}/sf_k.yaml, "
                     "{smoke}/sf_ds_k.yaml]\n", 3, "budgets must increase"),
    "last budget": ("name: s\nmetric: eval/epe\nbudgets: [0.25, 0.5]\ncandidates: [{smoke}/sf_k.yaml, "
                    "{smoke}/sf_ds_k.yaml]\n", 3, "the last budget must be 1.0"),
    "budget 0": ("name: s\nmetric: eval/epe\nbudgets: [0, 1.0]\ncandidates: [{smoke}/sf_k.yaml, "
                 "{smoke}/sf_ds_k.yaml]\n", 3, "greater than 0"),
    "mode": ("name: s\nmetric: eval/epe\nmode: lowest\nbudgets: [0.5, 1.0]\ncandidates: [{smoke}/sf_k.yaml, "
             "{smoke}/sf_ds_k.yaml]\n", 3, "'mode': input should be 'min' or 'max'"),
    "missing file": ("name: s\nmetric: eval/epe\nbudgets: [0.5, 1.0]\ncandidates:\n  - {smoke}/sf_k.yaml\n"
                     "  - nowhere.yaml\n", 6, "candidate pipeline 'nowhere.yaml' not found"),
    "same name": ("name: s\nmetric: eval/epe\nbudgets: [0.5, 1.0]\ncandidates:\n  - {smoke}/sf_k.yaml\n"
                  "  - {smoke}/sf_k.yaml\n", 6, "candidate name 'smoke_sf_k' is used twice"),
    "metric prefix": ("name: s\nmetric: k_val/epe\nbudgets: [0.5, 1.0]\ncandidates: [{smoke}/sf_k.yaml, "
                      "{smoke}/sf_ds_k.yaml]\n", 2, "so its metrics are named eval/..."),
    "search name": ("name: ../up\nmetric: eval/epe\nbudgets: [0.5, 1.0]\ncandidates: [{smoke}/sf_k.yaml, "
                    "{smoke}/sf_ds_k.yaml]\n", 1, "invalid search name '../up'"),
    "candidate key": ("name: s\nmetric: eval/epe\nbudgets: [0.5, 1.0]\ncandidates:\n  - {smoke}/sf_k.yaml\n"
                      "  - {{pipline: {smoke}/sf_k.yaml}}\n", 6, "unknown key 'pipline' in candidate 2"),
    "no metric": ("name: s\nbudgets: [0.5, 1.0]\ncandidates: [{smoke}/sf_k.yaml, {smoke}/sf_ds_k.yaml]\n", 1,
                  "the search file has no `metric:`"),
    "one candidate": ("name: s\nmetric: eval/epe\nbudgets: [0.5, 1.0]\ncandidates: [{smoke}/sf_k.yaml]\n", 4,
                      "at least two candidates"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_search_files_exit_2_with_one_line_at_their_place_and_create_nothing(tmp_path, case):
    text, line, message = BAD[case]
    path = search_file(tmp_path, text)
    ws = tmp_path / "ws"
    out = CliRunner().invoke(main, ["search", str(path), "--workspace", str(ws)])
    assert out.exit_code == 2, out.output
    [err] = out.stderr.strip().splitlines()
    assert err.startswith(f"error: {path}:{line}:"), err
    assert message in err, err
    assert not ws.exists()


# ------------------------------------------------------------------------------------------------ interrupted
@pytest.mark.slow
def test_a_killed_search_continues_where_it_stopped(tmp_path, store, searched, scratch):
    """kill -9 inside the continued `sf` stage of rung 1 (at its second checkpoint write), then the same command:
    rung 0 is up to date, the stage resumes from its own newest checkpoint, and the search ends as uninterrupted."""
    ws = workspace_with_store(tmp_path / "ws", store)
    path = search_file(tmp_path)
    cmd = [sys.executable, "-m", "orchestrator.cli", "search", str(path), "--workspace", str(ws)]
    # rung 0 writes 14 training states (sf at 4, 5; each of the three k at 3, 4, 5; ds at 2, 4, 4); rung 1's
    # continued sf writes its state at 6, then is killed writing the one at 8
    killed = subprocess.run(cmd, env=env(ORCHESTRATE_FAULT="checkpoint-write:16"), capture_output=True, text=True,
                            timeout=300)  # fmt: skip
    assert killed.returncode == -signal.SIGKILL, killed.stdout + killed.stderr
    assert "rung 1, budget 1" in killed.stdout and "sf: resuming train" in killed.stdout.split("rung 1")[-1]
    again = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    head = again.stdout.split("rung 1, budget 1")[0]
    assert head.count("up to date, nothing to run") == 3  # rung 0: nothing trained again
    report = searched[1]
    assert f"winner: {report.winner.candidate.name} (" in again.stdout
    key = scratch[1].keys["sf"]
    assert same(weights(ws, key), weights(scratch[0], key))


@pytest.mark.slow
def test_a_search_on_ray_runs_the_rungs_and_picks_what_the_local_search_picks(tmp_path, searched):
    """The same search under `--executor ray` (a local Ray of this machine): the same winner, and every rung's
    metrics and weights bit for bit (one torch thread per stage on both executors)."""
    pytest.importorskip("ray", reason="Ray is an optional extra (make setup installs it)")
    local, _, output = searched
    ws = tmp_path / "ray"
    cmd = [sys.executable, "-m", "orchestrator", "search", str(search_file(tmp_path)), "--executor", "ray",
           "--workspace", str(ws)]  # fmt: skip
    done = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    winner = [line for line in done.stdout.splitlines() if line.startswith("winner: ")]
    assert winner and winner == [line for line in output.splitlines() if line.startswith("winner: ")]
    ran = sorted(p.name for p in (ws / "pipelines").iterdir())
    assert len(ran) == 5  # 3 candidates at budget 0.5, 2 whole
    for name in ran:  # every rung's scores, exactly (times differ)
        scores = [{k: v for k, v in records(w, name)["metrics"].items() if k.startswith("eval/")} for w in (ws, local)]
        assert scores[0] == scores[1] and scores[0], name
    for final in ws.glob("stages/*/final.pt"):
        assert same(weights(ws, final.parent.name), weights(local, final.parent.name)), final.parent.name
