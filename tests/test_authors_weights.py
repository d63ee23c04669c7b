"""The authors' checkpoint files as networks of ours (issue 13, item 1): esnet.models.load_authors_checkpoint,
`orchestrate import-weights`, and `from_checkpoint:` in pipelines.

Checkpoints in the authors' layout are built from a model of ours by the inverse mapping (to_authors_state_dict),
wrapped as their main.py saves them from nn.DataParallel: {'state_dict': {'module.' + name: tensor}, ...}. The
name table itself is pinned by literal names and shapes read off their source (networks/DispNetC.py, ESNet.py,
ESNet_M.py, submodules.py), and conv3_1's input order by their forward: torch.cat((conv_redir, corr), 1).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner

from esnet.models import (
    AuthorsCheckpointError,
    CheckpointLoadError,
    build_model,
    load_authors_checkpoint,
    load_model,
    read_checkpoint,
    save_model,
    to_authors_state_dict,
)
from esnet.models import authors as authors_module
from orchestrator import __version__
from orchestrator.cli import main
from orchestrator.graph import plan_identity, stage_keys
from orchestrator.spec import SpecError, load_pipeline

ARCHS = ("fadnets", "esnet", "esnet_m")
WIDTH = 0.25
SIZE = (128, 192)  # H, W: multiples of 64


def ours(arch: str, width: float = WIDTH, seed: int = 0) -> torch.nn.Module:
    """A network of ours with every tensor random, BatchNorm statistics included (init leaves them 0 and 1)."""
    torch.manual_seed(seed)
    model = build_model(arch, width)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
                m.num_batches_tracked.fill_(1234)
    return model.eval()


def their_file(model, path: Path, *, wrap: bool = True, drop=(), add=None, **save_kwargs) -> Path:
    """`model`'s weights as the authors' main.py saves them (from nn.DataParallel when `wrap`)."""
    state = to_authors_state_dict(model)
    state = {k: v for k, v in state.items() if k not in drop}
    state.update(add or {})
    prefix = "module." if wrap else ""
    payload = {"round": 0, "epoch": 12, "arch": "ESNet", "state_dict": {prefix + k: v for k, v in state.items()},
               "best_EPE": 1.23}  # fmt: skip
    torch.save(payload, path, **save_kwargs)
    return path


def inputs(seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, 3, *SIZE, generator=g), torch.randn(1, 3, *SIZE, generator=g)


def outputs(model, left, right) -> list[torch.Tensor]:
    with torch.no_grad():
        out = model.eval()(left, right)
    return list(out.disparities) + list(out.mask_logits or [])


def max_diff(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    assert len(a) == len(b)
    return max((x - y).abs().max().item() for x, y in zip(a, b, strict=True))


# ------------------------------------------------------------------------------------------ import and predict
@pytest.mark.parametrize("arch", ARCHS)
def test_authors_checkpoint_imports_and_predicts_the_original_outputs(tmp_path, arch, one_thread):
    model = ours(arch)
    path = their_file(model, tmp_path / f"{arch}.pth")
    assert all(k.startswith("module.") for k in torch.load(path, weights_only=True)["state_dict"])
    imported = load_authors_checkpoint(path, arch)
    assert (imported.arch, imported.width, imported.max_disp) == (arch, WIDTH, 192)
    left, right = inputs()
    expected = outputs(model, left, right)
    assert max_diff(outputs(imported, left, right), expected) <= 1e-3
    assert expected[0].abs().max() > 1  # the outputs are not trivially zero
    # Through our own format: save_model -> load_model predicts the same.
    save_model(imported, tmp_path / "ours.pt")
    assert max_diff(outputs(load_model(tmp_path / "ours.pt"), left, right), expected) <= 1e-3


@pytest.mark.parametrize("arch", ARCHS)
def test_loading_without_the_conv3_1_reordering_changes_the_outputs(tmp_path, arch, one_thread):
    model = ours(arch)
    mine = model.state_dict()
    # conv3_1's weights left in our input order (corr, redir): the names map, the channel order does not.
    unpermuted = {k: mine["encoder." + k] for k in ("conv3_1.conv1.weight", "conv3_1.shortcut.0.weight")}
    path = their_file(model, tmp_path / "bad.pth", add=unpermuted)
    left, right = inputs()
    assert max_diff(outputs(load_authors_checkpoint(path, arch), left, right), outputs(model, left, right)) > 1.0


def test_conv3_1_weights_read_their_concat_order_redir_then_corr(one_thread):
    """Their forward: in_conv3b = torch.cat((out_conv3a_redir, out_corr), 1); conv3b = conv3_1(in_conv3b)."""
    model = ours("esnet")
    seen = {}
    model.encoder.conv3_1.conv1.register_forward_hook(lambda m, args, out: seen.update(x=args[0], y=out))
    outputs(model, *inputs())
    x = seen["x"]  # ours: (corr 40, redir)
    redir, corr = x[:, 40:], x[:, :40]
    theirs = to_authors_state_dict(model)
    y = F.conv2d(torch.cat((redir, corr), 1), theirs["conv3_1.conv1.weight"], theirs["conv3_1.conv1.bias"], 1, 1)
    assert (y - seen["y"]).abs().max() <= 1e-4
    assert (x.shape[1] - 40) == round(32 * WIDTH)


# ------------------------------------------------------------------------------------------ the name table
def their_tensors(arch: str) -> dict[str, tuple[int, ...]]:
    """Every tensor of the authors' network at full width, as their source declares it (written out by hand)."""
    t: dict[str, tuple[int, ...]] = {}

    def conv(name, cin, cout, k, bias=True):  # nn.Conv2d: weight (cout, cin, k, k)
        t[name + ".weight"] = (cout, cin, k, k)
        if bias:
            t[name + ".bias"] = (cout,)

    def tconv(name, cin, cout, k, bias=True):  # nn.ConvTranspose2d: weight (cin, cout, k, k)
        t[name + ".weight"] = (cin, cout, k, k)
        if bias:
            t[name + ".bias"] = (cout,)

    def bn(name, c):
        for p in ("weight", "bias", "running_mean", "running_var"):
            t[f"{name}.{p}"] = (c,)
        t[name + ".num_batches_tracked"] = ()

    def res(name, cin, cout, stride=1):  # submodules.ResBlock
        conv(name + ".conv1", cin, cout, 3)
        bn(name + ".bn1", cout)
        conv(name + ".conv2", cout, cout, 3)
        bn(name + ".bn2", cout)
        if stride != 1 or cin != cout:
            conv(name + ".shortcut.0", cin, cout, 1)
            bn(name + ".shortcut.1", cout)

    conv("conv1.0", 3, 64, 7)  # conv(input_channel, 64, 7, 2): Sequential(Conv2d, LeakyReLU)
    res("conv2", 64, 128, 2)
    res("conv3", 128, 256, 2)
    res("conv_redir", 256, 32)
    res("conv3_1", 72, 256)
    res("conv4", 256, 512, 2)
    res("conv4_1", 512, 512)
    res("conv5", 512, 512, 2)
    res("conv5_1", 512, 512)
    res("conv6", 512, 1024, 2)
    res("conv6_1", 1024, 1024)
    conv("pred_flow6", 1024, 1, 3, bias=False)
    fmm = {"fadnets": 0, "esnet": 5 + 1, "esnet_m": 5}[arch]
    iconv_in = {5: 1025, 4: 769, 3: 385, 2: 193 + fmm, 1: 97 + fmm, 0: 17 + 3 + fmm}
    iconv_out = {5: 512, 4: 256, 3: 128, 2: 64, 1: 32, 0: 16}
    up_in = {5: 1024, 4: 512, 3: 256, 2: 128, 1: 64, 0: 32}
    for s in range(5, -1, -1):
        tconv(f"iconv{s}", iconv_in[s], iconv_out[s], 3)
        tconv(f"upconv{s}.0", up_in[s], iconv_out[s], 4, bias=False)  # deconv: Sequential(ConvTranspose2d, ...)
        tconv(f"upflow{s + 1}to{s}", 1, 1, 4, bias=False)
        masked = arch == "esnet_m" and s in (3, 2, 1)  # predict_flow(..., out_planes=2)
        conv(f"pred_flow{s}", iconv_out[s], 2 if masked else 1, 3, bias=False)
    if arch == "esnet_m":
        for s, c, coarse in ((2, 128, 128), (1, 64, 64), (0, 3, 32)):
            tconv(f"upfeature{s}", coarse, 16, 4)  # deconv_MFN: bias=True
            t[f"deform{s}.weight"] = (c, c, 3, 3)  # DeformConv(..., bias=False)
            conv(f"trade_off_conv{s}", 16, c, 3)
            if s < 2:
                conv(f"bottleneck{s}.0", 128, c, 1)
    return t


@pytest.mark.parametrize("arch", ARCHS)
def test_name_table_gives_the_names_and_shapes_of_their_source(arch):
    expected = {k: tuple(shape) for k, (_, shape) in authors_module._expected(arch, 1.0).items()}
    assert expected == their_tensors(arch)


def test_the_inverse_mapping_names_every_tensor_of_ours_once():
    for arch in ARCHS:
        model = build_model(arch, 0.0625)
        theirs = to_authors_state_dict(model)
        assert len(theirs) == len(model.state_dict())
        assert set(theirs) == set(their_tensors(arch))


# ------------------------------------------------------------------------------------------ what files load
def test_old_non_zip_format_bare_state_dicts_and_missing_counters_load(tmp_path, one_thread):
    model = ours("esnet")
    left, right = inputs()
    expected = outputs(model, left, right)
    legacy = their_file(model, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    with open(legacy, "rb") as f:
        assert f.read(2) != b"PK"  # not a zip archive: the old format
    counters = [k for k in to_authors_state_dict(model) if k.endswith("num_batches_tracked")]
    bare = their_file(model, tmp_path / "bare.pth", wrap=False, drop=counters)  # PyTorch < 0.4.1: no counters
    for path in (legacy, bare):
        imported = load_authors_checkpoint(path, "esnet")
        assert max_diff(outputs(imported, left, right), expected) <= 1e-3
    torch.save(to_authors_state_dict(model), tmp_path / "plain.pth")  # torch.save(net.state_dict())
    assert max_diff(outputs(load_authors_checkpoint(tmp_path / "plain.pth", "esnet"), left, right), expected) <= 1e-3
    imported = load_authors_checkpoint(bare, "esnet")
    assert all(m.num_batches_tracked.item() == 0 for m in imported.modules() if isinstance(m, torch.nn.BatchNorm2d))


def one_line_error(path, arch) -> str:
    with pytest.raises(AuthorsCheckpointError) as info:
        load_authors_checkpoint(path, arch)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path))
    assert isinstance(info.value, CheckpointLoadError)
    return message


def test_missing_extra_and_misshapen_tensors_are_refused_naming_the_tensor(tmp_path):
    model = ours("esnet")
    missing = one_line_error(their_file(model, tmp_path / "m.pth", drop=["conv4_1.bn2.running_var"]), "esnet")
    assert "no tensor 'module.conv4_1.bn2.running_var'" in missing
    extra = their_file(model, tmp_path / "e.pth", add={"disp_expand.conv1.weight": torch.zeros(192, 16, 3, 3)})
    assert "unexpected tensor 'module.disp_expand.conv1.weight'" in one_line_error(extra, "esnet")
    bad = to_authors_state_dict(model)["iconv3.weight"][:-1]
    shape = one_line_error(their_file(model, tmp_path / "s.pth", add={"iconv3.weight": bad}), "esnet")
    assert "tensor 'module.iconv3.weight' has shape (" in shape and "esnet width 0.25 needs (" in shape


def test_a_file_of_another_network_says_which_arch_it_matches(tmp_path):
    esnet_m = their_file(ours("esnet_m"), tmp_path / "esnet_m.pth")
    message = one_line_error(esnet_m, "esnet")
    assert "unexpected tensor 'module.upfeature2.weight'" in message
    assert message.endswith("(the file matches --arch esnet_m)")
    esnet = their_file(ours("esnet"), tmp_path / "esnet.pth")
    message = one_line_error(esnet, "fadnets")
    assert "tensor 'module.iconv2.weight' has shape" in message and message.endswith("(the file matches --arch esnet)")


class Payload:
    """A pickled object: weights_only must refuse it without running anything."""

    def __reduce__(self):
        return (os.system, ("echo ran > /dev/null",))


def test_unknown_layouts_and_unsafe_files_are_refused(tmp_path):
    torch.save([torch.zeros(1)], tmp_path / "list.pth")
    assert "unknown layout" in one_line_error(tmp_path / "list.pth", "esnet")
    torch.save({"epoch": 3, "optimizer": {"lr": 0.1}}, tmp_path / "other.pth")
    assert "unknown layout" in one_line_error(tmp_path / "other.pth", "esnet")
    save_model(ours("esnet"), tmp_path / "ours.pt")
    assert "already a checkpoint of this project" in one_line_error(tmp_path / "ours.pt", "esnet")
    torch.save({"state_dict": build_model("esnet", WIDTH).state_dict()}, tmp_path / "our_names.pth")
    assert "named as in this project" in one_line_error(tmp_path / "our_names.pth", "esnet")
    (tmp_path / "text.pth").write_text("not a checkpoint\n")
    assert "not a checkpoint that loads safely" in one_line_error(tmp_path / "text.pth", "esnet")
    (tmp_path / "empty.pth").write_bytes(b"")
    assert "not a checkpoint that loads safely" in one_line_error(tmp_path / "empty.pth", "esnet")
    assert "no such file" in one_line_error(tmp_path / "absent.pth", "esnet")
    torch.save({"state_dict": {}, "args": Payload()}, tmp_path / "unsafe.pth")
    assert "weights_only refused it" in one_line_error(tmp_path / "unsafe.pth", "esnet")
    torch.save({"state_dict": {"module.conv1.0.weight": torch.zeros(16, 1, 7, 7)}}, tmp_path / "gray.pth")
    assert "tensor 'module.conv1.0.weight' has shape (16, 1, 7, 7)" in one_line_error(tmp_path / "gray.pth", "esnet")


# ------------------------------------------------------------------------------------------ the CLI
def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_import_weights_writes_our_format_with_the_source_and_its_sha256(tmp_path, one_thread):
    model = ours("esnet_m")
    source = their_file(model, tmp_path / "esnet_m_sceneflow.pth")
    out = tmp_path / "imported.pt"
    result = invoke("import-weights", "--from-authors", source, "--arch", "esnet_m", "--out", out)
    assert result.exit_code == 0, result.output
    assert "esnet_m width 0.25" in result.output
    meta = read_checkpoint(out)["meta"]
    assert meta["source_sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
    assert meta["source_path"] == str(source.resolve()) and meta["authors_class"] == "ESNet_M"
    left, right = inputs()
    assert max_diff(outputs(load_model(out), left, right), outputs(model, left, right)) <= 1e-3


def test_import_weights_refusals_exit_2_in_one_line(tmp_path):
    model = ours("esnet")
    source = their_file(model, tmp_path / "e.pth", drop=["pred_flow0.weight"])
    result = invoke("import-weights", "--from-authors", source, "--arch", "esnet", "--out", tmp_path / "o.pt")
    assert result.exit_code == 2
    assert result.output.count("\n") == 1 and "no tensor 'module.pred_flow0.weight'" in result.output
    assert not (tmp_path / "o.pt").exists()
    good = their_file(model, tmp_path / "good.pth")
    result = invoke("import-weights", "--from-authors", good, "--arch", "esnet_m", "--out", tmp_path / "o.pt")
    assert result.exit_code == 2 and "(the file matches --arch esnet)" in result.output
    result = invoke("import-weights", "--from-authors", good, "--arch", "esnet", "--out", tmp_path / "no" / "o.pt")
    assert result.exit_code == 2 and "does not exist" in result.output
    result = invoke("import-weights", "--from-authors", good, "--arch", "esnet", "--out", good)
    assert result.exit_code == 2 and "is the --from-authors file" in result.output
    assert torch.load(good, weights_only=True)["epoch"] == 12  # untouched
    result = invoke("import-weights", "--from-authors", tmp_path / "absent.pth", "--arch", "esnet", "--out",
                    tmp_path / "o.pt")  # fmt: skip
    assert result.exit_code == 2 and "no such file" in result.output


# ------------------------------------------------------------------------------------------ from_checkpoint
WORLD = "k: {kind: kitti2015, synthetic: {pairs: 6, seed: 5, size: [256, 128], test_pairs: 1}}"


def pipeline(folder: Path, stages: str, model: str = "{arch: esnet, width: 0.0625}", name: str = "p.yaml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(
        f"name: fc\nmodel: {model}\n"
        "runtime: {num_workers: 0, progress: false, log_every: 1}\n"
        f"datasets:\n  {WORLD}\nstages:\n{stages}"
    )
    return path


EVAL = "  ev: {kind: evaluate, from_checkpoint: ckpt.pt, data: k:val, max_pairs: 1, visualize: 0}\n"
FINETUNE = (
    "  ft: {kind: finetune, from_checkpoint: ckpt.pt, data: k:train, batch_size: 1, crop: [64, 128],\n"
    "       rounds: [{weights: [1, 0, 0, 0, 0, 0, 0], iterations: 2}]}\n"
    "  ft_val: {kind: evaluate, from: ft, data: k:val, max_pairs: 1, visualize: 0}\n"
)


def keys(spec) -> dict:
    return stage_keys(spec, plan_identity, __version__)


@pytest.fixture
def ckpt(tmp_path) -> Path:
    return save_model(build_model("esnet", 0.0625), tmp_path / "ckpt.pt")


def test_from_checkpoint_keys_the_stage_by_the_files_sha256(tmp_path, ckpt):
    spec = load_pipeline(pipeline(tmp_path, EVAL + FINETUNE))
    ev = spec.stages["ev"]
    sha = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert ev.from_checkpoint == ckpt and ev.checkpoint_sha256 == sha and ev.upstream is None
    assert spec.resolved["stages"]["ev"]["from_checkpoint"] == str(ckpt)  # absolute: the DDP worker reloads it
    first = keys(spec)
    # The same bytes at another path: the same keys.
    (tmp_path / "elsewhere").mkdir()
    shutil.copy(ckpt, tmp_path / "elsewhere" / "other_name.pt")
    moved = load_pipeline(tmp_path / "p.yaml", ["stages.ev.from_checkpoint=" + str(tmp_path / "elsewhere" /
                                                                                   "other_name.pt")])  # fmt: skip
    assert keys(moved)["ev"] == first["ev"]
    # Other bytes: other keys, downstream too.
    save_model(build_model("esnet", 0.0625), ckpt)  # another random init
    changed = keys(load_pipeline(tmp_path / "p.yaml"))
    assert changed["ev"] != first["ev"] and changed["ft"] != first["ft"] and changed["ft_val"] != first["ft_val"]
    # The resolved document reloads to the same spec from anywhere.
    import yaml

    (tmp_path / "far").mkdir()
    (tmp_path / "far" / "resolved.yaml").write_text(yaml.safe_dump(spec.resolved, sort_keys=False))
    assert load_pipeline(tmp_path / "far" / "resolved.yaml").stages["ev"].from_checkpoint == ckpt


def test_stages_without_from_checkpoint_keep_their_keys(tmp_path):
    from orchestrator.graph import _digest

    spec = load_pipeline(pipeline(tmp_path, "  ev: {kind: evaluate, data: k:val, max_pairs: 1, visualize: 0}\n"))
    ev = spec.stages["ev"]
    config = ev.config.key_fields()
    ds = spec.datasets["k"]
    config["data"] = {"kind": "kitti2015", "options": {}, "identity": plan_identity(ds, "val"), "split": "val"}
    payload = {"kind": "evaluate", "config": config, "model": spec.model.model_dump(mode="json"), "seed": 0,
               "upstream": None, "version": __version__}  # fmt: skip
    assert keys(spec)["ev"] == _digest(payload)
    assert spec.schedule == "untrained" and ev.from_checkpoint is None


def test_schedule_labels_of_pipelines_starting_from_a_file(tmp_path, ckpt):
    assert load_pipeline(pipeline(tmp_path, EVAL)).schedule == "ckpt"
    assert load_pipeline(pipeline(tmp_path, FINETUNE)).schedule == "ckpt+K"
    assert load_pipeline(pipeline(tmp_path, EVAL + FINETUNE)).schedule == "ckpt+K"


def spec_error(path: Path, overrides=()) -> str:
    with pytest.raises(SpecError) as info:
        load_pipeline(path, overrides)
    return str(info.value)


def test_from_checkpoint_refusals_point_at_the_yaml(tmp_path, ckpt):
    both = pipeline(
        tmp_path, FINETUNE.replace("ft_val: {kind: evaluate,", "ft_val: {kind: evaluate, from_checkpoint: ckpt.pt,")
    )
    message = spec_error(both)
    assert message.startswith(f"{both}:9:") and "both `from:` and `from_checkpoint:`" in message
    sgbm = pipeline(tmp_path, "  s: {kind: evaluate, method: sgbm, from_checkpoint: ckpt.pt, data: k:val}\n")
    message = spec_error(sgbm)
    assert message.startswith(f"{sgbm}:7:") and "`method: sgbm`" in message and "from_checkpoint" in message
    missing = pipeline(tmp_path, EVAL.replace("ckpt.pt", "nothing_here.pt"))
    message = spec_error(missing)
    assert message.startswith(f"{missing}:7:") and "'nothing_here.pt' not found" in message
    assert "from_checkpoint" in message and "\n" not in message
    folder = pipeline(tmp_path, EVAL.replace("ckpt.pt", "."))
    assert "is not a file" in spec_error(folder)
    for stage in ("  t: {kind: train, from_checkpoint: ckpt.pt, data: k:train, preset: quick}\n",
                  "  b: {kind: benchmark, from_checkpoint: ckpt.pt, size: [1, 3, 64, 64]}\n",
                  "  p: {kind: pretrain, from_checkpoint: ckpt.pt, data: k:train, iterations: 2}\n"):  # fmt: skip
        assert load_pipeline(pipeline(tmp_path, stage)).schedule in ("ckpt+K*", "ckpt+K", "ckpt")


def test_paths_are_relative_to_the_file_that_names_them_and_set_values_to_the_cwd(tmp_path, ckpt, monkeypatch):
    base_dir = tmp_path / "base"
    pipeline(base_dir, EVAL.replace("ckpt.pt", "../ckpt.pt"), name="base.yaml")
    child = tmp_path / "child" / "deeper"
    child.mkdir(parents=True)
    (child / "c.yaml").write_text("extends: ../../base/base.yaml\nname: child\n")
    assert load_pipeline(child / "c.yaml").stages["ev"].from_checkpoint == ckpt
    monkeypatch.chdir(tmp_path / "child")
    spec = load_pipeline(child / "c.yaml", ["stages.ev.from_checkpoint=../ckpt.pt"])
    assert spec.stages["ev"].from_checkpoint == ckpt  # relative to the cwd (tmp_path/child), not to c.yaml
    message = spec_error(child / "c.yaml", ["stages.ev.from_checkpoint=ckpt.pt"])
    assert "--set stages.ev.from_checkpoint=ckpt.pt" in message and "relative to the current folder" in message


def test_run_refuses_a_file_not_of_our_format_or_of_another_network_before_creating_anything(tmp_path, ckpt):
    ws = tmp_path / "ws"
    their_file(ours("esnet", 0.0625), tmp_path / "theirs.pth")
    authors = pipeline(tmp_path, EVAL.replace("ckpt.pt", "theirs.pth"), name="authors.yaml")
    result = invoke("run", authors, "--workspace", ws, "--skip-data-check")
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert f"{authors}:7:" in result.output and "not an esnet model checkpoint" in result.output
    assert "orchestrate import-weights" in result.output
    other = pipeline(tmp_path, EVAL, model="{arch: fadnets, width: 0.0625}", name="other.yaml")
    result = invoke("run", other, "--workspace", ws, "--skip-data-check")
    assert result.exit_code == 2 and "holds esnet width 0.0625, but the pipeline's model is fadnets" in result.output
    assert not ws.exists()


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    from orchestrator.tracking import ensure_store

    ws = tmp_path_factory.mktemp("template")
    ensure_store(ws, "sqlite:///" + str(ws / "mlflow.db"))
    return ws / "mlflow.db"


@pytest.mark.slow
def test_a_pipeline_starting_from_an_imported_file_runs(tmp_path, template, one_thread, monkeypatch):
    from mlflow.tracking import MlflowClient

    from orchestrator.runner import Runner
    from orchestrator.store import Workspace
    from orchestrator.tracking import Tracker, tracking_uri

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
    model = ours("esnet", 0.0625)
    source = their_file(model, tmp_path / "theirs.pth")
    imported = invoke("import-weights", "--from-authors", source, "--arch", "esnet", "--out", tmp_path / "ckpt.pt")
    assert imported.exit_code == 0, imported.output
    ws = tmp_path / "ws"
    ws.mkdir()
    shutil.copy(template, ws / "mlflow.db")
    path = pipeline(tmp_path, EVAL + FINETUNE)
    result = invoke("run", path, "--workspace", ws)
    assert result.exit_code == 0, result.output
    record = json.loads((ws / "pipelines" / "fc" / "seed-0.json").read_text())
    assert record["status"] == "FINISHED" and record["schedule"] == "ckpt+K"
    sha = hashlib.sha256((tmp_path / "ckpt.pt").read_bytes()).hexdigest()
    client = MlflowClient(tracking_uri(ws))
    runs = client.search_runs([client.get_experiment_by_name("esnet").experiment_id])
    by_stage = {r.data.tags["stage"]: r for r in runs if "stage" in r.data.tags}
    for name in ("ev", "ft"):
        tags = by_stage[name].data.tags
        assert tags["from_checkpoint"] == str(tmp_path / "ckpt.pt") and tags["from_checkpoint_sha256"] == sha
    assert "from_checkpoint" not in by_stage["ft_val"].data.tags
    assert record["stages"]["ev"]["metrics"]["epe"] > 0 and record["stages"]["ft_val"]["metrics"]["epe"] > 0
    # A file changed after the pipeline was read: the stage refuses to start from it.
    spec = load_pipeline(pipeline(tmp_path, EVAL.replace("max_pairs: 1", "max_pairs: 2"), name="p2.yaml"))
    save_model(build_model("esnet", 0.0625), tmp_path / "ckpt.pt")
    runner = Runner(Workspace(ws), lambda: Tracker(ws), ["orchestrate", "run"], out=lambda s: None)
    with pytest.raises(SpecError, match="changed since the pipeline was read"):
        runner.run([spec])
