"""The dataset kinds, their splits and traits, and the synthetic generator's version: one torch-free home.

esnet.data.datasets (the readers), esnet.data.synthetic (the generator), the orchestrator's pipeline schema,
its graph and the CLI all read these; nothing here imports numpy, OpenCV or torch.
"""

from __future__ import annotations

# kind -> splits; the first is what a reader (and a pipeline's ref without a split, `name`) reads by default.
SPLITS: dict[str, tuple[str, ...]] = {
    "sceneflow": ("train", "test"),
    "drivingstereo": ("train", "test"),
    "kitti2015": ("train", "val", "all", "test"),
    "middlebury2014": ("all",),
    "pairs": ("all",),  # a user's own left/ right/ [disparity/] folder
}
DATASET_KINDS: tuple[str, ...] = tuple(SPLITS)
# Splits known to lack ground truth; a `pairs` folder has it only with a disparity/ folder (checked on the data).
NO_GROUND_TRUTH: frozenset[tuple[str, str]] = frozenset({("kitti2015", "test")})
# Short tags of the kinds in a pipeline's schedule label (`SF -> K`).
SCHEDULE_TAGS: dict[str, str] = {
    "sceneflow": "SF",
    "drivingstereo": "DS",
    "kitti2015": "K",
    "middlebury2014": "MB",
    "pairs": "P",
}

# The kinds esnet.data.synthetic renders, and the (W, H) of the real datasets it renders them at by default
# (DrivingStereo at half resolution, its uint16 / 256 maps).
DEFAULT_SIZES: dict[str, tuple[int, int]] = {
    "sceneflow": (960, 540),
    "drivingstereo": (881, 400),
    "kitti2015": (1242, 375),
}
SYNTHETIC_KINDS: tuple[str, ...] = tuple(DEFAULT_SIZES)
# Bump when the same parameters render different pairs: it enters every synthetic world's identity (the
# orchestrator's stage keys), so stages trained on an older world are not reused. 2: dead-leaves textures.
GENERATOR_VERSION = "2"

__all__ = ["DATASET_KINDS", "DEFAULT_SIZES", "GENERATOR_VERSION", "NO_GROUND_TRUTH", "SCHEDULE_TAGS", "SPLITS",
           "SYNTHETIC_KINDS"]  # fmt: skip
