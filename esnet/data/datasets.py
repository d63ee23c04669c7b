"""Stereo datasets (Scene Flow, DrivingStereo, KITTI 2015, Middlebury 2014, a user's own pairs) as torch Datasets.

``dataset[i]`` returns a RAW sample dict of numpy arrays, no augmentation:

- ``id``: str, stable (relative path without extension, e.g. ``FlyingThings3D/TRAIN/A/0000/0006``)
- ``left``, ``right``: uint8 (H, W, 3) RGB
- ``disparity``: float32 (H, W) left disparity in pixels, 0 where invalid   (only with ground truth)
- ``valid``: bool (H, W)                                                     (only with ground truth)
- ``valid_noc``: bool (H, W), KITTI ``disp_noc_0`` validity                   (KITTI training)
- ``occlusion``: bool (H, W), True = left pixel hidden in the right view     (our optional side folder)
- ``fg``: bool (H, W), KITTI ``obj_map > 0``                                  (KITTI training)

Pairs are listed once at construction in sorted ``id`` order. Every optional source (disparity,
masks) is all-or-nothing: a dataset carries a key only when the file exists for every pair; a
source present for some pairs but not others raises DataError naming a missing file (so that
samples always collate and nothing is dropped silently). A dataset whose disparity source is absent
altogether has ``has_ground_truth = False`` (usable for self-supervised training).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from esnet.data.io import DataError, read_disparity_png, read_image, read_mask_png, read_pfm
from esnet.data.kinds import DATASET_KINDS, SPLITS

__all__ = [
    "DATASET_KINDS",
    "DrivingStereo",
    "GROUND_TRUTH_KEYS",
    "KITTI2015",
    "KITTI2015_VAL_INDICES",
    "Middlebury2014",
    "Pairs",
    "SceneFlow",
    "StereoDataset",
    "build_dataset",
]

# The authors' KITTI 2015 validation indices (DESIGN section 6).
KITTI2015_VAL_INDICES = (1, 6, 26, 38, 43, 49, 67, 81, 89, 109, 122, 129, 132, 141, 152, 159, 171, 179, 184, 187)

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_MASK_KEYS = ("valid_noc", "occlusion", "fg")
# Every key of a raw sample that comes from ground truth: what an unsupervised stage must never see.
GROUND_TRUTH_KEYS = ("disparity", "valid", *_MASK_KEYS)


@dataclass
class _Pair:
    """File paths of one stereo pair; optional sources are None when absent."""

    id: str
    left: Path
    right: Path
    sources: dict[str, Path] = field(default_factory=dict)  # key -> file, key in disparity + _MASK_KEYS


class _DirIndex:
    """Cached directory listings, so existence checks over thousands of pairs cost one listdir per folder."""

    def __init__(self) -> None:
        self._names: dict[Path, frozenset[str]] = {}

    def names(self, folder: Path) -> frozenset[str]:
        if folder not in self._names:
            try:
                self._names[folder] = frozenset(os.listdir(folder))
            except OSError:
                self._names[folder] = frozenset()
        return self._names[folder]

    def exists(self, path: Path) -> bool:
        return path.name in self.names(path.parent)

    def find_stem(self, folder: Path, stem: str, suffixes: Iterable[str]) -> Path | None:
        names = self.names(folder)
        for suffix in suffixes:
            if stem + suffix in names:
                return folder / (stem + suffix)
        return None


class StereoDataset(Dataset):
    """Base class: a sorted list of pairs plus loaders; subclasses only discover files.

    Attributes: ``name`` (kind string), ``root`` (Path), ``has_ground_truth``, ``keys`` (frozenset of
    sample keys), ``pairs`` (list of file records).
    """

    name: str = "stereo"
    layout: str = ""  # one-line description of the expected layout, used in error messages

    def __init__(self, root: str | os.PathLike, params: dict) -> None:
        self.root = Path(root)
        self._params = dict(params)
        self._identity: str | None = None
        if not self.root.is_dir():
            raise DataError(f"{self.root}: {self.name} root does not exist or is not a folder; {self.layout}")
        pairs = self._discover(_DirIndex())
        if not pairs:
            raise DataError(f"{self.root}: no {self.name} stereo pairs found ({self._describe()}); {self.layout}")
        pairs.sort(key=lambda p: p.id)
        self.pairs: list[_Pair] = pairs
        present = set(pairs[0].sources)
        for key in sorted({k for p in pairs for k in p.sources}):
            missing = [p for p in pairs if key not in p.sources]
            if missing:
                raise DataError(
                    f"{self.root}: {key} files exist for {len(pairs) - len(missing)} of {len(pairs)} pairs; "
                    f"missing e.g. {self._expected_source(missing[0], key)}"
                )
        self.has_ground_truth = "disparity" in present
        keys = {"id", "left", "right"} | present
        if self.has_ground_truth:
            keys.add("valid")
        self.keys = frozenset(keys)

    # ----------------------------------------------------------------------------------- subclass hooks

    def _discover(self, index: _DirIndex) -> list[_Pair]:
        raise NotImplementedError

    def _expected_source(self, pair: _Pair, key: str) -> Path:
        """Where ``key``'s file for ``pair`` was looked for (for error messages)."""
        raise NotImplementedError

    def _read_disparity(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _describe(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self._params.items()) or "no options"

    # ----------------------------------------------------------------------------------- Dataset API

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> dict:
        pair = self.pairs[i]
        left = read_image(pair.left)
        right = read_image(pair.right)
        if right.shape != left.shape:
            raise DataError(
                f"{pair.right}: right image is {right.shape[1]}x{right.shape[0]} but the left image "
                f"{pair.left} is {left.shape[1]}x{left.shape[0]}"
            )
        sample: dict = {"id": pair.id, "left": left, "right": right}
        hw = left.shape[:2]
        if "disparity" in pair.sources:
            path = pair.sources["disparity"]
            disparity, valid = self._read_disparity(path)
            _check_size(path, disparity.shape, hw, pair.left)
            sample["disparity"] = disparity
            sample["valid"] = valid
        for key in _MASK_KEYS:
            if key in pair.sources:
                path = pair.sources[key]
                mask = self._read_mask(key, path)
                _check_size(path, mask.shape, hw, pair.left)
                sample[key] = mask
        return sample

    def _read_mask(self, key: str, path: Path) -> np.ndarray:
        return read_mask_png(path)

    def identity(self) -> str:
        """16-hex fingerprint over the class parameters and every read file's relative path and size.

        Stat only (no reads); computed once per instance.
        """
        if self._identity is None:
            h = hashlib.sha256()
            h.update(json.dumps({"name": self.name, **self._params}, sort_keys=True).encode())
            files = sorted(
                {f for p in self.pairs for f in (p.left, p.right, *p.sources.values())},
            )
            for f in files:
                try:
                    size = f.stat().st_size
                except OSError as exc:
                    raise DataError(f"{f}: cannot stat ({exc.strerror or exc})") from None
                h.update(f"\n{f.relative_to(self.root).as_posix()}\t{size}".encode())
            self._identity = h.hexdigest()[:16]
        return self._identity

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, {self._describe()}, pairs={len(self)})"


def _check_size(path: Path, shape: tuple, hw: tuple, left: Path) -> None:
    if tuple(shape[:2]) != tuple(hw):
        raise DataError(f"{path}: size {shape[1]}x{shape[0]} does not match the left image {left} ({hw[1]}x{hw[0]})")


def _pfm_disparity(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PFM disparity map: NaN or negative values raise, +inf and 0 mean invalid."""
    d = read_pfm(path)
    if d.ndim != 2:
        raise DataError(f"{path}: disparity PFM must be single-channel (Pf), got shape {d.shape}")
    if np.isnan(d).any():
        raise DataError(f"{path}: disparity contains {int(np.isnan(d).sum())} NaN values")
    if (d < 0).any():
        raise DataError(f"{path}: disparity contains {int((d < 0).sum())} negative values (min {d.min()})")
    valid = np.isfinite(d) & (d > 0)
    if not valid.all():
        d = np.where(valid, d, np.float32(0))
    return d, valid


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")


def _files(folder: Path, index: _DirIndex, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted(folder / n for n in index.names(folder) if n.lower().endswith(suffixes))


def _subdirs(folder: Path, index: _DirIndex, accept: Callable[[str], bool] = lambda n: True) -> list[Path]:
    return sorted(folder / n for n in index.names(folder) if accept(n) and (folder / n).is_dir())


# --------------------------------------------------------------------------------------------- Scene Flow


class SceneFlow(StereoDataset):
    """Scene Flow (FlyingThings3D, Monkaa, Driving), 960x540, PFM disparity.

    train = FlyingThings3D TRAIN + Monkaa + Driving (the subsets that exist), test = FlyingThings3D TEST.
    Disparity = image path with ``frames_{pass}`` -> ``disparity`` and ``.png`` -> ``.pfm``; our optional
    occlusion masks use ``frames_{pass}`` -> ``occlusion`` with ``.png`` kept.
    """

    name = "sceneflow"

    def __init__(self, root: str | os.PathLike, split: str = "train", pass_: str = "finalpass") -> None:
        _check_choice("split", split, SPLITS[self.name])
        _check_choice("pass_", pass_, ("finalpass", "cleanpass"))
        self.split, self.pass_ = split, pass_
        frames = f"frames_{pass_}"
        self.layout = (
            f"expected <root>/FlyingThings3D/{frames}/{{TRAIN,TEST}}/{{A,B,C}}/0000/{{left,right}}/0006.png, "
            f"<root>/Monkaa/{frames}/<scene>/{{left,right}}/0000.png, "
            f"<root>/Driving/{frames}/{{15mm,35mm}}_focallength/scene_{{backwards,forwards}}/{{fast,slow}}/"
            f"{{left,right}}/0001.png, with disparity/ beside {frames}/ (.pfm)"
        )
        super().__init__(root, {"split": split, "pass": pass_})

    def _left_dirs(self, index: _DirIndex) -> list[tuple[str, Path]]:
        """(subset, folder holding left/ and right/) for every sequence of the split."""
        frames = f"frames_{self.pass_}"
        out: list[tuple[str, Path]] = []
        ft = self.root / "FlyingThings3D" / frames
        parts = ("TRAIN",) if self.split == "train" else ("TEST",)
        for part in parts:
            for letter in _subdirs(ft / part, index, lambda n: n in ("A", "B", "C")):
                out += [("FlyingThings3D", seq) for seq in _subdirs(letter, index)]
        if self.split == "train":
            out += [("Monkaa", s) for s in _subdirs(self.root / "Monkaa" / frames, index)]
            drv = self.root / "Driving" / frames
            for focal in _subdirs(drv, index, lambda n: n in ("15mm_focallength", "35mm_focallength")):
                for direction in _subdirs(focal, index, lambda n: n in ("scene_backwards", "scene_forwards")):
                    out += [("Driving", s) for s in _subdirs(direction, index, lambda n: n in ("fast", "slow"))]
        return out

    def _swap(self, image: Path, folder: str, suffix: str) -> Path:
        rel = image.relative_to(self.root).parts
        # parts: <subset>/frames_<pass>/...; replace the second component only
        return self.root.joinpath(rel[0], folder, *rel[2:]).with_suffix(suffix)

    def _expected_source(self, pair: _Pair, key: str) -> Path:
        if key == "disparity":
            return self._swap(pair.left, "disparity", ".pfm")
        return self._swap(pair.left, "occlusion", ".png")

    def _discover(self, index: _DirIndex) -> list[_Pair]:
        pairs = []
        for subset, seq in self._left_dirs(index):
            for left in _files(seq / "left", index, (".png",)):
                right = seq / "right" / left.name
                if not index.exists(right):
                    raise DataError(f"{right}: right image missing for {left}")
                rel = seq.relative_to(self.root / subset / f"frames_{self.pass_}").as_posix()
                pair = _Pair(f"{subset}/{rel}/{left.stem}", left, right)
                for key, folder, suffix in (("disparity", "disparity", ".pfm"), ("occlusion", "occlusion", ".png")):
                    path = self._swap(left, folder, suffix)
                    if index.exists(path):
                        pair.sources[key] = path
                pairs.append(pair)
        return pairs

    def _read_disparity(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        return _pfm_disparity(path)


# --------------------------------------------------------------------------------------------- DrivingStereo


class DrivingStereo(StereoDataset):
    """DrivingStereo: ``{split}-{left,right}-image/<seq>/*.jpg``, ``{split}-disparity-map/<seq>/*.png``.

    Disparity PNGs are uint16 / 256 at half resolution and / 128 at full resolution; 0 = invalid.
    Optional ``{split}-occlusion-map/<seq>/*.png`` (ours). Right/disparity files share the left's stem.
    """

    name = "drivingstereo"

    def __init__(self, root: str | os.PathLike, split: str = "train", resolution: str = "half") -> None:
        _check_choice("split", split, SPLITS[self.name])
        _check_choice("resolution", resolution, ("half", "full"))
        self.split, self.resolution = split, resolution
        self.scale = 256.0 if resolution == "half" else 128.0
        self.layout = (
            f"expected <root>/{split}-left-image/<seq>/<name>.jpg, <root>/{split}-right-image/<seq>/<name>.jpg "
            f"and <root>/{split}-disparity-map/<seq>/<name>.png (uint16)"
        )
        super().__init__(root, {"split": split, "resolution": resolution})

    def _folder(self, key: str) -> Path:
        suffix = {"left": "left-image", "right": "right-image", "disparity": "disparity-map"}
        return self.root / f"{self.split}-{suffix.get(key, 'occlusion-map')}"

    def _expected_source(self, pair: _Pair, key: str) -> Path:
        seq = pair.left.parent.name
        return self._folder(key) / seq / (pair.left.stem + ".png")

    def _discover(self, index: _DirIndex) -> list[_Pair]:
        pairs = []
        for seq in _subdirs(self._folder("left"), index):
            for left in _files(seq, index, _IMAGE_SUFFIXES):
                right = index.find_stem(self._folder("right") / seq.name, left.stem, _IMAGE_SUFFIXES)
                if right is None:
                    raise DataError(f"{self._folder('right') / seq.name / left.name}: right image missing for {left}")
                pair = _Pair(f"{self.split}/{seq.name}/{left.stem}", left, right)
                for key in ("disparity", "occlusion"):
                    path = self._expected_source(pair, key)
                    if index.exists(path):
                        pair.sources[key] = path
                pairs.append(pair)
        return pairs

    def _read_disparity(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        return read_disparity_png(path, scale=self.scale)


# --------------------------------------------------------------------------------------------- KITTI 2015


class KITTI2015(StereoDataset):
    """KITTI 2015 stereo: ``training/{image_2,image_3,disp_occ_0,disp_noc_0,obj_map}/NNNNNN_10.png``.

    split: ``val`` = the authors' 20 indices (those present), ``train`` = the other present training
    indices, ``all`` = both, ``test`` = ``testing/{image_2,image_3}`` (no ground truth).
    Disparity/valid from disp_occ_0, ``valid_noc`` from disp_noc_0, ``fg`` from obj_map > 0, optional
    ``occlusion`` from ``training/occlusion_0`` (ours).
    """

    name = "kitti2015"
    _SOURCES = {"disparity": "disp_occ_0", "valid_noc": "disp_noc_0", "fg": "obj_map", "occlusion": "occlusion_0"}

    def __init__(self, root: str | os.PathLike, split: str = "train") -> None:
        _check_choice("split", split, SPLITS[self.name])
        self.split = split
        self.part = "testing" if split == "test" else "training"
        self.layout = (
            f"expected <root>/{self.part}/image_2/000000_10.png and <root>/{self.part}/image_3/000000_10.png"
            + (", with disp_occ_0/, disp_noc_0/, obj_map/ beside them" if split != "test" else "")
        )
        super().__init__(root, {"split": split})

    def _expected_source(self, pair: _Pair, key: str) -> Path:
        return self.root / self.part / self._SOURCES[key] / pair.left.name

    def _discover(self, index: _DirIndex) -> list[_Pair]:
        base = self.root / self.part
        val = set(KITTI2015_VAL_INDICES)
        pairs = []
        for left in _files(base / "image_2", index, (".png",)):
            stem = left.stem
            if not (stem.endswith("_10") and stem[:-3].isdigit()):
                continue  # the _11 frames of the scene-flow benchmark are not stereo pairs we use
            idx = int(stem[:-3])
            if (self.split == "val" and idx not in val) or (self.split == "train" and idx in val):
                continue
            right = base / "image_3" / left.name
            if not index.exists(right):
                raise DataError(f"{right}: right image missing for {left}")
            pair = _Pair(f"{self.part}/{stem}", left, right)
            if self.split != "test":
                for key in self._SOURCES:
                    path = self._expected_source(pair, key)
                    if index.exists(path):
                        pair.sources[key] = path
            pairs.append(pair)
        return pairs

    def _read_disparity(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        return read_disparity_png(path, scale=256.0)

    def _read_mask(self, key: str, path: Path) -> np.ndarray:
        if key == "valid_noc":
            return read_disparity_png(path, scale=256.0)[1]
        return read_mask_png(path)


# --------------------------------------------------------------------------------------------- Middlebury


class Middlebury2014(StereoDataset):
    """Middlebury 2014: every folder under root (searched recursively) holding ``im0.png`` and ``im1.png``;
    ground truth ``disp0.pfm`` (+inf = invalid). The id is the scene folder relative to root."""

    name = "middlebury2014"
    layout = "expected <root>/<scene>/im0.png, <root>/<scene>/im1.png and <root>/<scene>/disp0.pfm"

    def __init__(self, root: str | os.PathLike, split: str | None = None) -> None:
        if split is not None and split not in SPLITS[self.name]:
            raise ValueError(f"Middlebury2014 has no splits (use split=None or 'all'), got {split!r}")
        super().__init__(root, {})

    def _expected_source(self, pair: _Pair, key: str) -> Path:
        return pair.left.parent / "disp0.pfm"

    def _discover(self, index: _DirIndex) -> list[_Pair]:
        pairs = []
        for dirpath, _dirnames, filenames in os.walk(self.root):
            if "im0.png" in filenames and "im1.png" in filenames:
                scene = Path(dirpath)
                pair = _Pair(scene.relative_to(self.root).as_posix(), scene / "im0.png", scene / "im1.png")
                if scene == self.root:
                    pair.id = "."
                if "disp0.pfm" in filenames:
                    pair.sources["disparity"] = scene / "disp0.pfm"
                pairs.append(pair)
        return pairs

    def _read_disparity(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        return _pfm_disparity(path)


# --------------------------------------------------------------------------------------------- own pairs


class Pairs(StereoDataset):
    """A user's own stereo pairs: ``left/<name>.{png,jpg,jpeg}`` and ``right/<name>.{png,jpg,jpeg}`` matched by
    file name (stem), optional ``disparity/<name>.pfm`` (float; +inf, NaN and <= 0 invalid) or
    ``disparity/<name>.png`` (uint16 / 256; 0 invalid). The id is ``<name>``; one split, ``all``.

    Construction checks names only: every left image has exactly one right partner and the other way round,
    and, when ``disparity/`` exists, every pair has exactly one disparity file and every disparity file a pair.
    Files are read (sizes, decodability) when a sample is loaded, e.g. by ``orchestrate data check``.
    """

    name = "pairs"
    layout = (
        "expected <root>/left/<name>.png|.jpg|.jpeg and <root>/right/<name>.png|.jpg|.jpeg (matched by <name>), "
        "optionally <root>/disparity/<name>.pfm or .png (16-bit, disparity x 256) for every pair"
    )
    _DISPARITY_SUFFIXES = (".pfm", ".png")

    def __init__(self, root: str | os.PathLike, split: str | None = None) -> None:
        if split is not None and split not in SPLITS[self.name]:
            raise ValueError(f"pairs has one split, 'all' (got {split!r}); put held-out pairs in a folder of their own")
        super().__init__(root, {})

    def _by_stem(self, folder: Path, index: _DirIndex, suffixes: tuple[str, ...]) -> dict[str, Path]:
        """stem -> file of ``folder`` (hidden entries skipped); DataError on any other entry or a repeated stem."""
        found: dict[str, Path] = {}
        for n in sorted(index.names(folder)):
            if n.startswith("."):
                continue
            path = folder / n
            if not (path.suffix.lower() in suffixes and path.is_file()):
                kinds = ", ".join(suffixes)
                raise DataError(
                    f"{path}: not a {kinds} file; {folder.name}/ may hold only those (move it out of {folder})"
                )
            if path.stem in found:
                raise DataError(
                    f"{path}: two files named {path.stem!r} in {folder} ({found[path.stem].name}, {n}); keep one"
                )
            found[path.stem] = path
        return found

    def _discover(self, index: _DirIndex) -> list[_Pair]:
        lefts = self._by_stem(self.root / "left", index, _IMAGE_SUFFIXES)
        rights = self._by_stem(self.root / "right", index, _IMAGE_SUFFIXES)
        for stem, left in lefts.items():
            if stem not in rights:
                raise DataError(
                    f"{left}: no right image {self.root / 'right' / stem}.png|.jpg|.jpeg "
                    "(pairs are matched by file name: add it or remove the left image)"
                )
        for stem, right in rights.items():
            if stem not in lefts:
                raise DataError(
                    f"{right}: no left image {self.root / 'left' / stem}.png|.jpg|.jpeg "
                    "(pairs are matched by file name: add it or remove the right image)"
                )
        folder = self.root / "disparity"
        disparities = self._by_stem(folder, index, self._DISPARITY_SUFFIXES) if folder.is_dir() else None
        pairs = []
        for stem, left in lefts.items():
            pair = _Pair(stem, left, rights[stem])
            if disparities is not None:
                if stem not in disparities:
                    raise DataError(
                        f"{left}: no disparity {folder / stem}.pfm|.png (with a disparity/ folder every pair needs "
                        "one: add it, or move disparity/ away to use the pairs without ground truth)"
                    )
                pair.sources["disparity"] = disparities[stem]
            pairs.append(pair)
        for stem, path in (disparities or {}).items():
            if stem not in lefts:
                raise DataError(f"{path}: disparity without a pair (no left/{stem}.png|.jpg|.jpeg): remove it")
        return pairs

    def _expected_source(self, pair: _Pair, key: str) -> Path:
        return self.root / "disparity" / (pair.id + ".pfm")

    def _read_disparity(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        if path.suffix.lower() == ".png":
            return read_disparity_png(path, scale=256.0)
        d = read_pfm(path)
        if d.ndim != 2:
            raise DataError(f"{path}: disparity PFM must be single-channel (Pf), got shape {d.shape}")
        valid = np.isfinite(d) & (d > 0)  # other tools mark unknown pixels with inf, NaN, 0 or negatives
        return np.where(valid, d, np.float32(0)).astype(np.float32, copy=False), valid


# --------------------------------------------------------------------------------------------- factory

# The reader of each kind of esnet.data.kinds, in its order.
_KINDS: dict[str, type[StereoDataset]] = {
    cls.name: cls for cls in (SceneFlow, DrivingStereo, KITTI2015, Middlebury2014, Pairs)
}
assert tuple(_KINDS) == DATASET_KINDS, "esnet.data.kinds and the readers here list different kinds"


def build_dataset(kind: str, root: str | os.PathLike, split: str | None = None, **options) -> StereoDataset:
    """Build a dataset by kind name (one of DATASET_KINDS); ``split=None`` takes the class default.

    ``options`` go to the class (``pass_`` for sceneflow, ``resolution`` for drivingstereo).
    """
    if kind not in _KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; valid kinds: {', '.join(DATASET_KINDS)}")
    cls = _KINDS[kind]
    if split is not None:
        options["split"] = split
    return cls(root, **options)
