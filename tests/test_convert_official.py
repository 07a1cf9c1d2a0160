"""``mtc-data convert`` on a fake official release made from the four real scenes of sunrgbd_mini.

The fixture inverts VoteNet's MATLAB extraction: each real scene's upright points are projected back
through Rtilt^-1 and K to a 16-bit depth PNG (millimetres, bits rotated left by 3, as the sensors
store them), its JPEG is copied into a SUNRGBD/<sensor>/.../<scene>/image/ folder beside
intrinsics.txt and extrinsics/, and its calib and label files become the v2 3D/2D and the v1 meta
structs, saved with scipy.io.savemat in the structure of the real files. Converting that release must
give back the fixture: the label, calib, image and split files byte for byte (they are what the MATLAB
scripts printed), the points in the same (column-major) order to the 1 mm quantisation of the PNG.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from mtc.data import official_meta
from mtc.data.convert_official import convert_release, decode_depth, depth_to_points
from mtc.data.errors import DataError
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.geometry import Calibration

PREFIX = "/n/fs/sun3d/data/"
# Scene 1 is the real scene's folder (its v1 meta entry is quoted in public code); the others are
# made-up folders of the same shapes. Scene 3 takes the form of the non-kv2 sensors: '//' before
# depth/ in the meta paths and a trailing '/' in allsplit.mat.
SEQUENCES = {
    "000001": ("SUNRGBD/kv2/kinect2data/000002_2014-05-26_14-23-37_260595134347_rgbf000103-resize", "0000103", "/"),
    "000002": ("SUNRGBD/kv2/kinect2data/000900_2014-06-08_11-25-47_260595134347_rgbf000101-resize", "0000101", "/"),
    "000003": ("SUNRGBD/xtion/sun3ddata/mtc_fixture_room/0000003", "0000003", "//"),
    "000004": ("SUNRGBD/kv2/align_kv2/2014-12-18_16-07-51_260595134347_rgbf000097-resize", "0000097", "/"),
}
# The real v2 metadata's scene 2 goes on past the bed and the night stand of its label file: its
# third 3D object is a lamp, its third 2D box a pillow (VoteNet issues #117, #144), where MATLAB's
# assert ends the file. The objects after it are made up: 3D classes, 2D classes.
UNLABELLED_OBJECTS = {"000002": (["lamp", "pillow", "night_stand"], ["pillow", "lamp", "night_stand"])}
# camera (x right, y down, z forward) -> tilted depth (x right, y forward, z up)
CAMERA_TO_TILTED = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


def struct_array(records: list[dict], fields: list[str]) -> np.ndarray:
    """A 1 x N MATLAB struct array for scipy.io.savemat (0 x 0 when empty, as MATLAB's [])."""
    array = np.empty((1, len(records)) if records else (0, 0), dtype=[(name, object) for name in fields])
    for index, record in enumerate(records):
        for name in fields:
            array[0, index][name] = record[name]
    return array


def cell(strings: list[str]) -> np.ndarray:
    array = np.empty((1, len(strings)), dtype=object)
    array[0, :] = strings
    return array


def parse_labels(path: Path) -> list[tuple[str, np.ndarray]]:
    return [(line.split()[0], np.array([float(v) for v in line.split()[1:]])) for line in path.read_text().splitlines()]


def box_2d(values: np.ndarray) -> np.ndarray:
    """gtBb2D as the real meta stores it: uint16 when integral, double otherwise."""
    return values.astype(np.uint16)[None] if np.all(values == np.round(values)) else values[None]


def objects_3d(labels, sequence: str, v1: bool) -> list[dict]:
    objects = []
    for index, (name, values) in enumerate(labels):
        ox, oy = values[10:12]
        coeffs = values[7:10] * np.array([1.0, -1.0, 1.0])  # the scripts take abs(coeffs): a sign must not matter
        obj = {"basis": np.array([[-oy, ox, 0.0], [-ox, -oy, 0.0], [0.0, 0.0, 1.0]]), "coeffs": coeffs[None],
               "centroid": values[4:7][None], "classname": name, "sequenceName": sequence,
               "orientation": np.array([[ox, oy, 0.0]]), "label": np.array([[index + 1]], dtype=np.uint8)}
        if v1:
            obj.update(labelname="", gtBb2D=box_2d(values[:4]))
        objects.append(obj)
    return objects


def encode_depth(points: np.ndarray, calib: Calibration, height: int, width: int) -> np.ndarray:
    """The inverse of read3dPoints: a uint16 PNG image of millimetres rotated left by 3 bits."""
    uv, depth = calib.depth_to_pixel(points[:, :3])
    cols, rows = np.rint(uv).astype(int).T
    millimetres = np.zeros((height, width), dtype=np.uint16)
    millimetres[rows, cols] = np.rint(depth * 1000).astype(np.uint16)
    return (millimetres << 3) | (millimetres >> 13)


def build_release(mini: Path, root: Path) -> Path:
    """The official release layout (see mtc.data.official_meta) for the scenes of ``mini``."""
    meta3d, meta2d, meta_v1, split = [], [], [], {"train": [], "val": []}
    train_ids = (mini / "train_data_idx.txt").read_text().split()
    for scene_id, (sequence, frame, separator) in SEQUENCES.items():
        folder = root / sequence
        calib = Calibration.from_file(mini / "calib" / f"{scene_id}.txt")
        points = scipy.io.loadmat(mini / "depth" / f"{scene_id}.mat")["instance"]
        image = cv2.imread(str(mini / "image" / f"{scene_id}.jpg"))
        (folder / "image").mkdir(parents=True)
        shutil.copyfile(mini / "image" / f"{scene_id}.jpg", folder / "image" / f"{frame}.jpg")
        (folder / "depth").mkdir()
        cv2.imwrite(str(folder / "depth" / f"{frame}.png"), encode_depth(points, calib, *image.shape[:2]))
        # The release also holds the hole-filled depth_bfx/; the v2 meta names depth/: a converter that
        # read depth_bfx would put a 1 m plane everywhere.
        (folder / "depth_bfx").mkdir()
        cv2.imwrite(str(folder / "depth_bfx" / f"{frame}.png"), np.full(image.shape[:2], 1000 << 3, np.uint16))
        K = calib.K
        (folder / "intrinsics.txt").write_text("\n".join(" ".join(f"{v:g}" for v in row) for row in K) + "\n")
        extrinsics = CAMERA_TO_TILTED.T @ calib.Rtilt @ CAMERA_TO_TILTED  # the meta's anno_extrinsics
        (folder / "extrinsics").mkdir()
        np.savetxt(folder / "extrinsics" / "20140526142337.txt", np.hstack([extrinsics, np.zeros((3, 1))]), "%.6f")
        server = PREFIX + sequence + separator
        scene = {"sequenceName": sequence, "Rtilt": calib.Rtilt, "K": K, "depthpath": f"{server}depth/{frame}.png",
                 "rgbpath": f"{server}image/{frame}.jpg", "anno_extrinsics": extrinsics,
                 "depthname": f"{frame}.png", "rgbname": f"{frame}.jpg", "sensorType": sequence.split("/")[1],
                 "valid": np.array([[1]], dtype=np.uint8)}
        labels = parse_labels(mini / "label" / f"{scene_id}.txt")
        labels_v1 = parse_labels(mini / "label_v1" / f"{scene_id}.txt")
        objects, boxes_2d = labels, labels
        if scene_id in UNLABELLED_OBJECTS:  # the objects past the first 2D / 3D class mismatch
            extra_3d, extra_2d = UNLABELLED_OBJECTS[scene_id]
            values = labels[0][1]
            objects = labels + [(name, values) for name in extra_3d]
            boxes_2d = labels + [(name, values) for name in extra_2d]
        meta3d.append({**scene, "groundtruth3DBB": struct_array(
            objects_3d(objects, sequence, v1=False),
            ["basis", "coeffs", "centroid", "classname", "sequenceName", "orientation", "label"])})
        boxes = [{"objid": np.array([[k + 1]], np.uint16), "gtBb2D": box_2d(values[:4]), "classname": name,
                  "has3dbox": np.array([[1]], np.uint8)} for k, (name, values) in enumerate(boxes_2d)]
        # 2D-only objects follow the 3D ones in the real 2D meta; the scripts never read them.
        boxes.append({"objid": np.array([[len(boxes) + 1]], np.uint16), "gtBb2D": np.array([[5.5, 6, 7, 8]]),
                      "classname": "picture", "has3dbox": np.array([[0]], np.uint8)})
        meta2d.append({"sequenceName": sequence,
                       "groundtruth2DBB": struct_array(boxes, ["objid", "gtBb2D", "classname", "has3dbox"])})
        meta_v1.append({**scene, "groundtruth3DBB": struct_array(
            objects_3d(labels_v1, sequence, v1=True),
            ["basis", "coeffs", "centroid", "classname", "labelname", "sequenceName", "orientation", "gtBb2D",
             "label"]),
            "gtCorner3D": np.zeros((3, 0)),
            "groundtruth2DBB": struct_array([{"gtBb2D": box_2d(v[:4])} for _, v in labels_v1], ["gtBb2D"])})
        entry = PREFIX + sequence + ("/" if separator == "//" else "")
        split["train" if str(int(scene_id)) in train_ids else "val"].append(entry)
    scene_fields = list(meta3d[0])
    scipy.io.savemat(root / "SUNRGBDMeta3DBB_v2.mat", {"SUNRGBDMeta": struct_array(meta3d, scene_fields)},
                     do_compression=True)
    scipy.io.savemat(root / "SUNRGBDMeta2DBB_v2.mat",
                     {"SUNRGBDMeta2DBB": struct_array(meta2d, ["sequenceName", "groundtruth2DBB"])})
    toolbox = root / "SUNRGBDtoolbox"
    (toolbox / "Metadata").mkdir(parents=True)
    v1_fields = ["sequenceName", "groundtruth3DBB", "Rtilt", "K", "depthpath", "rgbpath", "anno_extrinsics",
                 "depthname", "rgbname", "sensorType", "valid", "gtCorner3D", "groundtruth2DBB"]
    scipy.io.savemat(toolbox / "Metadata" / "SUNRGBDMeta.mat", {"SUNRGBDMeta": struct_array(meta_v1, v1_fields)})
    (toolbox / "traintestSUNRGBD").mkdir()
    # allsplit.mat also lists folders that are not among these scenes (the real one: every scene).
    trainval = struct_array([{"train": cell(split["train"]), "val": cell(split["val"][:1])}], ["train", "val"])
    scipy.io.savemat(toolbox / "traintestSUNRGBD" / "allsplit.mat", {
        "alltrain": cell(split["train"] + [PREFIX + "SUNRGBD/kv1/NYUdata/NYU9999/"]),
        "alltest": cell(split["val"]), "trainvalsplit": trainval})
    return root


@pytest.fixture(scope="module")
def release(sunrgbd_mini, tmp_path_factory) -> Path:
    return build_release(sunrgbd_mini, tmp_path_factory.mktemp("official"))


@pytest.fixture(scope="module")
def converted(release, tmp_path_factory):
    out = tmp_path_factory.mktemp("converted") / "sunrgbd_trainval"
    return out, convert_release(release, out, workers=2)


def copy_of(release: Path, tmp_path: Path) -> Path:
    target = tmp_path / "official"
    shutil.copytree(release, target)
    return target


# -- the conversion reproduces the MATLAB extraction ----------------------------------------------
def test_labels_calib_images_and_splits_are_the_matlab_files_byte_for_byte(converted, sunrgbd_mini):
    out, summary = converted
    assert summary.converted == list(SEQUENCES) and summary.skipped == []
    for scene_id in SEQUENCES:
        for folder, suffix in (("label", "txt"), ("label_v1", "txt"), ("calib", "txt"), ("image", "jpg")):
            name = f"{folder}/{scene_id}.{suffix}"
            assert (out / name).read_bytes() == (sunrgbd_mini / name).read_bytes(), name
    for split in ("train", "val"):
        name = f"{split}_data_idx.txt"
        assert (out / name).read_bytes() == (sunrgbd_mini / name).read_bytes()
    assert summary.train == ["000001", "000002"] and summary.val == ["000003", "000004"]
    assert summary.unassigned == []
    # Scene 2's label file ends where the MATLAB's does (checked byte for byte above), and says why.
    assert summary.labels_ended_early == {"000002": "2D box 3 is a 'pillow' but 3D object 3 a 'lamp'"}
    assert summary.labels_v1_ended_early == {}


@pytest.mark.parametrize("scene_id", list(SEQUENCES))
def test_points_are_the_fixtures_in_matlabs_order_to_the_millimetre(converted, sunrgbd_mini, scene_id):
    out, _ = converted
    content = scipy.io.loadmat(out / "depth" / f"{scene_id}.mat")
    points = content["instance"]
    expected = scipy.io.loadmat(sunrgbd_mini / "depth" / f"{scene_id}.mat")["instance"]
    assert points.dtype == np.float32 and points.shape == expected.shape  # every pixel with depth, no other
    # Row by row: the same column-major pixel order as the MATLAB-written file.
    assert np.abs(points[:, :3] - expected[:, :3]).max() < 1e-3
    np.testing.assert_allclose(points[:, 3:], expected[:, 3:], atol=1e-6)  # the same decoded JPEG colours


def test_the_reader_loads_every_converted_scene_as_the_fixture(converted, sunrgbd_mini):
    out, _ = converted
    reader, fixture = SUNRGBDReader(out, use_cache=False), SUNRGBDReader(sunrgbd_mini, use_cache=False)
    for version in ("v2", "v1"):
        reader.label_version = fixture.label_version = version
        for scene_id in reader.scene_ids("train") + reader.scene_ids("val"):
            scene, expected = reader.read_scene(scene_id, with_maps=True), fixture.read_scene(scene_id, with_maps=True)
            np.testing.assert_array_equal(scene.boxes, expected.boxes)
            np.testing.assert_array_equal(scene.labels, expected.labels)
            np.testing.assert_array_equal(scene.image, expected.image)
            assert (scene.seg_gt != expected.seg_gt).mean() < 1e-3  # a few pixels on box faces may flip


def test_a_rerun_skips_converted_scenes_and_force_redoes_them(release, tmp_path):
    out = tmp_path / "out"
    convert_release(release, out, workers=1)
    (out / "label" / "000002.txt").unlink()  # scene 2 incomplete, as after an interrupted run
    stamps = {p: p.stat().st_mtime_ns for p in (out / "depth").iterdir()}
    again = convert_release(release, out, workers=1)
    assert again.converted == ["000002"] and again.skipped == ["000001", "000003", "000004"]
    assert {p: p.stat().st_mtime_ns for p in (out / "depth").iterdir() if p.name != "000002.mat"} == \
        {p: t for p, t in stamps.items() if p.name != "000002.mat"}
    forced = convert_release(release, out, workers=1, force=True)
    assert forced.converted == list(SEQUENCES) and forced.skipped == []


# -- bad input ------------------------------------------------------------------------------------
def assert_nothing_half_written(out: Path) -> None:
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert not (out / "train_data_idx.txt").exists()  # the split files mark a finished conversion


def test_a_corrupt_depth_png_stops_with_the_scene_and_file(release, tmp_path):
    broken = copy_of(release, tmp_path)
    png = broken / SEQUENCES["000003"][0] / "depth" / "0000003.png"
    png.write_bytes(png.read_bytes()[:200])
    out = tmp_path / "out"
    with pytest.raises(DataError, match="scene 000003: .*0000003.png: depth PNG cannot be decoded"):
        convert_release(broken, out, workers=1)
    assert_nothing_half_written(out)
    assert not list(out.glob("*/000003.*"))


def test_a_missing_scene_folder_is_named_and_the_cli_exits_2(release, tmp_path, capsys):
    from mtc.cli.data import main

    broken = copy_of(release, tmp_path)
    shutil.rmtree(broken / SEQUENCES["000002"][0])
    assert main(["convert", str(broken), str(tmp_path / "out"), "--workers", "2"]) == 2
    error = capsys.readouterr().err
    assert "scene 000002" in error and "000900_2014-06-08" in error and "is missing" in error
    assert_nothing_half_written(tmp_path / "out")


def test_the_cli_counts_the_label_files_that_end_early(release, tmp_path, capsys):
    from mtc.cli.data import main

    assert main(["convert", str(release), str(tmp_path / "out"), "--workers", "1"]) == 0
    printed = " ".join(capsys.readouterr().out.split())  # rich wraps at the console's width
    assert ("label/: 1 of 4 files end before their scene's last 3D object, where extract_rgbd_data_v2.m's do (the "
            "files every SUN RGB-D benchmark uses), e.g. 000002 (2D box 3 is a 'pillow' but 3D object 3 a 'lamp')"
            ) in printed
    assert "label_v1/:" not in printed


def test_an_interrupted_write_leaves_no_partial_file_and_the_rerun_finishes(release, tmp_path, monkeypatch):
    out, real_savemat, calls = tmp_path / "out", scipy.io.savemat, []

    def savemat_then_crash(stream, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # the second scene dies half-way through its depth file
            stream.write(b"MATLAB 5.0 MAT-file, half")
            raise KeyboardInterrupt
        return real_savemat(stream, *args, **kwargs)

    monkeypatch.setattr(scipy.io, "savemat", savemat_then_crash)
    with pytest.raises(KeyboardInterrupt):
        convert_release(release, out, workers=1)
    assert not (out / "depth" / "000002.mat").exists()
    assert_nothing_half_written(out)
    monkeypatch.setattr(scipy.io, "savemat", real_savemat)
    assert convert_release(release, out, workers=1).skipped == ["000001"]
    assert (out / "train_data_idx.txt").is_file()


def test_missing_or_disagreeing_metadata_is_an_error_naming_the_file(release, tmp_path):
    broken = copy_of(release, tmp_path)
    (broken / "SUNRGBDtoolbox" / "traintestSUNRGBD" / "allsplit.mat").unlink()
    with pytest.raises(DataError, match="allsplit.mat: is missing"):
        convert_release(broken, tmp_path / "out")
    (broken / "SUNRGBDMeta2DBB_v2.mat").write_bytes(b"not a mat file")
    with pytest.raises(DataError, match="SUNRGBDMeta2DBB_v2.mat: cannot be read"):
        convert_release(broken, tmp_path / "out")


def _scene(**fields):
    return type("Struct", (), fields)()


def test_label_lines_follow_the_scripts_fprintf_and_check_the_2d_meta(tmp_path):
    obj = _scene(classname="chair", centroid=np.array([1.5, -2.0, 0.25]), coeffs=np.array([-0.5, 0.25, 1.0]),
                 orientation=np.array([0.0, -1.0, 0.0]))
    box = _scene(classname="chair", gtBb2D=np.array([12.0, 3.25, 100.0, 7e-5]))
    line = ("chair 12 3.250000e+00 100 7.000000e-05 1.500000 -2.000000 0.250000 0.500000 0.250000 "
            "1.000000 0.000000 -1.000000\n")

    def lines(objects, boxes, check_classnames=True):
        return official_meta.label_lines(_scene(groundtruth3DBB=objects), tmp_path / "3d",
                                         _scene(groundtruth2DBB=boxes), tmp_path / "2d", "000007",
                                         check_classnames=check_classnames)

    # %d of a non-integer is %e in MATLAB; coeffs are abs()'d; the third orientation value is dropped.
    assert lines(obj, box) == official_meta.LabelLines(line)
    assert lines(np.empty((0, 0)), np.empty((0, 0))) == official_meta.LabelLines("")
    # The scripts' try ends the file at the first object without its 2D box, or (v2) of another class.
    table = _scene(classname="table", gtBb2D=box.gtBb2D)
    assert lines(np.array([obj, obj, obj]), np.array([box, table, box])) == official_meta.LabelLines(
        line, "2D box 2 is a 'table' but 3D object 2 a 'chair'")
    assert lines(np.array([obj, obj]), np.array([box, table]), check_classnames=False) == \
        official_meta.LabelLines(line * 2)  # v1 has no assert
    assert lines(np.array([obj, obj]), box) == official_meta.LabelLines(
        line, "3D object 2 (a 'chair') has no 2D box: groundtruth2DBB has 1")
    assert lines(obj, np.empty(0)).text == ""
    # A malformed field is not MATLAB's skip: the release has none.
    with pytest.raises(DataError, match="scene 000007: .*3d: .*centroid of 3D object 1"):
        lines(_scene(classname="chair", centroid=np.array([1.0]), coeffs=obj.coeffs, orientation=obj.orientation),
              box)


def test_one_object_structs_survive_squeeze_me(tmp_path):
    """scipy's squeeze_me turns a 1 x 1 struct array into a bare struct: still one label line."""
    path = tmp_path / "one.mat"
    obj = {"classname": "bed", "centroid": np.array([[1.0, 2.0, 3.0]]), "coeffs": np.array([[1.0, 1.0, 1.0]]),
           "orientation": np.array([[1.0, 0.0, 0.0]]), "gtBb2D": np.array([[1, 2, 3, 4]], np.uint16)}
    scenes = struct_array([{"groundtruth3DBB": struct_array([obj], list(obj)),
                            "groundtruth2DBB": struct_array([obj], list(obj))}], ["groundtruth3DBB", "groundtruth2DBB"])
    scipy.io.savemat(path, {"SUNRGBDMeta": scenes})
    [scene] = official_meta._load_structs(path, "SUNRGBDMeta")
    assert official_meta.label_lines(scene, path, scene, path, "000001", check_classnames=True).text == \
        "bed 1 2 3 4 1.000000 2.000000 3.000000 1.000000 1.000000 1.000000 1.000000 0.000000\n"


# -- the point computation, against a literal transcription of the MATLAB ---------------------------
def test_depth_decoding_rotates_the_bits_and_clamps_at_8_m():
    raw = np.array([[0, 1000 << 3, 8000 << 3, 8191 << 3, 5, (1234 << 3) | 0b101]], dtype=np.uint16)
    # 8.191 m is clamped; 5 -> its 3 low bits rotate to the top: 40.96 m, clamped; 1234 mm with low
    # bits set -> 1234 + 5 * 8192 mm, clamped too.
    np.testing.assert_array_equal(decode_depth(raw), np.float32([[0, 1, 8, 8, 8, 8]]))
    assert decode_depth(raw).dtype == np.float32


def test_depth_to_points_is_read_3d_pts_general_then_rtilt():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4, (3, 4)).astype(np.float32)
    depth[0, 1] = depth[2, 2] = 0  # no depth: dropped
    rgb = rng.integers(0, 256, (3, 4, 3), dtype=np.uint8)
    K = np.array([[500.0, 0, 1.7], [0, 510.0, 1.2], [0, 0, 1]])
    angle = 0.2
    Rtilt = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    # MATLAB: [x,y] = meshgrid(1:W, 1:H); x3 = (x-cx).*d/fx; y3 = (y-cy).*d/fy; p = [x3(:) d(:) -y3(:)]
    x, y = np.meshgrid(np.arange(1, 5), np.arange(1, 4))
    x3, y3 = (x - K[0, 2]) * depth / K[0, 0], (y - K[1, 2]) * depth / K[1, 1]
    flat = lambda a: a.reshape(-1, order="F")  # noqa: E731  (MATLAB's (:))
    p = np.stack([flat(x3), flat(depth), -flat(y3)], 1) @ Rtilt.T
    colours = rgb.reshape(-1, 3, order="F")[flat(depth) != 0] / 255.0
    expected = np.hstack([p[flat(depth) != 0], colours])
    np.testing.assert_allclose(depth_to_points(depth, rgb, K, Rtilt), expected, rtol=1e-6, atol=1e-7)
