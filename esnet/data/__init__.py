"""Stereo data: file formats (io), datasets and training/evaluation transforms; the dataset kinds (kinds).

The names below load on first use (PEP 562), so `esnet.data.kinds` and `esnet.data.io` import without torch.
"""

from __future__ import annotations

import importlib

# name -> the submodule that defines it
_EXPORTS: dict[str, str] = {
    "DATASET_KINDS": "kinds",
    "KITTI2015": "datasets",
    "KITTI2015_VAL_INDICES": "datasets",
    "DataError": "io",
    "DrivingStereo": "datasets",
    "EvalTransform": "transforms",
    "GROUND_TRUTH_KEYS": "datasets",
    "Middlebury2014": "datasets",
    "Pairs": "datasets",
    "SceneFlow": "datasets",
    "StereoDataset": "datasets",
    "TrainTransform": "transforms",
    "build_dataset": "datasets",
    "authors_color_jitter": "transforms",
    "color_jitter": "transforms",
    "denormalize": "transforms",
    "normalize": "transforms",
    "pad_to_multiple": "transforms",
    "random_crop": "transforms",
    "random_scaled_crop": "transforms",
    "read_disparity_png": "io",
    "read_image": "io",
    "read_mask_png": "io",
    "read_pfm": "io",
    "unpad": "transforms",
    "write_disparity_png": "io",
    "write_image": "io",
    "write_mask_png": "io",
    "write_pfm": "io",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
