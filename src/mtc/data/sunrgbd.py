"""Reader for the ``sunrgbd_trainval`` layout (the MATLAB extraction VoteNet and MMDetection3D read).

Layout under ``ROOT``::

    image/000001.jpg          RGB image
    depth/000001.mat          key ``instance``: N x 6 float32, upright depth xyz + RGB in [0, 1]
    calib/000001.txt          Rtilt and K, column-major (see mtc.geometry.calibration)
    label/000001.txt          v2 labels, one object a line (label_v1/ for v1)
    train_data_idx.txt        scene ids of each split, one integer a line
    val_data_idx.txt

Label lines read ``classname xmin ymin w2d h2d cx cy cz c1 c2 c3 ox oy``. They become boxes of the
project's convention ``[x, y, z, dx, dy, dz, yaw]`` as MMDetection3D converts them:

* ``x, y, z = cx, cy, cz``;
* ``c1 c2 c3`` are *half* sizes with ``c2`` along the heading: ``dx = 2 c2``, ``dy = 2 c1``, ``dz = 2 c3``;
* ``(ox, oy)`` is the heading direction: ``yaw = atan2(oy, ox)``.

(VoteNet stores the same box as ``[c2, c1, c3]`` half sizes with ``heading = -atan2(oy, ox)`` and
rotates by ``-heading``: the same corners.) Names outside the 10 classes are skipped; boxes with
a non-positive size are dropped and counted in ``Scene.dropped_zero_size``.

Point clouds load from the ``.npy`` cache written by ``mtc-data cache`` when it is there (see
:mod:`mtc.data.cache`), from the ``.mat`` otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..geometry import Calibration, CalibrationError
from .cache import PointCache, bytes_sha1, maps_source_key
from .classes import CLASS_TO_INDEX
from .errors import DataError, depth_file_error
from .seg_gt import rasterize_depth, seg_gt_from_boxes

LABEL_FIELDS = 13
SPLITS = ("train", "val")
LABEL_DIRS = {"v2": "label", "v1": "label_v1"}

# How far (pixels) a projected depth point may fall outside the image before the image and the
# calibration are declared inconsistent: a correct point lands within 0.01 px of a pixel centre.
PROJECTION_TOLERANCE_PX = 0.5
# With cached 2D maps, every this-many-th point is projected to check the image against the calibration.
CACHED_CHECK_STRIDE = 16


def check_label_version(label_version: str) -> str:
    """``label_version`` if it names a label folder (``v2``, ``v1``); ValueError otherwise."""
    if label_version not in LABEL_DIRS:
        raise ValueError(f"label_version must be one of {sorted(LABEL_DIRS)}, got {label_version!r}")
    return label_version


@dataclass(frozen=True)
class PainterInputs:
    """The SHA-1s of the files a Painter's input is made of: the RGB of the image, the depth channel
    of the points projected with the calibration. A painter map records them, and a reader refuses
    a map whose files have changed since (a dataset re-converted in place keeps its image sizes, and
    often its images). ``depth_sha1`` is None where unknown (a point cache written before mtc
    recorded its .mat's digest)."""

    image_sha1: str
    depth_sha1: str | None
    calib_sha1: str

    def digests(self) -> dict[str, str]:
        """The known digests by name (``image_sha1``, ``depth_sha1``, ``calib_sha1``)."""
        return {name: value for name, value in
                (("image_sha1", self.image_sha1), ("depth_sha1", self.depth_sha1), ("calib_sha1", self.calib_sha1))
                if value}


@dataclass
class Scene:
    """One scene as read from disk, before sampling or augmentation.

    ``pixels`` are the integer (u, v) pixels the depth points were measured at and ``depth`` their
    camera depth; both come from projecting ``points`` with ``calib``. ``seg_gt`` (the 2D GT of
    :mod:`mtc.data.seg_gt`) and ``depth_image`` are filled when asked for (``with_maps=True``);
    when they come from the cache the full projection is skipped and ``pixels``/``depth`` are None.
    """

    scene_id: str
    image: np.ndarray            # (H, W, 3) uint8 RGB
    points: np.ndarray           # (N, 6) float32: upright depth xyz + RGB in [0, 1]
    calib: Calibration
    boxes: np.ndarray            # (M, 7) float32, the project's box convention
    labels: np.ndarray           # (M,) int64 indices into CLASS_NAMES
    boxes_2d: np.ndarray         # (M, 4) float32 [xmin, ymin, xmax, ymax], 0-based pixels
    pixels: np.ndarray | None    # (N, 2) int32 (u, v)
    depth: np.ndarray | None     # (N,) float32 camera depth (metres)
    dropped_zero_size: int = 0
    skipped_names: dict[str, int] = field(default_factory=dict)
    seg_gt: np.ndarray | None = None       # (H, W) uint8
    depth_image: np.ndarray | None = None  # (H, W) float32 metres, 0 where no depth
    painter_inputs: PainterInputs | None = None  # what painter maps of the scene are checked against

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


@dataclass
class Labels:
    boxes: np.ndarray
    labels: np.ndarray
    boxes_2d: np.ndarray
    dropped_zero_size: int
    skipped_names: dict[str, int]
    digest: str = ""  # SHA-1 of the label file: the key of the cached 2D maps


def scene_file_name(scene_id: str | int) -> str:
    """``1``, ``"1"`` or ``"000001"`` -> ``"000001"``; ValueError in words for anything else."""
    try:
        return f"{int(scene_id):06d}"
    except (TypeError, ValueError):
        raise ValueError(f"a scene id is a number, e.g. 1 or 000001, got {scene_id!r}") from None


def parse_label_lines(text: str, scene_id: str, path: Path) -> Labels:
    boxes, labels, boxes_2d = [], [], []
    dropped, skipped = 0, {}
    for line_number, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != LABEL_FIELDS:
            raise DataError(f"line {line_number} has {len(fields)} fields, expected {LABEL_FIELDS} "
                            "(classname xmin ymin w2d h2d cx cy cz c1 c2 c3 ox oy)", scene_id, path)
        name = fields[0]
        try:
            values = np.array([float(v) for v in fields[1:]], dtype=np.float64)
        except ValueError as error:
            raise DataError(f"line {line_number} is not numeric ({error})", scene_id, path) from error
        if name not in CLASS_TO_INDEX:  # read past, whatever its values: a lamp's NaN is no scene's loss
            skipped[name] = skipped.get(name, 0) + 1
            continue
        if not np.isfinite(values).all():
            raise DataError(f"line {line_number} has a non-finite value", scene_id, path)
        xmin, ymin, w2d, h2d, cx, cy, cz, c1, c2, c3, ox, oy = values
        if min(c1, c2, c3) <= 0:
            dropped += 1
            continue
        boxes.append([cx, cy, cz, 2 * c2, 2 * c1, 2 * c3, math.atan2(oy, ox)])
        labels.append(CLASS_TO_INDEX[name])
        # 2D boxes in the files are MATLAB 1-based.
        boxes_2d.append([xmin - 1, ymin - 1, xmin - 1 + w2d, ymin - 1 + h2d])
    return Labels(
        boxes=np.asarray(boxes, dtype=np.float32).reshape(-1, 7),
        labels=np.asarray(labels, dtype=np.int64),
        boxes_2d=np.asarray(boxes_2d, dtype=np.float32).reshape(-1, 4),
        dropped_zero_size=dropped,
        skipped_names=skipped,
    )


def read_mat_points(path: Path, scene_id: str) -> tuple[np.ndarray, str]:
    """The ``instance`` array of a depth .mat, validated ((N, 6) float32, finite), and the SHA-1 of
    the file. Both come from one read of its bytes, so the hash is that of the points returned even
    when the file is replaced meanwhile (what the point cache records and the 2D maps are keyed on)."""
    import io

    import scipy.io

    try:
        data = path.read_bytes()
    except OSError as error:
        raise depth_file_error(error, scene_id, path) from error
    try:
        content = scipy.io.loadmat(io.BytesIO(data), variable_names=["instance"])
    except NotImplementedError as error:  # MATLAB v7.3 (HDF5) files
        raise DataError("MATLAB v7.3 files are not supported; re-save with -v7 or run "
                        "`mtc-data cache` from an environment with h5py", scene_id, path) from error
    except Exception as error:  # scipy raises several types for corrupt files
        raise DataError(f"cannot read depth .mat ({type(error).__name__}: {error})", scene_id, path) from error
    if "instance" not in content:
        raise DataError("depth .mat has no 'instance' array", scene_id, path)
    return validate_points(content["instance"], scene_id, path), bytes_sha1(data)


def validate_points(points: np.ndarray, scene_id: str, path: Path) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 6:
        raise DataError(f"points must be N x 6 (xyz + rgb), got shape {points.shape}", scene_id, path)
    if not np.issubdtype(points.dtype, np.floating):
        raise DataError(f"points must be floating point, got {points.dtype}", scene_id, path)
    if len(points) == 0:
        raise DataError("point cloud is empty", scene_id, path)
    if not np.isfinite(points).all():  # the cheap test first; count rows only to report
        bad = int((~np.isfinite(points).all(1)).sum())
        raise DataError(f"{bad} of {len(points)} points are NaN or infinite", scene_id, path)
    return np.ascontiguousarray(points, dtype=np.float32)


class SUNRGBDReader:
    """Reads scenes of one ``sunrgbd_trainval`` root.

    Args:
        root: the ``sunrgbd_trainval`` folder.
        label_version: ``"v2"`` (``label/``, the standard) or ``"v1"`` (``label_v1/``).
        cache_dir: where ``mtc-data cache`` wrote the point clouds; default ``ROOT/mtc_cache``.
            Used only when a scene's cached file is present; ``use_cache=False`` ignores it.
    """

    def __init__(self, root: str | Path, label_version: str = "v2", cache_dir: str | Path | None = None,
                 use_cache: bool = True):
        self.root = Path(root)
        check_label_version(label_version)
        if not self.root.is_dir():
            raise DataError("SUN RGB-D root folder does not exist", path=self.root)
        self.label_version = label_version
        self.cache = PointCache(cache_dir if cache_dir is not None else self.root / "mtc_cache")
        self.use_cache = use_cache

    # -- paths -------------------------------------------------------------------------------
    def image_path(self, scene_id: str) -> Path:
        return self.root / "image" / f"{scene_file_name(scene_id)}.jpg"

    def depth_path(self, scene_id: str) -> Path:
        return self.root / "depth" / f"{scene_file_name(scene_id)}.mat"

    def calib_path(self, scene_id: str) -> Path:
        return self.root / "calib" / f"{scene_file_name(scene_id)}.txt"

    def label_path(self, scene_id: str) -> Path:
        return self.root / LABEL_DIRS[self.label_version] / f"{scene_file_name(scene_id)}.txt"

    def missing_files(self, scene_id: str) -> list[Path]:
        """The scene's files that are not there (a stat each; nothing is read). The depth .mat counts
        as there when the point cache holds the scene's cloud: the reader then loads that."""
        missing = [path for path in (self.image_path(scene_id), self.calib_path(scene_id), self.label_path(scene_id))
                   if not path.is_file()]
        depth = self.depth_path(scene_id)
        if not depth.is_file() and not (self.use_cache and self.cache.path(scene_id).is_file()):
            missing.insert(1, depth)
        return missing

    def split_path(self, split: str) -> Path:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return self.root / f"{split}_data_idx.txt"

    # -- pieces ------------------------------------------------------------------------------
    def scene_ids(self, split: str) -> list[str]:
        path = self.split_path(split)
        try:
            # utf-8-sig: an editor's byte-order mark is not part of the first entry.
            lines = path.read_text(encoding="utf-8-sig").split()
        except OSError as error:
            raise DataError(f"cannot read split file ({error.strerror or error})", path=path) from error
        except UnicodeDecodeError as error:
            raise DataError(f"split file is not UTF-8 text ({error})", path=path) from error
        ids, entries = [], {}
        for number, token in enumerate(lines, 1):
            if not (token.isascii() and token.isdigit()):
                raise DataError(f"entry {number} ({token!r}) is not a scene number", path=path)
            ids.append(scene_file_name(token))
            entries.setdefault(ids[-1], []).append(number)
        # A scene listed twice would be trained on twice as often and counted twice in every AP and mIoU.
        repeated = {scene: numbers for scene, numbers in entries.items() if len(numbers) > 1}
        if repeated:
            scene, numbers = next(iter(repeated.items()))
            others = len(repeated) - 1
            more = {0: "", 1: "; 1 more scene is listed more than once"}.get(
                others, f"; {others} more scenes are listed more than once")
            raise DataError(f"scene {scene} is listed {len(numbers)} times (entries "
                            f"{', '.join(map(str, numbers))}){more}", path=path)
        if not ids:
            raise DataError("split file lists no scene", path=path)
        return ids

    def check_splits_disjoint(self) -> None:
        """DataError naming the split files where a scene is in both train and val: every validation
        figure would then count scenes the model was trained on (SUN RGB-D's splits share none)."""
        val = self.scene_ids("val")
        shared = set(self.scene_ids("train")).intersection(val)
        if shared:
            examples = sorted(shared)[:3]
            more = f" and {len(shared) - len(examples)} more" if len(shared) > len(examples) else ""
            raise DataError(f"{len(shared)} scenes are in both {self.split_path('train').name} and "
                            f"{self.split_path('val').name} ({', '.join(examples)}{more}): a scene belongs to "
                            f"one split, or the validation figures measure scenes the model was trained on",
                            path=self.split_path("val"))

    def read_image(self, scene_id: str) -> np.ndarray:
        return self.read_image_and_digest(scene_id)[0]

    def read_image_and_digest(self, scene_id: str) -> tuple[np.ndarray, str]:
        """The (H, W, 3) uint8 RGB image and the SHA-1 of its file, which painter maps are tied to.
        One read: the bytes are hashed and decoded (``cv2.imdecode`` is what ``cv2.imread`` runs)."""
        path = self.image_path(scene_id)
        try:
            data = path.read_bytes()
        except FileNotFoundError as error:
            raise DataError("image file is missing", scene_id, path) from error
        except OSError as error:
            raise DataError(f"cannot read image file ({error.strerror or error})", scene_id, path) from error
        # The pixels as stored, as MATLAB's imread and mtc-data convert read them: the points' colours
        # and the calibration are of that grid, so an EXIF orientation tag must not turn it.
        flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags) if data else None
        if image is None:
            raise DataError("image cannot be decoded (corrupt or not an image)", scene_id, path)
        # cvtColor, not a copy of image[:, :, ::-1]: 0.06 ms against 2.2 ms for a 730 x 530 image
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB), bytes_sha1(data)

    def read_points(self, scene_id: str) -> np.ndarray:
        return self._read_points(scene_id)[0]

    def _read_points(self, scene_id: str) -> tuple[np.ndarray, str | None]:
        """(points, the SHA-1 of their depth .mat; None for a cached cloud that does not record it)."""
        if self.use_cache:
            cached = self.cache.load(scene_id, self.depth_path(scene_id))
            if cached is not None:
                points, depth_sha1 = cached
                return validate_points(points, scene_id, self.cache.path(scene_id)), depth_sha1
        return read_mat_points(self.depth_path(scene_id), scene_id)

    def cache_points(self, scene_id: str) -> Path:
        """Cache the scene's depth points (``mtc-data cache`` does this for every scene)."""
        return self.cache.save(scene_id, self.depth_path(scene_id), lambda path: read_mat_points(path, scene_id))

    def read_calib(self, scene_id: str) -> Calibration:
        return self.read_calib_and_digest(scene_id)[0]

    def read_calib_and_digest(self, scene_id: str) -> tuple[Calibration, str]:
        """The calibration and the SHA-1 of its file, from one read (the 2D maps and painter maps are
        tied to the digest)."""
        path = self.calib_path(scene_id)
        data = self._calib_bytes(scene_id)
        try:
            return Calibration.from_bytes(data, path), bytes_sha1(data)
        except CalibrationError as error:
            raise DataError(str(error).removeprefix(f"{path}: "), scene_id, path) from error

    def _calib_bytes(self, scene_id: str) -> bytes:
        path = self.calib_path(scene_id)
        try:
            return path.read_bytes()
        except FileNotFoundError as error:
            raise DataError("calibration file is missing", scene_id, path) from error
        except OSError as error:
            raise DataError(f"cannot read calibration ({error.strerror or error})", scene_id, path) from error

    def read_labels(self, scene_id: str) -> Labels:
        path = self.label_path(scene_id)
        try:
            raw = path.read_bytes()
            # utf-8-sig: a byte-order mark left by an editor would otherwise glue itself to the first
            # class name, and that object would be skipped as an unknown class without a word.
            text = raw.decode("utf-8-sig")
        except FileNotFoundError as error:
            raise DataError("label file is missing", scene_id, path) from error
        except (OSError, UnicodeDecodeError) as error:
            raise DataError(f"cannot read label file ({error})", scene_id, path) from error
        labels = parse_label_lines(text, scene_id, path)
        labels.digest = bytes_sha1(raw)
        return labels

    def calib_sha1(self, scene_id: str) -> str:
        return bytes_sha1(self._calib_bytes(scene_id))

    def maps_key(self, scene_id: str, labels: Labels | None = None, depth_sha1: str | None = None,
                 calib_sha1: str | None = None) -> str | None:
        """The :func:`~mtc.data.cache.maps_source_key` of the scene's files as they are now (None: its
        depth points exist nowhere); ``depth_sha1`` and ``calib_sha1``, when the caller has them, save
        looking them up (for the depth a stat and a small read where the point cache is current, else
        a hash)."""
        labels = labels if labels is not None else self.read_labels(scene_id)
        calib_sha1 = calib_sha1 or self.calib_sha1(scene_id)
        depth_sha1 = depth_sha1 or self.cache.source_sha1(scene_id, self.depth_path(scene_id))
        return None if depth_sha1 is None else maps_source_key(labels.digest, calib_sha1, depth_sha1)

    def painter_inputs(self, scene_id: str) -> PainterInputs:
        """The scene's :class:`PainterInputs` from its files as they are now, without decoding any
        (the depth's from the point cache's record where it is current, else a hash of the .mat)."""
        scene_id = scene_file_name(scene_id)
        path = self.image_path(scene_id)
        try:
            image_sha1 = bytes_sha1(path.read_bytes())
        except OSError as error:
            raise DataError(f"cannot read image file ({error.strerror or error})", scene_id, path) from error
        return PainterInputs(image_sha1, self.cache.source_sha1(scene_id, self.depth_path(scene_id)),
                             self.calib_sha1(scene_id))

    def read_scene(self, scene_id: str, *, with_maps: bool = False) -> Scene:
        """The scene; with ``with_maps`` also its 2D GT mask and depth image (cached ones when valid)."""
        scene_id = scene_file_name(scene_id)
        image, image_sha1 = self.read_image_and_digest(scene_id)
        points, depth_sha1 = self._read_points(scene_id)
        calib, calib_sha1 = self.read_calib_and_digest(scene_id)
        labels = self.read_labels(scene_id)
        height, width = image.shape[:2]
        image_path, calib_path = self.image_path(scene_id), self.calib_path(scene_id)
        cached = (self.cache.load_maps(scene_id, self.label_version,
                                       self.maps_key(scene_id, labels, depth_sha1, calib_sha1))
                  if with_maps and self.use_cache else None)
        seg_gt = depth_image = pixels = depth = None
        if cached is not None:
            seg_gt, depth_image = cached
            if seg_gt.shape != (height, width):
                raise DataError(f"cached 2D maps are {seg_gt.shape[1]}x{seg_gt.shape[0]} but the image is "
                                f"{width}x{height}: rerun `mtc-data cache`", scene_id,
                                self.cache.maps_path(scene_id, self.label_version))
            # The cache saves the full projection; a strided subset still proves that image,
            # calibration and points belong together.
            project_to_image(points[::CACHED_CHECK_STRIDE], calib, height, width, scene_id, image_path, calib_path)
        else:
            pixels, depth = project_to_image(points, calib, height, width, scene_id, image_path, calib_path)
            if with_maps:
                seg_gt = seg_gt_from_boxes(points, pixels, labels.boxes, labels.labels, height, width)
                depth_image = rasterize_depth(pixels, depth, height, width)
        return Scene(scene_id=scene_id, image=image, points=points, calib=calib, boxes=labels.boxes,
                     labels=labels.labels, boxes_2d=labels.boxes_2d, pixels=pixels, depth=depth,
                     dropped_zero_size=labels.dropped_zero_size, skipped_names=labels.skipped_names,
                     seg_gt=seg_gt, depth_image=depth_image,
                     painter_inputs=PainterInputs(image_sha1, depth_sha1, calib_sha1))


def project_to_image(points: np.ndarray, calib: Calibration, height: int, width: int,
                     scene_id: str | None = None, image_path: Path | None = None,
                     calib_path: Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels and camera depth of depth points, checking that they agree with the image size.

    A point behind the camera (the error names ``calib_path``) or outside the image by more than
    PROJECTION_TOLERANCE_PX (``image_path``) means the image, the calibration and the depth file do
    not belong together.
    """
    uv, depth = calib.depth_to_pixel(points[:, :3])
    if (depth <= 0).any():
        raise DataError(f"{int((depth <= 0).sum())} depth points lie behind the camera: calibration "
                        "and depth file disagree", scene_id, calib_path)
    # Column by column: numpy's axis-0 reduction of an (N, 2) array is ~10x slower.
    low = np.array([uv[:, 0].min(), uv[:, 1].min()])
    high = np.array([uv[:, 0].max(), uv[:, 1].max()])
    tol = PROJECTION_TOLERANCE_PX
    if low[0] < -tol or low[1] < -tol or high[0] > width - 1 + tol or high[1] > height - 1 + tol:
        raise DataError(
            f"image is {width}x{height} (WxH) but the depth points project to u in [{low[0]:.1f}, {high[0]:.1f}], "
            f"v in [{low[1]:.1f}, {high[1]:.1f}]: image size disagrees with the calibration", scene_id, image_path)
    pixels = np.rint(uv).astype(np.int32)
    np.clip(pixels[:, 0], 0, width - 1, out=pixels[:, 0])
    np.clip(pixels[:, 1], 0, height - 1, out=pixels[:, 1])
    return pixels, depth.astype(np.float32)
