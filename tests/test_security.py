"""Security (docs/reliability.md): pickled code in a checkpoint never runs (model loader, training-state store,
`orchestrate evaluate/predict`); names that could leave the workspace are refused at the CLI; nothing in a pipeline
file executes; the servers the product starts bind to the loopback interface by default."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from esnet.data.synthetic import generate
from esnet.models import build_model, load_model
from esnet.models.checkpoint import CheckpointLoadError, model_state
from orchestrator.cli import main
from stages.checkpoint import CheckpointError, CheckpointStore, encode

ROOT = Path(__file__).resolve().parents[1]


class Payload:
    """Unpickling this creates the folder `marker`: the proof that unpickling ran code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


@pytest.fixture
def evil(tmp_path):
    """A model checkpoint that is valid in every respect except one pickled payload among its entries."""
    marker = tmp_path / "payload-ran"
    state = model_state(build_model("esnet", 0.0625))
    state["meta"] = {"note": Payload(marker)}
    path = tmp_path / "evil.pt"
    torch.save(state, path)
    assert not marker.exists()
    return path, marker


def test_the_payload_is_real_when_loaded_unsafely(evil, tmp_path):
    path, marker = evil
    torch.load(path, weights_only=False)  # what a careless loader would do
    assert marker.is_dir()


def test_model_loader_refuses_a_pickle_payload_without_running_it(evil):
    path, marker = evil
    with pytest.raises(CheckpointLoadError, match="refused to load as a safe checkpoint"):
        load_model(path)
    assert not marker.exists()


def test_training_state_store_refuses_a_pickle_payload_without_running_it(tmp_path):
    marker = tmp_path / "payload-ran"
    store = CheckpointStore(tmp_path / "checkpoints", warn=(warnings := []).append)
    store.path(4).parent.mkdir()
    store.path(4).write_bytes(encode({"position": {"step": 4}, "evil": Payload(marker)}))  # a valid checksum
    with pytest.raises(CheckpointError, match="refusing to restart the stage from scratch"):
        store.load_latest()
    assert any("refused to load" in w for w in warnings), warnings
    assert not marker.exists()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    generate("sceneflow", root, pairs=2, seed=0, size=(128, 64), test_pairs=1)
    return root


def one_error_line(result) -> str:
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_cli_evaluate_and_predict_refuse_a_pickle_payload_without_running_it(evil, world, tmp_path):
    path, marker = evil
    result = CliRunner().invoke(main, ["evaluate", "--checkpoint", str(path), "--data", f"sceneflow={world}:test"])
    assert result.exit_code == 2 and "refused to load as a safe checkpoint" in one_error_line(result)
    left = next(world.rglob("frames_finalpass/**/left/*.png"))
    right = Path(str(left).replace("/left/", "/right/"))
    out = tmp_path / "d.pfm"
    result = CliRunner().invoke(main, ["predict", "--checkpoint", str(path), str(left), str(right), "--out", str(out)])
    assert result.exit_code == 2 and "refused to load as a safe checkpoint" in one_error_line(result)
    assert not marker.exists() and not out.exists()


PIPELINE = """\
name: NAME
model: {arch: esnet, width: 0.0625}
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 2, seed: 0, size: [128, 64]}}
stages:
  STAGE: {kind: benchmark, size: [1, 3, 64, 128], repeats: 1, warmup: 0}
"""


@pytest.mark.parametrize(
    ("name", "stage", "overrides", "phrase"),
    [
        ('"../outside"', "b", [], "invalid pipeline name '../outside'"),
        ('"a/b"', "b", [], "invalid pipeline name 'a/b'"),
        ('"/etc/cron.d/x"', "b", [], "invalid pipeline name '/etc/cron.d/x'"),
        ('"a\\tb"', "b", [], "invalid pipeline name 'a\\tb'"),  # a YAML escape: a real control character
        ('"a\\nb"', "b", [], "invalid pipeline name 'a\\nb'"),
        ("ok", '"../b"', [], "invalid stage name '../b'"),
        ("ok", '"b/c"', [], "invalid stage name 'b/c'"),
        ("ok", '"b\\u0000"', [], "invalid stage name 'b\\x00'"),
        ("ok", "b", ["--set", "name=../../x"], "invalid pipeline name '../../x'"),
    ],
)
def test_names_that_could_leave_the_workspace_are_refused_by_the_cli(tmp_path, name, stage, overrides, phrase):
    path = tmp_path / "p.yaml"
    path.write_text(PIPELINE.replace("NAME", name).replace("STAGE", stage))
    ws = tmp_path / "ws"
    result = CliRunner().invoke(main, ["run", str(path), "--workspace", str(ws), *overrides])
    assert result.exit_code == 2, result.output
    assert phrase in one_error_line(result)
    assert not ws.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["p.yaml"]


@pytest.mark.parametrize("tag", ["!!python/object/apply:os.mkdir", "!!python/name:os.mkdir", "!!binary"])
def test_yaml_tags_never_run_code_through_the_cli(tmp_path, tag):
    marker = tmp_path / "payload-ran"
    path = tmp_path / "p.yaml"
    path.write_text(f"name: p\nstages: {tag} ['{marker}']\n")
    for command in (["run", str(path), "--workspace", str(tmp_path / "ws")], ["plan", str(path)]):
        result = CliRunner().invoke(main, command)
        assert result.exit_code == 2 and "is not allowed" in one_error_line(result), result.output
    assert not marker.exists() and not (tmp_path / "ws").exists()


def test_ui_binds_to_loopback_by_default(tmp_path, monkeypatch):
    [host] = [p for p in main.commands["ui"].params if p.name == "host"]
    assert host.default == "127.0.0.1"
    started = []
    monkeypatch.setattr(os, "execv", lambda file, args: started.append(args))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    result = CliRunner().invoke(main, ["ui", "--workspace", str(tmp_path / "ws"), "--port", "5999"])
    assert result.exit_code == 0, result.output
    [cmd] = started
    assert cmd[1:4] == ["-m", "mlflow", "ui"] and cmd[cmd.index("--host") + 1] == "127.0.0.1"


def test_nothing_in_the_product_binds_every_interface():
    """The only other listeners are DDP rendezvous: torchrun's, which `--standalone` puts on localhost (across
    machines, `--rdzv-endpoint` is the address the user names), and under Ray rank 0's store on its node's address
    on Ray's network."""
    sources = [p for d in ("orchestrator", "stages", "esnet") for p in (ROOT / d).rglob("*.py")]
    assert sources
    for path in sources:
        text = path.read_text()
        assert not re.search(r"""["']0\.0\.0\.0["']|["']::["']""", text), path
    assert '"--standalone"' in (ROOT / "orchestrator" / "distributed.py").read_text()
    assert "s.bind((ip, 0))" in (ROOT / "orchestrator" / "ray_executor.py").read_text()
