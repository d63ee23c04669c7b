"""Dataset classes over tiny fake trees written with cv2/numpy directly (not our writers)."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from esnet.data import (
    DATASET_KINDS,
    KITTI2015,
    KITTI2015_VAL_INDICES,
    DataError,
    DrivingStereo,
    Middlebury2014,
    SceneFlow,
    build_dataset,
)

H, W = 24, 32


def rgb(seed: int, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def put_image(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img[:, :, ::-1])


def put_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), arr)


def put_pfm(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = arr.shape
    path.write_bytes(f"Pf\n{w} {h}\n-1.0\n".encode() + arr[::-1].astype("<f4").tobytes())


def disp_map(seed: int, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.5, 20, size=(h, w)).astype(np.float32)


# --------------------------------------------------------------------------------------------- Scene Flow


def make_sceneflow(root: Path, occlusion: bool = False) -> None:
    seed = 0

    def pair(subset: str, rel: str, name: str) -> None:
        nonlocal seed
        seed += 1
        for side in ("left", "right"):
            put_image(root / subset / "frames_finalpass" / rel / side / f"{name}.png", rgb(seed))
        put_image(root / subset / "frames_cleanpass" / rel / "left" / f"{name}.png", rgb(seed))
        put_image(root / subset / "frames_cleanpass" / rel / "right" / f"{name}.png", rgb(seed))
        d = disp_map(seed)
        d[0, 0] = np.inf
        put_pfm(root / subset / "disparity" / rel / "left" / f"{name}.pfm", d)
        put_pfm(root / subset / "disparity" / rel / "right" / f"{name}.pfm", d)  # ignored
        if occlusion:
            m = np.zeros((H, W), np.uint8)
            m[:, :3] = 255
            put_png(root / subset / "occlusion" / rel / "left" / f"{name}.png", m)

    for part in ("TRAIN", "TEST"):
        for letter in ("A", "B"):
            for seq in ("0000", "0001"):
                for name in ("0006", "0007"):
                    pair("FlyingThings3D", f"{part}/{letter}/{seq}", name)
    for scene in ("eating_x2", "a_rain"):
        pair("Monkaa", scene, "0000")
    pair("Driving", "15mm_focallength/scene_forwards/fast", "0001")
    pair("Driving", "35mm_focallength/scene_backwards/slow", "0001")


def test_sceneflow_splits_and_ids(tmp_path):
    make_sceneflow(tmp_path)
    train = SceneFlow(tmp_path, "train")
    test = SceneFlow(tmp_path, "test")
    assert len(train) == 8 + 2 + 2 and len(test) == 8
    ids = [p.id for p in train.pairs]
    assert ids == sorted(ids)
    assert "FlyingThings3D/TRAIN/A/0000/0006" in ids
    assert "Monkaa/eating_x2/0000" in ids
    assert "Driving/15mm_focallength/scene_forwards/fast/0001" in ids
    assert all(i.startswith("FlyingThings3D/TEST/") for i in (p.id for p in test.pairs))
    assert train.name == "sceneflow" and train.has_ground_truth
    assert train.keys == {"id", "left", "right", "disparity", "valid"}
    s = train[ids.index("FlyingThings3D/TRAIN/A/0000/0006")]
    assert set(s) == train.keys
    assert s["left"].dtype == np.uint8 and s["left"].shape == (H, W, 3)
    assert s["disparity"].dtype == np.float32 and s["valid"].dtype == bool
    assert not s["valid"][0, 0] and s["disparity"][0, 0] == 0 and s["valid"][1:].all()
    # the left image decoded as RGB (we wrote it with an explicit BGR swap)
    np.testing.assert_array_equal(s["left"], rgb(1))


def test_sceneflow_pass_and_occlusion(tmp_path):
    make_sceneflow(tmp_path, occlusion=True)
    fin = SceneFlow(tmp_path, "train", "finalpass")
    clean = SceneFlow(tmp_path, "train", "cleanpass")
    assert "occlusion" in fin.keys
    s = fin[0]
    assert s["occlusion"].dtype == bool and s["occlusion"][:, :3].all() and not s["occlusion"][:, 3:].any()
    assert "frames_finalpass" in str(fin.pairs[0].left)
    assert "frames_cleanpass" in str(clean.pairs[0].left)
    assert fin.identity() != clean.identity()


def test_sceneflow_only_some_subsets(tmp_path):
    put_image(tmp_path / "Monkaa/frames_finalpass/s/left/0000.png", rgb(0))
    put_image(tmp_path / "Monkaa/frames_finalpass/s/right/0000.png", rgb(0))
    ds = SceneFlow(tmp_path)
    assert len(ds) == 1 and not ds.has_ground_truth and ds.keys == {"id", "left", "right"}
    assert set(ds[0]) == {"id", "left", "right"}
    with pytest.raises(DataError, match="FlyingThings3D/frames_finalpass"):
        SceneFlow(tmp_path, "test")


def test_partial_source_is_an_error(tmp_path):
    make_sceneflow(tmp_path)
    (tmp_path / "Monkaa/disparity/a_rain/left/0000.pfm").unlink()
    with pytest.raises(DataError, match=r"disparity files exist for 11 of 12 pairs"):
        SceneFlow(tmp_path)


def test_missing_right_is_an_error(tmp_path):
    make_sceneflow(tmp_path)
    (tmp_path / "Monkaa/frames_finalpass/a_rain/right/0000.png").unlink()
    with pytest.raises(DataError, match="right image missing"):
        SceneFlow(tmp_path)


@pytest.mark.parametrize("kind", DATASET_KINDS)
def test_missing_and_empty_root(tmp_path, kind):
    with pytest.raises(DataError) as ei:
        build_dataset(kind, tmp_path / "nope")
    assert str(tmp_path / "nope") in str(ei.value) and "expected" in str(ei.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError) as ei:
        build_dataset(kind, tmp_path / "empty")
    assert str(tmp_path / "empty") in str(ei.value) and "no " in str(ei.value) and "expected" in str(ei.value)


def test_sceneflow_bad_samples(tmp_path):
    make_sceneflow(tmp_path)
    ds = SceneFlow(tmp_path, "test")
    p0 = ds.pairs[0]
    dpath = Path(str(p0.left).replace("frames_finalpass", "disparity")).with_suffix(".pfm")
    d = disp_map(0)
    d[3, 3] = np.nan
    put_pfm(dpath, d)
    with pytest.raises(DataError, match="NaN") as ei:
        ds[0]
    assert str(dpath) in str(ei.value)
    d[3, 3] = -2
    put_pfm(dpath, d)
    with pytest.raises(DataError, match="negative"):
        ds[0]
    put_pfm(dpath, disp_map(0, H, W + 1))
    with pytest.raises(DataError, match="does not match the left image"):
        ds[0]
    put_image(ds.pairs[1].right, rgb(0, H + 2, W))
    with pytest.raises(DataError, match="right image") as ei:
        ds[1]
    assert str(ds.pairs[1].right) in str(ei.value)


def test_identity(tmp_path):
    make_sceneflow(tmp_path)
    a = SceneFlow(tmp_path)
    ident = a.identity()
    assert len(ident) == 16 and int(ident, 16) >= 0
    assert a.identity() == ident and SceneFlow(tmp_path).identity() == ident
    assert SceneFlow(tmp_path, "test").identity() != ident
    # a file that is read changes size -> identity changes
    f = tmp_path / "Monkaa/disparity/a_rain/left/0000.pfm"
    put_pfm(f, disp_map(5, H, W + 1))
    assert SceneFlow(tmp_path).identity() != ident
    # a file that is not read does not matter
    put_pfm(tmp_path / "Monkaa/disparity/a_rain/left/0000.pfm", disp_map(1))
    back = SceneFlow(tmp_path).identity()
    (tmp_path / "Monkaa/README.txt").write_text("hello")
    assert SceneFlow(tmp_path).identity() == back


# --------------------------------------------------------------------------------------------- DrivingStereo


def make_drivingstereo(root: Path, split: str = "train", occlusion: bool = False) -> np.ndarray:
    raw = np.full((H, W), 2560, np.uint16)
    raw[0, :4] = 0
    for seq in ("2018-07-09-16-11-56", "2018-07-10-09-54-03"):
        for k in range(3):
            stem = f"{seq}_2018-07-09-16-11-56-{k:03d}"
            put_image(root / f"{split}-left-image" / seq / f"{stem}.jpg", rgb(k))
            put_image(root / f"{split}-right-image" / seq / f"{stem}.jpg", rgb(k))
            put_png(root / f"{split}-disparity-map" / seq / f"{stem}.png", raw)
            if occlusion:
                put_png(root / f"{split}-occlusion-map" / seq / f"{stem}.png", np.zeros((H, W), np.uint8))
    return raw


def test_drivingstereo_scaling(tmp_path):
    raw = make_drivingstereo(tmp_path)
    half = DrivingStereo(tmp_path, "train", "half")
    full = DrivingStereo(tmp_path, "train", "full")
    assert len(half) == 6 and half.name == "drivingstereo"
    assert half.pairs[0].id == "train/2018-07-09-16-11-56/2018-07-09-16-11-56_2018-07-09-16-11-56-000"
    sh, sf = half[0], full[0]
    assert sh["disparity"][5, 5] == 10.0 and sf["disparity"][5, 5] == 20.0
    np.testing.assert_array_equal(sh["valid"], raw > 0)
    assert (sh["disparity"][0, :4] == 0).all()
    assert half.identity() != full.identity()
    assert "occlusion" not in half.keys
    with pytest.raises(DataError):
        DrivingStereo(tmp_path, "test")


def test_drivingstereo_occlusion_and_test_split(tmp_path):
    make_drivingstereo(tmp_path, "test", occlusion=True)
    ds = build_dataset("drivingstereo", tmp_path, "test", resolution="full")
    assert ds.keys == {"id", "left", "right", "disparity", "valid", "occlusion"}
    assert not ds[2]["occlusion"].any()


def test_drivingstereo_8bit_disparity(tmp_path):
    make_drivingstereo(tmp_path)
    ds = DrivingStereo(tmp_path)
    bad = ds.pairs[0].sources["disparity"]
    put_png(bad, np.full((H, W), 10, np.uint8))
    with pytest.raises(DataError, match="16-bit") as ei:
        ds[0]
    assert str(bad) in str(ei.value)


# --------------------------------------------------------------------------------------------- KITTI 2015


def make_kitti(root: Path, indices, occlusion: bool = False, obj_dtype=np.uint8) -> None:
    tr = root / "training"
    for i in indices:
        name = f"{i:06d}_10.png"
        put_image(tr / "image_2" / name, rgb(i))
        put_image(tr / "image_2" / f"{i:06d}_11.png", rgb(i))  # scene-flow frame: must be ignored
        put_image(tr / "image_3" / name, rgb(i))
        occ = np.full((H, W), 256 * 7, np.uint16)
        occ[0] = 0
        noc = occ.copy()
        noc[1] = 0
        put_png(tr / "disp_occ_0" / name, occ)
        put_png(tr / "disp_noc_0" / name, noc)
        obj = np.zeros((H, W), obj_dtype)
        obj[:, :5] = 2
        put_png(tr / "obj_map" / name, obj)
        if occlusion:
            put_png(tr / "occlusion_0" / name, np.full((H, W), 255, np.uint8))
    for i in range(3):
        put_image(root / "testing" / "image_2" / f"{i:06d}_10.png", rgb(i))
        put_image(root / "testing" / "image_3" / f"{i:06d}_10.png", rgb(i))


def test_kitti_splits(tmp_path):
    present = list(range(30))
    make_kitti(tmp_path, present)
    val = KITTI2015(tmp_path, "val")
    train = KITTI2015(tmp_path, "train")
    all_ = build_dataset("kitti2015", tmp_path, "all")
    expected_val = [i for i in KITTI2015_VAL_INDICES if i in present]
    assert [p.id for p in val.pairs] == [f"training/{i:06d}_10" for i in expected_val]
    assert len(val) == 3 and len(train) == 27 and len(all_) == 30
    assert not {p.id for p in val.pairs} & {p.id for p in train.pairs}
    assert len({val.identity(), train.identity(), all_.identity()}) == 3
    test = KITTI2015(tmp_path, "test")
    assert len(test) == 3 and not test.has_ground_truth and test.keys == {"id", "left", "right"}
    assert set(test[0]) == {"id", "left", "right"} and test.pairs[0].id == "testing/000000_10"


@pytest.mark.parametrize("obj_dtype", [np.uint8, np.uint16])
def test_kitti_masks(tmp_path, obj_dtype):
    make_kitti(tmp_path, [1, 2], occlusion=True, obj_dtype=obj_dtype)
    ds = KITTI2015(tmp_path, "all")
    assert ds.keys == {"id", "left", "right", "disparity", "valid", "valid_noc", "fg", "occlusion"}
    s = ds[0]
    assert s["disparity"][5, 5] == 7.0 and not s["valid"][0].any() and s["valid"][1].all()
    assert not s["valid_noc"][:2].any() and s["valid_noc"][2:].all()
    assert s["fg"][:, :5].all() and not s["fg"][:, 5:].any()
    assert s["occlusion"].all()
    for k in ("valid", "valid_noc", "fg", "occlusion"):
        assert s[k].dtype == bool and s[k].shape == (H, W)


def test_kitti_without_occlusion_folder(tmp_path):
    make_kitti(tmp_path, [3, 6])
    ds = KITTI2015(tmp_path, "all")
    assert "occlusion" not in ds.keys and "fg" in ds.keys


# --------------------------------------------------------------------------------------------- Middlebury


def make_middlebury(root: Path, scenes=("Adirondack", "Motorcycle")) -> None:
    for k, scene in enumerate(scenes):
        put_image(root / scene / "im0.png", rgb(k))
        put_image(root / scene / "im1.png", rgb(k + 10))
        d = disp_map(k)
        d[2, :] = np.inf
        put_pfm(root / scene / "disp0.pfm", d)
        (root / scene / "calib.txt").write_text("ndisp=64\n")


def test_middlebury(tmp_path):
    make_middlebury(tmp_path)
    ds = build_dataset("middlebury2014", tmp_path)
    assert [p.id for p in ds.pairs] == ["Adirondack", "Motorcycle"] and ds.name == "middlebury2014"
    s = ds[1]
    assert not s["valid"][2].any() and s["valid"][3].all() and (s["disparity"][2] == 0).all()
    np.testing.assert_array_equal(s["right"], rgb(11))
    with pytest.raises(ValueError):
        Middlebury2014(tmp_path, split="train")


# --------------------------------------------------------------------------------------------- factory / collate


def test_build_dataset_unknown_kind(tmp_path):
    with pytest.raises(ValueError) as ei:
        build_dataset("kitti2012", tmp_path)
    for k in DATASET_KINDS:
        assert k in str(ei.value)
    with pytest.raises(ValueError, match="split"):
        build_dataset("sceneflow", tmp_path, "val")


def test_samples_work_with_dataloader(tmp_path):
    from esnet.data import EvalTransform

    make_kitti(tmp_path, [1, 2, 3, 4])

    class Wrapped(torch.utils.data.Dataset):
        def __init__(self, ds):
            self.ds, self.t = ds, EvalTransform()

        def __len__(self):
            return len(self.ds)

        def __getitem__(self, i):
            return self.t(self.ds[i])

    batch = default_collate([Wrapped(KITTI2015(tmp_path, "all"))[i] for i in range(2)])
    assert batch["left"].shape == (2, 3, H, W) and batch["fg"].shape == (2, 1, H, W)
    assert batch["id"] == ["training/000001_10", "training/000002_10"]
    # picklable for DataLoader workers started with spawn
    ds = KITTI2015(tmp_path, "all")
    clone = pickle.loads(pickle.dumps(ds))
    assert clone.identity() == ds.identity() and np.array_equal(clone[3]["left"], ds[3]["left"])
