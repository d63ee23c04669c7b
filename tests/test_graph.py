"""Stage graph: stable order, cycle and edge errors, content-addressed stage keys."""

from __future__ import annotations

from pathlib import Path

import pytest

from orchestrator.graph import plan_identity, stage_keys, synthetic_identity, topological_order
from orchestrator.spec import SpecError, load_pipeline

GOOD = Path(__file__).parent / "data" / "good"
VERSION = "0.1.0"


def _write(tmp_path: Path, text: str, name: str = "p.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _keys(name: str, overrides=(), identity=plan_identity, version: str = VERSION) -> dict:
    return stage_keys(load_pipeline(GOOD / name, overrides=overrides, env={}), identity, version)


def test_order_is_stable_yaml_order_where_dependencies_allow(tmp_path):
    path = _write(
        tmp_path,
        "name: o\ndatasets:\n  k: {kind: kitti2015, synthetic: {pairs: 4}}\nstages:\n"
        "  ev: {kind: evaluate, from: ft, data: k:val}\n"
        "  bench: {kind: benchmark}\n"
        "  ft: {kind: finetune, from: pre, data: k:train}\n"
        "  pre: {kind: pretrain, data: k:train}\n"
        "  other: {kind: train, data: k:train, preset: kitti}\n",
    )
    spec = load_pipeline(path, env={})
    assert topological_order(spec) == ["bench", "pre", "ft", "ev", "other"]
    assert spec.schedule == "K"  # the last training stage in order is `other`, trained from scratch


def test_order_of_full_pipeline():
    spec = load_pipeline(GOOD / "sf_ds_k.yaml", env={})
    assert topological_order(spec) == ["sf_pre", "sf", "ds", "k", "k_eval", "bench"]


def test_cycle_points_at_a_from_line(tmp_path):
    path = _write(
        tmp_path,
        "name: c\nstages:\n"
        "  x: {kind: benchmark}\n"
        "  b:\n    kind: pretrain\n    from: c\n    data: k\n"
        "  a:\n    kind: train\n    from: b\n    data: k\n    preset: kitti\n"
        "  c:\n    kind: train\n    from: a\n    data: k\n    preset: kitti\n"
        "datasets:\n  k: {kind: kitti2015, synthetic: {pairs: 4}}\n",
    )
    with pytest.raises(SpecError) as info:
        load_pipeline(path, env={})
    assert str(info.value) == (
        f"{path}:6:11: cycle: b -> c -> a -> b (read 'a -> b' as 'a starts from b'; remove one of these `from:`)"
    )


def test_self_cycle(tmp_path):
    path = _write(tmp_path, "name: s\nstages:\n  b: {kind: benchmark, from: b}\n")
    with pytest.raises(SpecError, match=r"p\.yaml:3:30: cycle: b -> b"):
        load_pipeline(path, env={})


def test_edge_errors(tmp_path):
    path = _write(tmp_path, "name: e\nstages:\n  only: {kind: benchmark, from: nothing}\n")
    with pytest.raises(SpecError, match=r"p\.yaml:3:33: stage 'only' starts from unknown stage 'nothing'"):
        load_pipeline(path, env={})
    path = _write(tmp_path, "name: e\nstages:\n  b1: {kind: benchmark}\n  b2: {kind: benchmark, from: b1}\n")
    with pytest.raises(SpecError, match=r"4:31: .*'b1', a benchmark stage that produces no weights \(remove"):
        load_pipeline(path, env={})


# ------------------------------------------------------------------------------------------------ keys
def test_keys_are_16_hex_and_deterministic():
    keys = _keys("sf_ds_k.yaml")
    assert set(keys) == {"sf_pre", "sf", "ds", "k", "k_eval", "bench"}
    assert all(len(k) == 16 and int(k, 16) >= 0 for k in keys.values())
    assert len(set(keys.values())) == len(keys)
    assert keys == _keys("sf_ds_k.yaml")


def test_shared_prefix_shares_keys_across_names():
    a, b = _keys("prefix_a.yaml"), _keys("prefix_b.yaml")
    # Other pipeline/stage/dataset names, experiment, runtime, explicit defaults: the same computations.
    assert (a["sf_pre"], a["sf"], a["ds"]) == (b["unsupervised"], b["supervised"], b["driving_stage"])
    assert a["k"] != b["kitti_stage"]  # iterations_per_round differs


@pytest.mark.parametrize(
    "override",
    [
        "runtime.num_workers=7",
        "runtime.log_every=1",
        "runtime.checkpoint_every=5",
        "stages.sf.runtime.num_workers=3",
        "stages.sf.runtime.device=cpu",
        "name=renamed",
        "experiment=elsewhere",
        "schedule=label",
    ],
)
def test_keys_ignore_runtime_and_names(override):
    assert _keys("prefix_a.yaml", [override]) == _keys("prefix_a.yaml")


@pytest.mark.parametrize(
    ("override", "first_changed"),
    [
        ("stages.sf_pre.batch_size=4", "sf_pre"),
        ("stages.sf.lr=0.001", "sf"),
        ("stages.ds.crop=[128, 128]", "ds"),
        ("stages.k.jitter=0.1", "k"),
        ("stages.k_eval.max_pairs=2", "k_eval"),
        ("stages.sf.val=sf:train", "sf"),
        ("model.width=0.5", "sf_pre"),
        ("model.arch=esnet", "sf_pre"),
        ("seed=6", "sf_pre"),
        ("datasets.ds.synthetic.seed=9", "ds"),
        ("datasets.ds.resolution=full", "ds"),
        ("datasets.k.synthetic.pairs=11", "k"),
        ("stages.sf.from=null", "sf"),
        ("stages.ds.kind=finetune", "ds"),
    ],
)
def test_keys_change_with_results(override, first_changed):
    base, changed = _keys("prefix_a.yaml"), _keys("prefix_a.yaml", [override])
    order = list(base)
    cut = order.index(first_changed)
    for name in order[:cut]:
        assert base[name] == changed[name], name
    for name in order[cut:]:  # a changed stage changes everything downstream (a chain here)
        assert base[name] != changed[name], name


def test_mask_balance_moves_only_the_keys_of_a_network_with_a_mask():
    # sf_ds_k.yaml's sf stage is supervised with explicit rounds: it takes the option as a preset stage would.
    on = ["stages.sf.mask_loss=1.5", "stages.sf.mask_balance=true"]
    off = ["stages.sf.mask_loss=1.5"]
    for arch, moves in (("esnet", False), ("fadnets", False), ("esnet_m", True)):
        a = _keys("sf_ds_k.yaml", [f"model.arch={arch}", *off])
        b = _keys("sf_ds_k.yaml", [f"model.arch={arch}", *on])
        assert (a["sf"] != b["sf"]) is moves, arch
        assert a["sf_pre"] == b["sf_pre"]
    assert _keys("sf_ds_k.yaml", ["stages.sf.mask_balance=false"]) == _keys("sf_ds_k.yaml")


def test_key_changes_with_version_and_identity():
    base = _keys("prefix_a.yaml")
    other = _keys("prefix_a.yaml", version="0.2.0")
    assert all(base[n] != other[n] for n in base)

    def identity(dataset, split):
        ident = plan_identity(dataset, split)
        return ident + "x" if dataset.kind == "kitti2015" else ident

    moved = _keys("prefix_a.yaml", identity=identity)
    assert [n for n in base if base[n] != moved[n]] == ["k", "k_eval"]


def test_unknown_identity_propagates_none():
    calls = []

    def identity(dataset, split):
        calls.append((dataset.name, split))
        return None if dataset.kind == "drivingstereo" else plan_identity(dataset, split)

    keys = _keys("prefix_a.yaml", identity=identity)
    assert keys["sf_pre"] is not None and keys["sf"] is not None
    assert keys["ds"] is None and keys["k"] is None and keys["k_eval"] is None
    # Splits are normalised: `data: sf` reads the default `train`.
    assert ("sf", "train") in calls and ("sf", "test") in calls and ("ds", "train") in calls
    assert not any(name == "k" for name, _ in calls)  # downstream of an unknown key: nothing to ask


def test_real_data_keys_unknown_at_plan_time(tmp_path):
    path = _write(
        tmp_path,
        "name: r\ndatasets:\n  k: {kind: kitti2015, root: /nowhere}\nstages:\n"
        "  b: {kind: benchmark}\n  t: {kind: train, data: k, preset: kitti}\n"
        "  e: {kind: evaluate, from: t, data: k:val}\n",
    )
    keys = stage_keys(load_pipeline(path, env={}), plan_identity, VERSION)
    assert keys["b"] is not None and keys["t"] is None and keys["e"] is None


def test_synthetic_identity():
    spec = load_pipeline(GOOD / "prefix_a.yaml", env={})
    other = load_pipeline(GOOD / "prefix_b.yaml", env={})
    assert synthetic_identity(spec.datasets["sf"]) == synthetic_identity(other.datasets["scene"])
    assert synthetic_identity(spec.datasets["sf"]) != synthetic_identity(spec.datasets["ds"])
    changed = load_pipeline(GOOD / "prefix_a.yaml", overrides=["datasets.sf.synthetic.size=[64, 32]"], env={})
    assert synthetic_identity(changed.datasets["sf"]) != synthetic_identity(spec.datasets["sf"])
    assert len(synthetic_identity(spec.datasets["k"])) == 16
    real = load_pipeline(GOOD / "prefix_a.yaml", overrides=["datasets.sf.synthetic=null", "datasets.sf.root=/d"])
    with pytest.raises(ValueError, match="not synthetic"):
        synthetic_identity(real.datasets["sf"])
