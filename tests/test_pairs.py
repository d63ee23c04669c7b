"""The `pairs` dataset kind: a user's own left/ right/ [disparity/] folder matched by file name, through the dataset
and the CLI (`data check`, `run` with pretrain and evaluate stages, `evaluate --save-predictions`).

Files are written here with cv2 and a PFM writer of this file's own, and read back through esnet.data."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from esnet.data import DATASET_KINDS, DataError, Pairs, build_dataset
from orchestrator.cli import main

W, H = 128, 64

PIPELINE = """\
name: own_pairs
experiment: own-pairs
model: {arch: esnet, width: 0.0625}
runtime: {num_workers: 0, log_every: 1, checkpoint_every: 100, progress: false}
datasets:
  mine: {kind: pairs, root: "${MY_PAIRS}"}
  truth: {kind: pairs, root: "${MY_TRUTH}"}
stages:
STAGES"""
ADAPT_AND_SCORE = """\
  adapt: {kind: pretrain, data: mine, batch_size: 2, crop: [64, 128], iterations: 2}
  score: {kind: evaluate, from: adapt, data: truth, visualize: 1}
"""


def texture(seed: int, channels: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = (H, W + 16) if channels == 1 else (H, W + 16, channels)
    return rng.integers(0, 256, shape, dtype=np.uint8)


def put_pair(root: Path, name: str, seed: int, left_ext: str = ".png", right_ext: str = ".png") -> None:
    """A left image and its right view, where every pixel sits 8 px further left (disparity 8, what `folder`'s
    disparity files say; BGR or gray, as cv2 writes them)."""
    t = texture(seed)
    for side, ext, img in (("left", left_ext, t[:, :W]), ("right", right_ext, t[:, 8 : 8 + W])):
        (root / side).mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(root / side / (name + ext)), img)


def pfm_bytes(d: np.ndarray) -> bytes:
    """A little-endian `Pf` file, rows bottom-to-top (written independently of esnet.data.io.write_pfm)."""
    h, w = d.shape
    return f"Pf\n{w} {h}\n-1.0\n".encode() + np.flipud(d).astype("<f4").tobytes()


def folder(tmp_path: Path, names=("a", "b", "c", "d"), disparity: str | None = None) -> Path:
    root = tmp_path / "pairs"
    for i, n in enumerate(names):
        put_pair(root, n, i)
        if disparity == "pfm":
            (root / "disparity").mkdir(exist_ok=True)
            (root / "disparity" / f"{n}.pfm").write_bytes(pfm_bytes(np.full((H, W), 8.0, np.float32)))
        elif disparity == "png":
            (root / "disparity").mkdir(exist_ok=True)
            assert cv2.imwrite(str(root / "disparity" / f"{n}.png"), np.full((H, W), 8 * 256, np.uint16))
    return root


def invoke(*args, env: dict | None = None):
    return CliRunner().invoke(main, [str(a) for a in args], env={"MLFLOW_TRACKING_URI": None, **(env or {})})


def one_error_line(result) -> str:
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    return lines[0]


# --------------------------------------------------------------------------------------------- the dataset


def test_pairs_are_matched_by_name_across_png_and_jpg_and_sorted(tmp_path):
    root = tmp_path / "pairs"
    put_pair(root, "b", 1, ".jpg", ".png")
    put_pair(root, "a", 0, ".png", ".jpeg")
    put_pair(root, "c", 2, ".JPG", ".jpg")
    (root / "left" / ".DS_Store").write_bytes(b"\0")  # hidden files are not pairs
    ds = build_dataset("pairs", root)
    assert isinstance(ds, Pairs) and ds.name == "pairs" and len(ds) == 3
    assert [p.id for p in ds.pairs] == ["a", "b", "c"]
    assert [p.right.name for p in ds.pairs] == ["a.jpeg", "b.png", "c.jpg"]
    assert not ds.has_ground_truth and ds.keys == {"id", "left", "right"}
    s = ds[0]
    assert s["id"] == "a" and s["left"].dtype == np.uint8 and s["left"].shape == (H, W, 3)
    bgr = texture(0)[:, :W]
    np.testing.assert_array_equal(s["left"], bgr[:, :, ::-1])  # RGB, as every kind returns
    assert build_dataset("pairs", root, "all").identity() == ds.identity()
    with pytest.raises(ValueError, match="one split, 'all'"):
        build_dataset("pairs", root, "train")


def test_gray_images_come_back_with_three_channels(tmp_path):
    root = tmp_path / "pairs"
    for side in ("left", "right"):
        (root / side).mkdir(parents=True)
        assert cv2.imwrite(str(root / side / "g.png"), texture(5, channels=1)[:, :W])
    s = Pairs(root)[0]
    assert s["left"].shape == (H, W, 3) and (s["left"][..., 0] == s["left"][..., 2]).all()


def test_identity_follows_the_files(tmp_path):
    root = folder(tmp_path, names=("a", "b"))
    first = Pairs(root).identity()
    assert Pairs(root).identity() == first
    put_pair(root, "c", 9)
    assert Pairs(root).identity() != first
    (root / "left" / "c.png").unlink()
    (root / "right" / "c.png").unlink()
    assert Pairs(root).identity() == first
    (root / "right" / "b.png").write_bytes((root / "right" / "b.png").read_bytes() + b"\0")  # changed content
    assert Pairs(root).identity() != first


def test_ground_truth_from_pfm_marks_inf_nan_and_non_positive_invalid(tmp_path):
    root = folder(tmp_path, names=("a",))
    d = np.linspace(1, 40, H * W, dtype=np.float32).reshape(H, W)
    d[0, 0], d[1, 1], d[2, 2], d[3, 3] = np.inf, np.nan, 0.0, -4.0
    (root / "disparity").mkdir()
    (root / "disparity" / "a.pfm").write_bytes(pfm_bytes(d))
    ds = Pairs(root)
    assert ds.has_ground_truth and {"disparity", "valid"} <= ds.keys
    s = ds[0]
    bad = np.zeros((H, W), bool)
    bad[[0, 1, 2, 3], [0, 1, 2, 3]] = True
    np.testing.assert_array_equal(s["valid"], ~bad)
    np.testing.assert_array_equal(s["disparity"][~bad], d[~bad])  # top row first: the file's rows are flipped back
    assert (s["disparity"][bad] == 0).all() and s["disparity"].dtype == np.float32


def test_ground_truth_from_16_bit_png_is_value_over_256_with_0_invalid(tmp_path):
    root = folder(tmp_path, names=("a", "b"))
    raw = np.arange(H * W, dtype=np.uint16).reshape(H, W) * 7
    (root / "disparity").mkdir()
    assert cv2.imwrite(str(root / "disparity" / "a.png"), raw)
    (root / "disparity" / "b.pfm").write_bytes(pfm_bytes(np.full((H, W), 3.5, np.float32)))  # formats may mix
    ds = Pairs(root)
    a, b = ds[0], ds[1]
    assert a["valid"][0, 0] == np.False_ and a["valid"].sum() == H * W - 1
    np.testing.assert_allclose(a["disparity"], raw / 256.0, rtol=0, atol=1e-6)
    assert (b["disparity"] == 3.5).all() and b["valid"].all()


@pytest.mark.parametrize(
    ("damage", "named", "problem"),
    [
        (lambda r: (r / "right" / "b.png").unlink(), "left/b.png", "no right image"),
        (lambda r: (r / "left" / "c.png").unlink(), "right/c.png", "no left image"),
        (lambda r: put_pair(r, "a", 0, ".jpg", ".jpg"), "left/a.png", "two files named 'a'"),
        (lambda r: (r / "left" / "notes.txt").write_text("x"), "left/notes.txt", "not a .png, .jpg, .jpeg file"),
        (lambda r: (r / "disparity" / "b.pfm").unlink(), "left/b.png", "no disparity"),
        (lambda r: (r / "disparity" / "z.pfm").write_bytes(b"Pf"), "disparity/z.pfm", "disparity without a pair"),
    ],
    ids=["no-right", "no-left", "two-lefts", "not-an-image", "no-disparity", "lone-disparity"],
)
def test_names_without_a_partner_exit_2_naming_the_file(tmp_path, damage, named, problem):
    root = folder(tmp_path, disparity="pfm")
    damage(root)
    with pytest.raises(DataError, match=problem):
        Pairs(root)
    check = invoke("data", "check", "pairs", root)
    assert check.exit_code == 2, check.output
    line = one_error_line(check)
    assert line.startswith(f"error: {root / named}: ") and problem in line, line


def test_missing_and_empty_folders_say_what_is_expected(tmp_path):
    with pytest.raises(DataError, match=r"does not exist.*<root>/left/<name>\.png"):
        Pairs(tmp_path / "nope")
    (tmp_path / "empty" / "left").mkdir(parents=True)
    with pytest.raises(DataError, match="no pairs stereo pairs found"):
        Pairs(tmp_path / "empty")


def corrupt(root: Path) -> tuple[Path, str]:
    path = root / "right" / "b.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)
    return path, "truncated PNG"


def not_an_image(root: Path) -> tuple[Path, str]:
    path = root / "left" / "c.png"
    path.write_bytes(b"this is not a picture")
    return path, "not a decodable image"


def right_of_another_size(root: Path) -> tuple[Path, str]:
    path = root / "right" / "b.png"
    assert cv2.imwrite(str(path), texture(1)[: H // 2, :W])
    return path, f"right image is {W}x{H // 2} but the left image"


def disparity_of_another_size(root: Path) -> tuple[Path, str]:
    path = root / "disparity" / "d.pfm"
    path.write_bytes(pfm_bytes(np.ones((H, W + 2), np.float32)))
    return path, "does not match the left image"


def eight_bit_disparity_png(root: Path) -> tuple[Path, str]:
    (root / "disparity" / "a.pfm").unlink()
    path = root / "disparity" / "a.png"
    assert cv2.imwrite(str(path), np.full((H, W), 8, np.uint8))
    return path, "must be 16-bit"


@pytest.mark.parametrize(
    "damage", [corrupt, not_an_image, right_of_another_size, disparity_of_another_size, eight_bit_disparity_png]
)
def test_a_bad_file_exits_2_in_one_line_naming_it_and_run_creates_nothing(tmp_path, damage):
    root = folder(tmp_path, disparity="pfm")
    path, problem = damage(root)
    check = invoke("data", "check", "pairs", root)
    assert check.exit_code == 2, check.output
    bad = [line for line in check.stderr.splitlines() if line.strip()]
    assert len(bad) == 1 and bad[0].startswith(f"bad: {path}: ") and problem in bad[0], check.output
    assert "Traceback" not in check.output

    pipeline = tmp_path / "own.yaml"
    pipeline.write_text(PIPELINE.replace("STAGES", "  score: {kind: evaluate, data: truth}\n"))
    ws = tmp_path / "ws"
    run = invoke("run", pipeline, "--workspace", ws, env={"MY_PAIRS": str(root), "MY_TRUTH": str(root)})
    assert run.exit_code == 2, run.output
    line = one_error_line(run)
    assert line.startswith(f"error: {path}: ") and problem in line, line
    assert not ws.exists()


def test_data_check_of_a_good_folder_reports_pairs_and_disparity(tmp_path):
    root = folder(tmp_path, disparity="png")
    check = invoke("data", "check", "pairs", root)
    assert check.exit_code == 0, check.output
    assert f"pairs at {root} (split default): 4 pairs, 0 bad" in check.output
    assert "disparity 8.00..8.00 px, valid pixels 100.0% on average" in check.output
    shutil.rmtree(root / "disparity")
    check = invoke("data", "check", "pairs", root)
    assert check.exit_code == 0 and "4 pairs, 0 bad" in check.output, check.output
    assert "no ground truth (no disparity files): fit for pretrain and predictions" in check.output


# --------------------------------------------------------------------------------------------- pipelines


def test_pretrain_on_own_pairs_then_evaluate_where_there_is_ground_truth(tmp_path, store, one_thread):
    mine = folder(tmp_path / "mine")
    truth = folder(tmp_path / "truth", names=("x", "y"), disparity="pfm")
    pipeline = tmp_path / "own.yaml"
    pipeline.write_text(PIPELINE.replace("STAGES", ADAPT_AND_SCORE))
    ws = tmp_path / "ws"
    ws.mkdir()
    shutil.copy(store, ws / "mlflow.db")
    env = {"MY_PAIRS": str(mine), "MY_TRUTH": str(truth)}
    plan = invoke("plan", pipeline, "--workspace", ws, env=env)
    assert plan.exit_code == 0 and "schedule P*" in plan.output, plan.output
    run = invoke("run", pipeline, "--workspace", ws, env=env)
    assert run.exit_code == 0, run.output
    record = json.loads((ws / "pipelines" / "own_pairs" / "seed-0.json").read_text())
    metrics = record["stages"]["score"]["metrics"]
    assert {"epe", "d1_all"} <= set(metrics) and np.isfinite(metrics["epe"]), metrics
    assert (ws / "stages" / record["keys"]["adapt"] / "final.pt").exists()


@pytest.mark.parametrize(
    ("stages", "problem"),
    [
        (ADAPT_AND_SCORE, "stage 'score' field 'data': pairs dataset 'truth' at {root} has no ground truth"),
        (
            "  sup: {kind: train, data: truth, crop: [64, 128], preset: kitti, iterations_per_round: 1}\n",
            "stage 'sup' field 'data': pairs dataset 'truth' at {root} has no ground truth",
        ),
        (
            "  adapt: {kind: pretrain, data: mine, val: truth, crop: [64, 128], iterations: 1}\n",
            "stage 'adapt' field 'val': pairs dataset 'truth' at {root} has no ground truth (no disparity files), and "
            "validation reports errors against it (add them: expected",
        ),
    ],
    ids=["evaluate", "train", "val"],
)
def test_scoring_on_pairs_without_ground_truth_exits_2_before_anything_runs(tmp_path, stages, problem):
    mine = folder(tmp_path / "mine")
    pipeline = tmp_path / "own.yaml"
    pipeline.write_text(PIPELINE.replace("STAGES", stages))
    ws = tmp_path / "ws"
    run = invoke("run", pipeline, "--workspace", ws, env={"MY_PAIRS": str(mine), "MY_TRUTH": str(mine)})
    assert run.exit_code == 2, run.output
    line = one_error_line(run)
    assert line.startswith(f"error: {pipeline}:") and problem.format(root=mine) in line, line
    assert "disparity/<name>.pfm" in line, line
    assert not ws.exists()


def test_evaluate_command_writes_one_prediction_per_pair_without_ground_truth(tmp_path, one_thread):
    from esnet.data import read_pfm
    from esnet.models import build_model, save_model

    mine = folder(tmp_path / "mine", names=("a", "b"))
    ckpt = tmp_path / "m.pt"
    save_model(build_model("esnet", width=0.0625), ckpt, stage="t", seed=0, steps=0)
    out = tmp_path / "pred"
    result = invoke("evaluate", "--checkpoint", ckpt, "--data", f"pairs={mine}", "--save-predictions", out)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["a.pfm", "b.pfm"]
    assert read_pfm(out / "a.pfm").shape == (H, W)


def test_evaluate_and_predict_at_a_scale_score_and_write_at_the_pairs_own_size(tmp_path, one_thread):
    from esnet.data import read_pfm
    from esnet.models import build_model, save_model

    truth = folder(tmp_path / "t", names=("a", "b"), disparity="pfm")
    old, new = tmp_path / "old.pt", tmp_path / "new.pt"
    model = build_model("esnet", width=0.0625)
    save_model(model, old, stage="t", seed=0, steps=0)  # records no training range, as checkpoints before it
    model.reference_disparity = 1.0  # an untrained net answers small disparities: pretend it was trained on tinier
    save_model(model, new, stage="t", seed=0, steps=0)
    report = tmp_path / "r.json"
    pred = tmp_path / "pred"
    ok = invoke("evaluate", "--checkpoint", new, "--data", f"pairs={truth}", "--scale", "0.5", "--json", report,
                "--save-predictions", pred)  # fmt: skip
    assert ok.exit_code == 0, ok.output
    assert [p["scale"] for p in json.loads(report.read_text())["pairs"]] == [0.5, 0.5]
    assert read_pfm(pred / "a.pfm").shape == (H, W)
    auto = invoke("evaluate", "--checkpoint", new, "--data", f"pairs={truth}", "--scale", "auto", "--json", report)
    assert auto.exit_code == 0, auto.output
    assert all(0.125 <= p["scale"] <= 1 for p in json.loads(report.read_text())["pairs"])
    for args, phrase in [
        (("--checkpoint", old, "--scale", "auto"), "records no training disparity range for --scale auto"),
        (("--method", "sgbm", "--scale", "0.5"), "--scale applies to a network under the devkit protocol only"),
    ]:
        bad = invoke("evaluate", "--data", f"pairs={truth}", *args)
        assert bad.exit_code == 2 and phrase in one_error_line(bad), bad.output
    for value, phrase in [("9", "a factor must lie in (0, 4]"), ("big", "is neither a factor nor 'auto'")]:
        bad = invoke("evaluate", "--checkpoint", new, "--data", f"pairs={truth}", "--scale", value)  # click's usage
        assert bad.exit_code == 2 and phrase in bad.output.strip().splitlines()[-1] and "Traceback" not in bad.output
    # `predict` defaults to auto, and falls back to the native size where the checkpoint records no range.
    left, right = truth / "left" / "a.png", truth / "right" / "a.png"
    native = invoke("predict", "--checkpoint", old, left, right, "--out", tmp_path / "d.pfm")
    assert native.exit_code == 0 and native.output.strip().endswith("(scale 1, refine 7, match 0, passes 1, sgm on)"), (
        native.output
    )
    assert read_pfm(tmp_path / "d.pfm").shape == (H, W)


# --------------------------------------------------------------------------------------------- one list of kinds


def test_the_orchestrator_knows_every_dataset_kind_of_esnet():
    from orchestrator import spec
    from orchestrator.cli import check

    assert spec.DATASET_KINDS == DATASET_KINDS and set(spec.SCHEDULE_TAGS) == set(DATASET_KINDS)
    assert tuple(check.params[0].type.choices) == DATASET_KINDS


@pytest.mark.slow
def test_the_real_pairs_pipeline_scores_zero_shot_sgbm_and_adapted_side_by_side(tmp_path, store, one_thread):
    """pipelines/bench/real_pairs.yaml, shrunk by --set, on a folder with ground truth: the comparison its comment
    gives is one row with the network before and after adaptation (each also refined) and SGBM, each scored on
    the same pairs."""
    truth = folder(tmp_path, disparity="pfm")
    ws = tmp_path / "ws"
    ws.mkdir()
    shutil.copy(store, ws / "mlflow.db")
    small = ["model.width=0.0625", "runtime.progress=false", "datasets.sf.synthetic.pairs=8",
             "datasets.sf.synthetic.test_pairs=2", "datasets.sf.synthetic.size=[256,128]",
             "stages.sf.iterations_per_round=2", "stages.sf.bn_recalibrate=1", "stages.real_pre.iterations=2",
             "stages.real_pre.crop=[64,128]", "stages.real_sgbm.sgbm.num_disparities=16"]  # fmt: skip
    pipeline = Path(__file__).resolve().parents[1] / "pipelines" / "bench" / "real_pairs.yaml"
    sets = [a for s in small for a in ("--set", s)]
    run = invoke("run", pipeline, "--workspace", ws, *sets, env={"PAIRS_ROOT": str(truth)})
    assert run.exit_code == 0, run.output
    stages = ("real_zero", "real_adapted", "real_sgbm", "real_zero_refined", "real_adapted_refined")
    names = [f"{stage}/{m}" for stage in stages for m in ("epe", "bad2")]
    args = ["compare", pipeline, "--workspace", ws, "--format", "json"]
    [row] = json.loads(invoke(*args, *[a for n in names for a in ("--metric", n)]).output)
    assert all(row[n]["n"] == 1 for n in names), row
    assert row["real_sgbm/epe"]["mean"] < 2.0  # an 8-px shift of a random texture: SGBM finds it
    record = json.loads((ws / "pipelines" / "real_pairs" / "seed-0.json").read_text())
    assert record["stages"]["real_zero"]["metrics"]["count"] == 4  # every pair of the folder, scored
