"""The painter cache: per-scene class-probability maps of a 2D network, for painting points.

The Painter stage writes, for every scene, the (C, H, W) class probabilities its 2D network
predicts at the native image resolution; the dataset then gives every sampled point the C values
at its native pixel (bilinear). Full-resolution float32 maps would take
C x H x W x 4 B = 11 x 530 x 730 x 4 B = 17 MB a scene, 176 GB for SUN RGB-D's 10,335 scenes, so
the cache stores them compactly:

* **downsampled** by ``downsample`` (default 4) with area averaging (``cv2.INTER_AREA``, which
  keeps probabilities summing to 1). The 2D network's DL3 head predicts at stride 4 and
  upsamples, so factor 4 keeps what it resolved, bilinear detail aside (the painted points differ
  from the network's own probabilities by about 0.001 on average, uint8 rounding included);
* **quantised** to ``uint8`` (``round(p * 255)``, error <= 1/510; the default) or stored as
  ``float16``.

An 11-channel 730x530 scene then takes 11 x 133 x 183 B = 268 kB (uint8, factor 4): 2.8 GB for
all of SUN RGB-D before compression, 0.7 GB at factor 8.

Layout::

    CACHE/meta.json           {"format": "mtc-painter-cache", "version": 1, "num_channels": C,
                               "channel_names": [...], "dtype": "uint8" | "float16",
                               "downsample": 4, "compressed": false, "source": "..."}
    CACHE/probs/000001.npz    "probs": (C, h, w) of the stored dtype, h = ceil(H / downsample),
                              likewise w; "image_hw": (2,) int64 native (H, W); "image_sha1",
                              "depth_sha1", "calib_sha1": () the SHA-1s of the files the map was
                              predicted from (maps written before 2026-12-22 have none and are
                              checked by size only; before 2026-12-24 the image's only)

A map is the Painter's view of one scene's image and depth: a reader given the scene's
:class:`~mtc.data.sunrgbd.PainterInputs` refuses a map of other files (a cache reused over a
regenerated or re-converted dataset whose images kept their sizes), and names the file that changed.

Scene ids are unique across SUN RGB-D's splits, so one folder holds both. A map cell ``(i, j)``
covers the native pixels around ``((j + 0.5) W / w - 0.5, (i + 0.5) H / h - 0.5)``, the same
pixel-centre convention as :class:`mtc.data.transforms.ImageResize`; the reader samples it
bilinearly (edge cells extend to the image border). Files are written atomically (temporary file
then rename). The dequantised values are not renormalised: they sum to 1 within C/510 (uint8).

One process paints a folder at a time (:func:`painting_lock`, ``CACHE/.painting.lock``): a second
painter waits for the first rather than mixing its maps into, or clearing, the first's.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from ..checks import is_whole_number
from ..io import ARRAY_FILE_ERRORS, atomic_write
from .errors import DataError
from .sunrgbd import PainterInputs, scene_file_name

log = logging.getLogger(__name__)

FORMAT_NAME = "mtc-painter-cache"
FORMAT_VERSION = 1
STORED_DTYPES = ("uint8", "float16")
META_FILE = "meta.json"
MAPS_DIR = "probs"
LOCK_FILE = ".painting.lock"
UINT8_SCALE = 255.0
# Probabilities a writer accepts: in [-tol, 1 + tol], summing to 1 within tol (float16 softmax
# outputs of 11 classes sum to 1 within ~3e-3).
PROBABILITY_TOLERANCE = 1e-2
# How far (pixels) outside the native image a sampled pixel may lie (the reader allows 0.5 px).
PIXEL_TOLERANCE = 1.0
# cv2.resize handles at most 4 channels at a time.
_CV2_MAX_CHANNELS = 4
# The digests a map records (PainterInputs' fields) and the file each is of, for messages.
INPUT_DIGESTS = {"image_sha1": "image", "depth_sha1": "depth file", "calib_sha1": "calibration"}


def _changed_input(stored: dict[str, str], inputs: PainterInputs | None) -> tuple[str, str, str] | None:
    """(the file, its digest in the map, its digest now) of the first input recorded in the map
    that differs from the scene's; None when every input known on both sides agrees."""
    if inputs is None:
        return None
    for name, now in inputs.digests().items():
        if name in stored and stored[name] != now:
            return INPUT_DIGESTS[name], stored[name], now
    return None


def _stored_digests(content) -> dict[str, str]:
    return {name: str(content[name]) for name in INPUT_DIGESTS if name in content.files}


def _recorded_digests(path: Path) -> dict[str, str] | None:
    """The input digests the map file at ``path`` records, read without its map; None where it cannot
    be read (:meth:`PainterCache.read_map` says why)."""
    try:
        with np.load(path, allow_pickle=False) as content:
            return _stored_digests(content)
    except (*ARRAY_FILE_ERRORS, AttributeError):  # AttributeError: not an .npz
        return None


def _atomic_write(path: Path, write) -> None:
    with atomic_write(path, "wb") as stream:
        write(stream)


def stored_shape(image_hw: tuple[int, int], downsample: int) -> tuple[int, int]:
    """(h, w) of the stored map of a native (H, W) image: ``ceil(H / downsample)``, likewise w."""
    return -(-int(image_hw[0]) // downsample), -(-int(image_hw[1]) // downsample)


def downsample_probabilities(probs: np.ndarray, target_hw: tuple[int, int]) -> np.ndarray:
    """(C, H, W) float -> (C, h, w) float32 by area averaging."""
    probs = np.asarray(probs, dtype=np.float32)
    if probs.shape[1:] == tuple(target_hw):
        return probs.copy()
    channels_last = np.ascontiguousarray(probs.transpose(1, 2, 0))
    parts = []
    for start in range(0, probs.shape[0], _CV2_MAX_CHANNELS):
        part = cv2.resize(channels_last[:, :, start:start + _CV2_MAX_CHANNELS], (target_hw[1], target_hw[0]),
                          interpolation=cv2.INTER_AREA)
        parts.append(part.reshape(target_hw[0], target_hw[1], -1))
    return np.ascontiguousarray(np.concatenate(parts, axis=2).transpose(2, 0, 1))


def _validated_meta(meta: dict, path: Path) -> dict:
    def fail(message: str):
        raise DataError(f"painter cache meta.json {message}", path=path)

    if meta.get("format") != FORMAT_NAME:
        fail(f"has format {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    if meta.get("version") != FORMAT_VERSION:
        fail(f"has version {meta.get('version')!r}; this code reads version {FORMAT_VERSION}")
    channels = meta.get("num_channels")
    if not is_whole_number(channels, 1):
        fail(f"num_channels must be a positive integer, got {channels!r}")
    names = meta.get("channel_names")
    if not isinstance(names, list) or len(names) != channels:
        fail(f"channel_names must list {channels} names, got {names!r}")
    if meta.get("dtype") not in STORED_DTYPES:
        fail(f"dtype must be one of {STORED_DTYPES}, got {meta.get('dtype')!r}")
    factor = meta.get("downsample")
    if not is_whole_number(factor, 1):
        fail(f"downsample must be an integer >= 1, got {factor!r}")
    return {**meta, "num_channels": int(channels), "downsample": int(factor)}  # numpy ints are not JSON


def pinned_source(folder: str | Path | None, run_folder: str | Path | None, run_source: str | None) -> str | None:
    """The producer a reader of the cache ``folder`` must find (``data.painter_source``), for a run
    that trained on the paint of ``run_source`` in ``run_folder``: that source for the run's own
    folder (compared as absolute paths), None for another folder, which brings its own paint
    (Table 8's evaluation on another Painter's cache)."""
    if folder is None or run_folder is None:
        return None
    return run_source if os.path.abspath(str(folder)) == os.path.abspath(str(run_folder)) else None


def read_meta(root: str | Path) -> dict:
    """The validated meta.json of a painter cache; DataError if it is missing or malformed."""
    path = Path(root) / META_FILE
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError as error:
        raise DataError("painter cache has no meta.json (not a painter cache, or never written)",
                        path=path) from error
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DataError(f"painter cache meta.json cannot be read ({error})", path=path) from error
    if not isinstance(meta, dict):
        raise DataError("painter cache meta.json is not a JSON object", path=path)
    return _validated_meta(meta, path)


# How often a painter waiting for another's lock tries again, and says it still waits.
LOCK_POLL_SECONDS = 2.0
LOCK_REPORT_SECONDS = 600.0
_HELD_LOCKS: dict[str, int] = {}  # the folders this process holds the lock of, and how deep


@contextlib.contextmanager
def painting_lock(root: str | Path):
    """Held while this process paints the cache ``root``: a painter of a folder another process
    paints waits for it, then finds the folder as that one left it (its maps, to skip if of the same
    source; another source's, refused or cleared by ``overwrite``). Two painters at once (two
    ``mtc-paint ... paint.overwrite=true`` of other checkpoints, or one beside a training's
    painting) each cleared or filled the folder under their own source, and it ended with both
    networks' maps. Re-entrant within a process (a training holds it over clearing its own cache
    and painting it).

    An advisory ``flock`` on ``root/.painting.lock``: the kernel releases it when the holder (and
    its forked loader workers) exit, however they exit, so a killed painting leaves no stale lock
    (the file stays, naming its last holder for the waiting message). Where the file system has no
    locks, or the folder is read-only (a finished cache: nothing will be written), painting goes on
    unlocked."""
    try:
        import fcntl
    except ImportError:  # Windows: no flock
        yield
        return
    root = Path(root)
    key = os.path.abspath(root)
    if key in _HELD_LOCKS:
        _HELD_LOCKS[key] += 1
        try:
            yield
        finally:
            _HELD_LOCKS[key] -= 1
        return
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_FILE
    try:
        stream = open(path, "a+")
    except OSError as error:
        log.debug("painting %s without a lock: %s cannot be written (%s)", root, path, error)
        yield
        return
    with stream:
        if not _acquire(fcntl, stream, root):
            yield
            return
        stream.seek(0)
        stream.truncate()
        stream.write(f"process {os.getpid()} on {socket.gethostname()} since "
                     f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        stream.flush()
        _HELD_LOCKS[key] = 1
        try:
            yield
        finally:
            del _HELD_LOCKS[key]
            fcntl.flock(stream.fileno(), fcntl.LOCK_UN)  # not only at close: a forked loader worker shares the file


def _acquire(fcntl, stream, root: Path) -> bool:
    """Take the lock on ``stream``, waiting for its holder; False where the file system has none."""
    waited_since = reported_at = None
    while True:
        try:
            fcntl.flock(stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            now = time.monotonic()
            if reported_at is None or now - reported_at >= LOCK_REPORT_SECONDS:
                stream.seek(0)
                holder = stream.read().strip() or "another process"
                waited = "" if waited_since is None else f" (waiting for {(now - waited_since) / 60:.0f} min)"
                # A holder that hangs holds the lock for as long as it lives: say what ends the wait.
                log.warning("%s is being painted by %s: waiting for it to finish%s; if that process hangs, stop "
                            "it, or paint another folder (mtc-paint's paint.out, a training's data.painter_cache_dir)",
                            root, holder, waited)
                waited_since = now if waited_since is None else waited_since
                reported_at = now
            time.sleep(LOCK_POLL_SECONDS)
        except OSError as error:  # ENOLCK: a file system without locks
            log.warning("painting %s without a lock: %s cannot be locked (%s)", root, root / LOCK_FILE, error)
            return False
        else:
            if waited_since is not None:
                log.info("%s: the other painting finished after %.0f s; painting", root,
                         time.monotonic() - waited_since)
            return True


class PainterCacheWriter:
    """Writes a painter cache (see the module docstring for the format).

    Args:
        root: the cache folder (created).
        num_channels: C, the number of class-probability channels.
        channel_names: C names (default ``channel_0`` ...), e.g. ``mtc.data.classes.SEG_CLASS_NAMES``.
        dtype: ``"uint8"`` (quantised) or ``"float16"``.
        downsample: integer factor of the stored maps (1 = native resolution).
        source: free text saying which network / checkpoint produced the maps.
        compressed: zip-deflate the files: an 11-channel uint8 map of smooth probabilities shrinks
            from 265 kB to ~105 kB but takes ~1.5 ms longer to read (2-core CPU), so it is off by
            default; the reader handles both.

    A cache whose meta.json exists must have the same num_channels, channel_names, dtype and
    downsample, or the constructor raises DataError: one folder never mixes formats.
    """

    def __init__(self, root: str | Path, num_channels: int, channel_names: list[str] | tuple[str, ...] | None = None,
                 dtype: str = "uint8", downsample: int = 4, source: str = "", compressed: bool = False):
        self.root = Path(root)
        names = list(channel_names) if channel_names is not None else [f"channel_{i}" for i in range(num_channels)]
        meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "num_channels": num_channels,
                "channel_names": names, "dtype": dtype, "downsample": downsample,
                "compressed": bool(compressed), "source": source}
        try:
            self.meta = _validated_meta(meta, self.root / META_FILE)
        except DataError as error:
            raise ValueError(f"invalid painter cache settings: {error.reason}") from error
        meta_path = self.root / META_FILE
        self.existing_source = ""   # the producer an existing cache records ("" for a new one)
        # Created exclusively: two first paintings of one folder both found no meta.json, and the
        # second's overwrote the first's while both wrote maps, two producers' maps under one source.
        try:
            if meta_path.exists():  # a cache painted before, maybe read-only: nothing written to it here
                raise FileExistsError(meta_path)
            self._write_meta(exclusive=True)
        except FileExistsError:
            existing = read_meta(self.root)
            keys = ("num_channels", "channel_names", "dtype", "downsample")
            different = [k for k in keys if existing.get(k) != meta[k]]
            if different:
                raise DataError(f"the existing cache was written with other settings "
                                f"({', '.join(f'{k}: {existing.get(k)!r} vs {meta[k]!r}' for k in different)})",
                                path=meta_path)
            self.existing_source = str(existing.get("source", ""))

    def _write_meta(self, exclusive: bool = False) -> None:
        text = json.dumps(self.meta, indent=2).encode()
        with atomic_write(self.root / META_FILE, "wb", exclusive=exclusive) as stream:
            stream.write(text)

    def clear(self) -> int:
        """Remove every map and record this writer's source in meta.json; returns the maps removed."""
        maps = sorted((self.root / MAPS_DIR).glob("*.npz"))
        for path in maps:
            path.unlink()
        self._write_meta()
        self.existing_source = self.meta["source"]
        return len(maps)

    def path(self, scene_id: str) -> Path:
        return self.root / MAPS_DIR / f"{scene_file_name(scene_id)}.npz"

    def holds(self, scene_id: str, inputs: PainterInputs | None = None) -> bool:
        """Whether the cache has a complete map of the scene, predicted from its ``inputs`` as far
        as both the map and ``inputs`` know them (a map of other files is to be repainted)."""
        path = self.path(scene_id)
        if not path.is_file():
            return False
        if inputs is None:
            return True
        recorded = _recorded_digests(path)
        return recorded is not None and _changed_input(recorded, inputs) is None  # unreadable: paint it again

    def write(self, scene_id: str, probs: np.ndarray, inputs: PainterInputs | None = None) -> Path:
        """Store a (C, H, W) float probability map at native image resolution, predicted from the
        files of ``inputs`` (their digests are recorded so that readers can tell); returns the file."""
        scene_id = scene_file_name(scene_id)
        probs = np.asarray(probs)
        channels = self.meta["num_channels"]
        if probs.ndim != 3 or probs.shape[0] != channels or min(probs.shape) == 0:
            raise ValueError(f"scene {scene_id}: probs must be (C={channels}, H, W), got shape {probs.shape}")
        if not np.issubdtype(probs.dtype, np.floating):
            raise ValueError(f"scene {scene_id}: probs must be floating point, got {probs.dtype}")
        if not np.isfinite(probs).all():
            raise ValueError(f"scene {scene_id}: probs has {int((~np.isfinite(probs)).sum())} NaN/infinite values")
        tol = PROBABILITY_TOLERANCE
        if probs.min() < -tol or probs.max() > 1 + tol:
            raise ValueError(f"scene {scene_id}: probabilities must lie in [0, 1], "
                             f"got [{probs.min()}, {probs.max()}]")
        sums = probs.sum(0, dtype=np.float64)
        if np.abs(sums - 1).max() > tol:
            raise ValueError(f"scene {scene_id}: probabilities must sum to 1 over the {channels} channels "
                             f"(softmax output), got sums in [{sums.min():.4f}, {sums.max():.4f}]")
        image_hw = probs.shape[1:]
        small = np.clip(downsample_probabilities(probs, stored_shape(image_hw, self.meta["downsample"])), 0, 1)
        if self.meta["dtype"] == "uint8":
            stored = np.rint(small * UINT8_SCALE).astype(np.uint8)
        else:
            stored = small.astype(np.float16)
        arrays = {"probs": stored, "image_hw": np.asarray(image_hw, dtype=np.int64)}
        if inputs is not None:
            arrays.update({name: np.array(value) for name, value in inputs.digests().items()})
        save = np.savez_compressed if self.meta["compressed"] else np.savez
        path = self.path(scene_id)
        _atomic_write(path, lambda stream: save(stream, **arrays))
        return path


class PainterCache:
    """Reads a painter cache and samples it at points' native pixels.

    Args:
        root: the cache folder.
        num_channels: the channel count the configuration expects; a cache with another count
            raises DataError (None accepts the cache's).
        source: the producer the configuration's run was trained on (meta.json's ``source``); a cache
            painted since by another (``mtc-paint ... paint.overwrite=true`` into the folder) raises
            DataError (None accepts the cache's).
    """

    def __init__(self, root: str | Path, num_channels: int | None = None, source: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError("painter cache folder does not exist", path=self.root)
        self.meta = read_meta(self.root)
        if num_channels is not None and num_channels != self.meta["num_channels"]:
            raise DataError(f"painter cache has {self.meta['num_channels']} channels but the configuration "
                            f"expects {num_channels}", path=self.root / META_FILE)
        if source is not None and source != self.meta["source"]:
            raise DataError(f"painter cache was painted by {self.meta['source']!r}, but the run was trained on the "
                            f"paint of {source!r} (data.painter_source): the folder was painted again since; paint "
                            "it with the run's Painter, or add data.painter_source=null to use this paint",
                            path=self.root / META_FILE)

    @property
    def num_channels(self) -> int:
        return int(self.meta["num_channels"])

    @property
    def channel_names(self) -> list[str]:
        return list(self.meta["channel_names"])

    def path(self, scene_id: str) -> Path:
        return self.root / MAPS_DIR / f"{scene_file_name(scene_id)}.npz"

    def changed_input(self, scene_id: str, inputs: PainterInputs) -> tuple[str, str, str] | None:
        """(the file, its digest in the map, its digest now) where the scene's map was predicted from
        another file than ``inputs`` says; None where they agree or the map cannot tell (absent,
        unreadable, or recording nothing): :meth:`read_map` says what is wrong with such a map."""
        recorded = _recorded_digests(self.path(scene_id))
        return None if recorded is None else _changed_input(recorded, inputs)

    def read_map(self, scene_id: str, image_hw: tuple[int, int], inputs: PainterInputs | None = None) -> np.ndarray:
        """The stored (C, h, w) map of a scene (stored dtype), checked against the native image size
        and, where both the map and the caller know them, the digests of the scene's files."""
        scene_id = scene_file_name(scene_id)
        path = self.path(scene_id)
        if not path.is_file():
            raise DataError("painter cache has no map for this scene (run the Painter stage for it)", scene_id, path)
        corrupt = ARRAY_FILE_ERRORS
        advice = "delete it and rerun the Painter stage"
        try:
            content = np.load(path, allow_pickle=False)
        except corrupt as error:
            raise DataError(f"painter cache file is corrupt ({type(error).__name__}: {error}); {advice}",
                            scene_id, path) from error
        if not isinstance(content, np.lib.npyio.NpzFile):
            raise DataError(f"painter cache file is not an .npz archive; {advice}", scene_id, path)
        with content:
            missing = sorted({"probs", "image_hw"} - set(content.files))
            if missing:
                raise DataError(f"painter cache file lacks the array(s) {missing}; {advice}", scene_id, path)
            try:
                probs, stored_hw = content["probs"], content["image_hw"]
                stored_digests = _stored_digests(content)
            except corrupt as error:
                raise DataError(f"painter cache file is corrupt ({type(error).__name__}: {error}); {advice}",
                                scene_id, path) from error
        channels, dtype = self.num_channels, self.meta["dtype"]
        if probs.ndim != 3 or probs.shape[0] != channels:
            raise DataError(f"map has shape {probs.shape}, expected ({channels}, h, w) as meta.json says",
                            scene_id, path)
        if probs.dtype != np.dtype(dtype):
            raise DataError(f"map is {probs.dtype}, meta.json says {dtype}", scene_id, path)
        if stored_hw.shape != (2,) or tuple(int(v) for v in stored_hw) != tuple(image_hw):
            raise DataError(f"map was written for a {tuple(stored_hw.tolist())} (H, W) image but the scene's "
                            f"image is {tuple(image_hw)}", scene_id, path,
                            kind="map was written for an image of another size")
        changed = _changed_input(stored_digests, inputs)
        if changed is not None:
            subject, stored_sha1, now_sha1 = changed
            advice = ("the cache belongs to another version of the dataset; `mtc-paint <Painter checkpoint> "
                      "paint.out=<this cache>` repaints such scenes, or name the cache painted from these files")
            raise DataError(f"map was predicted from another {subject} (SHA-1 {stored_sha1[:12]}..., the scene's "
                            f"{subject} is {now_sha1[:12]}...): {advice}", scene_id, path,
                            kind=f"map was predicted from another {subject}")
        if probs.shape[1:] != stored_shape(image_hw, self.meta["downsample"]):
            raise DataError(f"map is {probs.shape[1:]} but a {tuple(image_hw)} image at downsample "
                            f"{self.meta['downsample']} gives {stored_shape(image_hw, self.meta['downsample'])}",
                            scene_id, path)
        return probs

    def sample(self, scene_id: str, pixels: np.ndarray, image_hw: tuple[int, int],
               inputs: PainterInputs | None = None) -> np.ndarray:
        """(N, 2) 0-based native pixels (u, v) of a scene with a native (H, W) image -> (N, C) float32.

        Bilinear in the stored map, dequantised to probabilities. ``inputs``: the digests of the
        scene's files, checked against the map's record (:meth:`read_map`).
        """
        scene_id = scene_file_name(scene_id)
        pixels = np.asarray(pixels, dtype=np.float64)
        if pixels.ndim != 2 or pixels.shape[1] != 2:
            raise ValueError(f"scene {scene_id}: pixels must be (N, 2) (u, v), got shape {pixels.shape}")
        if not np.isfinite(pixels).all():
            raise ValueError(f"scene {scene_id}: pixels contain NaN or infinite values")
        height, width = (int(v) for v in image_hw)
        # Column by column: numpy's axis-0 reduction of an (N, 2) array is ten times slower.
        u, v = pixels[:, 0], pixels[:, 1]
        if len(pixels) and (u.min() < -PIXEL_TOLERANCE or v.min() < -PIXEL_TOLERANCE
                            or u.max() > width - 1 + PIXEL_TOLERANCE or v.max() > height - 1 + PIXEL_TOLERANCE):
            raise ValueError(f"scene {scene_id}: pixels lie outside the {width}x{height} (WxH) image "
                             f"(u in [{u.min():.1f}, {u.max():.1f}], v in [{v.min():.1f}, {v.max():.1f}])")
        probs = self.read_map(scene_id, (height, width), inputs)
        values = bilinear_sample(probs, pixels, (height, width))
        if self.meta["dtype"] == "uint8":
            values *= np.float32(1.0 / UINT8_SCALE)
        return values


def bilinear_sample(maps: np.ndarray, pixels: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """Sample (C, h, w) maps covering an (H, W) image at (N, 2) native pixels -> (N, C) float32.

    Map coordinates follow the pixel-centre convention ``x = (u + 0.5) w / W - 0.5``; beyond the
    outermost cell centres the edge value holds (cv2's BORDER_REPLICATE). This is exactly
    ``grid_sample(align_corners=False, padding_mode="border")`` at the normalised coordinate
    ``2 (u + 0.5) / W - 1`` (3x faster than gathering the four corners in numpy).
    """
    height, width = image_hw
    grid = (np.asarray(pixels, dtype=np.float64) + 0.5) * np.array([2.0 / width, 2.0 / height]) - 1.0
    values = torch.nn.functional.grid_sample(
        torch.from_numpy(maps).float()[None], torch.from_numpy(grid.astype(np.float32)).view(1, 1, -1, 2),
        mode="bilinear", padding_mode="border", align_corners=False)  # (1, C, 1, N)
    return values[0, :, 0].T.contiguous().numpy()
