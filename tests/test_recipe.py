"""The small-budget recipe's pieces: iteration LR rules, the optimiser options, gradient clipping, the learning
curve (`runtime.val_every`), and exact resume with all of them on."""

import math

import numpy as np
import pytest
import torch

from esnet.data.synthetic import make_pair
from esnet.losses import mask_loss, occlusion_from_disparity
from esnet.models import read_checkpoint
from stages import StageStopped, get_kind
from stages.config import LRRule, Round
from tests.test_stages import TINY, assert_bitwise_equal, context


def test_cosine_warms_up_linearly_then_follows_a_half_cosine_to_its_floor():
    rule = LRRule(rule="cosine", warmup=0.1, final=0.1)
    total = 100
    f = [rule.factor_at(0, i, total) for i in range(total)]
    assert f[:10] == pytest.approx([(i + 1) / 10 for i in range(10)])  # hand-computed warm-up
    for i in range(10, total):
        p = (i - 10) / 90
        assert f[i] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * p)))
    assert max(f) == pytest.approx(1.0) and f[-1] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 89 / 90)))


def test_onecycle_falls_in_a_straight_line_after_the_warm_up():
    rule = LRRule(rule="onecycle", warmup=0.2, final=0.0)
    assert [rule.factor_at(0, i, 10) for i in range(10)] == pytest.approx(
        [0.5, 1.0, 1.0, 0.875, 0.75, 0.625, 0.5, 0.375, 0.25, 0.125]
    )


def test_epoch_rules_ignore_the_iteration():
    assert LRRule(rule="halve_every", every=2).factor_at(5, 123, 1000) == 0.25
    assert LRRule().factor_at(3, 7, 10) == 1.0


RECIPE = {
    "data": "sf:train",
    "rounds": [
        {"weights": [0.6, 0.3, 0.1, 0, 0, 0, 0], "iterations": 6, "lr_rule": {"rule": "cosine", "warmup": 0.34}}
    ],
    **TINY,
    "batch_size": 4,
    "optimizer": "adamw",
    "weight_decay": 0.01,
    "amsgrad": False,
    "clip_grad_norm": 0.5,
    "lr": 1e-3,
}


def test_recipe_options_reach_the_optimiser_and_the_logged_lr(tmp_path, sf_root):
    ctx = context(tmp_path, sf_root, config=RECIPE)
    get_kind("train").run(ctx)
    lrs = [v for _, k, v in ctx.metrics if k == "train/lr"]
    rule = LRRule(rule="cosine", warmup=0.34)
    assert lrs == pytest.approx([1e-3 * rule.factor_at(0, i, 6) for i in range(6)])
    state = ctx.load_checkpoint()["optimizer"]
    group = state["param_groups"][0]
    assert group["weight_decay"] == 0.01 and group["amsgrad"] is False
    assert "max_exp_avg_sq" not in next(iter(state["state"].values()))


def _grad_norms_at_step(monkeypatch) -> list[float]:
    seen = []
    step = torch.optim.AdamW.step

    def recording(self, *args, **kwargs):
        grads = [p.grad for g in self.param_groups for p in g["params"] if p.grad is not None]
        seen.append(float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(x) for x in grads]))))
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.AdamW, "step", recording)
    return seen


def test_clipping_bounds_the_gradient_norm_the_optimiser_sees(tmp_path, sf_root, monkeypatch):
    free = _grad_norms_at_step(monkeypatch)
    get_kind("train").run(context(tmp_path, sf_root, config={**RECIPE, "clip_grad_norm": None}, name="free"))
    bound = min(free) / 2
    monkeypatch.undo()
    clipped = _grad_norms_at_step(monkeypatch)
    get_kind("train").run(context(tmp_path, sf_root, config={**RECIPE, "clip_grad_norm": bound}, name="clipped"))
    assert len(clipped) == len(free) == 6
    assert max(clipped) <= bound * (1 + 1e-5) and min(free) > bound


def test_val_every_logs_a_learning_curve_and_changes_no_weight(tmp_path, sf_root):
    curve = context(tmp_path, sf_root, config={**RECIPE, "runtime": {**TINY["runtime"], "val_every": 2}}, name="c")
    plain = context(tmp_path, sf_root, config=RECIPE, name="p")
    get_kind("train").run(curve)
    get_kind("train").run(plain)
    steps = [s for s, k, _ in curve.metrics if k == "val/epe"]
    assert steps == [2, 4, 6]
    secs = [v for _, k, v in curve.metrics if k == "val/seconds"]
    assert secs == sorted(secs) and secs[0] > 0
    assert [s for s, k, _ in plain.metrics if k == "val/epe"] == [6]
    assert_bitwise_equal(
        read_checkpoint(tmp_path / "c" / "final.pt")["state_dict"],
        read_checkpoint(tmp_path / "p" / "final.pt")["state_dict"],
    )


def test_occlusion_from_disparity_by_hand():
    d = torch.ones(1, 1, 1, 24)
    d[..., 10:16] = 5.0  # a 6-px object at 5 px in front of a background at 1 px
    occ = occlusion_from_disparity(d)[0, 0, 0].tolist()
    # x = 0 leaves the image; background x lands at x - 1, the object covers right columns 5..10 (+1 px of splat
    # footprint), so background pixels x = 6..11 are hidden: x = 6..9 on screen (10, 11 are the object itself).
    assert [i for i, o in enumerate(occ) if o] == [0, 6, 7, 8, 9]


def test_occlusion_from_disparity_agrees_with_the_renderers_analytic_occlusion():
    agree, iou = [], []
    for i in range(6):
        p = make_pair("sceneflow", seed=4, index=i, size=(256, 128))
        occ = occlusion_from_disparity(torch.from_numpy(p["disparity"])[None, None])[0, 0].numpy()
        truth = p["occlusion"]
        agree.append((occ == truth).mean())
        iou.append((occ & truth).sum() / max(1, (occ | truth).sum()))
    assert min(agree) > 0.96 and sum(iou) / len(iou) > 0.85


def test_mask_loss_rewards_the_true_visibility():
    occluded = torch.zeros(2, 1, 32, 64, dtype=torch.bool)
    occluded[..., 10:20] = True
    visible = (~occluded).float()
    logits = [torch.nn.functional.adaptive_avg_pool2d(visible, (32 // 2**s, 64 // 2**s)) * 20 - 10 for s in range(3)]
    good = mask_loss(logits, occluded)
    bad = mask_loss([-x for x in logits], occluded)
    flat = mask_loss([torch.zeros_like(x) for x in logits], occluded)
    assert good < 0.05 < flat < bad
    assert flat == pytest.approx(math.log(2), rel=1e-5)


def test_balanced_mask_loss_is_the_mean_of_the_two_classes_means():
    occluded = torch.zeros(1, 1, 32, 64, dtype=torch.bool)
    occluded[..., 8:16] = True  # one eighth, whole 2x2 and 4x4 cells: the pooled targets stay hard
    g = torch.Generator().manual_seed(0)
    logits = [torch.randn(1, 1, 32 // 2**s, 64 // 2**s, generator=g) for s in range(3)]
    by_hand = []
    for x in logits:
        occ = torch.nn.functional.adaptive_avg_pool2d(occluded.float(), x.shape[-2:]) > 0.5
        bce_vis = torch.nn.functional.softplus(-x)  # -log(sigmoid(x)): the target is "visible"
        bce_occ = torch.nn.functional.softplus(x)
        by_hand.append(0.5 * bce_vis[~occ].mean() + 0.5 * bce_occ[occ].mean())
    assert mask_loss(logits, occluded, balance=True) == pytest.approx(float(sum(by_hand) / 3), rel=1e-5)
    # "Everything visible" is cheap unbalanced (the occluded eighth is outvoted) and dear balanced.
    blind = [torch.full_like(x, 4.0) for x in logits]
    assert mask_loss(blind, occluded) < 0.6 < 2.0 < mask_loss(blind, occluded, balance=True)


def test_esnet_m_trains_its_mask_when_asked(tmp_path, sf_root):
    ctx = context(tmp_path, sf_root, config={**RECIPE, "mask_loss": 0.5}, arch="esnet_m")
    get_kind("train").run(ctx)
    assert [k for _, k, _ in ctx.metrics if k == "train/mask_bce"]


def test_bn_recalibration_averages_the_plans_batches_and_changes_no_learned_weight(tmp_path, sf_root):
    from esnet.data import TrainTransform
    from esnet.models import load_model
    from stages.batches import Augmented, Plan, loader

    plain = context(tmp_path, sf_root, config=RECIPE, name="plain")
    calib = context(tmp_path, sf_root, config={**RECIPE, "bn_recalibrate": 3}, name="calib")
    get_kind("train").run(plain)
    get_kind("train").run(calib)
    a = read_checkpoint(tmp_path / "plain" / "final.pt")["state_dict"]
    b = read_checkpoint(tmp_path / "calib" / "final.pt")["state_dict"]
    learned = [k for k in a if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert all(torch.equal(a[k], b[k]) for k in learned)
    # Independent reference: the same 3 batches through the plain network, the first BatchNorm's input averaged
    # per channel over each batch, then over the batches (a cumulative average of batch means).
    model = load_model(tmp_path / "plain" / "final.pt")
    bn = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    means = []
    bn.register_forward_hook(lambda m, inp, out: means.append(inp[0].float().mean((0, 2, 3))))
    cfg = calib.config
    tf = TrainTransform(cfg.crop, cfg.jitter, style=cfg.jitter_style, lighting=cfg.lighting, crop_top=cfg.crop_top)
    data = Augmented(calib.dataset(cfg.data), tf)
    model.per_view_norm = cfg.view_batchnorm == "per_view"  # as the trainer sets it
    model.train()
    with torch.no_grad():
        for batch in loader(data, Plan(7, 1, len(data), cfg.batch_size, 3), 0, 0):
            model(batch["left"], batch["right"])
    name = next(k for k in b if k.endswith("running_mean"))
    assert len(means) == 3 * (2 if model.per_view_norm else 1)  # per view: one call per view and batch
    assert torch.allclose(b[name], torch.stack(means).mean(0), atol=1e-5)
    assert not torch.allclose(a[name], b[name])


A, B, C, D = ([float(i == j) for j in range(7)] for i in range(4))  # pr0 alone, pr1 alone, ...


def test_phased_weights_take_equal_turns_over_the_round():
    rnd = Round(weights=[A, B, C, D], iterations=10)
    assert [rnd.weights_at(i, 10) for i in range(10)] == [A, A, A, B, B, C, C, C, D, D]  # i * 4 // 10, by hand
    assert [Round(weights=A, iterations=3).weights_at(i, 3) for i in range(3)] == [A, A, A]
    with pytest.raises(ValueError, match="expected 7 weights"):
        Round(weights=[A, [1.0] * 6], iterations=4)
    with pytest.raises(ValueError, match="phase 1: at least one weight"):
        Round(weights=[A, [0.0] * 7], iterations=4)


@pytest.mark.parametrize(
    ("weights", "message"),
    [
        ([A, [1, 0]], "phase 1: expected 7 weights (pr0..pr6), got 2"),
        ([1, 0, 0, 0, 0, 0, "x"], "weight 6 (pr6) must be a number >= 0, got 'x'"),
        ([A, [1, 0, 0, -1, 0, 0, 0]], "phase 1: weight 3 (pr3) must be a number >= 0, got -1"),
        ([A, 3], "give one list of 7 weights, or a list of such lists (phases), not a mix"),
    ],
)
def test_bad_weights_name_the_phase_and_the_weight_at_the_field_itself(weights, message):
    from pydantic import ValidationError

    from stages.kinds_config import TrainConfig

    with pytest.raises(ValidationError) as err:
        TrainConfig.model_validate({"data": "sf:train", "rounds": [{"weights": weights, "iterations": 4}]})
    (only,) = err.value.errors()
    assert only["loc"] == ("rounds", 0, "weights") and only["msg"] == f"Value error, {message}"


PHASED = {**RECIPE, "rounds": [{**RECIPE["rounds"][0], "weights": [A, D]}]}


def test_a_stage_with_phases_weighs_its_loss_by_the_phase_and_resumes_across_the_turn(tmp_path, sf_root, monkeypatch):
    import stages.kinds

    seen, real = [], stages.kinds.supervised_loss

    def recording(*args, weights, **kwargs):
        seen.append(weights)
        return real(*args, weights=weights, **kwargs)

    monkeypatch.setattr(stages.kinds, "supervised_loss", recording)
    whole = get_kind("train").run(context(tmp_path, sf_root, config=PHASED, name="whole"))
    assert seen == [A, A, A, D, D, D]  # 6 iterations, 2 phases
    calls = {"n": 0}

    def stop_after_two():  # inside the first phase: the resumed run must find the turn by itself
        calls["n"] += 1
        return calls["n"] == 2

    seen.clear()
    with pytest.raises(StageStopped):
        get_kind("train").run(context(tmp_path, sf_root, config=PHASED, name="cut", stop=stop_after_two))
    resumed = get_kind("train").run(context(tmp_path, sf_root, config=PHASED, name="cut"))
    assert seen == [A, A, A, D, D, D]  # a stop checkpoints where it stops: nothing redone, nothing skipped
    assert_bitwise_equal(
        read_checkpoint(whole.checkpoint)["state_dict"], read_checkpoint(resumed.checkpoint)["state_dict"]
    )


def test_the_logged_terms_average_over_the_iterations_that_had_them():
    from stages.training import _Meter

    meter = _Meter()
    meter.add({"loss": 1.0, "sl1_s1": 2.0})  # a phase that weighs pr1
    meter.add({"loss": 3.0})  # the next phase: pr0 alone
    meter.add({})  # a batch whose samples were all skipped
    out = meter.flush()
    assert out["loss"] == 2.0 and out["sl1_s1"] == 2.0 and out["it_per_s"] > 0  # by hand: (1+3)/2, 2/1
    assert meter.flush() == {}


def test_quick_preset_brings_its_field_defaults_and_a_stages_own_values_win():
    from stages.kinds_config import FinetuneConfig, TrainConfig
    from stages.schedule import PRESET_FIELDS, QUICK_ITERATIONS, ROUND_WEIGHTS

    quick = TrainConfig.model_validate({"data": "sf:train", "preset": "quick"})
    for field, value in PRESET_FIELDS["quick"].items():
        assert getattr(quick, field) == (tuple(value) if isinstance(value, list) else value)
    (only,) = quick.resolved_rounds()
    assert only.iterations == QUICK_ITERATIONS and only.lr_rule.rule == "cosine" and quick.resolved_lr() == 1e-3
    assert only.weights == ROUND_WEIGHTS  # the paper's four rounds of weights, in turn, in one run
    mine = TrainConfig.model_validate({"data": "sf:train", "preset": "quick", "jitter": 0.3, "iterations_per_round": 9})
    assert mine.jitter == 0.3 and mine.resolved_rounds()[0].iterations == 9 and mine.amp == "auto"
    # The paper presets bring nothing: their fields keep the authors' defaults.
    paper = TrainConfig.model_validate({"data": "sf:train", "preset": "sceneflow"})
    assert (paper.optimizer, paper.amsgrad, paper.jitter, paper.amp, paper.bn_recalibrate) == (
        "adam",
        True,
        0.4,
        "off",
        0,
    )
    tune = FinetuneConfig.model_validate({"data": "k:train", "preset": "quick"})
    assert tune.amp == "auto" and tune.mask_loss == 1.5  # the quick fields, and a fine-tune's crops on top
    assert (tune.batch_size, tune.crop, quick.batch_size, quick.crop) == (4, (128, 256), 8, (64, 256))
    own = FinetuneConfig.model_validate({"data": "k:train", "preset": "quick", "batch_size": 8, "crop": [64, 256]})
    assert (own.batch_size, own.crop) == (8, (64, 256)) and own.key_fields() != tune.key_fields()
    # The resolved values enter the key: a different jitter is a different stage.
    assert quick.key_fields() != mine.key_fields() and quick.key_fields()["jitter"] == 0.0


def test_a_change_inside_a_preset_moves_the_keys_of_its_stages(monkeypatch):
    import stages.schedule
    from stages.kinds_config import TrainConfig
    from stages.schedule import ROUND_WEIGHTS

    quick = {"data": "sf:train", "preset": "quick"}
    now = TrainConfig.model_validate(quick).key_fields()
    assert now["schedule"]["rounds"][0]["weights"] == ROUND_WEIGHTS and now["schedule"]["lr"] == 1e-3
    monkeypatch.setattr(stages.schedule, "QUICK_WEIGHTS", ROUND_WEIGHTS[0])  # the preset of sessions 5-9
    before = TrainConfig.model_validate(quick).key_fields()
    assert before != now and before["schedule"]["rounds"][0]["weights"] == ROUND_WEIGHTS[0]
    explicit = {"data": "sf:train", "rounds": [{"weights": ROUND_WEIGHTS[0], "iterations": 5}]}
    assert "schedule" not in TrainConfig.model_validate(explicit).key_fields()  # its rounds are in the key already


def test_a_value_a_preset_gives_anyway_keeps_the_key_of_leaving_it_out():
    from stages.kinds_config import FinetuneConfig, TrainConfig
    from stages.schedule import QUICK_ITERATIONS, preset_lr

    for cls, preset in ((TrainConfig, "quick"), (FinetuneConfig, "kitti")):
        plain = {"data": "k:train", "preset": preset}
        key = cls.model_validate(plain).key_fields()
        assert cls.model_validate({**plain, "lr": preset_lr(preset)}).key_fields() == key
        assert cls.model_validate({**plain, "lr": preset_lr(preset) / 2}).key_fields() != key
    quick = {"data": "sf:train", "preset": "quick"}
    key = TrainConfig.model_validate(quick).key_fields()
    same = TrainConfig.model_validate({**quick, "iterations_per_round": QUICK_ITERATIONS}).key_fields()
    assert same == key
    assert TrainConfig.model_validate({**quick, "iterations_per_round": QUICK_ITERATIONS + 1}).key_fields() != key


def test_kept_samples_give_the_batches_of_fresh_reads_and_stay_within_their_budget(sf_root):
    """The decoded-sample cache (runtime.cache_mb): two epochs of batches equal, tensor for tensor, those read from
    disk every time; a kept sample is never changed by the transform; and no more is kept than the budget holds."""
    from esnet.data import SceneFlow, TrainTransform
    from stages.batches import Augmented, Plan, loader

    raw = SceneFlow(sf_root, split="train")
    tf = TrainTransform((64, 128), 0.4)
    plan = Plan(3, 0, len(raw), 4, 2 * len(raw) // 4)  # two epochs: the second draws every sample from the cache
    fresh, kept = Augmented(raw, tf), Augmented(raw, tf, cache_mb=64)
    for a, b in zip(loader(fresh, plan, 0, 0), loader(kept, plan, 0, 0), strict=True):
        assert a["id"] == b["id"]
        for k in ("left", "right", "left_img", "disparity", "valid"):
            assert torch.equal(a[k], b[k]), k
    assert sorted(kept._kept) == list(range(len(raw)))
    for i, sample in kept._kept.items():  # unchanged by every transform that read it
        again = raw[i]
        assert all(np.array_equal(sample[k], again[k]) for k in again if isinstance(again[k], np.ndarray))
    one = sum(v.nbytes for v in raw[0].values() if isinstance(v, np.ndarray))
    small = Augmented(raw, tf, cache_mb=2.5 * one / 2**20)
    for i in range(len(raw)):
        small[(i, 0)]
    assert sorted(small._kept) == [0, 1]  # two fit the budget of two and a half
