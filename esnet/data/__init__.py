"""Stereo data: file formats (io), datasets and training/evaluation transforms."""

from esnet.data.io import (
    DataError,
    read_disparity_png,
    read_image,
    read_mask_png,
    read_pfm,
    write_disparity_png,
    write_image,
    write_mask_png,
    write_pfm,
)

__all__ = [
    "DataError",
    "read_disparity_png",
    "read_image",
    "read_mask_png",
    "read_pfm",
    "write_disparity_png",
    "write_image",
    "write_mask_png",
    "write_pfm",
]
