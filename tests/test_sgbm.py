"""The classical baseline: esnet.classical's StereoSGBM (recovers known disparities, fills holes densely), the
`method: sgbm` evaluate stage (spec rules, keys, a run and its row in `compare`) and `orchestrate evaluate --method
sgbm`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from esnet.classical import SGBMParams, effective_num_disparities, fill_holes, sgbm_disparity, sgbm_matches
from orchestrator.cli import main
from orchestrator.graph import plan_identity, stage_keys
from orchestrator.spec import SpecError, load_pipeline
from stages.kinds_config import EvaluateConfig


def _textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (3, 3), 0)


def test_sgbm_recovers_a_constant_disparity():
    h, w, d = 64, 160, 9
    scene = _textured(h, w + d)
    left, right = scene[:, :w], scene[:, d : d + w]  # right(x - d) = left(x)
    pred = sgbm_disparity(left, right)
    assert pred.shape == (h, w) and pred.dtype == np.float32 and np.isfinite(pred).all()
    assert np.abs(pred - d).mean() < 0.1
    # float RGB in [0, 1] is the same image
    np.testing.assert_array_equal(sgbm_disparity(left / 255.0, right / 255.0), pred)


def test_sgbm_matches_leave_the_unmatched_pixels_open_and_the_dense_map_fills_them():
    h, w, d = 64, 160, 9
    scene = _textured(h, w + d)
    left, right = scene[:, :w], scene[:, d : d + w]
    disp, valid = sgbm_matches(left, right, num_disparities=16)
    assert disp.dtype == np.float32 and valid.dtype == bool and disp.shape == valid.shape == (h, w)
    assert not valid[:, :15].any()  # the band left of the search range cannot be matched
    inner = valid[:, :-1]  # OpenCV keeps 0s in the last column; the losses drop disparities of 0
    assert inner[:, 16:].mean() > 0.9 and np.abs(disp[:, :-1][inner] - d).max() < 1.0  # what is kept is right
    assert (disp[~valid] == 0).all()
    np.testing.assert_array_equal(sgbm_disparity(left, right, num_disparities=16), fill_holes(disp, ~valid))


def test_sgbm_recovers_a_planar_disparity():
    """A slanted plane d(x) = 4 + 0.05 x, rendered exactly by sampling one texture row by row."""
    h, w = 48, 192
    texture = _textured(h, 2 * w, seed=1).astype(np.float32)
    xs = np.arange(w, dtype=np.float32)
    disp = 4.0 + 0.05 * xs
    # left(x) = T(x + 40), right(x - d(x)) = left(x): right(u) = T(u + d + 40) at u = x - d
    cols = np.arange(2 * w)
    left = np.stack([np.interp(xs + 40, cols, texture[y, :, c]) for y in range(h) for c in range(3)], -1)
    left = left.reshape(w, h, 3).transpose(1, 0, 2)
    u = xs - disp  # where each left pixel lands in the right view (increasing in x)
    right = np.stack([np.interp(xs, u, left[y, :, c]) for y in range(h) for c in range(3)], -1)
    right = right.reshape(w, h, 3).transpose(1, 0, 2)
    pred = sgbm_disparity(left.round().astype(np.uint8), right.round().astype(np.uint8), num_disparities=32)
    err = np.abs(pred - disp[None])
    # SGBM matches from column num_disparities on (the band left of it is filled from the right); the last
    # columns' matches fall outside the rendered right view
    assert err[:, 32:-4].mean() < 0.25 and err[:, 32:-4].max() < 1.0


def _slow_fill(d: np.ndarray, bad: np.ndarray) -> np.ndarray:
    out = d.astype(np.float32).copy()
    for y in range(d.shape[0]):
        for x in range(d.shape[1]):
            if not bad[y, x]:
                continue
            lefts = [i for i in range(x - 1, -1, -1) if not bad[y, i]]
            rights = [i for i in range(x + 1, d.shape[1]) if not bad[y, i]]
            out[y, x] = d[y, lefts[0]] if lefts else d[y, rights[0]] if rights else 0.0
    return out


def test_fill_holes_takes_the_left_neighbour_else_the_right():
    d = np.array(
        [
            [-1, -1, 5, -1, -1, 7, -1],
            [1, -1, -1, 2, 3, -1, -1],
            [-1, -1, -1, -1, -1, -1, -1],
            [4, 4, 4, 4, 4, 4, 4],
        ],
        np.float32,
    )
    filled = fill_holes(d, d < 0)
    expected = np.array(
        [[5, 5, 5, 5, 5, 7, 7], [1, 1, 1, 2, 3, 3, 3], [0, 0, 0, 0, 0, 0, 0], [4, 4, 4, 4, 4, 4, 4]], np.float32
    )
    np.testing.assert_array_equal(filled, expected)
    rng = np.random.default_rng(0)
    for _ in range(20):
        d = rng.uniform(0, 50, (5, 17)).astype(np.float32)
        bad = rng.random((5, 17)) < rng.uniform(0.1, 0.95)
        filled = fill_holes(np.where(bad, -1.0, d), bad)
        np.testing.assert_array_equal(filled, _slow_fill(d, bad))
        assert (filled >= 0).all()


def test_sgbm_leaves_no_hole_and_keeps_the_range_inside_the_image():
    left = _textured(32, 40)
    pred = sgbm_disparity(left, np.roll(left, -3, axis=1))  # 40 px wide: the range drops to 32
    assert np.isfinite(pred).all() and (pred >= 0).all()
    assert effective_num_disparities(128, 40) == 32 and effective_num_disparities(128, 448) == 128
    assert effective_num_disparities(64, 1000) == 64 and effective_num_disparities(128, 10) == 16
    assert SGBMParams().penalties() == (216, 864)  # 8 * 3 * 3**2, 32 * 3 * 3**2
    with pytest.raises(ValueError, match="multiple of 16"):
        SGBMParams(num_disparities=100)


# --------------------------------------------------------------------------------------------- the stage kind


def _pipeline(tmp_path: Path, name: str, stages: str, model: str = "{arch: esnet, width: 0.0625}") -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(
        f"name: {name}\nexperiment: sgbm-test\nmodel: {model}\n"
        "runtime: {num_workers: 0, progress: false}\n"
        "datasets:\n  k: {kind: kitti2015, synthetic: {pairs: 6, seed: 3, size: [256, 128], test_pairs: 1}}\n"
        f"stages:\n{stages}"
    )
    return path


def test_sgbm_stage_rules_and_labels(tmp_path):
    bad = _pipeline(
        tmp_path,
        "bad",
        "  t: {kind: train, data: k:train, preset: kitti}\n  e: {kind: evaluate, method: sgbm, from: t, data: k:val}\n",
    )
    with pytest.raises(SpecError) as info:
        load_pipeline(bad)
    assert str(info.value).startswith(f"{bad}:9:") and "remove `from:`" in str(info.value)
    assert "\n" not in str(info.value)
    result = CliRunner().invoke(main, ["plan", str(bad), "--workspace", str(tmp_path / "w")])
    assert result.exit_code == 2 and f"{bad}:9:" in result.output and "Traceback" not in result.output
    stray = _pipeline(tmp_path, "stray", "  e: {kind: evaluate, data: k:val, sgbm: {block_size: 5}}\n")
    with pytest.raises(SpecError, match=r"stray\.yaml:8:.*`sgbm` parameters apply to `method: sgbm` only"):
        load_pipeline(stray)
    even = _pipeline(tmp_path, "even", "  e: {kind: evaluate, method: sgbm, data: k:val, sgbm: {block_size: 4}}\n")
    with pytest.raises(SpecError, match="block_size 4 must be odd"):
        load_pipeline(even)
    # a network evaluation without `from:` still scores the untrained network, as before
    untrained = load_pipeline(_pipeline(tmp_path, "untrained", "  e: {kind: evaluate, data: k:val}\n"))
    assert (untrained.schedule, untrained.model_label) == ("untrained", "esnet")
    only = load_pipeline(_pipeline(tmp_path, "only", "  e: {kind: evaluate, method: sgbm, data: k:val}\n"))
    assert (only.schedule, only.model_label) == ("SGBM", "sgbm")
    mixed = load_pipeline(
        _pipeline(
            tmp_path,
            "mixed",
            "  t: {kind: train, data: k:train, preset: kitti}\n  e: {kind: evaluate, method: sgbm, data: k:val}\n",
        )
    )
    assert (mixed.schedule, mixed.model_label) == ("K", "esnet")


def test_sgbm_keys_hold_its_parameters_not_the_network():
    def key(stages: str, model: str = "{arch: esnet, width: 0.0625}") -> str:
        spec = load_pipeline(_pipeline(Path(tmp), "p", stages, model))
        return stage_keys(spec, plan_identity, "v")["e"]

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        base = key("  e: {kind: evaluate, method: sgbm, data: k:val}\n")
        assert base == key("  e: {kind: evaluate, method: sgbm, data: k:val}\n", "{arch: esnet_m, width: 1.0}")
        assert base != key("  e: {kind: evaluate, method: sgbm, data: k:val, sgbm: {num_disparities: 64}}\n")
        assert base != key("  e: {kind: evaluate, data: k:val}\n")
    assert "method" not in EvaluateConfig.model_validate({"data": "k:val"}).key_fields()  # network keys unchanged


def test_sgbm_pipeline_runs_and_compare_shows_its_row(tmp_path):
    ws = tmp_path / "ws"
    sgbm = _pipeline(tmp_path, "classic", "  e: {kind: evaluate, method: sgbm, data: k:val, visualize: 1}\n")
    result = CliRunner().invoke(main, ["run", str(sgbm), "--workspace", str(ws)])
    assert result.exit_code == 0, result.output
    record = json.loads((ws / "pipelines" / "classic" / "seed-0.json").read_text())
    metrics = record["metrics"]
    assert {"eval/epe", "eval/d1_all", "eval/bad1", "eval/bad2", "eval/bad3", "eval/d1_fg"} <= metrics.keys()
    assert not any("mask" in k for k in metrics)  # ESNet-M's mask metrics are for networks only
    assert metrics["eval/epe"] < 5 and record["schedule"] == "SGBM"
    [key] = record["keys"].values()
    assert len(list((ws / "stages" / key / "visualizations").glob("*.png"))) == 1
    table = CliRunner().invoke(main, ["compare", str(sgbm), "--workspace", str(ws), "--format", "csv"])
    assert table.exit_code == 0, table.output
    header, row = table.output.strip().splitlines()[:2]
    assert header.startswith("schedule,pipeline,model,seeds,eval/epe,eval/d1_all")
    assert row.startswith("SGBM,classic,sgbm,1,") and f"{metrics['eval/epe']:.3f}" in row
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{ws / 'mlflow.db'}")
    exp = client.get_experiment_by_name("sgbm-test")
    [parent] = [r for r in client.search_runs([exp.experiment_id]) if "mlflow.parentRunId" not in r.data.tags]
    assert (parent.data.tags["schedule"], parent.data.tags["model"]) == ("SGBM", "sgbm")
    assert parent.data.metrics["eval/epe"] == pytest.approx(metrics["eval/epe"])


def test_cli_evaluate_method_sgbm_prints_the_same_metrics_as_the_stage(tmp_path, kitti_small):
    from esnet.data import build_dataset
    from stages.evaluation import score, sgbm_predictions

    out = tmp_path / "r.json"
    args = ["evaluate", "--method", "sgbm", "--data", f"kitti2015={kitti_small}:val", "--json", str(out),
            "--visualize", str(tmp_path / "png")]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "epe" in result.output and "d1_all" in result.output
    report = json.loads(out.read_text())
    assert report["method"] == "sgbm" and report["checkpoint"] is None
    expected = score(sgbm_predictions(build_dataset("kitti2015", kitti_small, "val")))
    assert report["metrics"] == pytest.approx(expected)
    assert len(list((tmp_path / "png").glob("*.png"))) == len(report["pairs"])


@pytest.mark.parametrize(
    ("extra", "phrase"),
    [
        ([], "--checkpoint PATH is needed to score a network"),
        (["--method", "sgbm", "--checkpoint", "m.pt"], "takes no --checkpoint"),
    ],
)
def test_cli_evaluate_checkpoint_rules(extra, phrase, kitti_small):
    result = CliRunner().invoke(main, ["evaluate", "--data", f"kitti2015={kitti_small}:val", *extra])
    assert result.exit_code == 2 and phrase in result.output
    assert len(result.output.strip().splitlines()) == 1 and "Traceback" not in result.output
