"""The data check (orchestrator.datacheck, issue 16 item 4): the same verdicts in one thread and in worker
processes; a manifest of file sizes and mtimes so that a later check, from any workspace, reads only what changed;
every bad pair read again until fixed; a summary line."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from esnet.data import DataError, SceneFlow
from esnet.data.synthetic import generate
from orchestrator import datacheck
from orchestrator.cli import main
from orchestrator.datacheck import Source, check

PAIRS = 6
PIPELINE = """\
name: check_me
experiment: check-me
model: {arch: esnet, width: 0.0625}
runtime: {num_workers: 0, progress: false}
datasets:
  sf: {kind: sceneflow, root: "ROOT"}
stages:
  sf: {kind: train, data: "sf:train", batch_size: 2, crop: [64, 128],
       rounds: [{weights: [1, 0, 0, 0, 0, 0, 0], iterations: 1}]}
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("world")
    generate("sceneflow", root, pairs=PAIRS, seed=0, size=(128, 64), test_pairs=2, workers=1)
    return root


@pytest.fixture
def root(world, tmp_path) -> Path:
    """A copy of the world of this test's own, to damage and grow."""
    root = tmp_path / "root"
    shutil.copytree(world, root)
    return root


@pytest.fixture
def reads(monkeypatch) -> list[str]:
    """The ids of the pairs read in this process (the one-thread and threads paths)."""
    seen: list[str] = []
    real = datacheck.verdict

    def counting(dataset, i):
        seen.append(dataset.pairs[i].id)
        return real(dataset, i)

    monkeypatch.setattr(datacheck, "verdict", counting)
    return seen


def source(root: Path) -> Source:
    return Source.of("sceneflow", root, "train")


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def touch(path: Path) -> None:
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))


def test_one_thread_and_two_processes_give_the_same_verdicts(root):
    broken = SceneFlow(root, "train").pairs[3].left
    truncate(broken)
    one = check(source(root), workers=1, cache=False, progress=False)
    two = check(source(root), workers=2, cache=False, progress=False)
    assert two.how == "2 processes" and one.how == "1 thread"
    assert one.bad == two.bad and len(one.bad) == 1 and one.bad[0].startswith(f"{broken}: truncated PNG")
    assert one.stats == two.stats and len(one.stats) == PAIRS - 1 and all(s["density"] > 0 for s in one.stats)
    assert (one.pairs, one.read, one.unchanged) == (two.pairs, two.read, two.unchanged) == (PAIRS, PAIRS, 0)


def test_ray_tasks_give_the_same_verdicts(root):
    """Under `--executor ray` the pairs are read as Ray tasks on the cluster (here a local one of 2 CPUs)."""
    ray = pytest.importorskip("ray", reason="Ray is an optional extra (make setup installs it)")
    truncate(SceneFlow(root, "train").pairs[2].right)
    one = check(source(root), workers=1, cache=False, progress=False)
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    try:
        on_ray = check(source(root), cache=False, progress=False, ray=True)
    finally:
        ray.shutdown()
    assert on_ray.how == "2 Ray tasks at a time"
    assert on_ray.bad == one.bad and len(one.bad) == 1 and on_ray.stats == one.stats


def test_processes_fill_the_manifest_that_threads_then_trust(root, reads, monkeypatch, capsys):
    monkeypatch.setenv("ESNET_PROGRESS_EVERY", "0")  # a progress line per update, as in a log file
    said = []
    assert check(source(root), workers=2, out=said.append, announce_over=1).read == PAIRS
    lines = capsys.readouterr().err.splitlines()
    assert re.match(rf"reading sceneflow: \d+/{PAIRS} \(\d+ %\), [\d.]+ pair/s, .*ETA", lines[0]), lines
    assert re.match(rf"reading sceneflow: {PAIRS}/{PAIRS} \(100 %\), [\d.]+ pair/s, done in", lines[-1]), lines
    assert said[0] == f"checking sceneflow train split at {root}: {PAIRS} pairs ({PAIRS} to read; 2 processes)"
    assert re.fullmatch(rf"checked {PAIRS} pairs \(0 unchanged, {PAIRS} read\) in [\d.]+ s, 2 processes", said[1])
    again = check(source(root), workers=1, progress=False)
    assert (again.read, again.unchanged, reads) == (0, PAIRS, [])


def test_a_second_check_reads_only_what_changed(root, reads, esnet_cache):
    first = check(source(root), workers=1, progress=False)
    assert first.read == PAIRS and sorted(reads) == sorted(p.id for p in SceneFlow(root, "train").pairs)
    [manifest] = (esnet_cache / "checked").iterdir()  # in ESNET_CACHE_DIR
    entries = json.loads(manifest.read_text())["pairs"]
    pairs = {p.id: p for p in SceneFlow(root, "train").pairs}
    assert set(entries) == set(pairs) and all(e["bad"] is None for e in entries.values())
    for pid, entry in entries.items():  # every file the sample reads: left, right, disparity, occlusion
        files = [pairs[pid].left, pairs[pid].right, *pairs[pid].sources.values()]
        assert sorted(entry["files"]) == sorted(f.relative_to(root).as_posix() for f in files)
        for f in files:
            assert entry["files"][f.relative_to(root).as_posix()] == [f.stat().st_size, f.stat().st_mtime_ns]

    reads.clear()
    second = check(source(root), workers=1, progress=False)
    assert (second.read, second.unchanged, reads) == (0, PAIRS, [])
    assert second.stats == first.stats and second.how == "nothing read"
    assert second.summary().startswith(f"checked {PAIRS} pairs ({PAIRS} unchanged, 0 read) in ")

    pair = SceneFlow(root, "train").pairs[2]
    touch(pair.sources["disparity"])  # same size, newer mtime
    third = check(source(root), workers=1, progress=False)
    assert (third.read, reads) == (1, [pair.id])

    reads.clear()
    for f in (pair.left, pair.right, *pair.sources.values()):  # a new pair beside it: 9999 in every folder
        shutil.copy(f, f.with_name("9999" + f.suffix))
    grown = check(source(root), workers=1, progress=False)
    new_id = pair.id.rsplit("/", 1)[0] + "/9999"
    assert (grown.pairs, grown.read, grown.unchanged, reads) == (PAIRS + 1, 1, PAIRS, [new_id])


def test_deleted_files_are_reported(root, reads):
    check(source(root), workers=1, progress=False)
    pairs = SceneFlow(root, "train").pairs
    disparity = pairs[1].sources["disparity"]
    saved = disparity.read_bytes()
    disparity.unlink()
    with pytest.raises(DataError, match=f"disparity files exist for {PAIRS - 1} of {PAIRS} pairs; missing e.g. "):
        check(source(root), workers=1, progress=False)
    disparity.write_bytes(saved)  # back, with a new mtime: read again
    reads.clear()
    assert check(source(root), workers=1, progress=False).read == 1 and reads == [pairs[1].id]

    for f in (pairs[4].left, pairs[4].right, *pairs[4].sources.values()):
        f.unlink()  # the whole pair: the dataset shrank
    reads.clear()
    shrunk = check(source(root), workers=1, progress=False)
    assert (shrunk.pairs, shrunk.read, shrunk.gone, reads) == (PAIRS - 1, 0, 1, [])
    assert ", 1 gone since the last check)" in shrunk.summary()


def test_a_bad_pair_is_read_every_time_until_fixed(root, reads):
    pair = SceneFlow(root, "train").pairs[0]
    check(source(root), workers=1, progress=False)
    good = pair.right.read_bytes()
    truncate(pair.right)
    for _ in range(2):
        reads.clear()
        report = check(source(root), workers=1, progress=False)
        assert (report.read, reads, len(report.bad)) == (1, [pair.id], 1)
        assert report.bad[0].startswith(f"{pair.right}: truncated PNG")
    pair.right.write_bytes(good)
    assert not check(source(root), workers=1, progress=False).bad
    reads.clear()
    assert check(source(root), workers=1, progress=False).read == 0 and reads == []


def test_a_damaged_manifest_is_read_past_and_rewritten(root, reads, esnet_cache):
    check(source(root), workers=1, progress=False)
    [manifest] = (esnet_cache / "checked").iterdir()
    manifest.write_text('{"version": 1, "pairs": {')
    assert check(source(root), workers=1, progress=False).read == PAIRS
    assert check(source(root), workers=1, progress=False).read == 0
    assert not [p for p in manifest.parent.iterdir() if p.name.startswith(".")]  # no temp file left


def test_the_manifest_serves_a_new_workspace(root, tmp_path, reads):
    from orchestrator import data
    from orchestrator.spec import load_pipeline
    from orchestrator.store import Workspace

    path = tmp_path / "check_me.yaml"
    path.write_text(PIPELINE.replace("ROOT", str(root)))
    spec = load_pipeline(path)
    todo = data.check_real_data([spec], Workspace(tmp_path / "ws1"))
    assert [r["bad"] for _, r in todo] == [[]] and len(reads) == PAIRS
    data.record_checks(todo)
    reads.clear()
    todo = data.check_real_data([spec], Workspace(tmp_path / "ws2"))  # no workspace record: the manifest answers
    assert [r["pairs"] for _, r in todo] == [PAIRS] and reads == []


def test_orchestrate_data_check_with_workers_prints_the_summary(root):
    def invoke(*args):
        return CliRunner().invoke(main, ["data", "check", "sceneflow", str(root), *args])

    first = invoke("--workers", "2")
    assert first.exit_code == 0, first.output
    assert f"sceneflow at {root} (split default): {PAIRS} pairs, 0 bad" in first.output
    assert f"checked {PAIRS} pairs (0 unchanged, {PAIRS} read) in " in first.output
    assert first.output.rstrip().endswith(", 2 processes"), first.output
    second = invoke()
    assert f"checked {PAIRS} pairs ({PAIRS} unchanged, 0 read) in " in second.output, second.output
    first_range = [line for line in first.output.splitlines() if line.startswith("disparity ")]
    assert first_range and first_range == [line for line in second.output.splitlines() if line.startswith("disparity ")]
    truncate(SceneFlow(root, "train").pairs[5].left)
    bad = invoke("--workers", "1")
    assert bad.exit_code == 2 and "(5 unchanged, 1 read, 1 bad) in " in bad.output, bad.output
    assert len([line for line in bad.stderr.splitlines() if line.strip()]) == 1


def test_an_address_without_ray_is_refused_before_anything_is_read(root, reads):
    done = CliRunner().invoke(main, ["data", "check", "sceneflow", str(root), "--address", "127.0.0.1:1"])
    assert done.exit_code == 2 and reads == []
    assert done.stderr.strip() == "error: --address names a Ray cluster: use it with --executor ray"
