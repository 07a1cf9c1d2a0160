"""Benchmark of the 3D-to-2D fusion map and the DeepLabV3+ forward (prints figures; asserts only equal answers).

Target (2-core CPU, torch.set_num_threads(2)): the fusion map of one scene -- 256 proposals x up to 512
points each, 20,000 points, 730 x 530 image -- in <= 100 ms. Measured side by side with a baseline
in this one run: the same rules written with a Python loop over the proposals (what a direct
implementation does), which must give the identical map.

    python scripts/bench_fusion.py [--root ROOT] [--scene 000001] [--repeats 10] [--threads 2]
                                   [--deeplab-repeats 2] [--no-deeplab]

Scene: a real SUN RGB-D scene read by SUNRGBDReader, 20,000 of its points drawn without
replacement, their exact pixels from its calibration. Proposals: 128 jittered copies of the GT
boxes (centre +- 0.1 m, sizes x U(0.8, 1.2), yaw +- 0.2 rad) and 128 random boxes centred on random
points with class mean sizes x U(0.5, 1.5) and random yaw; random class distributions and
confidences. The selection is also timed with ``sampling="contained"``, the other reading of
the paper's sampling, and the pixels each writes printed. Figures are the minimum over the repeats (the machine is shared and noisy), the
median beside it; the load average is printed with them. The GPU is timed when there is one
(CUDA-synchronised), else said to be absent. Also times DeepLabV3+ R18 (output stride 8, eval,
no grad) on a 4 x 17 x 530 x 730 input, for reference.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from mtc.data.classes import MEAN_SIZES, NUM_CLASSES
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.geometry import geometric_features, points_in_boxes
from mtc.models.deeplab import build_deeplabv3plus
from mtc.models.fusion import fusion_channels, fusion_feature_map, sampling_priorities, select_fusion_points

DEFAULT_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sunrgbd_mini" / "sunrgbd_trainval"
NUM_POINTS, NUM_PROPOSALS, POINTS_PER_PROPOSAL = 20_000, 256, 512


def make_inputs(root: Path, scene_id: str, seed: int = 0) -> dict:
    scene = SUNRGBDReader(root).read_scene(scene_id)
    rng = np.random.default_rng(seed)
    xyz = scene.points[rng.choice(len(scene.points), NUM_POINTS, replace=False), :3].astype(np.float32)
    uv, _ = scene.calib.depth_to_pixel(xyz)
    half = NUM_PROPOSALS // 2
    jittered = np.repeat(scene.boxes, -(-half // len(scene.boxes)), 0)[:half].astype(np.float64)
    jittered[:, :3] += rng.uniform(-0.1, 0.1, (half, 3))
    jittered[:, 3:6] *= rng.uniform(0.8, 1.2, (half, 3))
    jittered[:, 6] += rng.uniform(-0.2, 0.2, half)
    sizes = MEAN_SIZES[rng.integers(0, NUM_CLASSES, half)] * rng.uniform(0.5, 1.5, (half, 3))
    random_boxes = np.concatenate([xyz[rng.choice(NUM_POINTS, half)], sizes, rng.uniform(-np.pi, np.pi, (half, 1))], 1)
    boxes = np.concatenate([jittered, random_boxes]).astype(np.float32)
    logits = rng.normal(size=(NUM_PROPOSALS, NUM_CLASSES))
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    return {
        "points_xyz": torch.from_numpy(xyz)[None],
        "point_pixels": torch.from_numpy(uv.astype(np.float32))[None],
        "point_valid": None,
        "proposal_boxes": torch.from_numpy(boxes)[None],
        "proposal_class_probs": torch.from_numpy(probs.astype(np.float32))[None],
        "proposal_confidence": torch.from_numpy(rng.uniform(size=NUM_PROPOSALS).astype(np.float32))[None],
        "image_hw": (scene.height, scene.width),
    }


def loop_baseline(points_xyz, point_pixels, point_valid, proposal_boxes, proposal_class_probs, proposal_confidence,
                  image_hw, points_per_proposal, generator) -> torch.Tensor:
    """The same rules with a Python loop over the proposals of each scene, in confidence order."""
    height, width = image_hw
    batch, num_points = points_xyz.shape[:2]
    num_classes = proposal_class_probs.shape[-1]
    priorities = sampling_priorities(batch, num_points, generator)
    out = torch.zeros(batch, fusion_channels(num_classes), height, width)
    for b in range(batch):
        uv = torch.round(point_pixels[b]).long()
        free = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        painted = torch.zeros(height, width, dtype=torch.bool)
        for k in torch.sort(proposal_confidence[b], descending=True, stable=True).indices.tolist():
            members = (points_in_boxes(points_xyz[b], proposal_boxes[b, k:k + 1])[:, 0] & free).nonzero()[:, 0]
            free[members] = False  # assigned to this, the highest-confidence proposal containing them
            members = members[torch.argsort(priorities[b, members])][:points_per_proposal]
            u, v = uv[members, 0], uv[members, 1]
            # The first of the drawn points on a pixel wins it (points are in priority order).
            flat = v * width + u
            first = torch.ones_like(flat, dtype=torch.bool)
            sorted_flat, by_flat = torch.sort(flat, stable=True)
            first[by_flat[1:][sorted_flat[1:] == sorted_flat[:-1]]] = False
            keep = first & ~painted[v, u]
            members, u, v = members[keep], u[keep], v[keep]
            painted[v, u] = True
            features = geometric_features(points_xyz[b, members][:, None, :3], proposal_boxes[b, k])[:, 0]
            out[b, :num_classes, v, u] = proposal_class_probs[b, k][:, None]
            out[b, num_classes:, v, u] = features.T
    return out


def timed(fn, repeats: int, synchronize=None) -> tuple[float, float]:
    fn()  # warm-up (numba compile / cache load, allocator)
    times = []
    for _ in range(repeats):
        if synchronize:
            synchronize()
        start = time.perf_counter()
        fn()
        if synchronize:
            synchronize()
        times.append(time.perf_counter() - start)
    return min(times) * 1e3, statistics.median(times) * 1e3


def report(name: str, figures: tuple[float, float], baseline: tuple[float, float] | None = None) -> None:
    ratio = f"   ({baseline[0] / figures[0]:.1f}x faster than the loop baseline)" if baseline else ""
    print(f"  {name:<44} min {figures[0]:8.1f} ms   median {figures[1]:8.1f} ms{ratio}")


def bench_fusion(inputs: dict, repeats: int, device: str) -> None:
    on_device = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in inputs.items()}
    sync = torch.cuda.synchronize if device == "cuda" else None

    def fuse():
        return fusion_feature_map(**on_device, points_per_proposal=POINTS_PER_PROPOSAL,
                                  generator=torch.Generator().manual_seed(0))

    selection_args = {k: v for k, v in on_device.items() if k != "proposal_class_probs"}
    if device == "cpu":
        got = fuse()
        expected = loop_baseline(**inputs, points_per_proposal=POINTS_PER_PROPOSAL,
                                 generator=torch.Generator().manual_seed(0))
        if not torch.equal(got, expected):
            raise AssertionError("fusion_feature_map and the loop baseline disagree")
        written = int((got[0].abs().sum(0) > 0).sum())
        print(f"  map {tuple(got.shape)}: {written} pixels written, identical to the loop baseline")
        baseline = timed(lambda: loop_baseline(**inputs, points_per_proposal=POINTS_PER_PROPOSAL,
                                               generator=torch.Generator().manual_seed(0)), max(1, repeats // 3))
        report("loop baseline (Python loop over proposals)", baseline)
    else:
        baseline = None
    report("points_in_boxes alone (mtc.geometry)", timed(
        lambda: [points_in_boxes(p, b) for p, b in zip(on_device["points_xyz"], on_device["proposal_boxes"])],
        repeats, sync))
    report("select_fusion_points (no autograd)", timed(
        lambda: select_fusion_points(**selection_args, points_per_proposal=POINTS_PER_PROPOSAL,
                                     generator=torch.Generator().manual_seed(0)), repeats, sync))
    report("fusion_feature_map", timed(fuse, repeats, sync), baseline)
    # The other reading of the paper's sampling (mtc.models.fusion, rule 2): every proposal draws
    # among all the points it contains, so overlapping proposals write more pixels.
    contained = lambda: select_fusion_points(**selection_args, points_per_proposal=POINTS_PER_PROPOSAL,  # noqa: E731
                                             generator=torch.Generator().manual_seed(0), sampling="contained")
    report("select_fusion_points, sampling=contained", timed(contained, repeats, sync))
    assigned = select_fusion_points(**selection_args, points_per_proposal=POINTS_PER_PROPOSAL,
                                    generator=torch.Generator().manual_seed(0))
    print(f"  pixels written: {len(assigned.pixel)} (assigned), {len(contained().pixel)} (contained)")
    grad_inputs = dict(on_device, proposal_boxes=on_device["proposal_boxes"].clone().requires_grad_(),
                       proposal_class_probs=on_device["proposal_class_probs"].clone().requires_grad_())

    def fuse_backward():
        fusion_feature_map(**grad_inputs, points_per_proposal=POINTS_PER_PROPOSAL,
                           generator=torch.Generator().manual_seed(0)).sum().backward()

    report("fusion_feature_map + backward", timed(fuse_backward, repeats, sync))


def bench_deeplab(repeats: int, channels: int) -> None:
    network = build_deeplabv3plus(depth=18, in_channels=channels).eval()
    image = torch.randn(4, channels, 530, 730)
    with torch.no_grad():
        report(f"DeepLabV3+ R18 OS8 forward, 4x{channels}x530x730", timed(lambda: network(image), repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    parser.add_argument("--scene", default="000001")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--deeplab-repeats", type=int, default=2)
    parser.add_argument("--no-deeplab", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    inputs = make_inputs(args.root, args.scene)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"scene {args.scene}: {NUM_POINTS} points, {NUM_PROPOSALS} proposals x <= {POINTS_PER_PROPOSAL} points, "
          f"image {inputs['image_hw'][1]}x{inputs['image_hw'][0]}; torch threads {args.threads}, "
          f"{os.cpu_count()} CPUs, load average {load}")
    print("CPU:")
    bench_fusion(inputs, args.repeats, "cpu")
    if torch.cuda.is_available():
        print(f"GPU ({torch.cuda.get_device_name()}):")
        bench_fusion(inputs, args.repeats, "cuda")
    else:
        print("GPU: none on this machine (torch.cuda.is_available() is False): no GPU figures")
    if not args.no_deeplab:
        print("CPU, for reference:")
        bench_deeplab(args.deeplab_repeats, 17)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
