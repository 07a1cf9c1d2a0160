"""Painter cache: the compact format round-trips probabilities, sampling is bilinear in the
documented pixel convention, and every bad input gets a DataError / ValueError naming it."""

from __future__ import annotations

import dataclasses

import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mtc.data import painter_cache
from mtc.data.errors import DataError
from mtc.data.painter_cache import (
    PainterCache,
    PainterCacheWriter,
    bilinear_sample,
    read_meta,
    stored_shape,
)
from mtc.data.sunrgbd import PainterInputs

HEIGHT, WIDTH = 53, 73


def affine_probabilities(height: int, width: int) -> np.ndarray:
    """(3, H, W) probabilities affine in (u, v) and summing to 1: area averaging and bilinear
    interpolation reproduce them exactly, so the round trip error is the storage's alone."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    first = 0.1 + 0.5 * u / (width - 1)
    second = 0.05 + 0.3 * v / (height - 1)
    return np.stack([first, second, 1 - first - second]).astype(np.float32)


def expected_at(pixels: np.ndarray, height: int, width: int) -> np.ndarray:
    u, v = pixels[:, 0], pixels[:, 1]
    first = 0.1 + 0.5 * u / (width - 1)
    second = 0.05 + 0.3 * v / (height - 1)
    return np.stack([first, second, 1 - first - second], 1)


def interior_pixels(rng: np.random.Generator, count: int, factor: int) -> np.ndarray:
    """Pixels at least a stored cell from the border (no edge clamping there)."""
    return np.stack([rng.uniform(factor, WIDTH - 1 - factor, count),
                     rng.uniform(factor, HEIGHT - 1 - factor, count)], 1)


@pytest.mark.parametrize("dtype, tolerance", [("uint8", 0.5 / 255 + 1e-6), ("float16", 1e-3)])
@pytest.mark.parametrize("downsample, image_hw, area_error", [
    (1, (48, 72), 0.0), (3, (48, 72), 0.0), (4, (48, 72), 0.0),
    # 53 / 14 and 73 / 19 cells: cv2's fractional INTER_AREA is not exactly affine-preserving
    # (measured 2.5e-4), far below the uint8 quantisation step.
    (4, (HEIGHT, WIDTH), 5e-4)])
def test_round_trip_of_an_affine_map(tmp_path: Path, dtype: str, tolerance: float, downsample: int,
                                     image_hw: tuple[int, int], area_error: float):
    height, width = image_hw
    writer = PainterCacheWriter(tmp_path, 3, ["background", "bed", "table"], dtype=dtype, downsample=downsample,
                                source="test")
    path = writer.write("7", affine_probabilities(height, width))
    assert path == tmp_path / "probs" / "000007.npz"
    cache = PainterCache(tmp_path, num_channels=3)
    assert cache.channel_names == ["background", "bed", "table"]
    assert cache.read_map("000007", image_hw).shape == (3, *stored_shape(image_hw, downsample))
    rng = np.random.default_rng(0)
    pixels = np.stack([rng.uniform(downsample, width - 1 - downsample, 500),
                       rng.uniform(downsample, height - 1 - downsample, 500)], 1)  # no edge clamping
    values = cache.sample("000007", pixels, image_hw)
    assert values.shape == (500, 3) and values.dtype == np.float32
    np.testing.assert_allclose(values, expected_at(pixels, height, width), atol=tolerance + area_error)
    # Near the border the edge cells' values hold: off by at most the slope over half a cell.
    border = np.array([[0.0, 0.0], [width - 1, height - 1], [0.0, height - 1]])
    slope = 0.5 / (width - 1) + 0.3 / (height - 1)
    np.testing.assert_allclose(cache.sample("7", border, image_hw), expected_at(border, height, width),
                               atol=tolerance + area_error + slope * downsample / 2)


def test_native_resolution_uint8_is_exact_at_pixel_centres(tmp_path: Path):
    rng = np.random.default_rng(1)
    counts = rng.integers(0, 256, (4, 9, 11)).astype(np.float64)
    counts[3] = 0
    counts[3] = 255 * 4 - counts.sum(0)  # four channels of multiples of 1/255 summing to 4 * 255 / 255
    probs = (counts / 255 / 4).astype(np.float32)  # not multiples of 1/255 any more: quantised
    PainterCacheWriter(tmp_path, 4, downsample=1).write("1", probs)
    v, u = np.mgrid[0:9, 0:11]
    pixels = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    values = PainterCache(tmp_path).sample("1", pixels, (9, 11))
    expected = np.rint(probs.reshape(4, -1).T * 255) / 255
    np.testing.assert_allclose(values, expected, atol=1e-6)


def corner_gather_reference(maps: np.ndarray, pixels: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """Bilinear sampling written out with the four corners, as the format's docstring defines it."""
    channels, h, w = maps.shape
    x = np.clip((pixels[:, 0] + 0.5) * w / image_hw[1] - 0.5, 0, w - 1)
    y = np.clip((pixels[:, 1] + 0.5) * h / image_hw[0] - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    m = maps.astype(np.float64)
    out = (m[:, y0, x0] * (1 - fx) * (1 - fy) + m[:, y0, x1] * fx * (1 - fy)
           + m[:, y1, x0] * (1 - fx) * fy + m[:, y1, x1] * fx * fy)
    return out.T


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 30), st.integers(1, 30), st.integers(1, 200), st.integers(1, 200),
       st.integers(0, 2**31))
def test_bilinear_sampling_matches_the_corner_formula(channels, h, w, height, width, seed):
    rng = np.random.default_rng(seed)
    maps = rng.uniform(0, 1, (channels, h, w)).astype(np.float32)
    pixels = np.stack([rng.uniform(-0.5, width - 0.5, 100), rng.uniform(-0.5, height - 0.5, 100)], 1)
    np.testing.assert_allclose(bilinear_sample(maps, pixels, (height, width)),
                               corner_gather_reference(maps, pixels, (height, width)), atol=2e-5)


# -- writer validation ---------------------------------------------------------------------------
def test_writer_rejects_bad_probabilities(tmp_path: Path):
    writer = PainterCacheWriter(tmp_path, 3)
    good = affine_probabilities(HEIGHT, WIDTH)
    with pytest.raises(ValueError, match=r"scene 000001: probs must be \(C=3, H, W\)"):
        writer.write("1", good[:2])
    with pytest.raises(ValueError, match="shape"):
        writer.write("1", good[0])
    with pytest.raises(ValueError, match="floating point"):
        writer.write("1", (good * 255).astype(np.uint8))
    nan = good.copy()
    nan[0, 3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        writer.write("1", nan)
    with pytest.raises(ValueError, match="sum to 1"):
        writer.write("1", good * 0.9)
    negative = good.copy()
    negative[0, 0, 0] -= 0.5
    negative[1, 0, 0] += 0.5
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        writer.write("1", negative)
    assert not (tmp_path / "probs").exists() or not any((tmp_path / "probs").iterdir())


def test_writer_settings_are_validated_and_one_folder_never_mixes_formats(tmp_path: Path):
    with pytest.raises(ValueError, match="dtype"):
        PainterCacheWriter(tmp_path / "a", 3, dtype="float32")
    with pytest.raises(ValueError, match="channel_names"):
        PainterCacheWriter(tmp_path / "b", 3, channel_names=["x"])
    with pytest.raises(ValueError, match="downsample"):
        PainterCacheWriter(tmp_path / "c", 3, downsample=0)
    PainterCacheWriter(tmp_path / "d", 3, downsample=4)
    PainterCacheWriter(tmp_path / "d", 3, downsample=4)  # same settings: adds to the cache
    with pytest.raises(DataError, match="downsample: 4 vs 2"):
        PainterCacheWriter(tmp_path / "d", 3, downsample=2)
    meta = read_meta(tmp_path / "d")
    assert meta["num_channels"] == 3 and meta["dtype"] == "uint8" and meta["format"] == "mtc-painter-cache"


def test_writes_are_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    writer = PainterCacheWriter(tmp_path, 3, downsample=1)
    probs = affine_probabilities(HEIGHT, WIDTH)
    path = writer.write("5", probs)
    before = path.read_bytes()

    def failing_replace(source, target):
        raise OSError("disk full")

    import mtc.io

    monkeypatch.setattr(mtc.io.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        writer.write("5", probs[[1, 0, 2]])
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["000005.npz"]  # no temporary left


# -- reader errors -------------------------------------------------------------------------------
@pytest.fixture()
def written(tmp_path: Path) -> Path:
    PainterCacheWriter(tmp_path, 3, downsample=4).write("2", affine_probabilities(HEIGHT, WIDTH))
    return tmp_path


def test_reader_errors_name_the_scene_and_the_file(written: Path):
    cache = PainterCache(written)
    pixels = np.array([[1.0, 2.0]])
    with pytest.raises(DataError, match=r"scene 000009: .*000009\.npz: painter cache has no map"):
        cache.sample("9", pixels, (HEIGHT, WIDTH))
    with pytest.raises(DataError, match=r"scene 000002: .*written for a \(53, 73\) \(H, W\) image .* \(54, 73\)"):
        cache.sample("2", pixels, (HEIGHT + 1, WIDTH))
    with pytest.raises(DataError, match="has 3 channels but the configuration expects 11"):
        PainterCache(written, num_channels=11)
    with pytest.raises(ValueError, match="outside the 73x53"):
        cache.sample("2", np.array([[80.0, 2.0]]), (HEIGHT, WIDTH))
    with pytest.raises(ValueError, match="NaN"):
        cache.sample("2", np.array([[np.nan, 2.0]]), (HEIGHT, WIDTH))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        cache.sample("2", np.zeros((4, 3)), (HEIGHT, WIDTH))


def test_corrupt_files_are_reported(written: Path):
    cache = PainterCache(written)
    path = cache.path("2")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # truncated
    with pytest.raises(DataError, match=r"scene 000002: .*painter cache file is corrupt"):
        cache.sample("2", np.array([[1.0, 2.0]]), (HEIGHT, WIDTH))
    path.write_bytes(b"not a zip archive at all")
    with pytest.raises(DataError, match=r"scene 000002: .*painter cache file is corrupt"):
        cache.sample("2", np.array([[1.0, 2.0]]), (HEIGHT, WIDTH))
    path.write_bytes(b"")
    with pytest.raises(DataError, match="corrupt"):
        cache.read_map("2", (HEIGHT, WIDTH))
    # a compressed map whose deflate stream is damaged: zlib.error, naming neither scene nor file
    compressed = PainterCacheWriter(written / "compressed", 3, compressed=True).write(
        "2", affine_probabilities(HEIGHT, WIDTH))
    whole = bytearray(compressed.read_bytes())
    start = whole.index(b"probs.npy") + len("probs.npy") + 200  # inside the member's deflate data
    whole[start:start + 8] = bytes(byte ^ 0x55 for byte in whole[start:start + 8])
    compressed.write_bytes(bytes(whole))
    with pytest.raises(DataError, match=r"scene 000002: .*compressed/.*000002\.npz: painter cache file is corrupt "
                                        r"\(error: Error -3"):
        PainterCache(written / "compressed").read_map("2", (HEIGHT, WIDTH))
    np.savez(path, probs=np.zeros((5, 13, 18), np.uint8), image_hw=np.array([HEIGHT, WIDTH]))
    with pytest.raises(DataError, match=r"shape \(5, 13, 18\), expected \(3, h, w\)"):
        cache.read_map("2", (HEIGHT, WIDTH))
    np.savez(path, probs=np.zeros((3, 13, 18), np.float16), image_hw=np.array([HEIGHT, WIDTH]))
    with pytest.raises(DataError, match="float16, meta.json says uint8"):
        cache.read_map("2", (HEIGHT, WIDTH))
    with open(path, "wb") as stream:
        np.save(stream, np.zeros((3, 13, 18), np.uint8))
    with pytest.raises(DataError, match="not an .npz archive"):
        cache.read_map("2", (HEIGHT, WIDTH))
    np.savez(path, probs=np.zeros((3, 13, 18), np.uint8))
    with pytest.raises(DataError, match=r"lacks the array\(s\) \['image_hw'\]"):
        cache.read_map("2", (HEIGHT, WIDTH))


def test_meta_problems_are_reported(tmp_path: Path):
    tmp_path.joinpath("empty").mkdir()
    with pytest.raises(DataError, match="has no meta.json"):
        PainterCache(tmp_path / "empty")
    with pytest.raises(DataError, match="does not exist"):
        PainterCache(tmp_path / "missing")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "meta.json").write_text("{not json")
    with pytest.raises(DataError, match="cannot be read"):
        PainterCache(broken)
    PainterCacheWriter(tmp_path / "old", 3)
    meta = json.loads((tmp_path / "old" / "meta.json").read_text())
    meta["version"] = 99
    (tmp_path / "old" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match="version 99"):
        PainterCache(tmp_path / "old")


def test_compressed_and_plain_files_read_the_same(tmp_path: Path):
    probs = affine_probabilities(HEIGHT, WIDTH)
    plain = PainterCacheWriter(tmp_path / "plain", 3).write("3", probs)
    packed = PainterCacheWriter(tmp_path / "packed", 3, compressed=True).write("3", probs)
    pixels = interior_pixels(np.random.default_rng(2), 50, 4)
    np.testing.assert_array_equal(PainterCache(tmp_path / "plain").sample("3", pixels, (HEIGHT, WIDTH)),
                                  PainterCache(tmp_path / "packed").sample("3", pixels, (HEIGHT, WIDTH)))
    assert os.path.getsize(packed) < os.path.getsize(plain)


def test_a_map_records_its_files_and_refuses_others(tmp_path: Path):
    writer = PainterCacheWriter(tmp_path, 3)
    probs = affine_probabilities(24, 32)
    recorded = PainterInputs("a" * 40, "d" * 40, "c" * 40)
    writer.write("1", probs, recorded)
    writer.write("2", probs)  # as caches before 2026-12-22: no record, checked by size only
    writer.write("4", probs, PainterInputs("a" * 40, None, "c" * 40))  # a depth digest unknown when painted
    cache = PainterCache(tmp_path)
    pixels = np.array([[3.0, 4.0]])
    np.testing.assert_array_equal(cache.sample("1", pixels, (24, 32), recorded), cache.sample("1", pixels, (24, 32)))
    for changed, subject in (("image_sha1", "image"), ("depth_sha1", "depth file"), ("calib_sha1", "calibration")):
        other = dataclasses.replace(recorded, **{changed: "b" * 40})
        with pytest.raises(DataError, match=f"predicted from another {subject} ") as info:
            cache.sample("1", pixels, (24, 32), other)
        assert "scene 000001" in str(info.value) and "probs/000001.npz" in str(info.value)
        assert not writer.holds("1", other)
    # What is unknown on either side is not compared.
    assert cache.sample("1", pixels, (24, 32), dataclasses.replace(recorded, depth_sha1=None)).shape == (1, 3)
    assert cache.sample("4", pixels, (24, 32), dataclasses.replace(recorded, depth_sha1="b" * 40)).shape == (1, 3)
    with pytest.raises(DataError, match="predicted from another calibration"):
        cache.sample("4", pixels, (24, 32), dataclasses.replace(recorded, calib_sha1="b" * 40))
    other = PainterInputs("b" * 40, "b" * 40, "b" * 40)
    assert cache.sample("2", pixels, (24, 32), other).shape == (1, 3)
    assert writer.holds("1", recorded) and writer.holds("1") and writer.holds("2", other) and not writer.holds("3")
    writer.path("2").write_bytes(b"PK broken")
    assert not writer.holds("2", other)  # unreadable: painted again


def test_a_map_of_before_2026_12_24_is_checked_by_its_image_only(tmp_path: Path):
    writer = PainterCacheWriter(tmp_path, 3)
    path = writer.write("1", affine_probabilities(24, 32))
    with np.load(path) as content:
        arrays = dict(content)
    np.savez(path, **arrays, image_sha1=np.array("a" * 40))
    cache = PainterCache(tmp_path)
    pixel = np.array([[3.0, 4.0]])
    assert cache.sample("1", pixel, (24, 32), PainterInputs("a" * 40, "b" * 40, "c" * 40)).shape == (1, 3)
    with pytest.raises(DataError, match="predicted from another image"):
        cache.sample("1", pixel, (24, 32), PainterInputs("b" * 40, "b" * 40, "c" * 40))
