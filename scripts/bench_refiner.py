"""Benchmark of the Refiner: RoI point sampling and a training step (prints figures; asserts only equal answers).

    python scripts/bench_refiner.py [--repeats 3] [--threads 1]

1. RoI sampling, B = 2 scenes x 20,000 points, 256 RoIs x 512 points (the paper's sizes):
   :func:`mtc.models.refiner_points.sample_roi_points` (one sort of the inside pairs) against the
   dense baseline of the same run -- a random key per (scene, point), the points outside a box pushed
   back, ``topk`` of the n smallest per box -- and the containment test alone. Both draw distinct
   points when enough are inside; the check is that they take the same number of inside points.
2. A Refiner training step (forward, loss, backward) of ``conf/refiner/pointnet_small.yaml`` and of
   ``pointnet.yaml`` at the CPU recipe's sizes (B = 8, 4,096 points, 64 proposals), and the forward alone.

Figures are the minimum over the repeats (the machine is shared), the load average printed with them.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mtc.engine.build import fill_input_widths
from mtc.geometry import points_in_boxes
from mtc.models.fusion import sampling_priorities
from mtc.models.refiner_points import sample_roi_points

CONF = Path(__file__).resolve().parents[1] / "conf"


def timed(function, repeats: int) -> float:
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def random_scene(generator, batch, num_points, num_boxes, size_range=(0.3, 1.8)):
    extent, low = torch.tensor([6.0, 6.0, 2.0]), torch.tensor([-3.0, 0.0, -1.0])
    points = torch.rand(batch, num_points, 3, generator=generator) * extent + low
    centres = torch.rand(batch, num_boxes, 3, generator=generator) * extent + low
    sizes = torch.rand(batch, num_boxes, 3, generator=generator) * (size_range[1] - size_range[0]) + size_range[0]
    yaw = torch.rand(batch, num_boxes, 1, generator=generator) * 6.2 - 3.1
    return points, torch.cat([centres, sizes, yaw], -1)


def dense_topk_sampling(points, boxes, num_samples, generator):
    """Baseline: all (point, box) keys, outside ones pushed back, the n smallest per box."""
    inside = torch.stack([points_in_boxes(points[b], boxes[b]) for b in range(points.shape[0])])  # (B, N, K)
    priority = sampling_priorities(points.shape[0], points.shape[1], generator).float()[..., None]
    key = torch.where(inside, priority, priority + points.shape[1]).transpose(1, 2)  # (B, K, N)
    chosen = key.topk(num_samples, -1, largest=False).indices
    return chosen, inside.sum(1)


def bench_sampling(repeats: int) -> None:
    generator = torch.Generator().manual_seed(0)
    points, boxes = random_scene(generator, 2, 20_000, 256)
    containment = timed(lambda: [points_in_boxes(points[b], boxes[b]) for b in range(2)], repeats)
    ours = timed(lambda: sample_roi_points(points, boxes, 512, torch.Generator().manual_seed(1)), repeats)
    dense = timed(lambda: dense_topk_sampling(points, boxes, 512, torch.Generator().manual_seed(1)), repeats)
    sample = sample_roi_points(points, boxes, 512, torch.Generator().manual_seed(1))
    _, inside_counts = dense_topk_sampling(points, boxes, 512, torch.Generator().manual_seed(1))
    assert torch.equal(sample.count, inside_counts), "the two samplers disagree on the points inside the boxes"
    print(f"RoI sampling, 2 x 20000 points, 256 RoIs x 512 points ({int(inside_counts.sum())} inside pairs):")
    print(f"  sample_roi_points          {ours * 1e3:8.1f} ms   (containment test alone {containment * 1e3:.1f} ms)")
    print(f"  dense top-k baseline       {dense * 1e3:8.1f} ms   ({dense / ours:.1f}x slower)")


def refiner_from_config(name: str):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        node = OmegaConf.to_container(compose(config_name=f"refiner/{name}").refiner, resolve=True)
    node.pop("ckpt")
    fill_input_widths(OmegaConf.create({"data": {}}), "refiner", node)
    return instantiate(node)


def bench_step(name: str, repeats: int) -> None:
    generator = torch.Generator().manual_seed(0)
    batch_size, num_points, num_proposals, num_gt = 8, 4096, 64, 8
    points, gt_boxes = random_scene(generator, batch_size, num_points, num_gt, (0.4, 1.4))
    proposals = gt_boxes.repeat(1, num_proposals // num_gt, 1) + 0.1 * torch.randn(
        batch_size, num_proposals, 7, generator=generator)
    proposals[..., 3:6] = proposals[..., 3:6].abs() + 0.2
    height = points[..., 2:3] - points[..., 2:3].min()
    batch = {"points": torch.cat([points, height], -1), "proposal_boxes": proposals,
             "proposal_class_probs": torch.rand(batch_size, num_proposals, 10, generator=generator).softmax(-1),
             "proposal_objectness": torch.rand(batch_size, num_proposals, generator=generator),
             "gt_boxes": gt_boxes, "gt_labels": torch.randint(0, 10, (batch_size, num_gt), generator=generator),
             "gt_valid": torch.ones(batch_size, num_gt, dtype=torch.bool)}
    refiner = refiner_from_config(name).train()

    def step():
        outputs = {**batch, **refiner(batch)}
        refiner.compute_loss(outputs)["loss"].backward()

    def forward():
        with torch.no_grad():
            refiner(batch)

    train, infer = timed(step, repeats), timed(forward, repeats)
    print(f"Refiner {name:15s} B=8, 4096 points, 64 RoIs x {refiner.points_per_roi}: training step "
          f"{train * 1e3:7.0f} ms, forward {infer * 1e3:7.0f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch threads {args.threads}, {os.cpu_count()} CPUs, load average "
          + " ".join(f"{v:.2f}" for v in os.getloadavg()))
    bench_sampling(args.repeats)
    for name in ("pointnet_small", "pointnet"):
        bench_step(name, args.repeats)
    print("load average after: " + " ".join(f"{v:.2f}" for v in os.getloadavg()))


if __name__ == "__main__":
    main()
