"""Benchmark of the per-scene data pipeline on ONE core (prints figures; asserts nothing).

Target: a real 730x530, ~250k-point SUN RGB-D scene, read from the point cache, sampled to 20k
points, augmented and given its 2D GT mask in <= 50 ms on one core. The point cache is written
into a temporary folder (the shared data is read-only).

    python scripts/bench_data.py [--root ROOT] [--repeats 20] [--painter] [--loader-scenes 32]

Prints, per stage, the minimum and median over the repeats (a shared machine is noisy: the
minimum is the cost, the median what a busy machine gives), the end-to-end ``dataset[i]`` time,
and the DataLoader throughput with 0 and 2 workers.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from mtc.data.cache import PointCache
from mtc.data.tools import cache_dataset
from mtc.data.classes import SEG_CLASS_NAMES
from mtc.data.collate import SAMPLE_IMAGE_DEPTH, SAMPLE_IMAGE_RGB, collate_scenes
from mtc.data.dataset import EpochSampler, SUNRGBDDataset
from mtc.data.painter_cache import PainterCacheWriter, bilinear_sample
from mtc.data.sunrgbd import SUNRGBDReader, project_to_image
from mtc.data.transforms import (
    ImageResize,
    PhotometricConfig,
    PhotometricParams,
    apply_photometric,
    normalize_image,
    photometric_distortion,
)

DEFAULT_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sunrgbd_mini" / "sunrgbd_trainval"


def timed(function, repeats: int) -> list[float]:
    function()  # warm-up (imports, allocator, file cache)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return times


def row(name: str, seconds: list[float]) -> str:
    return f"  {name:<28} min {1e3 * min(seconds):7.2f} ms   median {1e3 * statistics.median(seconds):7.2f} ms"


def write_painter_cache(root: Path, reader: SUNRGBDReader, scene_ids: list[str]) -> None:
    """Softmax maps of smooth random logits: the size and value range of a real Painter's output."""
    writer = PainterCacheWriter(root, len(SEG_CLASS_NAMES), SEG_CLASS_NAMES, source="bench: random logits")
    rng = np.random.default_rng(0)
    for scene_id in scene_ids:
        height, width = reader.read_image(scene_id).shape[:2]
        logits = cv2.resize(rng.normal(size=(height // 32, width // 32, 4)).astype(np.float32), (width, height))
        logits = np.concatenate([logits, -logits, logits[..., :3] * 0.5], axis=2).transpose(2, 0, 1)
        probs = np.exp(logits - logits.max(0))
        writer.write(scene_id, probs / probs.sum(0))


def bench_stages(dataset: SUNRGBDDataset, reader: SUNRGBDReader, repeats: int) -> None:
    scene_id = dataset.scene_ids[0]
    print(f"\nPer-scene stages, scene {scene_id}, {dataset.num_points} points, one core:")
    reader_rows = {
        "read image (jpeg)": lambda: reader.read_image(scene_id),
        "read points (.npy cache)": lambda: reader.read_points(scene_id),
        "read calib + labels": lambda: (reader.read_calib(scene_id), reader.read_labels(scene_id)),
    }
    image, points, calib = reader.read_image(scene_id), reader.read_points(scene_id), reader.read_calib(scene_id)
    reader_rows["projection (all points)"] = lambda: project_to_image(points, calib, *image.shape[:2])
    for name, function in reader_rows.items():
        print(row(name, timed(function, repeats)))

    stage_times: dict[str, list[float]] = defaultdict(list)
    totals = []
    for epoch in range(repeats + 1):
        timings: dict[str, float] = {}
        start = time.perf_counter()
        dataset.prepare(0, epoch, timings)
        if epoch:  # the first is the warm-up
            totals.append(time.perf_counter() - start)
            for name, seconds in timings.items():
                stage_times[name].append(seconds)
    for name, seconds in stage_times.items():
        print(row(f"{name}{' (the rows above)' if name == 'read scene' else ''}", seconds))

    samples = [dataset.prepare(0, epoch).sample for epoch in range(8)]
    collate = [t / len(samples) for t in timed(lambda: collate_scenes(samples), repeats)]
    print(row("collate (per scene, B=8)", collate))
    best = sum(min(v) for v in stage_times.values()) + min(collate)
    print(row("TOTAL dataset[i] (measured)", totals))
    print(f"  {'sum of stage minima + collate':<28}     {1e3 * best:7.2f} ms   (target <= 50 ms)")

    print("\nImage augmentation split (resize to 600 short side, photometric, normalisation):")
    resize = ImageResize.to_short_side(image.shape[:2], 600)
    resized = resize.apply_image(image)
    depth = np.zeros(image.shape[:2], np.float32)
    rng = np.random.default_rng(0)
    config = PhotometricConfig()
    for name, function in {
        "resize RGB (bilinear)": lambda: resize.apply_image(image),
        "resize mask + depth (nearest)": lambda: (resize.apply_nearest(depth), resize.apply_nearest(depth)),
        "photometric (random flags)": lambda: photometric_distortion(resized, rng, config),
        "normalise (4 channels)": lambda: normalize_image(resized, resize.apply_nearest(depth)),
    }.items():
        print(row(name, timed(function, repeats)))


def bench_baselines(dataset: SUNRGBDDataset, repeats: int) -> None:
    """The measured reasons for three choices, each against the plain way in the same run."""
    print("\nChoices against their plain baselines (same run, same inputs):")
    samples = [dataset.prepare(i % len(dataset), i).sample for i in range(8)]
    rgb = samples[0][SAMPLE_IMAGE_RGB].numpy()

    def float_image_then_copy():  # normalise per scene into a float image, copy into the padded batch
        images = [normalize_image(s[SAMPLE_IMAGE_RGB].numpy(), s[SAMPLE_IMAGE_DEPTH].numpy(), 1.0) for s in samples]
        height = max(i.shape[1] for i in images)
        width = max(i.shape[2] for i in images)
        out = torch.zeros(len(images), 4, height, width)
        for k, image in enumerate(images):
            out[k, :, :image.shape[1], :image.shape[2]] = torch.from_numpy(image)

    compare("image: normalise into the batch", lambda: collate_scenes(samples),
            "float image + copy", float_image_then_copy, repeats, per=len(samples))

    params = PhotometricParams(brightness=10.0, contrast=1.2, contrast_first=False, saturation=0.8, hue=5)

    def mmseg_float_steps():  # whole-image float arithmetic and two HSV round trips, as mmseg
        def convert(img, alpha=1.0, beta=0.0):
            return np.clip(img.astype(np.float32) * alpha + beta, 0, 255).astype(np.uint8)
        img = convert(rgb, beta=params.brightness)
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        hsv[:, :, 1] = convert(hsv[:, :, 1], alpha=params.saturation)
        hsv = cv2.cvtColor(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), cv2.COLOR_RGB2HSV)
        hsv[:, :, 0] = (hsv[:, :, 0].astype(int) + params.hue) % 180
        convert(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), alpha=params.contrast)

    compare("photometric: lookup tables", lambda: apply_photometric(rgb, params),
            "mmseg float steps", mmseg_float_steps, repeats)

    rng = np.random.default_rng(0)
    maps = rng.integers(0, 256, (11, 133, 183)).astype(np.uint8)
    pixels = np.stack([rng.uniform(0, 729, 20000), rng.uniform(0, 529, 20000)], 1)

    def numpy_corners():  # gather the four corners per point
        x = np.clip((pixels[:, 0] + 0.5) * 183 / 730 - 0.5, 0, 182)
        y = np.clip((pixels[:, 1] + 0.5) * 133 / 530 - 0.5, 0, 132)
        x0, y0 = np.minimum(x.astype(int), 181), np.minimum(y.astype(int), 131)
        fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
        flat = maps.reshape(11, -1)
        corner = lambda dy, dx: flat[:, (y0 + dy) * 183 + x0 + dx].astype(np.float32)  # noqa: E731
        top = corner(0, 0) * (1 - fx) + corner(0, 1) * fx
        bottom = corner(1, 0) * (1 - fx) + corner(1, 1) * fx
        return (top * (1 - fy) + bottom * fy).T

    compare("painting: grid_sample 20k x 11", lambda: bilinear_sample(maps, pixels, (530, 730)),
            "numpy corner gather", numpy_corners, repeats)


def compare(name: str, chosen, baseline_name: str, baseline, repeats: int, per: int = 1) -> None:
    # Interleaved, so a busy machine slows both alike.
    times = {"chosen": [], "baseline": []}
    chosen(), baseline()
    for _ in range(repeats):
        for key, function in (("chosen", chosen), ("baseline", baseline)):
            start = time.perf_counter()
            function()
            times[key].append((time.perf_counter() - start) / per)
    best, base = min(times["chosen"]), min(times["baseline"])
    print(f"  {name:<34} {1e3 * best:7.2f} ms  vs {baseline_name:<20} {1e3 * base:7.2f} ms   x{base / best:4.1f}")


def bench_loader(dataset: SUNRGBDDataset, batch_size: int) -> None:
    print(f"\nDataLoader throughput ({len(dataset)} scenes a pass, batch {batch_size}, collate in the workers):")
    for workers in (0, 2):
        loader = DataLoader(dataset, batch_size=batch_size, num_workers=workers, collate_fn=collate_scenes,
                            sampler=EpochSampler(len(dataset), seed=0), persistent_workers=workers > 0)
        for _ in loader:  # warm-up pass (worker start-up)
            pass
        start = time.perf_counter()
        count = sum(len(batch["scene_id"]) for batch in loader)
        seconds = time.perf_counter() - start
        print(f"  {workers} workers: {count / seconds:6.1f} scenes/s  ({1e3 * seconds / count:6.1f} ms a scene)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--num-points", type=int, default=20000)
    parser.add_argument("--painter", action="store_true", help="also paint the points (11-channel cache)")
    parser.add_argument("--loader-scenes", type=int, default=32, help="scenes per DataLoader pass")
    args = parser.parse_args()

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        source = SUNRGBDReader(args.root, use_cache=False)
        scene_ids = source.scene_ids("train") + source.scene_ids("val")
        cache = PointCache(scratch / "points")
        for scene_id in scene_ids:
            cache.save(scene_id, source.read_points(scene_id), source.depth_path(scene_id))
        reader = SUNRGBDReader(args.root, cache_dir=scratch / "points")
        painter_dir = None
        if args.painter:
            painter_dir = scratch / "painter"
            write_painter_cache(painter_dir, reader, scene_ids)
        dataset = SUNRGBDDataset(args.root, scene_ids=scene_ids, num_points=args.num_points, train=True,
                                 point_cache_dir=scratch / "points", painter_cache_dir=painter_dir)
        print(f"torch threads {torch.get_num_threads()}, cv2 threads {cv2.getNumThreads()}, "
              f"scene {dataset.scene_ids[0]}: {len(reader.read_points(dataset.scene_ids[0]))} points")
        print("\n== points cached, 2D GT mask and depth image computed per sample (baseline)")
        bench_stages(dataset, reader, args.repeats)
        # The full scene cache of `mtc-data cache`: points plus each scene's 2D GT mask and depth image.
        full = scratch / "full"
        cache_dataset(args.root, cache_dir=full, workers=1)
        full_reader = SUNRGBDReader(args.root, cache_dir=full)
        cached = SUNRGBDDataset(args.root, scene_ids=scene_ids, num_points=args.num_points, train=True,
                                point_cache_dir=full, painter_cache_dir=painter_dir)
        print("\n== the full scene cache (mtc-data cache): points + 2D maps")
        bench_stages(cached, full_reader, args.repeats)
        bench_baselines(dataset, args.repeats)
        repeated = [scene_ids[i % len(scene_ids)] for i in range(args.loader_scenes)]
        loader_dataset = SUNRGBDDataset(args.root, scene_ids=repeated, num_points=args.num_points, train=True,
                                        point_cache_dir=full, painter_cache_dir=painter_dir)
        bench_loader(loader_dataset, batch_size=8)


if __name__ == "__main__":
    main()
