"""Broken data through the CLI (docs/reliability.md): `orchestrate data check` and `orchestrate run` of a pipeline
on a broken real root exit 2 with one line naming the file and the problem, and create nothing; a bad sample met
during training follows `on_bad_sample` (skip: counted in MLflow; error: the stage fails naming the file)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from esnet.data import SceneFlow, read_pfm, write_image, write_pfm
from esnet.data.synthetic import generate
from orchestrator.cli import main

PIPELINE = """\
name: bad_data
experiment: bad-data
model: {arch: esnet, width: 0.0625}
runtime: {num_workers: 0, log_every: 1, checkpoint_every: 100, progress: false}
datasets:
  sf: {kind: sceneflow, root: "${BAD_ROOT}"}
stages:
  sf: {kind: train, data: "sf:train", batch_size: 2, crop: [64, 128], on_bad_sample: POLICY,
       rounds: [{weights: [1, 0, 0, 0, 0, 0, 0], iterations: 3}]}
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("world")
    generate("sceneflow", root, pairs=6, seed=0, size=(256, 128), test_pairs=2)  # 6 train pairs: 3 batches of 2
    return root


def truncated_png(pair) -> tuple[Path, str]:
    data = pair.left.read_bytes()
    pair.left.write_bytes(data[: len(data) // 2])
    return pair.left, "truncated PNG"


def lying_pfm_header(pair) -> tuple[Path, str]:
    path = pair.sources["disparity"]
    data = path.read_bytes()
    path.write_bytes(data.replace(b"256 128", b"300 128", 1))  # says 300 columns, holds 256
    return path, "header says 300x128"


def right_of_another_size(pair) -> tuple[Path, str]:
    write_image(pair.right, np.zeros((64, 128, 3), np.uint8))
    return pair.right, "right image is 128x64 but the left image"


def nan_disparity(pair) -> tuple[Path, str]:
    path = pair.sources["disparity"]
    d = read_pfm(path)
    d[10, 20:30] = np.nan
    write_pfm(path, d)
    return path, "disparity contains 10 NaN values"


def negative_disparity(pair) -> tuple[Path, str]:
    path = pair.sources["disparity"]
    d = read_pfm(path)
    d[5, 5] = -3.0
    write_pfm(path, d)
    return path, "disparity contains 1 negative values"


BREAKS = [truncated_png, lying_pfm_header, right_of_another_size, nan_disparity, negative_disparity]


def broken(world: Path, tmp_path: Path, damage) -> tuple[Path, Path, str]:
    root = tmp_path / "root"
    shutil.copytree(world, root)
    pair = SceneFlow(root, "train").pairs[2]
    path, problem = damage(pair)
    return root, path, problem


def pipeline(tmp_path: Path, policy: str = "error") -> Path:
    path = tmp_path / "bad_data.yaml"
    path.write_text(PIPELINE.replace("POLICY", policy))
    return path


def invoke(*args, root: Path):
    return CliRunner().invoke(main, [str(a) for a in args], env={"BAD_ROOT": str(root), "MLFLOW_TRACKING_URI": None})


def one_error_line(result) -> str:
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    return lines[0]


@pytest.mark.parametrize("damage", BREAKS, ids=lambda f: f.__name__)
def test_bad_file_exits_2_in_one_line_naming_it_and_creates_nothing(world, tmp_path, damage):
    root, path, problem = broken(world, tmp_path, damage)
    check = invoke("data", "check", "sceneflow", root, "--split", "train", root=root)
    assert check.exit_code == 2, check.output
    bad = [line for line in check.stderr.splitlines() if line.strip()]
    assert len(bad) == 1 and bad[0].startswith(f"bad: {path}: ") and problem in bad[0], check.output
    assert "Traceback" not in check.output

    ws = tmp_path / "ws"
    run = invoke("run", pipeline(tmp_path), "--workspace", ws, root=root)
    assert run.exit_code == 2, run.output
    line = one_error_line(run)
    assert line.startswith(f"error: {path}: ") and problem in line, line
    assert not ws.exists()  # no workspace, so no MLflow store and no run


def test_empty_dataset_root_exits_2_in_one_line_and_creates_nothing(tmp_path):
    root = tmp_path / "empty"
    root.mkdir()
    check = invoke("data", "check", "sceneflow", root, root=root)
    assert check.exit_code == 2 and one_error_line(check).startswith(f"error: {root}: no sceneflow stereo pairs found")
    ws = tmp_path / "ws"
    run = invoke("run", pipeline(tmp_path), "--workspace", ws, root=root)
    assert run.exit_code == 2 and one_error_line(run).startswith(f"error: {root}: no sceneflow stereo pairs found")
    assert not ws.exists()


@pytest.mark.slow
def test_bad_sample_during_training_is_skipped_and_counted_in_mlflow(world, tmp_path, store, one_thread):
    root, path, _ = broken(world, tmp_path, truncated_png)
    ws = tmp_path / "ws"
    ws.mkdir()
    shutil.copy(store, ws / "mlflow.db")
    run = invoke("run", pipeline(tmp_path, "skip"), "--workspace", ws, root=root)
    assert run.exit_code == 0, run.output
    assert f"1 bad sample(s), skipped (on_bad_sample: skip): {path}: truncated PNG" in run.stderr
    from mlflow import MlflowClient

    c = MlflowClient(f"sqlite:///{ws / 'mlflow.db'}")
    [stage] = [r for r in c.search_runs([c.get_experiment_by_name("bad-data").experiment_id]) if "stage" in r.data.tags]
    assert stage.info.status == "FINISHED"
    assert stage.data.metrics["final/skipped_samples"] == 1.0  # every pair is drawn once in 3 batches of 2
    assert [m.value for m in c.get_metric_history(stage.info.run_id, "train/skipped_samples")][-1] == 1.0


@pytest.mark.slow
def test_bad_sample_during_training_with_error_fails_naming_the_file(world, tmp_path, store, one_thread):
    root, path, _ = broken(world, tmp_path, truncated_png)
    ws = tmp_path / "ws"
    ws.mkdir()
    shutil.copy(store, ws / "mlflow.db")
    # --skip-data-check: the run meets the bad file in training, as it would a file damaged after the check.
    run = invoke("run", pipeline(tmp_path), "--workspace", ws, "--skip-data-check", root=root)
    assert run.exit_code == 1, run.output
    errors = [line for line in run.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in run.output, run.output
    assert errors[0].startswith(f"error: stage sf (train) failed: DataError: {path}: truncated PNG"), errors[0]


def test_a_checked_dataset_is_not_loaded_again_in_the_same_workspace(world, tmp_path, monkeypatch):
    from orchestrator import data
    from orchestrator.spec import load_pipeline
    from orchestrator.store import Workspace

    root = tmp_path / "root"
    shutil.copytree(world, root)
    monkeypatch.setenv("BAD_ROOT", str(root))
    spec = load_pipeline(pipeline(tmp_path))
    ws = Workspace(tmp_path / "ws")
    todo = data.check_real_data([spec], ws)
    assert [r["bad"] for _, r in todo] == [[]] and [r["pairs"] for _, r in todo] == [6]
    data.record_checks(todo)
    assert data.check_real_data([spec], ws) == []  # recorded: nothing loaded
