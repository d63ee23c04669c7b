"""ONNX export (esnet.export, `orchestrate export`), the ops' export paths, and evaluate/predict's --device and
--format kitti."""

import re
import sys

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from esnet import ops
from esnet.data import SceneFlow, read_disparity_png
from esnet.export import ExportError, export_onnx, missing_dependencies, parity_inputs, parse_size
from esnet.models import build_model, load_model, predict, save_model
from esnet.models.blocks import cat_channels
from esnet.ops import cost_volume, warping
from orchestrator.cli import main
from stages import get_kind
from stages.config import ModelConfig
from stages.local import LocalContext

MISSING = missing_dependencies()
needs_onnx = pytest.mark.skipif(MISSING is not None, reason=MISSING or "")
NHWC = torch.channels_last


def close(a, b, tol=1e-5):
    assert a.shape == b.shape
    scale = max(1.0, b.abs().max().item())
    err = (a - b).abs().max().item()
    assert err <= tol * scale, f"max |diff| {err} > {tol * scale}"


def exported(fn, *args, **kwargs):
    with ops.export_mode():
        return fn(*args, **kwargs)


# ------------------------------------------------------------------------------ export paths = the custom ops


@pytest.fixture
def no_custom_functions(monkeypatch):
    """Inside export_mode no custom autograd function may run: make each one raise when called."""

    def refuse(*_a, **_k):
        raise AssertionError("a custom autograd function ran under export_mode")

    for cls in (cost_volume._BandCorrelation, cost_volume._FlatBandCorrelation, cost_volume._LocalPlanes):
        monkeypatch.setattr(cls, "apply", refuse)
    monkeypatch.setattr(warping, "_sample_rows", refuse)
    from esnet.models import blocks

    monkeypatch.setattr(blocks._CatChannels, "apply", refuse)


def _pair(C, H=6, W=37, nhwc=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    left, right = torch.randn(2, 2, C, H, W, generator=g)
    if nhwc:
        left, right = left.contiguous(memory_format=NHWC), right.contiguous(memory_format=NHWC)
    return left, right


@pytest.mark.parametrize("nhwc", [False, True], ids=["band", "flat"])
@pytest.mark.parametrize("D", [1, 7, 40])
def test_correlation_export_path_equals_the_custom_op(nhwc, D):
    left, right = _pair(24, nhwc=nhwc)
    fast = ops.correlation(left, right, D)
    close(exported(ops.correlation, left, right, D), fast)
    close(fast, ops.correlation_loop(left, right, D))  # and both the reference


@pytest.mark.parametrize("C,nhwc", [(3, False), (3, True), (32, False), (32, True)])
def test_local_correlation_export_path_equals_the_custom_op(C, nhwc):
    left, right = _pair(C, nhwc=nhwc, seed=1)
    close(exported(ops.local_correlation, left, right, 2), ops.local_correlation(left, right, 2))


@pytest.mark.parametrize("padding", ["border", "zeros"])
@pytest.mark.parametrize("C,nhwc", [(3, False), (32, True)], ids=["grid_sample", "row_gather"])
def test_warp_export_path_equals_the_fast_samplers(padding, C, nhwc):
    x, _ = _pair(C, nhwc=nhwc, seed=2)
    # Disparities that reach past both edges and sit on integer columns too.
    d = torch.linspace(-6.0, 45.0, 2 * 6 * 37).view(2, 1, 6, 37)
    d[:, :, 0] = torch.round(d[:, :, 0])
    close(exported(ops.warp, x, d, padding), ops.warp(x, d, padding))


@pytest.mark.parametrize("nhwc", [False, True])
def test_deformable_warp_export_path_equals_the_deformable_conv(nhwc):
    x, _ = _pair(16, nhwc=nhwc, seed=3)
    d = torch.rand(2, 1, 6, 37) * 12 - 1
    w = torch.randn(16, 16, 3, 3) * 0.2
    if nhwc:
        w = w.contiguous(memory_format=NHWC)
    out = exported(ops.disparity_deform_conv2d, x, d, w)
    close(out, ops.disparity_deform_conv2d(x, d, w))
    close(out, ops.deform_conv2d(x, ops.disparity_offsets(d, 3), w, padding=1))  # the general op's definition


def test_cat_channels_export_path_equals_the_custom_op():
    parts = [torch.randn(2, c, 4, 5).contiguous(memory_format=NHWC) for c in (1, 7, 3)] + [torch.randn(2, 2, 4, 5)]
    torch.testing.assert_close(exported(cat_channels, parts), cat_channels(parts), rtol=0, atol=0)


@pytest.mark.parametrize("arch", ["fadnets", "esnet", "esnet_m"])
def test_every_network_takes_only_traceable_paths_under_export_mode(arch, no_custom_functions):
    torch.manual_seed(0)
    model = build_model(arch, width=0.0625).eval()
    left, right = torch.randn(2, 1, 3, 64, 128)
    with torch.no_grad():
        ours = exported(model, left, right).disparity
    assert ours.shape == (1, 1, 64, 128)


def test_export_mode_is_restored():
    assert not ops.exporting()
    with pytest.raises(RuntimeError), ops.export_mode():
        assert ops.exporting()
        raise RuntimeError
    assert not ops.exporting()


# ------------------------------------------------------------------------------ ONNX


def test_sizes():
    assert parse_size("128x256") == (128, 256)
    for bad in ("128", "100x256", "0x64", "axb"):
        with pytest.raises(ExportError):
            parse_size(bad)


@needs_onnx
@pytest.mark.parametrize("arch", ["fadnets", "esnet", "esnet_m"])
def test_onnxruntime_matches_pytorch_for_every_network(arch, tmp_path):
    import onnxruntime as ort

    torch.manual_seed(1)
    model = build_model(arch, width=0.0625)
    out = tmp_path / f"{arch}.onnx"
    parity = export_onnx(model, out, size=(64, 128), tolerance=float("inf"))
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["left", "right"]
    assert [tuple(i.shape) for i in session.get_inputs()] == [(1, 3, 64, 128)] * 2
    left, right = parity_inputs((64, 128), seed=0)["rendered"]
    got = session.run(["disparity"], {"left": left.numpy(), "right": right.numpy()})[0]
    want = predict(model, left, right).disparity.numpy()
    assert got.shape == (1, 1, 64, 128)
    # An untrained network answers up to thousands of px: compare relative to that.
    scale = max(1.0, float(np.abs(want).max()))
    assert np.abs(got - want).max() <= 1e-5 * scale
    assert parity.max_abs_diff <= 1e-5 * scale


# One tiny ESNet trained through the product (the train stage kind on the synthetic Scene Flow world).
SMOKE = {
    "data": "sf:train",
    "rounds": [{"weights": [1, 0.5, 0.25, 0, 0, 0, 0], "iterations": 6}],
    "batch_size": 2,
    "crop": [64, 128],
    "lr": 1e-3,
    "runtime": {"num_workers": 0, "log_every": 1},
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory, sf_root):
    cfg = get_kind("train").Config.model_validate(SMOKE)
    datasets = {"sf": lambda split: SceneFlow(sf_root, split=split or "train")}
    work = tmp_path_factory.mktemp("smoke")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ctx = LocalContext("smoke", cfg, ModelConfig(arch="esnet", width=0.0625), work / "smoke", datasets, seed=3)
        result = get_kind("train").run(ctx)
    finally:
        torch.set_num_threads(n)
    return result.checkpoint


PARITY_LINE = re.compile(r"max \|onnxruntime - pytorch\| ([0-9.]+) px")


@needs_onnx
@pytest.mark.slow
def test_smoke_trained_esnet_exports_at_128x256_within_a_hundredth_of_a_pixel(trained, tmp_path, sf_root):
    import onnxruntime as ort

    out = tmp_path / "esnet.onnx"
    r = CliRunner().invoke(main, ["export", "--checkpoint", str(trained), "--out", str(out), "--size", "128x256"])
    assert r.exit_code == 0, r.output
    reported = float(PARITY_LINE.search(r.output).group(1))
    assert reported <= 0.01
    # Our own check, not the command's word: a real pair of the training world, resized to the graph's size.
    model = load_model(trained)
    sample = SceneFlow(sf_root, split="test")[0]
    from esnet.data import normalize

    views = [torch.from_numpy(normalize(sample[k])).permute(2, 0, 1)[None] for k in ("left", "right")]
    views = [torch.nn.functional.interpolate(v, size=(128, 256), mode="bilinear", align_corners=False) for v in views]
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    got = session.run(["disparity"], {"left": views[0].numpy(), "right": views[1].numpy()})[0]
    want = predict(model, *views).disparity.numpy()
    assert got.shape == want.shape == (1, 1, 128, 256)
    assert want.max() > 0.5  # trained a little: a disparity map, not zeros
    assert np.abs(got - want).max() <= 0.01
    print(f"ONNX parity at 128x256: command {reported:.6f} px, test pair {np.abs(got - want).max():.6f} px")


@needs_onnx
def test_export_refuses_and_writes_nothing_when_onnxruntime_disagrees(tmp_path, monkeypatch):
    ckpt = save_model(build_model("esnet", width=0.0625), tmp_path / "m.pt")
    real = warping._gather_rows
    # a wrong export path
    monkeypatch.setattr(warping, "_gather_rows", lambda x, px, padding: real(x, px + 0.5, padding))
    out = tmp_path / "m.onnx"
    r = CliRunner().invoke(main, ["export", "--checkpoint", str(ckpt), "--out", str(out), "--size", "64x128"])
    assert r.exit_code == 2, r.output
    assert len(r.output.strip().splitlines()) == 1 and "onnxruntime differs from PyTorch" in r.output
    assert list(tmp_path.iterdir()) == [ckpt]  # no .onnx, no temp file


def test_export_without_onnx_says_how_to_install(tmp_path, monkeypatch):
    ckpt = save_model(build_model("esnet", width=0.0625), tmp_path / "m.pt")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    r = CliRunner().invoke(main, ["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "m.onnx")])
    assert r.exit_code == 2, r.output
    assert len(r.output.strip().splitlines()) == 1
    assert "onnxruntime" in r.output and "make setup" in r.output and ".[export]" in r.output
    assert not (tmp_path / "m.onnx").exists()


@needs_onnx
def test_export_bad_size_and_missing_checkpoint_are_one_line(tmp_path):
    ckpt = save_model(build_model("fadnets", width=0.0625), tmp_path / "m.pt")
    for args in (["--checkpoint", str(ckpt), "--size", "100x256"], ["--checkpoint", str(tmp_path / "none.pt")]):
        r = CliRunner().invoke(main, ["export", *args, "--out", str(tmp_path / "m.onnx")])
        assert r.exit_code == 2, r.output
        assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "m.onnx").exists()


# ------------------------------------------------------------------------------ evaluate --format kitti, --device


def test_evaluate_writes_the_kitti_submission_layout(trained, kitti_root, tmp_path):
    from esnet.data import KITTI2015
    from stages.evaluation import predictions

    out = tmp_path / "sub"
    args = ["evaluate", "--checkpoint", str(trained), "--data", f"kitti2015={kitti_root}:all"]
    r = CliRunner().invoke(main, [*args, "--save-predictions", str(out), "--format", "kitti", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    dataset = KITTI2015(kitti_root, split="all")
    names = sorted(p.name for p in (out / "disp_0").iterdir())
    assert names == sorted(f"{s.split('/')[-1]}.png" for s in (dataset[i]["id"] for i in range(len(dataset))))
    assert all(re.fullmatch(r"\d{6}_10\.png", n) for n in names)
    assert list(out.iterdir()) == [out / "disp_0"]
    for result in predictions(load_model(trained), dataset, torch.device("cpu")):
        path = out / "disp_0" / f"{result.sample['id'].split('/')[-1]}.png"
        disparity, valid = read_disparity_png(path)  # KITTI's reader: uint16 / 256
        assert disparity.shape == result.sample["left"].shape[:2]  # the original size
        want = np.clip(np.round(np.clip(result.disparity, 0, None) * 256), 0, 65535) / 256
        hit = want > 0
        assert np.abs(disparity - want)[hit].max() <= 1e-6
        assert valid[hit].all()


def test_evaluate_kitti_format_names_other_data_by_index(trained, sf_root, tmp_path):
    out = tmp_path / "sub"
    args = ["evaluate", "--checkpoint", str(trained), "--data", f"sceneflow={sf_root}:test"]
    r = CliRunner().invoke(main, [*args, "--save-predictions", str(out), "--format", "kitti", "--max-pairs", "2"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (out / "disp_0").iterdir()) == ["000000_10.png", "000001_10.png"]
    d, _ = read_disparity_png(out / "disp_0" / "000000_10.png")
    assert d.shape == (128, 256)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_one_line_exit_2(tmp_path, sf_root):
    ckpt = save_model(build_model("esnet", width=0.0625), tmp_path / "m.pt")
    left = next((sf_root / "FlyingThings3D").rglob("left/*.png"))
    right = left.parent.parent / "right" / left.name
    runs = [
        ["evaluate", "--checkpoint", str(ckpt), "--data", f"sceneflow={sf_root}:test", "--device", "cuda"],
        ["predict", "--checkpoint", str(ckpt), str(left), str(right), "--out", str(tmp_path / "d.pfm"), "--device",
         "cuda"],
    ]  # fmt: skip
    for args in runs:
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2, r.output
        assert len(r.output.strip().splitlines()) == 1 and "CUDA" in r.output
    assert not (tmp_path / "d.pfm").exists()


def test_predict_runs_on_the_device_asked_for(tmp_path, sf_root):
    ckpt = save_model(build_model("esnet", width=0.0625), tmp_path / "m.pt")
    left = next((sf_root / "FlyingThings3D").rglob("left/*.png"))
    right = left.parent.parent / "right" / left.name
    r = CliRunner().invoke(
        main, ["predict", "--checkpoint", str(ckpt), str(left), str(right), "--out", str(tmp_path / "d.png"),
               "--device", "auto"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert (tmp_path / "d.png").exists()
