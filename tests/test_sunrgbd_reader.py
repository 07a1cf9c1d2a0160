import dataclasses
import math
import re

import numpy as np
import pytest
import scipy.io

from mtc.data.cache import file_digest
from mtc.data.classes import CLASS_TO_INDEX
from mtc.data.errors import DataError
from mtc.data.sunrgbd import SUNRGBDReader, parse_label_lines, read_mat_points
from mtc.data.tools import cache_dataset, check_dataset


def test_reads_the_real_scenes(sunrgbd_mini):
    reader = SUNRGBDReader(sunrgbd_mini)
    assert reader.scene_ids("train") == ["000001", "000002"]
    assert reader.scene_ids("val") == ["000003", "000004"]
    scene = reader.read_scene("1")
    assert scene.image.shape == (530, 730, 3) and scene.image.dtype == np.uint8
    assert scene.points.shape == (280961, 6) and scene.points.dtype == np.float32
    # bed, night_stand and dresser are kept; ottoman, dresser_mirror and lamp are skipped.
    assert scene.labels.tolist() == [CLASS_TO_INDEX[n] for n in ("bed", "night_stand", "dresser")]
    assert scene.skipped_names == {"ottoman": 1, "dresser_mirror": 1, "lamp": 1}
    assert scene.pixels.shape == (280961, 2)


def test_scene_file_names_and_ids_that_are_not_numbers():
    from mtc.data.sunrgbd import scene_file_name

    assert scene_file_name(1) == scene_file_name("1") == scene_file_name("000001") == "000001"
    with pytest.raises(ValueError, match=r"^a scene id is a number, e.g. 1 or 000001, got 'abc'$"):
        scene_file_name("abc")  # "invalid literal for int() with base 10: 'abc'" before (mtc-data preview)


def test_label_line_converts_to_the_box_convention(tmp_path):
    line = "bed 328 152 346 320 1.047307 4.168696 -0.246859 0.943792 1.151035 0.984807 -0.124529 -0.992216"
    labels = parse_label_lines(line, "000001", tmp_path / "x.txt")
    box = labels.boxes[0]
    np.testing.assert_allclose(box[:3], [1.047307, 4.168696, -0.246859], rtol=1e-6)
    # c2 is the half size along the heading, c1 across it, c3 vertical.
    np.testing.assert_allclose(box[3:6], [2 * 1.151035, 2 * 0.943792, 2 * 0.984807], rtol=1e-6)
    assert box[6] == pytest.approx(math.atan2(-0.992216, -0.124529), abs=1e-6)
    np.testing.assert_allclose(labels.boxes_2d[0], [327, 151, 327 + 346, 151 + 320])


def test_a_non_finite_value_fails_the_scene_only_in_a_line_of_an_evaluated_class(tmp_path):
    values = "328 152 346 320 1.047307 4.168696 -0.246859 0.943792 1.151035 0.984807 -0.124529 -0.992216"
    labels = parse_label_lines(f"lamp {values.replace('328', 'NaN')}\nbed {values}\n", "000001", tmp_path / "x.txt")
    assert labels.skipped_names == {"lamp": 1} and labels.labels.tolist() == [CLASS_TO_INDEX["bed"]]
    with pytest.raises(DataError, match="line 2 has a non-finite value"):
        parse_label_lines(f"lamp {values}\nchair {values.replace('346', 'inf')}\n", "000001", tmp_path / "x.txt")


def test_boxes_hold_their_objects_points(sunrgbd_mini):
    """Convention check on real data: the annotated boxes contain dense point clusters, which
    turning them by 90 degrees (swapping dx and dy's meaning) would not."""
    from mtc.geometry import points_in_boxes

    reader = SUNRGBDReader(sunrgbd_mini)
    scene = reader.read_scene("3")
    boxes = scene.boxes.copy()
    right = points_in_boxes(scene.points[:, :3], boxes).sum(0)
    turned = boxes.copy()
    turned[:, 6] += np.pi / 2
    wrong = points_in_boxes(scene.points[:, :3], turned).sum(0)
    assert (right > 1000).all()
    assert right.sum() > 1.2 * wrong.sum()


def test_cache_is_used_and_equal(writable_mini):
    reader = SUNRGBDReader(writable_mini)
    from_mat = reader.read_points("000002")
    assert cache_dataset(writable_mini, workers=1) == 0
    assert reader.cache.path("000002").is_file()
    np.testing.assert_array_equal(reader.read_points("000002"), from_mat)
    # The reader really reads the cache: with the .mat gone it still loads, the cloud being the only
    # copy, and so do its 2D maps, keyed on the SHA-1 the cloud recorded.
    (writable_mini / "depth" / "000002.mat").unlink()
    np.testing.assert_array_equal(reader.read_points("000002"), from_mat)
    assert reader.cache.status("000002", reader.depth_path("000002")) == "no source"
    assert reader.read_scene("000002", with_maps=True).pixels is None
    assert not list(reader.cache.root.rglob("*.tmp"))


def test_zero_size_boxes_are_dropped_and_counted(tmp_path):
    text = ("chair 1 1 10 10 0 2 0 0.3 0.3 0.4 1 0\n"
            "chair 1 1 10 10 0 2 0 0.0 0.3 0.4 1 0\n"
            "table 1 1 10 10 1 2 0 0.5 -0.2 0.4 1 0\n"
            "ottoman 1 1 10 10 1 2 0 0.5 0.2 0.4 1 0\n")
    labels = parse_label_lines(text, "000009", tmp_path / "l.txt")
    assert len(labels.boxes) == 1 and labels.dropped_zero_size == 2 and labels.skipped_names == {"ottoman": 1}


# -- bad input: every error names the scene and the file -------------------------------------------
def _expect(reader, scene_id, file_part, message):
    with pytest.raises(DataError, match=message) as info:
        reader.read_scene(scene_id)
    assert f"scene {scene_id}" in str(info.value)
    assert file_part in str(info.value)


def test_missing_files(writable_mini):
    (writable_mini / "image" / "000001.jpg").unlink()
    (writable_mini / "depth" / "000002.mat").unlink()
    (writable_mini / "label" / "000003.txt").unlink()
    (writable_mini / "calib" / "000004.txt").unlink()
    reader = SUNRGBDReader(writable_mini)
    _expect(reader, "000001", "image/000001.jpg", "image file is missing")
    _expect(reader, "000002", "depth/000002.mat", "depth file is missing")
    _expect(reader, "000003", "label/000003.txt", "label file is missing")
    _expect(reader, "000004", "calib/000004.txt", "calibration file is missing")


def test_corrupt_files(writable_mini):
    (writable_mini / "image" / "000001.jpg").write_bytes(b"not a jpeg at all")
    (writable_mini / "depth" / "000002.mat").write_bytes(b"\x00garbage" * 100)
    reader = SUNRGBDReader(writable_mini)
    _expect(reader, "000001", "image/000001.jpg", "cannot be decoded")
    _expect(reader, "000002", "depth/000002.mat", "cannot read depth .mat")


def test_label_with_wrong_field_count(writable_mini):
    path = writable_mini / "label" / "000001.txt"
    path.write_text(path.read_text() + "chair 1 2 3\n")
    _expect(SUNRGBDReader(writable_mini), "000001", "label/000001.txt", "line 7 has 4 fields, expected 13")


def test_calibration_with_wrong_value_count(writable_mini):
    (writable_mini / "calib" / "000003.txt").write_text("1 0 0 0 1 0 0 0 1 0\n529 0 0 0 529 0 365 265 1\n")
    _expect(SUNRGBDReader(writable_mini), "000003", "calib/000003.txt", "Rtilt line has 10 values, expected 9")


def test_nan_points(writable_mini):
    path = writable_mini / "depth" / "000004.mat"
    points = scipy.io.loadmat(path)["instance"]
    points[10:13, 1] = np.nan
    scipy.io.savemat(path, {"instance": points})
    _expect(SUNRGBDReader(writable_mini), "000004", "depth/000004.mat", "3 of .* points are NaN")


def test_wrong_point_shape(writable_mini):
    scipy.io.savemat(writable_mini / "depth" / "000004.mat", {"instance": np.zeros((10, 3), np.float32)})
    _expect(SUNRGBDReader(writable_mini), "000004", "depth/000004.mat", r"N x 6 .* got shape \(10, 3\)")


def test_image_size_disagreeing_with_calibration(writable_mini):
    import cv2

    path = writable_mini / "image" / "000002.jpg"
    image = cv2.imread(str(path))
    cv2.imwrite(str(path), cv2.resize(image, (365, 265)))
    _expect(SUNRGBDReader(writable_mini), "000002", "image/000002.jpg", "image size disagrees with the calibration")


def test_points_behind_the_camera_name_the_calibration(writable_mini):
    """Rtilt turned upside down puts every point behind the camera: the calib file is named, not the image."""
    path = writable_mini / "calib" / "000003.txt"
    rtilt, k = path.read_text().splitlines()[:2]
    flipped = " ".join(f"{-float(v):g}" for v in rtilt.split())
    path.write_text(f"{flipped}\n{k}\n")
    _expect(SUNRGBDReader(writable_mini), "000003", "calib/000003.txt",
            "depth points lie behind the camera: calibration and depth file disagree")


def test_an_exif_orientation_tag_does_not_turn_the_image_away_from_its_points(writable_mini):
    """MATLAB's imread (the points' colours) and mtc-data convert ignore the tag; decoding with it
    rotated the image 180 degrees under the points without a word (orientation 3)."""
    path = writable_mini / "image" / "000001.jpg"
    original = SUNRGBDReader(writable_mini, use_cache=False).read_scene("000001")
    tiff = b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01" + b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x03\x00\x00" + b"\x00" * 4
    exif = b"Exif\x00\x00" + tiff
    data = path.read_bytes()
    path.write_bytes(data[:2] + b"\xff\xe1" + (len(exif) + 2).to_bytes(2, "big") + exif + data[2:])
    scene = SUNRGBDReader(writable_mini, use_cache=False).read_scene("000001")
    assert np.array_equal(scene.image, original.image)
    colours = scene.image[scene.pixels[:, 1], scene.pixels[:, 0]] / 255.0
    assert np.abs(colours - scene.points[:, 3:6]).mean() < 1e-3


def test_corrupt_cache_file(writable_mini, capsys):
    assert cache_dataset(writable_mini, workers=1) == 0
    reader = SUNRGBDReader(writable_mini)
    whole = reader.cache.path("000001").read_bytes()
    reader.cache.path("000001").write_bytes(b"\x93NUMPY broken")
    _expect(reader, "000001", "mtc_cache/points/000001.npy", "cached point cloud is corrupt")
    # a header whose dict lost its brace: numpy's tokenizer raised TokenError, naming neither scene nor file
    closing = whole.index(b"}")
    reader.cache.path("000001").write_bytes(whole[:closing] + b" " + whole[closing + 1:])
    _expect(reader, "000001", "mtc_cache/points/000001.npy", "cached point cloud is corrupt")
    # What the errors say to do -- rerun `mtc-data cache` -- repairs each corrupt file, without --force.
    whole = reader.cache.path("000002").read_bytes()
    reader.cache.path("000002").write_bytes(whole[: len(whole) // 2])   # truncated: its record still matches
    reader.cache.source_record_path("000003").write_text("{")
    reader.cache.maps_path("000004", "v2").write_bytes(b"junk")
    capsys.readouterr()
    assert cache_dataset(writable_mini, workers=1) == 0
    assert "4 written, 0 already cached, 0 failed" in " ".join(capsys.readouterr().out.split())
    for scene in ("000001", "000002", "000003", "000004"):
        assert len(SUNRGBDReader(writable_mini).read_scene(scene, with_maps=True).points) > 1000


def test_a_scene_that_fails_after_its_points_were_cached_counts_as_failed_only(writable_mini, capsys):
    label = writable_mini / "label" / "000001.txt"
    label.write_text(label.read_text().replace("bed 328 152 346", "bed 328 152", 1))
    assert cache_dataset(writable_mini, workers=1) == 1
    assert "3 written, 0 already cached, 1 failed" in " ".join(capsys.readouterr().out.split())  # was 4, -1


@pytest.mark.parametrize(("split", "text", "message"), [
    ("val", "3\nfour\n", r"val_data_idx.txt: entry 2 \('four'\) is not a scene number"),
    # A scene listed twice (03 and 3 are one scene) would count twice in every AP and mIoU.
    ("val", "3\n4\n3\n03\n", r"val_data_idx.txt: scene 000003 is listed 3 times \(entries 1, 3, 4\)$"),
    ("val", "3\n4\n3\n4\n", r"listed 2 times \(entries 1, 3\); 1 more scene is listed more than once$"),
    ("train", "\n", r"train_data_idx.txt: split file lists no scene"),
    ("val", "3\n\u00b2\n", r"val_data_idx.txt: entry 2 \('\u00b2'\) is not a scene number"),  # isdigit, not int
    ("val", b"3\n\xff\xfe4\n", r"val_data_idx.txt: split file is not UTF-8 text"),
])
def test_bad_split_file(writable_mini, split, text, message):
    path = writable_mini / f"{split}_data_idx.txt"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(DataError, match=message):
        SUNRGBDReader(writable_mini).scene_ids(split)


def test_a_byte_order_mark_is_not_part_of_the_first_entry(writable_mini):
    """Notepad saves UTF-8 with a BOM; it would have glued itself to the first class name ("\\ufeffbed",
    an unknown class, skipped without a word), to the first split entry and to the first Rtilt value."""
    reader = SUNRGBDReader(writable_mini)
    labels, calib = reader.read_labels("000001"), reader.read_calib("000001")
    for path in (writable_mini / "label" / "000001.txt", writable_mini / "calib" / "000001.txt",
                 writable_mini / "train_data_idx.txt"):
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    reader = SUNRGBDReader(writable_mini)
    assert reader.read_labels("000001").skipped_names == labels.skipped_names
    np.testing.assert_array_equal(reader.read_labels("000001").boxes, labels.boxes)
    np.testing.assert_array_equal(reader.read_calib("000001").Rtilt, calib.Rtilt)
    assert SUNRGBDReader(writable_mini).scene_ids("train") == ["000001", "000002"]


def test_check_reports_every_bad_file(writable_mini, capsys):
    from rich.console import Console

    console = Console(width=200)
    assert check_dataset(writable_mini, workers=1, console=console) == 0
    out = capsys.readouterr().out
    assert "2 train, 2 val, 4 good, 0 bad" in out and "bed 4" in out
    (writable_mini / "image" / "000001.jpg").write_bytes(b"broken")
    (writable_mini / "calib" / "000004.txt").write_text("1 2 3\n")
    assert check_dataset(writable_mini, workers=1, console=console) == 1
    out = capsys.readouterr().out
    assert "2 good, 2 bad" in out
    assert "scene 000001" in out and "image/000001.jpg" in out
    assert "scene 000004" in out and "calib/000004.txt" in out


def test_a_scene_in_both_splits_fails_the_check_and_the_datamodule(writable_mini, capsys):
    """A scene in train and val: every validation figure would count a scene the model trained on.
    mtc-data check showed it in yellow and exited 0, and training took the dataset."""
    from rich.console import Console

    from mtc.data.datamodule import SUNRGBDDataModule

    (writable_mini / "val_data_idx.txt").write_text("1\n2\n3\n4\n")
    assert check_dataset(writable_mini, workers=1, console=Console(width=300)) == 1
    out = capsys.readouterr().out
    assert "4 good, 0 bad" in out
    assert re.search(r"in both splits +│ 2 scenes are in both train_data_idx.txt and val_data_idx.txt "
                     r"\(000001, 000002\): a scene belongs to one split", out)
    with pytest.raises(DataError, match=r"val_data_idx.txt: 2 scenes are in both train_data_idx.txt and "
                                        r"val_data_idx.txt \(000001, 000002\)"):
        SUNRGBDDataModule(writable_mini).setup("validate")
    (writable_mini / "val_data_idx.txt").write_text("3\n4\n")
    SUNRGBDDataModule(writable_mini).setup("validate")


def test_check_says_where_it_read_the_points_and_no_cache_reads_the_source(writable_mini, capsys):
    from rich.console import Console

    console = Console(width=300)
    assert cache_dataset(writable_mini, workers=1) == 0
    assert check_dataset(writable_mini, workers=1, console=console) == 0
    out = capsys.readouterr().out
    assert "points read from" in out and "the cache" in out and ": 4 scenes" in out and "depth .mat" not in out
    assert check_dataset(writable_mini, workers=1, console=console, use_cache=False) == 0
    assert "the depth .mat files (--no-cache)" in capsys.readouterr().out
    # A .mat corrupted after caching is read, as training would read it, not hidden behind its cache.
    (writable_mini / "depth" / "000002.mat").write_bytes(b"replaced after caching")
    assert check_dataset(writable_mini, workers=1, console=console) == 1
    out = capsys.readouterr().out
    assert "scene 000002" in out and "depth/000002.mat" in out and "cannot read depth .mat" in out


def test_check_painted_reads_every_map_as_a_painted_dataset_would(writable_mini, tmp_path, capsys):
    from rich.console import Console

    from mtc.data.painter_cache import PainterCacheWriter

    paint = tmp_path / "paint"
    writer = PainterCacheWriter(paint, 2, source="test painter")
    reader = SUNRGBDReader(writable_mini)
    for scene_id in ("1", "2", "3", "4"):
        scene = reader.read_scene(scene_id)
        writer.write(scene_id, np.full((2, scene.height, scene.width), 0.5, np.float32), scene.painter_inputs)
    console = Console(width=300)
    assert check_dataset(writable_mini, workers=1, console=console, painter_cache_dir=paint) == 0
    out = capsys.readouterr().out
    assert "painter maps" in out and "(2 channels, from test painter): 4 of 4 scenes read" in out
    writer.path("2").unlink()
    scene = reader.read_scene("3")
    another_image = dataclasses.replace(scene.painter_inputs, image_sha1="0" * 40)
    writer.write("3", np.full((2, scene.height, scene.width), 0.5, np.float32), another_image)
    assert check_dataset(writable_mini, workers=1, console=console, painter_cache_dir=paint) == 1
    out = " ".join(capsys.readouterr().out.split())
    assert "2 good, 2 bad" in out and "2 of 4 scenes read" in out
    assert "scene 000002" in out and "painter cache has no map for this scene" in out
    assert "scene 000003" in out and "map was predicted from another image" in out
    assert check_dataset(writable_mini, workers=1, console=console, painter_cache_dir=tmp_path / "none") == 1
    assert "painter cache folder does not exist" in capsys.readouterr().out
    # A cache of other images: every scene is bad for one reason, said in full once.
    for scene_id in ("1", "2", "3", "4"):
        scene = reader.read_scene(scene_id)
        writer.write(scene_id, np.full((2, scene.height, scene.width), 0.5, np.float32),
                     dataclasses.replace(scene.painter_inputs, image_sha1="0" * 40))
    assert check_dataset(writable_mini, workers=1, console=console, painter_cache_dir=paint) == 1
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("bad")]
    assert len(lines) == 2 and lines[0].startswith("bad scene 000001:") and "mtc-paint" in lines[0]
    assert lines[1] == "bad 3 more scenes like scene 000001 (map was predicted from another image): 000002-000004"


def test_bad_scenes_of_one_kind_are_named_in_ranges(capsys):
    from rich.console import Console

    from mtc.data.tools import format_scene_ids, print_bad_scenes

    assert format_scene_ids(["000007", "000001", "000002", "000003", "000005", "000008"]) == \
        "000001-000003, 000005, 000007, 000008"
    assert format_scene_ids(["b", "a"]) == "b, a"  # not numbers: as given
    missing = [DataError("label file is missing", f"{k:06d}", f"label/{k:06d}.txt") for k in range(1, 6)]
    other = [DataError(f"map is (3, {k}, 4)", "000009", "probs/000009.npz", kind="map of another shape")
             for k in (1, 2)]
    print_bad_scenes(Console(width=300), [missing[0], other[0], *missing[1:], other[1], DataError("no root")])
    assert capsys.readouterr().out.splitlines() == [
        "bad scene 000001: label/000001.txt: label file is missing",
        "bad 4 more scenes like scene 000001 (label file is missing): 000002-000005",
        "bad scene 000009: probs/000009.npz: map is (3, 1, 4)",  # 2 of a kind: each in full
        "bad scene 000009: probs/000009.npz: map is (3, 2, 4)",
        "bad no root",
    ]


def _replace_points(path, change):
    points = scipy.io.loadmat(path)["instance"]
    scipy.io.savemat(path, {"instance": change(points)})
    return change(points)


def test_a_replaced_depth_mat_is_read_instead_of_its_stale_cache(writable_mini, caplog, capsys):
    from rich.console import Console

    assert cache_dataset(writable_mini, workers=1) == 0
    reader = SUNRGBDReader(writable_mini)
    # Same point count (new colours), so the same file size: only the SHA-1 can tell.
    new = _replace_points(writable_mini / "depth" / "000001.mat", lambda p: np.concatenate([p[:, :3], p[:, 3:] * np.float32(0.5)], 1))
    old_size = reader.cache.path("000001").stat().st_size
    with caplog.at_level("WARNING", logger="mtc.data.cache"):
        np.testing.assert_array_equal(reader.read_points("000001"), new)
        _replace_points(writable_mini / "depth" / "000003.mat", lambda p: p[:-5])
        reader.read_points("000003")
    assert reader.cache.status("000001", reader.depth_path("000001")) == "stale"
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "scene 000001" in warnings[0] and "depth .mat changed since" in warnings[0]
    assert "mtc-data cache" in warnings[0]

    assert check_dataset(writable_mini, workers=1, console=Console(width=300)) == 0
    out = capsys.readouterr().out
    assert "the cache" in out and ": 2 scenes" in out
    assert "the depth .mat: 2 scenes whose cache is out of date (2 stale: its depth .mat changed" in out

    assert cache_dataset(writable_mini, workers=1) == 0
    assert "2 written, 2 already cached, 0 failed" in " ".join(capsys.readouterr().out.split())
    assert reader.cache.status("000001", reader.depth_path("000001")) == "current"
    assert reader.cache.path("000001").stat().st_size == old_size
    np.testing.assert_array_equal(np.load(reader.cache.path("000001")), new)


def test_a_copied_depth_mat_keeps_its_cache_and_is_restamped(writable_mini, capsys):
    """A copy without mtimes (cp -r, a fresh checkout) changes no byte: the cache stays in use."""
    import os

    assert cache_dataset(writable_mini, workers=1) == 0
    capsys.readouterr()
    reader = SUNRGBDReader(writable_mini)
    source = reader.depth_path("000004")
    marked = reader.read_points("000004").copy()
    marked[0, 3] = 0.123  # a cloud that differs from the .mat, to see which one is read
    reader.cache.save("000004", source, lambda path: (marked, file_digest(path)))
    stat = source.stat()
    os.utime(source, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    fresh = SUNRGBDReader(writable_mini)
    assert fresh.cache.status("000004", source) == "copied"
    assert fresh.read_points("000004")[0, 3] == np.float32(0.123)
    assert cache_dataset(writable_mini, workers=1) == 0
    out = " ".join(capsys.readouterr().out.split())  # rich wraps at the terminal width
    assert "0 written, 1 re-stamped (depth .mat copied, bytes unchanged), 3 already cached" in out
    assert SUNRGBDReader(writable_mini).cache.status("000004", source) == "current"
    assert SUNRGBDReader(writable_mini).read_points("000004")[0, 3] == np.float32(0.123)


def _halve_colours(points):
    return np.concatenate([points[:, :3], points[:, 3:] * np.float32(0.5)], 1)


def _replace_keeping_stamp(path, change):
    """New bytes of the same size under the old mtime: a change within one timestamp tick."""
    import os

    stat = path.stat()
    new = _replace_points(path, change)
    assert path.stat().st_size == stat.st_size
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    return new


def test_a_depth_mat_changed_within_a_tick_of_caching_is_hashed_not_trusted(writable_mini, monkeypatch):
    """git's "racy clean": a .mat modified right after it was cached can keep its size and mtime.
    A record taken within RACY_WINDOW_NS of the file's mtime is verified by hash, once per process;
    an older one is trusted on its stamp, with no hashing."""
    import mtc.data.cache as cache_module

    hashed = []
    digest = cache_module.file_digest
    monkeypatch.setattr(cache_module, "file_digest", lambda path: hashed.append(path.name) or digest(path))
    racy, settled = writable_mini / "depth" / "000001.mat", writable_mini / "depth" / "000002.mat"
    _replace_points(racy, lambda p: p)  # written just now (uncompressed); 000002.mat keeps its old mtime
    assert cache_dataset(writable_mini, workers=1) == 0
    reader = SUNRGBDReader(writable_mini)
    hashed.clear()
    for _ in range(3):
        assert reader.cache.status("000001", racy) == reader.cache.status("000002", settled) == "current"
    assert hashed == ["000001.mat"]  # the racy one, once; the settled one never

    new = _replace_keeping_stamp(racy, _halve_colours)
    fresh = SUNRGBDReader(writable_mini)
    assert fresh.cache.status("000001", racy) == "stale"
    np.testing.assert_array_equal(fresh.read_points("000001"), new)


def test_the_cache_records_the_bytes_it_parsed_even_if_the_mat_changes_meanwhile(writable_mini):
    """The stat is taken before the one read that gives both the points and the SHA-1, so a writer
    that replaces the .mat during caching leaves a record that no longer matches: the cloud is stale."""
    source = writable_mini / "depth" / "000003.mat"
    reader = SUNRGBDReader(writable_mini)
    replaced = []

    def read_then_replace(path):
        points_and_sha1 = read_mat_points(path, "000003")
        replaced.append(_replace_points(path, _halve_colours))  # a concurrent writer, after our read
        return points_and_sha1

    reader.cache.save("000003", source, read_then_replace)
    assert reader.cache.status("000003", source) == "stale"
    np.testing.assert_array_equal(reader.read_points("000003"), replaced[0])
    points, sha1 = read_mat_points(source, "000003")
    assert sha1 == file_digest(source)
    np.testing.assert_array_equal(points, replaced[0])


def test_a_cache_run_names_a_scene_whose_depth_mat_is_missing(writable_mini, capsys):
    (writable_mini / "depth" / "000002.mat").unlink()
    assert cache_dataset(writable_mini, workers=1) == 1
    out = "".join(capsys.readouterr().out.split())  # rich wraps even inside a path
    assert "3written,0alreadycached,1failed" in out
    assert "badscene000002:" in out and "depth/000002.mat:depthfileismissing" in out
    assert not SUNRGBDReader(writable_mini).cache.path("000002").exists()  # nothing half-written


def test_a_cache_without_its_source_record_is_not_trusted(writable_mini, capsys):
    assert cache_dataset(writable_mini, workers=1) == 0
    reader = SUNRGBDReader(writable_mini)
    reader.cache.source_record_path("000002").unlink()  # as an mtc before 2026-12-22 left it
    assert reader.cache.status("000002", reader.depth_path("000002")) == "unrecorded"
    np.save(reader.cache.path("000002"), np.zeros((7, 6), np.float32))
    assert len(reader.read_points("000002")) > 1000  # the .mat's, not the unverifiable cloud
    capsys.readouterr()
    assert cache_dataset(writable_mini, workers=1) == 0
    assert "1 written, 3 already cached" in " ".join(capsys.readouterr().out.split())
    assert reader.cache.status("000002", reader.depth_path("000002")) == "current"
    # A corrupt record is an error naming it.
    reader.cache.source_record_path("000002").write_text("{not json")
    _expect(reader, "000002", "mtc_cache/points/000002.source.json", "source record is corrupt")


def test_cached_2d_maps_equal_computed_ones_and_follow_the_labels(writable_mini):
    reader = SUNRGBDReader(writable_mini)
    computed = reader.read_scene("000003", with_maps=True)
    assert computed.pixels is not None  # nothing cached yet: the full projection ran
    assert cache_dataset(writable_mini, workers=1) == 0
    cached = reader.read_scene("000003", with_maps=True)
    assert cached.pixels is None  # served from the cache, projection skipped
    np.testing.assert_array_equal(cached.seg_gt, computed.seg_gt)
    np.testing.assert_array_equal(cached.depth_image, computed.depth_image)
    # Editing the labels invalidates the cached mask: the reader recomputes it.
    label = writable_mini / "label" / "000003.txt"
    label.write_text("\n".join(label.read_text().splitlines()[:1]) + "\n")
    edited = reader.read_scene("000003", with_maps=True)
    assert edited.pixels is not None
    assert (edited.seg_gt != cached.seg_gt).any()
    # A cache run brings it up to date again.
    assert cache_dataset(writable_mini, workers=1) == 0
    np.testing.assert_array_equal(reader.read_scene("000003", with_maps=True).seg_gt, edited.seg_gt)


def test_cached_2d_maps_follow_the_depth_and_calibration_files_too(writable_mini):
    """The maps are projections of the depth points through the calibration: either file replaced
    (a re-conversion into the same folder) invalidates them, as an edited label does."""
    assert cache_dataset(writable_mini, workers=1) == 0
    reader = SUNRGBDReader(writable_mini)
    assert reader.read_scene("000001", with_maps=True).pixels is None  # served from the cache
    moved = _replace_points(writable_mini / "depth" / "000001.mat",
                            lambda p: np.concatenate([p[:, :1], p[:, 1:2] * np.float32(1.01), p[:, 2:]], 1))
    scene = reader.read_scene("000001", with_maps=True)
    assert scene.pixels is not None  # recomputed from the new points, not the stale cached mask
    np.testing.assert_array_equal(scene.points, moved)
    calib = writable_mini / "calib" / "000002.txt"
    lines = calib.read_text().splitlines()
    focal = lines[1].split()
    focal[0] = f"{float(focal[0]) * 0.99:.6f}"
    calib.write_text("\n".join([lines[0], " ".join(focal)] + lines[2:]) + "\n")
    assert reader.read_scene("000002", with_maps=True).pixels is not None
    assert reader.read_scene("000003", with_maps=True).pixels is None  # untouched scenes keep theirs
    assert cache_dataset(writable_mini, workers=1) == 0
    for scene_id in ("000001", "000002"):
        cached = reader.read_scene(scene_id, with_maps=True)
        assert cached.pixels is None
        computed = SUNRGBDReader(writable_mini, use_cache=False).read_scene(scene_id, with_maps=True)
        np.testing.assert_array_equal(cached.seg_gt, computed.seg_gt)
        np.testing.assert_array_equal(cached.depth_image, computed.depth_image)


def test_corrupt_cached_maps_are_named(writable_mini):
    assert cache_dataset(writable_mini, workers=1) == 0
    reader = SUNRGBDReader(writable_mini)
    reader.cache.maps_path("000002", "v2").write_bytes(b"PK broken zip")
    _expect_maps = pytest.raises(DataError, match="cached 2D maps are corrupt")
    with _expect_maps as info:
        reader.read_scene("000002", with_maps=True)
    assert "maps_v2/000002.npz" in str(info.value) and "scene 000002" in str(info.value)


def test_check_reads_the_cached_2d_maps_as_training_does(writable_mini, capsys):
    """mtc-data check read the scenes without their maps: "4 good, 0 bad" over a corrupt cached map,
    on which training then failed."""
    assert cache_dataset(writable_mini, workers=1) == 0
    capsys.readouterr()
    assert check_dataset(writable_mini, workers=1) == 0
    SUNRGBDReader(writable_mini).cache.maps_path("000003", "v2").write_bytes(b"PK broken zip")
    assert check_dataset(writable_mini, workers=1) == 1
    printed = capsys.readouterr().out
    assert "000003" in printed and "cached 2D maps are corrupt" in printed


def test_image_size_is_checked_with_cached_maps_too(writable_mini):
    import cv2

    assert cache_dataset(writable_mini, workers=1) == 0
    path = writable_mini / "image" / "000001.jpg"
    cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (365, 265)))
    with pytest.raises(DataError, match="rerun `mtc-data cache`|image size disagrees"):
        SUNRGBDReader(writable_mini).read_scene("000001", with_maps=True)
