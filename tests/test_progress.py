"""Progress where a person waits: off a terminal, plain lines every `progress_every` seconds (nohup, Slurm, CI)."""

import io
import re
import sys

from esnet.progress import Progress
from stages import get_kind
from tests.test_stages import TRAIN, context


def test_off_a_terminal_progress_is_plain_lines_with_rate_and_eta():
    out = io.StringIO()  # not a terminal
    with Progress(10, "sf", every=0, stream=out) as bar:
        for _ in range(3):
            bar.update()
        bar.set_postfix(loss="0.412")
        bar.update()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()  # no bar redraws in a log file
    assert lines[0].startswith("sf: 1/10 (10 %), ") and re.search(r"[\d.]+ it/s, ETA \d+m\d\ds$", lines[0])
    assert lines[3].startswith("sf: 4/10 (40 %)") and "loss 0.412" in lines[3]
    assert lines[-1].startswith("sf: 4/10") and len(lines) == 5  # one line more when it closes


def test_lines_are_spaced_by_the_interval_and_disabled_progress_prints_nothing():
    out = io.StringIO()
    with Progress(1000, "x", every=3600, stream=out) as bar:
        for _ in range(1000):
            bar.update()
    assert out.getvalue() == ""  # a job shorter than the interval prints nothing, not even at its end
    quiet = io.StringIO()
    with Progress(5, "x", every=0, stream=quiet, enabled=False) as bar:
        bar.update(5)
    assert quiet.getvalue() == ""


def test_a_training_stage_with_stderr_to_a_file_prints_progress_lines(tmp_path, sf_root, monkeypatch):
    log = tmp_path / "stderr.log"
    config = {**TRAIN, "runtime": {**TRAIN["runtime"], "progress_every": 1e-3}}
    with open(log, "w") as f:
        monkeypatch.setattr(sys, "stderr", f)
        get_kind("train").run(context(tmp_path, sf_root, config=config))
    lines = [ln for ln in log.read_text().splitlines() if ln.startswith("stage: ")]
    assert [int(re.match(r"stage: (\d+)/7", ln).group(1)) for ln in lines][:7] == list(range(1, 8))
    assert all(" it/s" in ln for ln in lines) and "loss " in lines[-1] and "done in" in lines[-1]
    assert "ETA" in lines[0]


def test_an_evaluate_stage_reports_pairs(tmp_path, sf_root, monkeypatch):
    log = tmp_path / "stderr.log"
    cfg = {"data": "sf:test", "runtime": {"progress_every": 1e-3}}
    with open(log, "w") as f:
        monkeypatch.setattr(sys, "stderr", f)
        get_kind("evaluate").run(context(tmp_path, sf_root, kind="evaluate", config=cfg))
    assert re.search(r"^stage: \d+/\d+ \(100 %\), [\d.]+ pair/s, done in", log.read_text(), re.M)


def test_world_generation_and_data_checks_report_progress(tmp_path, monkeypatch):
    from esnet.data.synthetic import generate
    from orchestrator.datacheck import Source, check

    log = tmp_path / "stderr.log"
    monkeypatch.setenv("ESNET_PROGRESS_EVERY", "0")
    with open(log, "w") as f:
        monkeypatch.setattr(sys, "stderr", f)
        generate("sceneflow", tmp_path / "sf", pairs=3, size=(128, 64), test_pairs=2, workers=1, progress=True)
        check(Source.of("sceneflow", tmp_path / "sf", "train"), workers=1)
    text = log.read_text()
    assert re.search(r"^generating sceneflow world: (\d+)/\1 \(100 %\), .* done in", text, re.M)
    assert re.search(r"^reading sceneflow: 3/3 \(100 %\), [\d.]+ pair/s, done in", text, re.M)
