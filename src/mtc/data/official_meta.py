"""The official SUN RGB-D release's MATLAB metadata, read as VoteNet's extraction scripts read it.

``mtc-data convert`` (:mod:`mtc.data.convert_official`) ports VoteNet's ``sunrgbd/matlab/`` scripts
(copied unchanged to MMDetection3D's ``data/sunrgbd/matlab/``). This module is their metadata half:
which scene files to read, the label lines they print and the train/val split. Everything else
(depth decoding, back-projection, the files written) is in :mod:`mtc.data.convert_official`.

The release folder (MMDetection3D's ``OFFICIAL_SUNRGBD``) holds, as downloaded and unzipped::

    SUNRGBD/{kv1,kv2,realsense,xtion}/...      scene folders (image/, depth/, depth_bfx/, intrinsics.txt, ...)
    SUNRGBDMeta3DBB_v2.mat                     SUNRGBDMeta: 1 x 10335 struct (v2 3D boxes)
    SUNRGBDMeta2DBB_v2.mat                     SUNRGBDMeta2DBB: 1 x 10335 struct (v2 2D boxes)
    SUNRGBDtoolbox/Metadata/SUNRGBDMeta.mat    SUNRGBDMeta: 1 x 10335 struct (v1 3D + 2D boxes)
    SUNRGBDtoolbox/traintestSUNRGBD/allsplit.mat   alltrain / alltest: cells of scene folders

Fields are read by name (``scipy.io.loadmat(squeeze_me=True, struct_as_record=False)``): per scene
``sequenceName``, ``Rtilt`` (3x3), ``K`` (3x3), ``depthpath``, ``rgbpath``, ``groundtruth3DBB``
(``classname``, ``centroid``, ``coeffs``, ``orientation``, ``basis``), and ``groundtruth2DBB``
(``gtBb2D`` = [xmin ymin w h], MATLAB 1-based pixels; ``classname`` in the v2 2D meta). squeeze_me
turns a one-object struct array into a bare struct and a 1x3 vector into shape (3,); ``_structs`` and
``_vector`` undo that.

What each step ports:

* Paths (``extract_rgbd_data_v2.m``): ``data.depthpath(1:16) = ''`` drops ``/n/fs/sun3d/data``
  (Princeton's file server) and prefixes the release folder: ``/n/fs/sun3d/data/SUNRGBD/kv2/...``
  -> ``RELEASE/SUNRGBD/kv2/...``. The depth file is whatever ``depthpath`` names (the raw ``depth/``,
  not the hole-filled ``depth_bfx/``: the real extracted scenes have holes), never a guess.
* Label lines (``extract_rgbd_data_v2.m`` for ``label/``, ``extract_rgbd_data_v1.m`` for
  ``label_v1/``): object j of ``groundtruth3DBB`` with 2D box j of ``groundtruth2DBB`` (the v2 2D
  meta's; the v1 meta's own), printed with ``'%s %d %d %d %d %f %f %f %f %f %f %f %f\\n'`` of
  classname, gtBb2D(1:4), centroid(1:3), abs(coeffs(1:3)), orientation(1:2). MATLAB's ``%d`` prints
  a non-integer with ``%e`` (``5.725418e+02``): :func:`matlab_d`. v2 asserts that the 2D and the 3D
  classname agree. The loop runs inside ``try ... catch end``: at the first object whose 2D box is
  missing (an index error) or, in v2, of another class (the assert) the scene's file ends, keeping
  the lines printed before it. The official metadata has such scenes -- scene 2's third 3D object is
  a lamp and its third 2D box a pillow (VoteNet issues #117, #144), and the standard
  ``label/000002.txt`` holds just the bed and the night stand before it -- so the files every
  SUN RGB-D benchmark trains and evaluates on end there, and so do ours
  (:attr:`LabelLines.ended_early` says where and why; ``mtc-data convert`` counts them).
* Split (``extract_split.m``): a scene is in train if its depth file's grandparent folder is one of
  ``alltrain`` (else val if in ``alltest``, else in neither), both with the server prefix dropped.
  MATLAB compares the strings as they are; public readers of these files strip a trailing ``/`` from
  some split entries and split some depth paths at ``//``, so we compare normalised paths (``//``
  collapsed, no trailing ``/``), which matches every scene MATLAB matches.

Where MATLAB's ``try ... catch end`` silently skips the rest of a scene for anything else (a missing
file, an unreadable one), we stop with a :class:`DataError` naming the scene and the file.
"""

from __future__ import annotations

import math
import posixpath
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataError

SERVER_PREFIX = "/n/fs/sun3d/data/"  # what `path(1:16) = ''` drops (plus the slash strcat keeps)
META_3D = "SUNRGBDMeta3DBB_v2.mat"
META_2D = "SUNRGBDMeta2DBB_v2.mat"
META_V1 = "SUNRGBDtoolbox/Metadata/SUNRGBDMeta.mat"
SPLIT = "SUNRGBDtoolbox/traintestSUNRGBD/allsplit.mat"


@dataclass(frozen=True)
class SceneRecord:
    """One scene of the release: what converting it needs, as plain (picklable) values."""

    scene_id: str             # "%06d" of the 1-based imageId, the output file name
    sequence_name: str        # e.g. SUNRGBD/kv2/kinect2data/000002_..._rgbf000103-resize
    rgb_path: Path
    depth_path: Path
    Rtilt: np.ndarray         # (3, 3) float64
    K: np.ndarray             # (3, 3) float64
    label_text: str           # label/%06d.txt (v2)
    label_v1_text: str        # label_v1/%06d.txt
    split: str | None         # "train", "val" or None (in neither list of allsplit.mat)
    label_ended_early: str | None = None     # why label/ stops before the last 3D object (LabelLines)
    label_v1_ended_early: str | None = None  # ... label_v1/


@dataclass(frozen=True)
class LabelLines:
    """One scene's label file, and why it ends before the scene's last 3D object (None: it does not)."""

    text: str
    ended_early: str | None = None


def load_release(root: str | Path) -> list[SceneRecord]:
    """Every scene of the release at ``root``, in imageId order; DataError on any inconsistency."""
    root = Path(root)
    if not root.is_dir():
        raise DataError("SUN RGB-D release folder does not exist", path=root)
    meta3d = _load_structs(root / META_3D, "SUNRGBDMeta")
    meta2d = _load_structs(root / META_2D, "SUNRGBDMeta2DBB")
    meta_v1 = _load_structs(root / META_V1, "SUNRGBDMeta")
    for path, other in ((root / META_2D, meta2d), (root / META_V1, meta_v1)):
        if len(other) != len(meta3d):
            raise DataError(f"has {len(other)} scenes but {META_3D} has {len(meta3d)}: the files are from "
                            "different releases", path=path)
    train, val = load_split(root / SPLIT)
    return [_scene(root, index, scene3d, scene2d, scene_v1, train, val)
            for index, (scene3d, scene2d, scene_v1) in enumerate(zip(meta3d, meta2d, meta_v1))]


def _scene(root: Path, index: int, scene3d, scene2d, scene_v1, train: set[str], val: set[str]) -> SceneRecord:
    scene_id = f"{index + 1:06d}"
    meta3d = root / META_3D

    def text(name: str) -> str:
        return _text(_field(scene3d, name, scene_id, meta3d), name, scene_id, meta3d)

    sequence = text("sequenceName")
    for path, other in ((root / META_2D, scene2d), (root / META_V1, scene_v1)):
        name = _text(getattr(other, "sequenceName", sequence), "sequenceName", scene_id, path)
        if _folder(name) != _folder(sequence):
            raise DataError(f"sequenceName {name!r} is not {META_3D}'s {sequence!r}: the metadata files list the "
                            "scenes in different orders", scene_id, path)
    label = label_lines(scene3d, meta3d, scene2d, root / META_2D, scene_id, check_classnames=True)
    label_v1 = label_lines(scene_v1, root / META_V1, scene_v1, root / META_V1, scene_id, check_classnames=False)
    depth_meta = text("depthpath")
    # extract_split.m: fileparts twice -> the scene folder of the depth file.
    folder = _folder(posixpath.dirname(posixpath.dirname(_strip_server(depth_meta, scene_id, meta3d))))
    return SceneRecord(
        scene_id=scene_id, sequence_name=sequence,
        rgb_path=release_path(root, text("rgbpath"), scene_id, meta3d),
        depth_path=release_path(root, depth_meta, scene_id, meta3d),
        Rtilt=_matrix(_field(scene3d, "Rtilt", scene_id, meta3d), "Rtilt", scene_id, meta3d),
        K=_matrix(_field(scene3d, "K", scene_id, meta3d), "K", scene_id, meta3d),
        label_text=label.text, label_v1_text=label_v1.text,
        split="train" if folder in train else "val" if folder in val else None,
        label_ended_early=label.ended_early, label_v1_ended_early=label_v1.ended_early,
    )


# -- label lines ---------------------------------------------------------------------------------
def label_lines(scene3d, path_3d: Path, scene2d, path_2d: Path, scene_id: str, *,
                check_classnames: bool) -> LabelLines:
    """The label file of one scene: one line per object of ``scene3d.groundtruth3DBB`` with the 2D box
    of the same index in ``scene2d.groundtruth2DBB`` (the scripts' fprintf), up to the first object
    whose 2D box is missing or (``check_classnames``, v2) of another class, where the scripts' loop
    leaves its ``try`` (module doc). A malformed field is a DataError: the release has none."""
    objects = _structs(_field(scene3d, "groundtruth3DBB", scene_id, path_3d))
    boxes_2d = _structs(_field(scene2d, "groundtruth2DBB", scene_id, path_2d)) if objects else []

    def value(struct, name: str, what: str, path: Path, size: int | None = None):
        raw = _field(struct, name, scene_id, path, what)
        if size is None:
            return _text(raw, f"{name} of {what}", scene_id, path)
        return _vector(raw, size, f"{name} of {what}", scene_id, path)

    lines = []
    for j, obj in enumerate(objects, 1):
        what_3d, what_2d = f"3D object {j}", f"2D box {j}"
        # The 3D fields first, as the scripts read them before the 2D box.
        classname = value(obj, "classname", what_3d, path_3d)
        centroid = value(obj, "centroid", what_3d, path_3d, 3)
        coeffs = np.abs(value(obj, "coeffs", what_3d, path_3d, 3))
        orientation = value(obj, "orientation", what_3d, path_3d, 2)
        if j > len(boxes_2d):
            return LabelLines("".join(lines), f"{what_3d} (a {classname!r}) has no 2D box: groundtruth2DBB has "
                                              f"{len(boxes_2d)}")
        box = boxes_2d[j - 1]
        box2d = value(box, "gtBb2D", what_2d, path_2d, 4)
        if check_classnames and (other := value(box, "classname", what_2d, path_2d)) != classname:
            return LabelLines("".join(lines), f"{what_2d} is a {other!r} but {what_3d} a {classname!r}")
        fields = [classname, *map(matlab_d, box2d[:4]), *map(matlab_f, centroid[:3]), *map(matlab_f, coeffs[:3]),
                  *map(matlab_f, orientation[:2])]
        lines.append(" ".join(fields) + "\n")
    return LabelLines("".join(lines))


def matlab_d(value) -> str:
    """MATLAB's ``sprintf('%d', value)``: an integer as such, anything else as ``%e``."""
    value = float(value)
    if not math.isfinite(value):
        return _matlab_special(value)
    return f"{int(value)}" if value.is_integer() else f"{value:e}"


def matlab_f(value) -> str:
    """MATLAB's ``sprintf('%f', value)``."""
    value = float(value)
    return f"{value:f}" if math.isfinite(value) else _matlab_special(value)


def _matlab_special(value: float) -> str:
    return "NaN" if math.isnan(value) else "Inf" if value > 0 else "-Inf"


# -- split ---------------------------------------------------------------------------------------
def load_split(path: Path) -> tuple[set[str], set[str]]:
    """(train, val) scene folders of allsplit.mat (``alltrain``, ``alltest``), normalised."""
    content = _loadmat(path, ["alltrain", "alltest"])
    folders = []
    for key in ("alltrain", "alltest"):
        if key not in content:
            raise DataError(f"has no {key!r} list", path=path)
        entries = np.atleast_1d(content[key]).ravel()
        folders.append({_folder(_strip_server(_text(entry, f"an entry of {key}", None, path), None, path, key))
                        for entry in entries})
    return folders[0], folders[1]


# -- paths ---------------------------------------------------------------------------------------
def release_path(root: Path, meta_path: str, scene_id: str, meta_file: Path) -> Path:
    """The file a meta path names, inside the release folder (the scripts' ``path(1:16) = ''``)."""
    relative = posixpath.normpath(_strip_server(meta_path, scene_id, meta_file))
    if relative.startswith("..") or posixpath.isabs(relative):
        raise DataError(f"path {meta_path!r} leaves the release folder", scene_id, meta_file)
    return root.joinpath(*relative.split("/"))


def _strip_server(meta_path: str, scene_id: str | None, meta_file: Path, what: str = "path") -> str:
    if not meta_path.startswith(SERVER_PREFIX):
        raise DataError(f"{what} {meta_path!r} does not start with {SERVER_PREFIX!r} as the official metadata's "
                        "paths do", scene_id, meta_file)
    return meta_path[len(SERVER_PREFIX):]


def _folder(path: str) -> str:
    """A scene folder for comparison: no server prefix, '//' collapsed, no leading or trailing '/'."""
    return posixpath.normpath("/" + path.removeprefix(SERVER_PREFIX)).strip("/")


# -- MATLAB structs ------------------------------------------------------------------------------
def _loadmat(path: Path, variables: list[str]) -> dict:
    import scipy.io

    if not path.is_file():
        raise DataError("is missing (see docs/sunrgbd.md for what to download)", path=path)
    try:
        return scipy.io.loadmat(str(path), variable_names=variables, squeeze_me=True, struct_as_record=False)
    except NotImplementedError as error:  # MATLAB v7.3 (HDF5): not the official file
        raise DataError("is a MATLAB v7.3 file, which scipy cannot read; the official files are v7 "
                        "(re-download it)", path=path) from error
    except Exception as error:  # scipy raises several types for truncated or corrupt files
        raise DataError(f"cannot be read ({type(error).__name__}: {error}); re-download it", path=path) from error


def _load_structs(path: Path, variable: str) -> list:
    content = _loadmat(path, [variable])
    if variable not in content:
        raise DataError(f"has no {variable!r} variable", path=path)
    return _structs(content[variable])


def _structs(value) -> list:
    """A MATLAB struct array as a list (squeeze_me makes a 1x1 one a bare struct, a 0x0 one empty)."""
    if isinstance(value, np.ndarray):
        return list(value.ravel())
    return [value]


def _field(struct, name: str, scene_id: str, path: Path, what: str = "scene"):
    if not hasattr(struct, name):
        raise DataError(f"{what} has no field {name!r}", scene_id, path)
    return getattr(struct, name)


def _text(value, what: str, scene_id: str | None, path: Path) -> str:
    if isinstance(value, str):
        return value
    array = np.asarray(value)
    if array.size == 0:
        return ""
    if array.size == 1 and isinstance(array.item(), str):
        return array.item()
    raise DataError(f"{what} is not text (got {array.dtype} of shape {array.shape})", scene_id, path)


def _vector(value, size: int, what: str, scene_id: str, path: Path) -> np.ndarray:
    try:
        vector = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError) as error:
        raise DataError(f"{what} is not numeric", scene_id, path) from error
    if vector.size < size:
        raise DataError(f"{what} has {vector.size} values, expected {size}", scene_id, path)
    return vector


def _matrix(value, name: str, scene_id: str, path: Path) -> np.ndarray:
    try:
        matrix = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise DataError(f"{name} is not numeric", scene_id, path) from error
    if matrix.shape != (3, 3) or not np.isfinite(matrix).all():
        raise DataError(f"{name} must be a finite 3x3 matrix, got shape {matrix.shape}", scene_id, path)
    return matrix
