"""Each kind's on-disk layout: the files of every pair (paths by role), writing them, and the manifest."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np

from esnet.data.io import write_disparity_png, write_image, write_mask_png, write_pfm
from esnet.data.kinds import SPLITS
from esnet.data.synthetic.pairs import make_pair

# Top-level folders each kind writes under root (cleared when regenerating over an earlier synthetic run).
_TOP_LEVEL = {
    "sceneflow": ("FlyingThings3D", "Monkaa", "Driving"),
    "drivingstereo": tuple(
        f"{s}-{p}"
        for s in SPLITS["drivingstereo"]
        for p in ("left-image", "right-image", "disparity-map", "occlusion-map")
    ),
    "kitti2015": ("training", "testing"),
}
_MANIFEST = "synthetic.json"
_DS_TRAIN_SEQS = ("2018-07-09-16-11-56", "2018-07-10-09-54-03")
_DS_TEST_SEQS = ("2018-07-11-14-48-52",)
_MONKAA_SCENES = ("a_rain_of_stones_x2", "eating_x2")
_DRIVING_DIR = ("15mm_focallength", "scene_forwards", "fast")


@dataclass(frozen=True)
class _Task:
    kind: str
    split: str
    subset: str
    index: int
    size: tuple[int, int]
    seed: int
    paths: tuple[tuple[str, str], ...]  # (role, absolute path)
    floors: float = 0.0


def _run_task(task: _Task) -> None:
    p = make_pair(
        task.kind,
        task.seed,
        task.index,
        task.size,
        task.split,
        task.subset,
        right_occlusion=task.kind == "sceneflow",
        floors=task.floors,
    )
    for role, path in task.paths:
        if role in ("left", "right", "left_clean", "right_clean"):
            write_image(path, p[role])
        elif role == "pfm_left":
            write_pfm(path, p["disparity"])
        elif role == "pfm_right":
            write_pfm(path, p["disparity_right"])
        elif role in ("occlusion", "occlusion_right"):
            write_mask_png(path, p[role])
        elif role == "disp_occ":
            write_disparity_png(path, p["disparity"], 256.0, valid=p["valid"])
        elif role == "disp_noc":
            write_disparity_png(path, p["disparity"], 256.0, valid=p["valid"] & ~p["occlusion"])
        elif role == "obj_map":
            _write_obj_map(path, p["fg"])
        else:  # pragma: no cover - programming error
            raise ValueError(role)


def _write_obj_map(path: str, labels: np.ndarray) -> None:
    # io has no label-map writer (write_mask_png forces 0/255); KITTI obj_map keeps the object ids.
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    if not cv2.imwrite(str(tmp), labels.astype(np.uint8)):
        raise OSError(f"{path}: cv2 could not write the object map")
    os.replace(tmp, path)


def _sceneflow_tasks(root: Path, pairs: int, test_pairs: int, size, seed, floors: float = 0.0) -> list[_Task]:
    n_sub = max(1, pairs // 10) if pairs >= 3 else 0
    plan = [("FlyingThings3D", "train", pairs - 2 * n_sub), ("Monkaa", "train", n_sub), ("Driving", "train", n_sub)]
    plan.append(("FlyingThings3D", "test", test_pairs))
    tasks = []
    for subset, split, n in plan:
        for i in range(n):
            if subset == "FlyingThings3D":
                # 10 frames (0006-0015, as in the real data) per sequence folder.
                rel = Path("TRAIN" if split == "train" else "TEST", "A", f"{i // 10:04d}")
                frame = f"{6 + i % 10:04d}"
            elif subset == "Monkaa":
                rel, frame = Path(_MONKAA_SCENES[i % len(_MONKAA_SCENES)]), f"{i // len(_MONKAA_SCENES):04d}"
            else:
                rel, frame = Path(*_DRIVING_DIR), f"{i + 1:04d}"

            def at(folder: str, view: str, suffix: str) -> str:
                return str(root / subset / folder / rel / view / (frame + suffix))  # noqa: B023

            paths = (
                ("left", at("frames_finalpass", "left", ".png")),
                ("right", at("frames_finalpass", "right", ".png")),
                ("left_clean", at("frames_cleanpass", "left", ".png")),
                ("right_clean", at("frames_cleanpass", "right", ".png")),
                ("pfm_left", at("disparity", "left", ".pfm")),
                ("pfm_right", at("disparity", "right", ".pfm")),
                ("occlusion", at("occlusion", "left", ".png")),
                ("occlusion_right", at("occlusion", "right", ".png")),
            )
            tasks.append(_Task("sceneflow", split, subset, i, size, seed, paths, floors))
    return tasks


def _ds_stem(seq: str, i: int) -> str:
    t = datetime.strptime(seq, "%Y-%m-%d-%H-%M-%S") + timedelta(milliseconds=502 + 100 * i)
    return f"{seq}_{t.strftime('%Y-%m-%d-%H-%M-%S')}-{t.microsecond // 1000:03d}"


def _drivingstereo_tasks(root: Path, pairs: int, test_pairs: int, size, seed) -> list[_Task]:
    tasks = []
    for split, seqs, n in (("train", _DS_TRAIN_SEQS, pairs), ("test", _DS_TEST_SEQS, test_pairs)):
        per_seq = -(-n // len(seqs)) if n else 0
        for i in range(n):
            seq = seqs[i // per_seq]
            stem = _ds_stem(seq, i % per_seq)
            paths = (
                ("left", str(root / f"{split}-left-image" / seq / f"{stem}.jpg")),
                ("right", str(root / f"{split}-right-image" / seq / f"{stem}.jpg")),
                ("disp_occ", str(root / f"{split}-disparity-map" / seq / f"{stem}.png")),
                ("occlusion", str(root / f"{split}-occlusion-map" / seq / f"{stem}.png")),
            )
            tasks.append(_Task("drivingstereo", split, "drivingstereo", i, size, seed, paths))
    return tasks


def _kitti_tasks(root: Path, pairs: int, test_pairs: int, size, seed) -> list[_Task]:
    tasks = []
    for i in range(pairs):
        name = f"{i:06d}_10.png"
        folders = (
            ("left", "image_2"),
            ("right", "image_3"),
            ("disp_occ", "disp_occ_0"),
            ("disp_noc", "disp_noc_0"),
            ("obj_map", "obj_map"),
            ("occlusion", "occlusion_0"),
        )
        paths = tuple((role, str(root / "training" / f / name)) for role, f in folders)
        tasks.append(_Task("kitti2015", "train", "kitti2015", i, size, seed, paths))
    for i in range(test_pairs):
        name = f"{i:06d}_10.png"
        paths = (
            ("left", str(root / "testing" / "image_2" / name)),
            ("right", str(root / "testing" / "image_3" / name)),
        )
        tasks.append(_Task("kitti2015", "test", "kitti2015", i, size, seed, paths))
    return tasks


def _write_manifest(root: Path, manifest: dict, complete: bool) -> None:
    (root / _MANIFEST).write_text(json.dumps({**manifest, "complete": complete}, indent=2) + "\n")


def _clear(root: Path, kind: str) -> None:
    """Remove this kind's folders from an earlier synthetic run of the same kind; refuse to touch anything else."""
    present = [root / n for n in _TOP_LEVEL[kind] if (root / n).exists()]
    if not present:
        return
    try:
        earlier = json.loads((root / _MANIFEST).read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        earlier = None
    if earlier != kind:
        raise FileExistsError(
            f"{root}: already holds {present[0].name}/ and is not a synthetic {kind} root (no matching {_MANIFEST})"
        )
    for p in present:
        shutil.rmtree(p)
