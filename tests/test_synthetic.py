"""Synthetic stereo worlds: photometric consistency with the ground truth, true occlusions, determinism, and
the real readers (esnet.data.datasets) loading the written layouts unchanged."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from esnet.data import KITTI2015, DrivingStereo, SceneFlow, read_disparity_png, read_pfm
from esnet.data.synthetic import DEFAULT_SIZES, generate, make_pair

W, H = 256, 128
PAIRS = 6


@pytest.fixture(scope="module")
def roots(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("synthetic")
    out = {}
    for kind in ("sceneflow", "drivingstereo", "kitti2015"):
        out[kind] = base / kind
        summary = generate(kind, out[kind], pairs=PAIRS, seed=3, size=(W, H), workers=1)
        assert summary["kind"] == kind and summary["pairs"] == PAIRS and summary["test_pairs"] == 2
        assert summary["size"] == (W, H) and summary["seconds"] >= 0
    return out


def warp_right_to_left(right: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """Reference warp, plain numpy: left_hat(y, x) = right(y, x - d) by linear interpolation along x."""
    h, w = disparity.shape
    xs = np.clip(np.arange(w)[None, :] - disparity, 0, w - 1)
    x0 = np.clip(np.floor(xs).astype(int), 0, w - 2)
    f = (xs - x0)[..., None]
    rows = np.arange(h)[:, None]
    r = right.astype(np.float64)
    return r[rows, x0] * (1 - f) + r[rows, x0 + 1] * f


def warp_errors(samples: list[dict]) -> dict[str, float]:
    """Mean absolute colour error over pixels visible in both views, for the true and two wrong disparities."""
    err = {"true": [], "plus3": [], "times0.8": []}
    for s in samples:
        visible = s["valid"] & ~s["occlusion"]
        left = s["left"].astype(np.float64)
        d = s["disparity"]
        for name, dd in (("true", d), ("plus3", d + 3), ("times0.8", d * 0.8)):
            err[name].append(np.abs(warp_right_to_left(s["right"], dd) - left).mean(-1)[visible])
    return {k: float(np.concatenate(v).mean()) for k, v in err.items()}


# --------------------------------------------------------------------------------------------- photometry


@pytest.mark.parametrize(
    ("kind", "limit"),
    # cleanpass Scene Flow is noise-free; the road kinds carry sensor noise, gain/bias and (DS) JPEG.
    [("sceneflow", 3.0), ("drivingstereo", 8.0), ("kitti2015", 8.0)],
)
def test_ground_truth_reproduces_the_left_view(roots, kind, limit):
    if kind == "sceneflow":
        ds = SceneFlow(roots[kind], "train", "cleanpass")
    elif kind == "drivingstereo":
        ds = DrivingStereo(roots[kind], "train")
    else:
        ds = KITTI2015(roots[kind], "all")
    err = warp_errors([ds[i] for i in range(len(ds))])
    print(kind, {k: round(v, 2) for k, v in err.items()})
    assert err["true"] < limit
    assert err["true"] < 0.35 * min(err["plus3"], err["times0.8"])


def test_finalpass_differs_photometrically_but_stays_consistent(roots):
    clean = SceneFlow(roots["sceneflow"], "train", "cleanpass")
    final = SceneFlow(roots["sceneflow"], "train", "finalpass")
    c, f = clean[0], final[0]
    assert c["id"] == f["id"]
    diff = np.abs(c["left"].astype(int) - f["left"].astype(int)).mean()
    assert 0.5 < diff < 20
    err = warp_errors([final[i] for i in range(len(final))])
    assert err["true"] < 8 and err["true"] < 0.35 * min(err["plus3"], err["times0.8"])


# --------------------------------------------------------------------------------------------- occlusions


def left_of_near_surfaces(d: np.ndarray, occ: np.ndarray) -> tuple[int, int]:
    """(checked, occluded) over far pixels x just left of a rising edge whose near side continues smoothly.

    If d[x+1] - d[x] = J > 1 and the near surface spans x+1 .. x+K continuously (steps < 1 px, all nearer,
    d[x+K] - d[x] <= K), its right-view image covers x - d[x], so pixel x must be labelled occluded.
    """
    checked = occluded = 0
    ys, xs = np.nonzero(d[:, 1:] - d[:, :-1] > 2)
    for y, x in zip(ys, xs, strict=True):
        K = int(np.ceil(d[y, x + 1] - d[y, x])) + 2
        run = d[y, x + 1 : x + 1 + K]
        if len(run) < K or (run <= d[y, x] + 1).any() or (np.abs(np.diff(run)) >= 1).any():
            continue
        if run[-1] - d[y, x] > K - 1:
            continue
        checked += 1
        occluded += int(occ[y, x])
    return checked, occluded


def test_occlusions_are_true_ones():
    """Occlusion labels checked two independent ways: against the right view's own dense disparity, and by the
    geometry of left-view disparity edges."""
    agree = n_vis = confirmed = n_occ = checked = occluded = 0
    falling = []
    for i in range(4):
        p = make_pair("sceneflow", seed=11, index=i, size=(W, H))
        d, occ, dr = p["disparity"], p["occlusion"], p["disparity_right"]
        xr = np.arange(W)[None, :] - d
        # Pixels whose match would leave the right image are labelled occluded (they have no match).
        assert occ[xr < 0].all()
        inside = xr >= 0
        # Visible: the right view shows the same surface at x - d (same disparity, up to slant and rounding).
        j = np.clip(np.rint(xr).astype(int), 0, W - 1)
        dr_at = np.take_along_axis(dr, j, axis=1)
        vis = inside & ~occ
        agree += int((np.abs(dr_at - d) < 1.0)[vis].sum())
        n_vis += int(vis.sum())
        # Occluded (inside the image): the right view shows something nearer there.
        o = inside & occ
        confirmed += int((dr_at > d + 0.5)[o].sum())
        n_occ += int(o.sum())
        # Occlusions sit to the LEFT of nearer surfaces in the left view, not to their right.
        c, k = left_of_near_surfaces(d, occ)
        checked, occluded = checked + c, occluded + k
        falling.append(occ[:, 1:][d[:, 1:] - d[:, :-1] < -2])
    assert n_occ > 0.02 * 4 * W * H
    assert agree / n_vis > 0.97
    assert confirmed / n_occ > 0.9
    assert checked > 100 and occluded / checked > 0.98
    assert np.concatenate(falling).mean() < 0.1


def test_right_view_occlusion_mirrors_the_left():
    p = make_pair("sceneflow", seed=5, index=0, size=(W, H))
    dr, occ_r = p["disparity_right"], p["occlusion_right"]
    xl = np.arange(W)[None, :] + dr
    assert occ_r[xl > W - 1].all()
    j = np.clip(np.rint(xl).astype(int), 0, W - 1)
    vis = (xl <= W - 1) & ~occ_r
    dl_at = np.take_along_axis(p["disparity"], j, axis=1)
    assert (np.abs(dl_at - dr) < 1.0)[vis].mean() > 0.97


# --------------------------------------------------------------------------------------------- layouts


def test_sceneflow_layout(roots):
    root = roots["sceneflow"]
    for pass_ in ("finalpass", "cleanpass"):
        train, test = SceneFlow(root, "train", pass_), SceneFlow(root, "test", pass_)
        assert len(train) == PAIRS and len(test) == 2
        assert {"disparity", "valid", "occlusion"} <= train.keys
    ids = [p.id for p in train.pairs]
    assert {i.split("/")[0] for i in ids} == {"FlyingThings3D", "Monkaa", "Driving"}
    assert all(i.startswith("FlyingThings3D/TEST/A/") for i in (p.id for p in test.pairs))
    s = train[0]
    assert s["left"].shape == (H, W, 3) and s["left"].dtype == np.uint8
    assert s["disparity"].dtype == np.float32 and s["valid"].all()  # dense ground truth
    assert 0 < s["disparity"].max() <= 150 * W / 960 + 1
    for pair in train.pairs:
        # Dense right-view ground truth beside the left one.
        right_pfm = Path(str(pair.sources["disparity"]).replace("/left/", "/right/"))
        dr = read_pfm(right_pfm)
        assert dr.shape == (H, W) and (dr > 0).all()
        assert (Path(str(pair.sources["occlusion"]).replace("/left/", "/right/"))).is_file()
    manifest = json.loads((root / "synthetic.json").read_text())
    assert manifest["kind"] == "sceneflow" and manifest["seed"] == 3 and manifest["size"] == [W, H]
    assert manifest["pairs"] == PAIRS and manifest["complete"] is True


def test_drivingstereo_layout(roots):
    root = roots["drivingstereo"]
    train, test = DrivingStereo(root, "train"), DrivingStereo(root, "test")
    assert len(train) == PAIRS and len(test) == 2
    assert {"disparity", "valid", "occlusion"} <= train.keys
    seqs = {p.left.parent.name for p in train.pairs}
    assert len(seqs) == 2 and all(re.fullmatch(r"\d{4}(-\d\d){5}", q) for q in seqs)
    for p in train.pairs:
        assert p.left.suffix == ".jpg" and p.sources["disparity"].suffix == ".png"
        assert re.fullmatch(re.escape(p.left.parent.name) + r"_\d{4}(-\d\d){5}-\d{3}", p.left.stem)
    s = train[0]
    assert s["left"].shape == (H, W, 3)
    # uint16 / 256: the decoded values equal the generator's float disparity to 1/512 px.
    ref = make_pair("drivingstereo", seed=3, index=0, size=(W, H))
    assert np.array_equal(s["valid"], ref["valid"])
    assert np.abs(s["disparity"] - ref["disparity"])[s["valid"]].max() <= 1 / 512 + 1e-6
    # Dense-ish, with the sky / far region (top rows) invalid.
    valid = np.stack([train[i]["valid"] for i in range(len(train))])
    assert 0.3 < valid.mean() < 0.8
    assert not valid[:, : int(0.25 * H)].any()


def test_kitti_layout(roots):
    root = roots["kitti2015"]
    full = KITTI2015(root, "all")
    assert len(full) == PAIRS
    assert len(KITTI2015(root, "val")) == 1 and len(KITTI2015(root, "train")) == PAIRS - 1  # index 1 is val
    test = KITTI2015(root, "test")
    assert len(test) == 2 and not test.has_ground_truth
    assert {"disparity", "valid", "valid_noc", "occlusion", "fg"} <= full.keys
    density, top, bottom, fg = [], [], [], []
    for i in range(len(full)):
        s = full[i]
        assert s["left"].shape == (H, W, 3)
        assert np.array_equal(s["valid_noc"], s["valid"] & ~s["occlusion"])
        assert (s["disparity"][s["valid"]] > 0).all()
        fg.append(s["fg"].any())
        density.append(s["valid"].mean())
        top.append(s["valid"][: int(0.25 * H)].mean())
        bottom.append(s["valid"][H // 2 :].mean())
    # Sparse LiDAR-like ground truth: none in the sky rows, denser towards the bottom.
    assert 0.1 < np.mean(density) < 0.45
    assert max(top) == 0
    assert np.mean(fg) >= 0.8  # cars (obj_map > 0) in (nearly) every frame
    assert np.mean(bottom) > 1.3 * np.mean(density)
    # obj_map keeps per-object ids (not just 0/255).
    obj = full.pairs[0].sources["fg"]
    ids = cv2.imread(str(obj), cv2.IMREAD_UNCHANGED)
    assert ids.dtype == np.uint8 and 1 <= ids.max() < 20
    disp, valid = read_disparity_png(full.pairs[0].sources["disparity"])
    assert np.array_equal(valid, full[0]["valid"])


def test_default_sizes():
    assert DEFAULT_SIZES == {"sceneflow": (960, 540), "drivingstereo": (881, 400), "kitti2015": (1242, 375)}


# --------------------------------------------------------------------------------------------- determinism


def tree_hashes(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.mark.parametrize("kind", ["sceneflow", "drivingstereo", "kitti2015"])
def test_deterministic(tmp_path, kind):
    a = tree_hashes(Path(generate(kind, tmp_path / "a", pairs=3, seed=7, size=(96, 64), workers=1)["root"]))
    # The multi-process path writes the same bytes.
    b = tree_hashes(Path(generate(kind, tmp_path / "b", pairs=3, seed=7, size=(96, 64), workers=2)["root"]))
    c = tree_hashes(Path(generate(kind, tmp_path / "c", pairs=3, seed=8, size=(96, 64), workers=1)["root"]))
    assert a == b
    assert set(a) == set(c)
    images = [k for k in a if k.endswith((".png", ".jpg")) and ("image" in k or "frames" in k)]
    assert images and all(a[k] != c[k] for k in images)


def test_regenerating_replaces_an_earlier_synthetic_run(tmp_path):
    root = tmp_path / "k"
    generate("kitti2015", root, pairs=4, seed=0, size=(96, 64), test_pairs=1)
    generate("kitti2015", root, pairs=2, seed=0, size=(96, 64), test_pairs=1)
    assert len(KITTI2015(root, "all")) == 2  # no stale pairs left behind


def test_refuses_to_overwrite_foreign_data(tmp_path):
    (tmp_path / "training").mkdir()
    with pytest.raises(FileExistsError):
        generate("kitti2015", tmp_path, pairs=1, size=(96, 64))
    # A synthetic run of another kind in the same root does not license deleting training/ either.
    (tmp_path / "synthetic.json").write_text('{"kind": "sceneflow"}')
    with pytest.raises(FileExistsError):
        generate("kitti2015", tmp_path, pairs=1, size=(96, 64))
    assert (tmp_path / "training").is_dir()
    with pytest.raises(ValueError):
        generate("middlebury", tmp_path / "x", pairs=1)


# --------------------------------------------------------------------------------------------- floors


def test_floors_add_a_ground_plane_to_some_flying_training_scenes_and_leave_every_other_pair_as_it_was(tmp_path):
    plain = tree_hashes(Path(generate("sceneflow", tmp_path / "a", pairs=20, seed=7, size=(96, 64), workers=1)["root"]))
    floored = tree_hashes(
        Path(generate("sceneflow", tmp_path / "b", pairs=20, seed=7, size=(96, 64), workers=2, floors=0.5)["root"])
    )
    left_truth = [k for k in plain if "/disparity/" in k and "/left/" in k]  # one file per pair
    flying = [k for k in left_truth if "TRAIN" in k or "Monkaa" in k]
    changed = [k for k in left_truth if plain[k] != floored[k]]
    moved = [k for k in plain if plain[k] != floored[k] and "synthetic.json" not in k]
    assert all("TRAIN" in k or "Monkaa" in k for k in moved), moved  # test and Driving pairs as before
    assert len(flying) == 18 and 0 < len(changed) < 18  # some of the 18 flying training pairs, not all
    manifest = json.loads((tmp_path / "b" / "synthetic.json").read_text())
    assert manifest["floors"] == 0.5 and "floors" not in json.loads((tmp_path / "a" / "synthetic.json").read_text())

    # The floor meets the background along its row and nears the camera below it (a hand computation on the plane).
    from esnet.data.synthetic.scenes import _flying_scene

    rng = np.random.default_rng(0)
    surfaces = _flying_scene(rng, 384, 192, floor=True)
    background, floor = surfaces[0], surfaces[-1]
    assert floor.role == "floor"
    y_f = floor.shape.y0
    (a0, b0, c0), (a1, b1, c1) = background.plane, floor.plane
    for x in (0.0, 100.0, 383.0):
        assert a1 * x + b1 * y_f + c1 == pytest.approx(a0 * x + b0 * y_f + c0, abs=1e-6)
    assert 0.05 <= b1 - b0 <= 0.6 and a1 == a0
    p = make_pair("sceneflow", 21, 0, (384, 192), floors=1.0)  # its floor shows below row y_f where nothing covers it
    assert not np.array_equal(p["disparity"], make_pair("sceneflow", 21, 0, (384, 192))["disparity"])
    with pytest.raises(ValueError, match="floors"):
        generate("kitti2015", tmp_path / "k", pairs=1, size=(96, 64), floors=0.5)


def test_data_synth_writes_the_world_generate_writes_and_refuses_bad_options_without_writing(tmp_path):
    """`orchestrate data synth` is `generate` with the same arguments (byte for byte); a bad option is one line,
    exit 2, and nothing on disk."""
    from click.testing import CliRunner

    from orchestrator.cli import main

    args = ["data", "synth", "sceneflow", str(tmp_path / "cli"), "--pairs", "6", "--seed", "5", "--size", "96x64"]
    result = CliRunner().invoke(main, [*args, "--test-pairs", "3", "--floors", "0.5"])
    assert result.exit_code == 0, result.output
    direct = generate("sceneflow", tmp_path / "direct", pairs=6, seed=5, size=(96, 64), test_pairs=3, floors=0.5)
    assert tree_hashes(tmp_path / "cli") == tree_hashes(Path(direct["root"]))
    for bad, message in (
        (["kitti2015", "--floors", "0.5"], "floors must be in [0, 1] and only for sceneflow worlds"),
        (["sceneflow", "--size", "96by64"], "'96by64': expected WxH"),
        (["sceneflow", "--size", "16x16"], "size must be at least 32x32"),
        (["sceneflow", "--floors", "2"], "2"),
    ):
        out = tmp_path / "bad"
        result = CliRunner().invoke(main, ["data", "synth", bad[0], str(out), *bad[1:]])
        assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output, result.output
        assert not out.exists()
