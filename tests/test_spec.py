"""Pipeline loading: good pipelines, extends, interpolation, overrides, and one-line errors for broken files."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import pytest
import yaml

from orchestrator.spec import PipelineSpec, SpecError, load_pipeline
from stages.kinds_config import FinetuneConfig, PretrainConfig

DATA = Path(__file__).parent / "data"
GOOD, BAD = DATA / "good", DATA / "bad"


def _expected() -> list[tuple[str, int, str, str]]:
    rows = []
    with open(BAD / "EXPECTED.tsv", newline="") as f:
        for row in csv.reader(f, delimiter="\t", quoting=csv.QUOTE_NONE):
            if row and not row[0].startswith("#"):
                rows.append((row[0], int(row[1]), row[2], row[3] if len(row) > 3 else row[0]))
    return rows


EXPECTED = _expected()


@pytest.mark.parametrize(("name", "line", "phrase", "reported"), EXPECTED, ids=[r[0] for r in EXPECTED])
def test_bad_pipeline_is_one_line_error_at_its_place(name, line, phrase, reported):
    with pytest.raises(SpecError) as info:
        load_pipeline(BAD / name, env={})
    message = str(info.value)
    assert "\n" not in message and "\r" not in message
    assert message.startswith(f"{BAD / reported}:{line}:"), message
    assert phrase in message, message
    assert info.value.location.line == line


def test_every_bad_file_is_listed():
    listed = {r[0] for r in EXPECTED}
    assert len(listed) >= 25
    assert {p.name for p in BAD.glob("*.yaml")} == listed


def test_alias_bomb_fails_fast():
    start = time.perf_counter()
    with pytest.raises(SpecError, match="alias bomb"):
        load_pipeline(BAD / "alias_bomb.yaml", env={})
    assert time.perf_counter() - start < 1.0


def test_python_tag_runs_nothing(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "p.yaml"
    path.write_text(f"name: p\nstages: !!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(SpecError, match="is not allowed"):
        load_pipeline(path, env={})
    assert not marker.exists()


def test_missing_file(tmp_path):
    with pytest.raises(SpecError, match=r"nope\.yaml:1:1: cannot read pipeline file"):
        load_pipeline(tmp_path / "nope.yaml")


# ------------------------------------------------------------------------------------------------ good pipelines
def test_full_pipeline_loads():
    spec = load_pipeline(GOOD / "sf_ds_k.yaml", env={})
    assert isinstance(spec, PipelineSpec)
    assert (spec.name, spec.experiment, spec.seed, spec.schedule) == ("sf_ds_k", "esnet-schedules", 0, "SF*+SF+DS+K")
    assert spec.model.arch == "esnet" and spec.model.max_disp == 192
    assert list(spec.stages) == ["sf_pre", "sf", "ds", "k", "k_eval", "bench"]
    pre, ds, k = spec.stages["sf_pre"], spec.stages["ds"], spec.stages["k"]
    assert isinstance(pre.config, PretrainConfig) and pre.config.crop == (384, 768) and pre.upstream is None
    assert isinstance(k.config, FinetuneConfig) and k.config.preset == "kitti" and k.upstream == "ds"
    assert (pre.line, ds.line, k.line) == (12, 14, 21)
    assert str(spec.stages["sf"].config.val) == "sf:test"
    # Pipeline runtime under the stage's own.
    assert pre.config.runtime.num_workers == 2 and pre.config.runtime.log_every == 10
    assert ds.config.runtime.num_workers == 4 and ds.config.runtime.log_every == 5
    sf = spec.datasets["sf"]
    assert sf.kind == "sceneflow" and sf.root is None and sf.synthetic.pairs == 24
    assert sf.options == {"pass": "finalpass"} and sf.build_kwargs() == {"pass_": "finalpass"}
    assert spec.datasets["k"].synthetic.size == (320, 96)
    assert spec.resolved["stages"]["ds"]["runtime"] == {"num_workers": 4, "log_every": 5}


def test_defaults_and_labels(tmp_path):
    path = tmp_path / "min.yaml"
    path.write_text(
        "name: m\n"
        "datasets:\n  ds: {kind: drivingstereo, root: ~/data/ds}\n  sf: {kind: sceneflow, root: /d/sf}\n"
        "  mb: {kind: middlebury2014, root: /d/mb}\n"
        "stages:\n  a: {kind: train, data: ds, preset: drivingstereo}\n"
        "  b: {kind: train, from: a, data: sf:train, preset: sceneflow}\n"
        "  c: {kind: finetune, from: b, data: mb}\n  e: {kind: evaluate, data: mb}\n"
    )
    spec = load_pipeline(path, env={})
    assert (spec.experiment, spec.seed, spec.schedule) == ("esnet", 0, "DS+SF+MB")
    assert spec.model.arch == "esnet" and spec.runtime.num_workers == 1
    assert spec.datasets["ds"].root == Path("~/data/ds").expanduser()
    assert spec.datasets["ds"].options == {"resolution": "half"}
    assert spec.stages["e"].upstream is None  # an untrained model may be evaluated
    bench = tmp_path / "bench.yaml"
    bench.write_text("name: b\nschedule: mine\nstages:\n  b: {kind: benchmark}\n")
    assert load_pipeline(bench).schedule == "mine"
    bench.write_text("name: b\nstages:\n  b: {kind: benchmark}\n")
    assert load_pipeline(bench).schedule == "untrained"


def test_yaml_details(tmp_path):
    path = tmp_path / "y.yaml"
    path.write_text(
        "name: y\n"
        "x-defaults: &d {preset: kitti, crop: [64, 128]}\n"
        "x-unused: '${UNSET_BUT_UNUSED}'\n"
        "datasets:\n  k: {kind: kitti2015, synthetic: {pairs: 4}}\n"
        "stages:\n"
        "  on: &t {kind: train, data: k:train, preset: kitti, lr: 1e-4, amp: off, crop: [64, 128]}\n"
        "  no: {<<: *t, from: on, batch_size: 3}\n"
        "  ft: {<<: *d, kind: finetune, from: no, data: k:train}\n"
    )
    spec = load_pipeline(path, env={})
    assert "x-defaults" not in spec.resolved and "x-unused" not in spec.resolved
    assert spec.stages["ft"].config.crop == (64, 128) and spec.stages["ft"].config.preset == "kitti"
    assert list(spec.stages) == ["on", "no", "ft"]  # keys stay strings, not YAML 1.1 booleans
    no = spec.stages["no"].config
    assert no.lr == 1e-4 and no.amp == "off" and no.crop == (64, 128) and no.batch_size == 3
    assert spec.stages["no"].upstream == "on"
    assert spec.resolved["stages"]["on"]["lr"] == 1e-4


# ------------------------------------------------------------------------------------------------ extends
def test_extends_merges_and_drops():
    spec = load_pipeline(GOOD / "child.yaml", env={})
    assert spec.name == "child" and spec.experiment == "esnet-tests" and spec.seed == 1
    assert (spec.model.arch, spec.model.width, spec.model.max_disp) == ("esnet", 0.5, 64)
    assert list(spec.stages) == ["sf", "k", "bench"]
    k = spec.stages["k"]
    assert k.config.batch_size == 4 and k.config.crop == (64, 128) and k.upstream == "sf"
    assert (k.config.runtime.num_workers, k.config.runtime.log_every, k.config.runtime.device) == (1, 1, "cpu")
    assert k.at.file.endswith("child.yaml")
    assert spec.stages["sf"].at.file.endswith("base.yaml") and spec.stages["sf"].line == 11
    assert "extends" not in spec.resolved and "k_eval" not in spec.resolved["stages"]
    assert spec.schedule == "SF+K"


def test_extends_chain():
    spec = load_pipeline(GOOD / "grandchild.yaml", env={})
    assert (spec.name, spec.seed, spec.model.width) == ("grandchild", 7, 0.5)
    assert spec.stages["bench"].config.repeats == 2 and spec.stages["bench"].upstream == "k"


def test_resolved_reloads_to_the_same_spec(tmp_path):
    spec = load_pipeline(GOOD / "grandchild.yaml", env={}, overrides=["stages.k.batch_size=6"])
    path = tmp_path / "resolved.yaml"
    path.write_text(yaml.safe_dump(spec.resolved, sort_keys=False))
    again = load_pipeline(path, env={})
    assert again.model == spec.model and again.seed == spec.seed and again.schedule == spec.schedule
    assert {n: (s.kind, s.upstream, s.config) for n, s in again.stages.items()} == {
        n: (s.kind, s.upstream, s.config) for n, s in spec.stages.items()
    }


# ------------------------------------------------------------------------------------------------ interpolation
def test_interpolation_from_env():
    env = {"KSEED": "4", "SF_ROOT": "/data", "LABEL": "L", "PAIRS": "12"}
    spec = load_pipeline(GOOD / "interp.yaml", env=env)
    assert spec.name == "interp"  # default
    assert spec.experiment == "price ${NOT_A_VAR} in EUR"  # $${ escapes; default for unset
    assert spec.schedule == "L"
    syn = spec.datasets["k"].synthetic
    assert (syn.pairs, syn.seed) == (12, 4)
    assert spec.resolved["datasets"]["k"]["synthetic"] == {"pairs": 12, "seed": 4}  # re-read as ints
    assert spec.datasets["sf"].root == Path("/data/sceneflow")
    assert spec.resolved["stages"]["t"]["lr"] == 1e-5
    assert spec.resolved["stages"]["t"]["val_pairs"] == "3"  # quoted: stays a string (pydantic reads the int)
    assert spec.stages["t"].config.val_pairs == 3
    assert spec.stages["pre"].config.amp == "off" and spec.stages["pre"].config.jitter == 0.2


def test_interpolation_empty_uses_default_and_unset_is_an_error():
    env = {"KSEED": "4", "SF_ROOT": "/d", "LABEL": "L", "PAIRS": "", "PIPE_NAME": "other"}
    spec = load_pipeline(GOOD / "interp.yaml", env=env)
    assert spec.datasets["k"].synthetic.pairs == 20 and spec.name == "other"
    with pytest.raises(SpecError) as info:
        load_pipeline(GOOD / "interp.yaml", env={"KSEED": "4", "LABEL": "L"})
    assert str(info.value).startswith(f"{GOOD / 'interp.yaml'}:13:11: environment variable SF_ROOT is not set")
    assert "${SF_ROOT:-default}" in str(info.value)


def test_interpolation_reads_os_environ(monkeypatch):
    monkeypatch.setenv("KSEED", "9")
    monkeypatch.setenv("SF_ROOT", "/env")
    monkeypatch.setenv("LABEL", "E")
    assert load_pipeline(GOOD / "interp.yaml").datasets["k"].synthetic.seed == 9


def test_unused_base_variable_is_not_required(tmp_path):
    (tmp_path / "base.yaml").write_text(
        "name: b\ndatasets:\n  sf: {kind: sceneflow, root: '${NEVER_SET_ROOT}'}\nstages:\n  b: {kind: benchmark}\n"
    )
    (tmp_path / "child.yaml").write_text(
        "extends: base.yaml\nname: c\ndatasets:\n  sf: {root: null, synthetic: {pairs: 3}}\n"
    )
    assert load_pipeline(tmp_path / "child.yaml", env={}).datasets["sf"].synthetic.pairs == 3


# ------------------------------------------------------------------------------------------------ overrides
def test_overrides():
    sets = [
        "stages.sf.batch_size=8",
        "model.width=0.25",
        "seed=3",
        "stages.k.crop=[128, 256]",
        "stages.k.runtime.num_workers=5",
        "datasets.k.synthetic.pairs=30",
        "stages.k_eval=null",
        "schedule=custom",
    ]
    spec = load_pipeline(GOOD / "sf_ds_k.yaml", overrides=sets, env={})
    assert spec.stages["sf"].config.batch_size == 8 and spec.model.width == 0.25 and spec.seed == 3
    assert spec.stages["k"].config.crop == (128, 256) and spec.stages["k"].config.runtime.num_workers == 5
    assert spec.datasets["k"].synthetic.pairs == 30 and spec.datasets["k"].synthetic.seed == 3
    assert "k_eval" not in spec.stages and spec.schedule == "custom"
    assert spec.resolved["stages"]["sf"]["batch_size"] == 8 and spec.resolved["seed"] == 3
    # A null override restores the default.
    assert load_pipeline(GOOD / "sf_ds_k.yaml", overrides=["stages.sf_pre.batch_size=null"]).stages[
        "sf_pre"
    ].config.batch_size == (PretrainConfig.model_fields["batch_size"].default)


@pytest.mark.parametrize(
    ("override", "line", "phrase"),
    [
        ("stages.sf.bach_size=8", 13, "unknown key 'bach_size' in stage 'sf' (did you mean 'batch_size'?)"),
        ("modle.width=1", 1, "unknown key 'modle' in the top level of the pipeline (did you mean 'model'?)"),
        ("model.widht=1", 5, "(did you mean 'width'?)"),
        ("stages.sff.batch_size=8", 11, "there is no stage 'sff' (did you mean 'sf'?)"),
        ("stages.sf.crop.0=64", 13, "has no sub-keys"),
        ("stages.sf_pre.loss.alfa=1", 12, "(did you mean 'alpha'?)"),
        ("stages.sf.batch_size=-1", 13, "greater than 0"),
        ("stages.sf.crop=[1, 2", 13, "cannot read the value"),
        ("seed", 1, "expected KEY.PATH=VALUE"),
        ("seed=true", 4, "expected an integer"),
    ],
)
def test_bad_overrides(override, line, phrase):
    with pytest.raises(SpecError) as info:
        load_pipeline(GOOD / "sf_ds_k.yaml", overrides=[override], env={})
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{GOOD / 'sf_ds_k.yaml'}:{line}:"), message
    assert f"--set {override}" in message and phrase in message, message


def test_with_seed():
    spec = load_pipeline(GOOD / "base.yaml", env={})
    other = spec.with_seed(11)
    assert other.seed == 11 and other.resolved["seed"] == 11 and other.stages == spec.stages
    assert spec.seed == 1 and spec.resolved["seed"] == 1
    with pytest.raises(SpecError, match=r"base\.yaml:4:7: --seed -1: seed must be an integer"):
        spec.with_seed(-1)
