"""Stage kinds on synthetic data: tiny runs of each kind, exact resume (in process and after kill -9),
checkpoint fallback, 2-process DDP, and config validation."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from esnet.data import KITTI2015, SceneFlow
from esnet.models import load_model, read_checkpoint
from stages import StageStopped, get_kind
from stages.config import ModelConfig
from stages.local import LocalContext

WORKER = Path(__file__).parent / "helpers" / "stage_worker.py"
ROOT = Path(__file__).resolve().parents[1]
TINY = {"batch_size": 2, "crop": [64, 128], "val": "sf:test", "runtime": {"num_workers": 0, "log_every": 1}}
TRAIN = {
    "data": "sf:train",
    "rounds": [  # 12 pairs / batch 4 = 3 iterations per epoch
        {"weights": [0.5, 0.3, 0.2, 0, 0, 0, 0], "iterations": 4, "lr_rule": {"rule": "halve_every", "every": 1}},
        {"weights": [1, 0, 0, 0, 0, 0, 0], "iterations": 3},
    ],
    **TINY,
    "batch_size": 4,
}


def context(tmp_path, sf_root, kind="train", config=TRAIN, arch="esnet", name="stage", **kw):
    cfg = get_kind(kind).Config.model_validate(config)
    datasets = {"sf": lambda split: SceneFlow(sf_root, split=split or "train")}
    return LocalContext(name, cfg, ModelConfig(arch=arch, width=0.0625), tmp_path / name, datasets, seed=7, **kw)


def weights(path):
    return read_checkpoint(path)["state_dict"]


def assert_bitwise_equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs"


def test_train_runs_rounds_validates_and_leaves_a_self_describing_checkpoint(tmp_path, sf_root):
    ctx = context(tmp_path, sf_root)
    result = get_kind("train").run(ctx)
    assert result.metrics["steps"] == 7
    assert "val_epe" in result.metrics and "val_d1_all" in result.metrics
    ckpt = torch.load(result.checkpoint, weights_only=True)
    assert (ckpt["arch"], ckpt["width"], ckpt["max_disp"]) == ("esnet", 0.0625, 192)
    # The training range that predict(scale="auto") aims for: 95 % of the training disparities (every pair of
    # this small world), by numpy's percentile over the files read here.
    train = SceneFlow(sf_root, split="train")
    truth = np.concatenate([s["disparity"][s["valid"]] for s in (train[i] for i in range(len(train)))])
    assert ckpt["reference_disparity"] == pytest.approx(np.percentile(truth, 95), abs=1e-3)
    assert load_model(result.checkpoint).reference_disparity == ckpt["reference_disparity"]  # strict load
    steps = [s for s, k, _ in ctx.metrics if k == "train/loss"]
    assert steps == list(range(1, 8))  # one point per global step, rounds continue the count
    lrs = [v for _, k, v in ctx.metrics if k == "train/lr"]
    assert lrs == pytest.approx([1e-4, 1e-4, 1e-4, 5e-5, 1e-4, 1e-4, 1e-4])  # halved in epoch 2, restarted in round 2
    assert [s for s, k, _ in ctx.metrics if k == "val/epe"] == [4, 7]  # after each round


@pytest.mark.parametrize("arch", ["fadnets", "esnet", "esnet_m"])
def test_train_with_bf16_autocast_runs_for_every_model(tmp_path, sf_root, arch):
    # `amp: bf16`: the convolutions answer in bf16 while warps and resizes stay fp32; the FMMs once refused the mix.
    ctx = context(tmp_path, sf_root, config=TRAIN | {"amp": "bf16"}, arch=arch)
    result = get_kind("train").run(ctx)
    losses = [v for _, k, v in ctx.metrics if k == "train/loss"]
    assert len(losses) == 7 and all(map(math.isfinite, losses))
    load_model(result.checkpoint)


@pytest.mark.parametrize("fast", [False, True], ids=["emulated-bf16", "native-bf16"])
def test_amp_auto_trains_what_bf16_or_off_trains_by_what_the_machine_runs_fast(tmp_path, sf_root, monkeypatch, fast):
    """`amp: auto` (the quick preset's): bf16 where the device has native bf16, fp32 where bf16 is emulated (6-8x
    slower on an AVX2 CPU); the choice is in the stage's metrics."""
    from stages import runtime

    monkeypatch.setattr(runtime, "fast_bf16", lambda device: fast)
    auto = get_kind("train").run(context(tmp_path, sf_root, config=TRAIN | {"amp": "auto"}, name="auto"))
    same = get_kind("train").run(context(tmp_path, sf_root, config=TRAIN | {"amp": "bf16" if fast else "off"}))
    assert_bitwise_equal(weights(auto.checkpoint), weights(same.checkpoint))
    assert auto.metrics["amp_bf16"] == float(fast) and "amp_bf16" not in same.metrics
    assert get_kind("train").Config.model_validate({"data": "sf:train", "preset": "quick"}).amp == "auto"


def test_interrupted_stage_resumes_to_bitwise_equal_weights(tmp_path, sf_root):
    uninterrupted = get_kind("train").run(context(tmp_path, sf_root, name="a"))
    calls = {"n": 0}

    def stop_after_five():
        calls["n"] += 1
        return calls["n"] == 5

    ctx = context(tmp_path, sf_root, name="b", stop=stop_after_five)
    with pytest.raises(StageStopped):
        get_kind("train").run(ctx)
    resumed_ctx = context(tmp_path, sf_root, name="b")
    resumed = get_kind("train").run(resumed_ctx)
    assert_bitwise_equal(weights(uninterrupted.checkpoint), weights(resumed.checkpoint))
    assert [s for s, k, _ in resumed_ctx.metrics if k == "train/loss"] == [6, 7]  # nothing before the checkpoint


@pytest.mark.slow
def test_kill_9_mid_stage_then_resume_gives_bitwise_equal_weights(tmp_path, sf_root):
    config = {**TRAIN, "runtime": {**TRAIN["runtime"], "checkpoint_every": 2}}
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def run(work, wait_for_checkpoint=None):
        cmd = [sys.executable, str(WORKER), str(work), str(sf_root), "train", json.dumps(config)]
        if wait_for_checkpoint is None:
            return subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 120
        target = work / "checkpoints" / f"state-{wait_for_checkpoint:010d}.ckpt"
        while not target.exists():
            assert proc.poll() is None and time.time() < deadline, "worker ended before its checkpoint"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        return None

    run(tmp_path / "full")
    run(tmp_path / "killed", wait_for_checkpoint=4)
    assert not (tmp_path / "killed" / "final.pt").exists()
    out = run(tmp_path / "killed")
    assert_bitwise_equal(weights(tmp_path / "full" / "final.pt"), weights(tmp_path / "killed" / "final.pt"))
    assert json.loads(out.stdout.strip().splitlines()[-1])["losses"]  # it resumed and trained the rest


def test_damaged_newest_checkpoint_falls_back_to_the_previous_with_a_warning(tmp_path, sf_root):
    config = {**TRAIN, "runtime": {**TRAIN["runtime"], "checkpoint_every": 1}}
    reference = get_kind("train").run(context(tmp_path, sf_root, config=config, name="ref"))
    calls = {"n": 0}

    def stop_at(n):
        def stop():
            calls["n"] += 1
            return calls["n"] == n

        return stop

    ctx = context(tmp_path, sf_root, config=config, name="x", stop=stop_at(5))
    with pytest.raises(StageStopped):
        get_kind("train").run(ctx)
    store = ctx.checkpoints
    assert store.steps() == [4, 5]
    newest = store.path(5)
    data = bytearray(newest.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped bit pattern in the middle
    newest.write_bytes(bytes(data))
    resumed = context(tmp_path, sf_root, config=config, name="x")
    result = get_kind("train").run(resumed)
    assert any("state-0000000005.ckpt is damaged" in w and "falling back to step 4" in w for w in resumed.warnings)
    assert_bitwise_equal(weights(reference.checkpoint), weights(result.checkpoint))


def test_every_checkpoint_damaged_refuses_to_restart_from_scratch(tmp_path, sf_root):
    ctx = context(tmp_path, sf_root, stop=lambda: True)
    with pytest.raises(StageStopped):
        get_kind("train").run(ctx)
    for step in ctx.checkpoints.steps():
        ctx.checkpoints.path(step).write_bytes(b"garbage")
    with pytest.raises(Exception, match="refusing to restart the stage from scratch"):
        get_kind("train").run(context(tmp_path, sf_root))


def test_pretrain_needs_no_ground_truth_and_hands_weights_downstream(tmp_path, sf_root):
    config = {"data": "sf:train", "iterations": 3, **TINY}
    pre = get_kind("pretrain").run(context(tmp_path, sf_root, "pretrain", config, name="pre"))
    assert pre.metrics["steps"] == 3 and "val_epe" in pre.metrics
    cfg = {**TRAIN, "rounds": [{"weights": [1, 0, 0, 0, 0, 0, 0], "iterations": 1}]}
    sup = get_kind("train").run(context(tmp_path, sf_root, config=cfg, name="sup", upstream=pre.checkpoint))
    before, after = weights(pre.checkpoint), weights(sup.checkpoint)
    # One Adam step moves each weight by about lr = 1e-4: the stage started from the upstream weights.
    name = "encoder.conv3.conv1.weight"
    assert 0 < (after[name] - before[name]).abs().max() < 5e-4


def test_upstream_of_another_architecture_is_refused(tmp_path, sf_root):
    config = {"data": "sf:train", "iterations": 1, **TINY}
    pre = get_kind("pretrain").run(context(tmp_path, sf_root, "pretrain", config, arch="fadnets", name="pre"))
    with pytest.raises(ValueError, match="holds fadnets.*trains esnet"):
        get_kind("train").run(context(tmp_path, sf_root, upstream=pre.checkpoint))


def test_evaluate_esnet_m_scores_metrics_mask_quality_and_writes_pictures(tmp_path, sf_root):
    config = {"data": "sf:test", "visualize": 2}
    ctx = context(tmp_path, sf_root, "evaluate", config, arch="esnet_m", name="eval")
    result = get_kind("evaluate").run(ctx)
    assert {"epe", "d1_all", "bad3", "mask_auc"} <= result.metrics.keys()
    assert len(result.artifacts) == 2 and all(p.suffix == ".png" and p.stat().st_size > 0 for p in result.artifacts)


def test_evaluate_kitti_reports_foreground_and_background_d1(tmp_path, kitti_root):
    cfg = get_kind("evaluate").Config.model_validate({"data": "k:val", "visualize": 0})
    ctx = LocalContext(
        "eval", cfg, ModelConfig(arch="esnet", width=0.0625), tmp_path, {"k": lambda s: KITTI2015(kitti_root, s)}
    )
    metrics = get_kind("evaluate").run(ctx).metrics
    assert {"d1_all", "d1_fg", "d1_bg"} <= metrics.keys()


def test_benchmark_reports_time_flops_memory(tmp_path, sf_root):
    config = {"size": [1, 3, 64, 128], "repeats": 2, "warmup": 1}
    result = get_kind("benchmark").run(context(tmp_path, sf_root, "benchmark", config, name="bench"))
    assert result.metrics["bench_ms"] > 0 and result.metrics["bench_gflops"] > 0
    assert result.metrics["bench_peak_mib"] > 0


@pytest.mark.slow
def test_two_process_gloo_ddp_trains_and_its_checkpoint_loads(tmp_path, sf_root):
    config = {
        "data": "sf:train",
        "rounds": [{"weights": [1, 0.5, 0.25, 0, 0, 0, 0], "iterations": 12}],
        "batch_size": 4,
        "crop": [64, 128],
        "runtime": {"num_workers": 0, "log_every": 1, "checkpoint_every": 4},
    }
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += [str(WORKER), str(tmp_path / "ddp"), str(sf_root), "train", json.dumps(config), "--width", "0.125"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    losses = json.loads(out.stdout.strip().splitlines()[-1])["losses"]
    assert len(losses) == 12
    assert sum(losses[-4:]) < sum(losses[:4])  # the loss falls
    load_model(tmp_path / "ddp" / "final.pt")


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"data": "sf", "preset": "imagenet"}, "preset"),
        ({"data": "sf", "rounds": [{"weights": [1, 0, 0], "epochs": 1}]}, "rounds.0.weights"),
        ({"data": "sf", "rounds": [{"weights": [1, 0, 0, 0, 0, 0, 0], "epochs": 0}]}, "rounds.0.epochs"),
        ({"data": "sf", "preset": "kitti", "crop": [100, 200]}, "crop"),
        ({"data": "sf", "preset": "kitti", "bach_size": 2}, "bach_size"),
        ({"data": "sf"}, "preset"),
    ],
)
def test_bad_config_is_rejected_naming_the_field(config, field):
    with pytest.raises(ValidationError) as err:
        get_kind("train").Config.model_validate(config)
    assert field in str(err.value)


def test_finetune_defaults_to_the_kitti_preset():
    cfg = get_kind("finetune").Config.model_validate({"data": "k:train"})
    rounds = cfg.resolved_rounds()
    assert [r.epochs for r in rounds] == [1200, 1200, 1200] and cfg.resolved_lr() == 1e-5
    assert rounds[0].lr_rule.factor_at(599) == 1.0 and rounds[0].lr_rule.factor_at(600) == pytest.approx(0.1)


def test_train_refuses_data_without_ground_truth(tmp_path, kitti_root):
    cfg = get_kind("train").Config.model_validate({"data": "k:test", "preset": "kitti", "batch_size": 1})
    ctx = LocalContext("t", cfg, ModelConfig(width=0.0625), tmp_path, {"k": lambda s: KITTI2015(kitti_root, s)})
    with pytest.raises(ValueError, match="data: k:test has no ground truth"):
        get_kind("train").run(ctx)


def test_proxy_labels_come_from_the_images_alone_and_pretrain_learns_them(tmp_path, sf_root):
    from esnet.classical import SGBMParams, fill_holes, sgbm_matches
    from stages.batches import WithProxies

    raw = SceneFlow(sf_root, split="train")
    sample = WithProxies(raw, SGBMParams(num_disparities=64))[3]
    assert not {"disparity", "valid", "occlusion"} & sample.keys()  # the stage cannot read the ground truth
    proxy, valid = sgbm_matches(raw[3]["left"], raw[3]["right"], num_disparities=64)
    np.testing.assert_array_equal(sample["proxy"], proxy)
    np.testing.assert_array_equal(sample["proxy_valid"], valid)
    truth, dense = raw[3], fill_holes(proxy, ~valid)  # dense: what `method: sgbm` scores
    err = np.abs(proxy - truth["disparity"])
    kept_err = err[valid & truth["valid"]].mean()
    dense_err = np.abs(dense - truth["disparity"])[truth["valid"]].mean()
    assert 0.3 < valid.mean() < 1 and kept_err < 0.7 * dense_err  # the kept matches are the confident ones

    # The proxy term alone (no photometric loss), from scratch: the network fits SGBM's matches.
    config = {"data": "sf:train", "iterations": 40, "lr": 2e-3, "proxy_loss": 1.0,
              "proxy_sgbm": {"num_disparities": 64}, "loss": {"lambda_pe": 0, "lambda_sm": 0},
              **TINY, "batch_size": 4, "crop": [128, 256]}  # fmt: skip
    ctx = context(tmp_path, sf_root, "pretrain", config, name="proxy")
    result = get_kind("pretrain").run(ctx)
    curve = [v for _, k, v in ctx.metrics if k == "train/proxy_sl1"]
    assert len(curve) == 40 and np.mean(curve[-5:]) < 0.75 * np.mean(curve[:5])  # 0.66 on the reference machine
    # The range it trained on, for `scale: auto`: the 95th percentile of the matches it was fitted to (all pairs).
    matches = [sgbm_matches(s["left"], s["right"], num_disparities=64) for s in (raw[i] for i in range(len(raw)))]
    seen = np.percentile(np.concatenate([d[v] for d, v in matches]), 95)
    assert read_checkpoint(result.checkpoint)["reference_disparity"] == pytest.approx(seen, abs=1e-3)


def test_proxy_labels_are_computed_once_per_pair_within_their_budget(monkeypatch, sf_root):
    import stages.batches as batches
    from esnet.classical import SGBMParams

    calls = []
    real = batches.sgbm_matches
    monkeypatch.setattr(batches, "sgbm_matches", lambda *a, **k: calls.append(1) or real(*a, **k))
    raw, params = SceneFlow(sf_root, split="train"), SGBMParams(num_disparities=64)
    kept = batches.WithProxies(raw, params)
    first, again = kept[2], kept[2]
    assert len(calls) == 1  # a loader worker reuses them epoch after epoch
    np.testing.assert_array_equal(first["proxy"], again["proxy"])
    none_kept = batches.WithProxies(raw, params, keep_mb=0)
    none_kept[2], none_kept[2]
    assert len(calls) == 3
    np.testing.assert_array_equal(none_kept[2]["proxy_valid"], first["proxy_valid"])


def test_pretrain_keys_hold_the_proxy_only_when_it_is_on():
    base = {"data": "k:train", "iterations": 10}
    off = get_kind("pretrain").Config.model_validate(base).key_fields()
    on = get_kind("pretrain").Config.model_validate({**base, "proxy_loss": 0.5}).key_fields()
    assert "proxy_loss" not in off and "proxy_sgbm" not in off  # photometric stages keep their keys
    assert on["proxy_loss"] == 0.5 and on["proxy_sgbm"]["num_disparities"] == 128
    assert on["range"] == "proxies" and "range" not in off  # its checkpoint records the proxies' range
