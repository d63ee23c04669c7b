"""Format readers/writers checked against independent raw-bytes / raw-cv2 writers and parsers."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from esnet.data import (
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


def raw_pfm_bytes(arr: np.ndarray, little: bool, header_sep: bytes = b"\n") -> bytes:
    """Independent PFM writer: header text, then rows bottom-to-top."""
    magic = b"PF" if arr.ndim == 3 else b"Pf"
    h, w = arr.shape[:2]
    scale = b"-1.0" if little else b"1.0"
    header = magic + header_sep + f"{w} {h}".encode() + header_sep + scale + header_sep
    return header + arr[::-1].astype("<f4" if little else ">f4").tobytes()


def raw_pfm_parse(data: bytes) -> np.ndarray:
    """Independent PFM parser for files with exactly three newline-terminated header lines."""
    lines = data.split(b"\n", 3)
    magic, dims, scale, body = lines
    w, h = map(int, dims.split())
    dt = "<f4" if float(scale) < 0 else ">f4"
    c = 3 if magic == b"PF" else 1
    a = np.frombuffer(body, dt).reshape((h, w, c) if c == 3 else (h, w))
    return a[::-1].astype(np.float32)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("channels", [1, 3])
def test_read_pfm_independent_writer(tmp_path, rng, little, channels):
    shape = (5, 7) if channels == 1 else (5, 7, 3)
    arr = rng.normal(size=shape).astype(np.float32) * 100
    arr.flat[0] = np.inf  # Middlebury's invalid marker must survive
    p = tmp_path / "a.pfm"
    p.write_bytes(raw_pfm_bytes(arr, little))
    out = read_pfm(p)
    assert out.dtype == np.float32 and out.shape == shape
    np.testing.assert_array_equal(out, arr)


def test_read_pfm_varied_whitespace(tmp_path, rng):
    arr = rng.normal(size=(3, 4)).astype(np.float32)
    for sep in (b" ", b"\r\n", b"\n"):
        p = tmp_path / "w.pfm"
        p.write_bytes(raw_pfm_bytes(arr, True, header_sep=sep))
        np.testing.assert_array_equal(read_pfm(p), arr)


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("channels", [1, 3])
def test_write_pfm_independent_parser(tmp_path, rng, little, channels):
    shape = (6, 9) if channels == 1 else (6, 9, 3)
    arr = rng.normal(size=shape).astype(np.float32)
    p = tmp_path / "sub" / "dir" / "b.pfm"
    write_pfm(p, arr, little_endian=little)
    np.testing.assert_array_equal(raw_pfm_parse(p.read_bytes()), arr)
    assert [f for f in os.listdir(p.parent)] == ["b.pfm"]  # no temp file left behind


@pytest.mark.parametrize(
    "content, needle",
    [
        (b"P6\n3 2\n-1.0\n" + bytes(24), "magic"),
        (b"Pf\nx 2\n-1.0\n" + bytes(24), "non-numeric"),
        (b"Pf\n3 2\n-1.0\n" + bytes(10), "truncated"),
        (b"Pf\n100000 100000\n-1.0\n" + bytes(24), "absurd"),
        (b"Pf\n30000 30000\n-1.0\n" + bytes(24), "truncated"),  # lying header
        (b"Pf\n3 2\n0\n" + bytes(24), "scale"),
        (b"", "PFM"),
    ],
)
def test_read_pfm_errors(tmp_path, content, needle):
    p = tmp_path / "bad.pfm"
    p.write_bytes(content)
    with pytest.raises(DataError) as ei:
        read_pfm(p)
    assert str(p) in str(ei.value) and needle in str(ei.value)


def test_missing_file(tmp_path):
    for fn in (read_pfm, read_image, read_disparity_png, read_mask_png):
        with pytest.raises(DataError, match="not found"):
            fn(tmp_path / "nope.png")


def test_read_disparity_png_independent_writer(tmp_path, rng):
    raw = rng.integers(0, 65536, size=(8, 11), dtype=np.uint16)
    raw[0, :3] = 0
    p = str(tmp_path / "d.png")
    assert cv2.imwrite(p, raw)
    d, v = read_disparity_png(p)
    assert d.dtype == np.float32 and v.dtype == bool
    np.testing.assert_array_equal(v, raw > 0)
    np.testing.assert_array_equal(d, raw.astype(np.float32) / 256)
    d128, _ = read_disparity_png(p, scale=128.0)
    np.testing.assert_array_equal(d128, raw.astype(np.float32) / 128)
    assert (d[~v] == 0).all()


def test_write_disparity_png(tmp_path):
    d = np.array([[1.5, 0.0, -1.0, np.nan], [np.inf, 300.0, 1e-4, 2.25]], np.float32)
    valid = np.array([[True, True, False, True], [True, True, True, True]])
    p = tmp_path / "x" / "d.png"
    write_disparity_png(p, d, valid=valid)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[384, 0, 0, 0], [0, 65535, 1, 576]])
    with pytest.raises(ValueError, match="negative"):
        write_disparity_png(p, d)  # -1.0 is marked valid when no mask is given
    write_disparity_png(p, np.full((2, 2), 3.0), scale=128.0)
    assert (cv2.imread(str(p), cv2.IMREAD_UNCHANGED) == 384).all()


def test_disparity_png_errors(tmp_path):
    p8 = str(tmp_path / "eight.png")
    cv2.imwrite(p8, np.ones((4, 4), np.uint8))
    with pytest.raises(DataError, match="16-bit") as ei:
        read_disparity_png(p8)
    assert p8 in str(ei.value)
    p3 = str(tmp_path / "three.png")
    cv2.imwrite(p3, np.ones((4, 4, 3), np.uint16))
    with pytest.raises(DataError, match="single-channel"):
        read_disparity_png(p3)


@pytest.mark.parametrize("keep", [0.5, 0.98, 8])
def test_truncated_png(tmp_path, rng, keep):
    raw = rng.integers(0, 65536, size=(40, 50), dtype=np.uint16)
    ok, buf = cv2.imencode(".png", raw)
    data = buf.tobytes()
    n = int(len(data) * keep) if keep < 1 else keep
    p = tmp_path / "t.png"
    p.write_bytes(data[:n])
    for fn in (read_disparity_png, read_mask_png, read_image):
        with pytest.raises(DataError) as ei:
            fn(p)
        assert str(p) in str(ei.value)


def test_garbage_image(tmp_path):
    p = tmp_path / "g.jpg"
    p.write_bytes(b"not an image at all")
    with pytest.raises(DataError, match="decodable"):
        read_image(p)


def test_image_roundtrip(tmp_path, rng):
    rgb = rng.integers(0, 256, size=(9, 13, 3), dtype=np.uint8)
    p = tmp_path / "im" / "a.png"
    write_image(p, rgb)
    # Independent check: cv2 reads BGR
    np.testing.assert_array_equal(cv2.imread(str(p))[:, :, ::-1], rgb)
    np.testing.assert_array_equal(read_image(p), rgb)
    # Independent writer: cv2.imwrite of BGR
    q = str(tmp_path / "b.png")
    cv2.imwrite(q, rgb[:, :, ::-1])
    np.testing.assert_array_equal(read_image(q), rgb)
    # JPEG: lossy, but close and RGB-ordered
    smooth = np.zeros((16, 16, 3), np.uint8)
    smooth[..., 0] = 200
    j = tmp_path / "c.jpg"
    write_image(j, smooth)
    out = read_image(j)
    assert out.shape == (16, 16, 3) and abs(int(out[..., 0].mean()) - 200) < 4 and out[..., 2].mean() < 4
    # Grayscale is replicated to RGB
    g = str(tmp_path / "g.png")
    cv2.imwrite(g, rgb[:, :, 0])
    out = read_image(g)
    assert out.shape == (9, 13, 3) and (out == rgb[:, :, :1]).all()
    with pytest.raises(ValueError, match="suffix"):
        write_image(tmp_path / "a.bmp", rgb)


def test_16bit_image_rejected(tmp_path):
    p = str(tmp_path / "i16.png")
    cv2.imwrite(p, np.ones((4, 4, 3), np.uint16))
    with pytest.raises(DataError, match="8-bit"):
        read_image(p)


def test_mask_roundtrip(tmp_path, rng):
    m = rng.random((7, 5)) > 0.5
    p = tmp_path / "m" / "mask.png"
    write_mask_png(p, m)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and set(np.unique(raw)) <= {0, 255}
    np.testing.assert_array_equal(raw == 255, m)
    np.testing.assert_array_equal(read_mask_png(p), m)
    # uint16 label maps (KITTI obj_map may be either width) read as > 0
    q = str(tmp_path / "obj.png")
    labels = rng.integers(0, 3, size=(7, 5)).astype(np.uint16)
    cv2.imwrite(q, labels)
    np.testing.assert_array_equal(read_mask_png(q), labels > 0)


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "a.pfm"
    write_pfm(p, np.zeros((2, 2), np.float32))
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        write_pfm(p, np.ones((3, 3), np.float32))
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["a.pfm"]
