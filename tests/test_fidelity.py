"""Preset fields that follow the authors' code (docs/fidelity.md): one Adam across rounds, KITTI fine-tuning's
batch, optimiser and partial batch, their colour augmentation, per-view BatchNorm, their deformable-conv init,
DrivingStereo's crop rule and best-validation selection, each under exact resume where it carries state."""

import numpy as np
import pytest
import torch

from esnet.data import TrainTransform, authors_color_jitter, random_crop
from esnet.models import build_model, read_checkpoint
from esnet.ops import DeformConv2d
from stages import StageStopped, get_kind
from stages.batches import Plan
from stages.kinds_config import FinetuneConfig, TrainConfig
from stages.training import _optimiser
from tests.test_stages import TRAIN, assert_bitwise_equal, context, weights


def _stopper(at: int):
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] == at

    return stop


def _adam_steps(ctx) -> set[int]:
    state = ctx.load_checkpoint()["optimizer"]["state"]
    return {int(s["step"]) for s in state.values()}


# --------------------------------------------------------------------------------------------- optimiser


def test_one_adam_carries_its_moments_across_rounds_and_restart_gives_a_fresh_one(tmp_path, sf_root):
    carry = context(tmp_path, sf_root, name="carry")  # TRAIN: rounds of 4 and 3 iterations
    restart = context(tmp_path, sf_root, config=TRAIN | {"optimizer_state": "restart"}, name="restart")
    a, b = get_kind("train").run(carry), get_kind("train").run(restart)
    assert _adam_steps(carry) == {7}  # the authors' one trainer: Adam's step count runs on through round 2
    assert _adam_steps(restart) == {3}  # a fresh Adam for round 2
    assert not torch.equal(*(weights(r.checkpoint)["pred6.weight"] for r in (a, b)))
    lrs = [v for _, k, v in carry.metrics if k == "train/lr"]
    assert lrs == pytest.approx([1e-4, 1e-4, 1e-4, 5e-5, 1e-4, 1e-4, 1e-4])  # the LR still restarts per round


@pytest.mark.parametrize("stop_at", [4, 5])  # at the round boundary, and inside round 2
def test_carried_optimiser_state_is_restored_on_resume(tmp_path, sf_root, stop_at):
    whole = get_kind("train").run(context(tmp_path, sf_root, name="whole"))
    ctx = context(tmp_path, sf_root, name="cut", stop=_stopper(stop_at))
    with pytest.raises(StageStopped):
        get_kind("train").run(ctx)
    resumed_ctx = context(tmp_path, sf_root, name="cut")
    resumed = get_kind("train").run(resumed_ctx)
    assert_bitwise_equal(weights(whole.checkpoint), weights(resumed.checkpoint))
    assert _adam_steps(resumed_ctx) == {7}


# --------------------------------------------------------------------------------------------- KITTI preset


def test_kitti_fine_tuning_follows_kitti_finetune_py():
    cfg = FinetuneConfig.model_validate({"data": "k:train", "val": "k:val"})
    assert (cfg.preset, cfg.batch_size, cfg.amsgrad, cfg.jitter, cfg.drop_last) == ("kitti", 8, False, 0.0, False)
    assert cfg.select == "best_val"  # their best.tar
    assert FinetuneConfig.model_validate({"data": "k:train"}).select == "final"  # nothing to choose by
    own = FinetuneConfig.model_validate({"data": "k:train", "batch_size": 16, "amsgrad": True})
    assert (own.batch_size, own.amsgrad) == (16, True)  # a stage's own values win
    adam = _optimiser(torch.nn.Linear(2, 2), cfg, 1e-5)
    assert type(adam) is torch.optim.Adam and adam.defaults["amsgrad"] is False
    scene_flow = TrainConfig.model_validate({"data": "sf:train", "preset": "sceneflow"})
    assert scene_flow.amsgrad is True and scene_flow.batch_size == 4 and scene_flow.jitter == 0.4


def test_an_epoch_keeps_its_last_partial_batch_unless_drop_last():
    order = torch.arange(12)
    kept = Plan(0, 0, 12, 8, 4, drop_last=False)
    assert kept.per_epoch == 2 and [len(kept.batch(i, order)) for i in range(2)] == [8, 4]
    assert sorted(k for i in range(2) for k, _ in kept.batch(i, order)) == list(range(12))  # every sample once
    dropped = Plan(0, 0, 12, 8, 4, drop_last=True)
    assert dropped.per_epoch == 1 and len(dropped.batch(1, order)) == 8  # the next epoch's first batch


def test_training_by_epochs_counts_the_partial_batch(tmp_path, sf_root):
    # 12 training pairs, batch 8: two iterations per epoch kept, one dropped.
    one_epoch = {**TRAIN, "batch_size": 8, "rounds": [{"weights": [1, 0, 0, 0, 0, 0, 0], "epochs": 1}]}
    kept = get_kind("train").run(context(tmp_path, sf_root, config=one_epoch, name="kept"))
    dropped = get_kind("train").run(context(tmp_path, sf_root, config=one_epoch | {"drop_last": True}, name="dropped"))
    assert (kept.metrics["steps"], dropped.metrics["steps"]) == (2, 1)


# --------------------------------------------------------------------------------------------- augmentation


def _their_jitter_reference(img_u8, order, alphas, noise):
    """utils/preprocess.py's inception_color_preproccess, written out per pixel on the whole image (H, W, 3)."""
    img = img_u8.astype(np.float64) / 255.0
    h, w, _ = img.shape
    for op in order:
        a = alphas[op]
        out = np.empty_like(img)
        grey_mean = sum(0.299 * img[y, x, 0] + 0.587 * img[y, x, 1] + 0.114 * img[y, x, 2]
                        for y in range(h) for x in range(w)) / (h * w)  # fmt: skip
        for y in range(h):
            for x in range(w):
                p = img[y, x]
                grey = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]
                target = {0: np.zeros(3), 1: np.full(3, grey_mean), 2: np.full(3, grey)}[op]
                out[y, x] = p + a * (target - p)  # torch's lerp(img, target, alpha)
        img = out
    eigval = np.array([0.2175, 0.0188, 0.0045])
    eigvec = np.array([[-0.5675, 0.7192, 0.4009], [-0.5808, -0.0045, -0.8140], [-0.5836, -0.6948, 0.4203]])
    return img + (eigvec * (noise * eigval)[None, :]).sum(1)


def test_their_colour_augmentation_on_the_crop_equals_theirs_on_the_whole_image_then_cropped():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (12, 20, 3), dtype=np.uint8)
    sample = {"id": "p", "left": img, "right": img[:, ::-1].copy()}
    t = TrainTransform((8, 12), jitter=0.4, style="authors", lighting=0.1)
    out = t(sample, np.random.default_rng(11))
    # Replay the transform's draws: crop y, x; then per view the order, three alphas, three normals.
    g = np.random.default_rng(11)
    y, x = int(g.integers(0, 5)), int(g.integers(0, 9))
    for key in ("left", "right"):
        order, alphas, noise = g.permutation(3), g.uniform(0, 0.4, 3), g.normal(0, 0.1, 3)
        assert np.all((1 - alphas >= 0.6) & (1 - alphas <= 1.0))  # every factor darkens or flattens, never more
        ref = _their_jitter_reference(sample[key], order, alphas, noise)[y : y + 8, x : x + 12]
        got = out[key].numpy().transpose(1, 2, 0) * np.array([0.229, 0.224, 0.225]) + [0.485, 0.456, 0.406]
        np.testing.assert_allclose(got, ref, atol=2e-5)
    seen = {tuple(np.random.default_rng(s).permutation(3)) for s in range(40)}
    assert len(seen) == 6  # the order is random, as theirs


def test_their_jitter_never_brightens_and_zero_jitter_means_no_colour_augmentation():
    img = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    for seed in range(20):
        out = authors_color_jitter(img, np.random.default_rng(seed), 0.4, lighting=0.0)
        assert out.mean() <= img.mean() / 255.0 + 1e-6
    sample = {"id": "p", "left": img, "right": img}
    plain = TrainTransform((16, 16), jitter=0.0, style="authors", lighting=0.1)(sample, np.random.default_rng(1))
    assert torch.equal(plain["left"], TrainTransform((16, 16), jitter=0.0)(sample, np.random.default_rng(1))["left"])


def test_drivingstereo_preset_starts_crops_at_row_120():
    cfg = TrainConfig.model_validate({"data": "ds:train", "preset": "drivingstereo"})
    assert cfg.crop_top == 120
    sample = {"left": np.zeros((400, 881, 3), np.uint8), "disparity": np.arange(400, dtype=np.float32)[:, None]
              * np.ones((1, 881), np.float32)}  # fmt: skip
    tops = {int(random_crop(sample, (256, 768), np.random.default_rng(s), top=120)["disparity"][0, 0])
            for s in range(200)}  # fmt: skip
    assert min(tops) == 120 and max(tops) == 144  # random.randint(120, h - th), both ends included
    short = {"left": np.zeros((200, 64, 3), np.uint8)}
    assert random_crop(short, (192, 64), np.random.default_rng(0), top=120)["left"].shape[0] == 192  # clamped


# --------------------------------------------------------------------------------------------- network


def test_per_view_batchnorm_normalises_each_view_on_its_own_in_training_only():
    torch.manual_seed(0)
    net = build_model("esnet", 0.125)
    left, right = torch.randn(2, 3, 64, 128), torch.randn(2, 3, 64, 128) * 2 + 1
    bn = next(m for m in net.encoder.conv2.modules() if isinstance(m, torch.nn.BatchNorm2d))  # conv1 has none
    inputs = []
    hook = bn.register_forward_hook(lambda m, inp, out: inputs.append(inp[0].detach().mean((0, 2, 3))))
    net.train()
    net.per_view_norm = True
    net(left, right)
    m_l, m_r = inputs
    # Two updates of momentum 0.1 from zero, left then right (by hand), not one update with the joint mean.
    torch.testing.assert_close(bn.running_mean, 0.9 * 0.1 * m_l + 0.1 * m_r, rtol=1e-4, atol=1e-6)
    hook.remove()
    net.eval()
    with torch.no_grad():
        per_view = net(left, right).disparity
        net.per_view_norm = False
        joint = net(left, right).disparity
    assert torch.equal(per_view, joint)  # in eval mode the running statistics serve both alike


def test_deformable_convolutions_keep_their_own_uniform_init():
    torch.manual_seed(0)
    net = build_model("esnet_m", 0.25)
    convs = [m for m in net.modules() if isinstance(m, DeformConv2d)]
    assert convs
    for m in convs:
        bound = 1 / (m.in_channels * m.kernel_size**2) ** 0.5
        w = m.weight.detach()
        assert w.abs().max() <= bound  # kaiming-normal would exceed it (its std is sqrt(2) * bound * sqrt(3))
        if w.numel() > 200:
            assert abs(w.std().item() - bound / 3**0.5) < 0.15 * bound


# --------------------------------------------------------------------------------------------- selection


BEST = TRAIN | {"select": "best_val"}  # validations at epoch ends: steps 3, 4 (round 1's end) and 7


def test_best_val_hands_on_the_weights_of_the_lowest_validation_epe(tmp_path, sf_root):
    ctx = context(tmp_path, sf_root, config=BEST, name="best")
    result = get_kind("train").run(ctx)
    logged = {s: v for s, k, v in ctx.metrics if k == "val/epe"}
    assert sorted(logged) == [3, 4, 7]
    best_step = min(logged, key=logged.get)
    assert result.metrics["selected_step"] == best_step
    assert result.metrics["val_epe"] == pytest.approx(logged[best_step])
    final = read_checkpoint(result.checkpoint)
    assert_bitwise_equal(final["state_dict"], weights(ctx.work_dir / "best.pt"))
    last = weights(ctx.work_dir / "last.pt")
    plain = get_kind("train").run(context(tmp_path, sf_root, name="plain"))
    assert_bitwise_equal(last, weights(plain.checkpoint))  # the last weights are what `select: final` hands on
    with pytest.raises(ValueError, match="needs a `val:`"):
        TrainConfig.model_validate({k: v for k, v in BEST.items() if k != "val"})


@pytest.mark.parametrize("stop_at", [2, 5])  # before any validation, and after two
def test_best_val_selection_survives_an_interruption(tmp_path, sf_root, stop_at):
    whole = get_kind("train").run(context(tmp_path, sf_root, config=BEST, name="whole"))
    with pytest.raises(StageStopped):
        get_kind("train").run(context(tmp_path, sf_root, config=BEST, name="cut", stop=_stopper(stop_at)))
    resumed = get_kind("train").run(context(tmp_path, sf_root, config=BEST, name="cut"))
    assert resumed.metrics["selected_step"] == whole.metrics["selected_step"]
    assert_bitwise_equal(weights(whole.checkpoint), weights(resumed.checkpoint))


def test_paper_lr_rules_equal_the_authors_epoch_rules():
    from stages.config import LRRule
    from stages.schedule import PRESETS

    kitti, sceneflow = PRESETS["kitti"][1], PRESETS["sceneflow"][1]
    for epoch in range(1200):  # ours count epochs from 0, kitti_finetune.py from 1: lr /10 once epoch > 600
        assert kitti.factor_at(epoch, 0, 1) == (1.0 if epoch + 1 <= 600 else 0.1)
        assert sceneflow.factor_at(epoch, 0, 1) == 1 / 2 ** (epoch // 10)  # dltrainer.adjust_learning_rate
    ds_epochs, ds_rule, _ = PRESETS["drivingstereo"]
    assert ds_rule == LRRule(rule="constant") and max(ds_epochs) <= 10  # their halving never fires within 10 epochs


def test_pretrain_from_trained_weights_adapts_with_frozen_batchnorm(tmp_path):
    from orchestrator.spec import load_pipeline

    (tmp_path / "p.yaml").write_text(
        "name: p\nmodel: {arch: esnet, width: 0.25}\n"
        "datasets:\n  k: {kind: kitti2015, synthetic: {pairs: 4, seed: 1, size: [320, 128], test_pairs: 2}}\n"
        "stages:\n"
        "  pre: {kind: pretrain, data: k:train, iterations: 2}\n"
        "  sup: {kind: train, from: pre, data: k:train, preset: quick, iterations_per_round: 2}\n"
        "  adapt: {kind: pretrain, from: sup, data: k:train, iterations: 2}\n"
        "  adapt_bn: {kind: pretrain, from: sup, data: k:train, iterations: 2, batchnorm: train, proxy_loss: 0}\n"
    )
    stages = load_pipeline(tmp_path / "p.yaml").stages
    assert stages["pre"].config.batchnorm == "train"  # the paper's pre-training from scratch
    assert stages["pre"].config.proxy_loss == 0  # photometric only, as the paper
    assert stages["adapt"].config.batchnorm == "frozen"  # adaptation of trained weights
    assert stages["adapt"].config.proxy_loss == 1.0  # with SGBM's confident matches as labels
    assert stages["adapt_bn"].config.batchnorm == "train"  # a stage's own value wins
    assert stages["adapt_bn"].config.proxy_loss == 0


def test_frozen_batchnorm_stays_frozen_through_validations_inside_a_round(tmp_path, sf_root):
    # Validation (here after every step) puts the network in eval mode and back: the BatchNorms must come back
    # frozen, not training, or the steps after the first validation would move their running statistics.
    config = TRAIN | {"batchnorm": "frozen", "runtime": {**TRAIN["runtime"], "val_every": 1}}
    ctx = context(tmp_path, sf_root, config=config)
    result = get_kind("train").run(ctx)
    assert len([k for _, k, _ in ctx.metrics if k == "val/epe"]) == 7
    state = weights(result.checkpoint)
    means = [v for k, v in state.items() if k.endswith("running_mean")]
    variances = [v for k, v in state.items() if k.endswith("running_var")]
    assert means and all(torch.equal(m, torch.zeros_like(m)) for m in means)  # BatchNorm's initial statistics
    assert all(torch.equal(v, torch.ones_like(v)) for v in variances)
