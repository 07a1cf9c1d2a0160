"""3D-to-2D fusion (paper §3.3, Eq. 1): the proposals painted into an image-sized feature map.

For every proposal, up to ``n`` scene points inside it are drawn; each drawn point carries
``f_i = [s_i, g_i]`` -- the proposal's class distribution ``s_i`` (C) and the point's 9-d canonical
geometric feature ``g_i`` (:func:`mtc.geometry.geometric_features`) -- to the pixel it was measured
at. The result, ``(B, C + 9, H, W)``, is zero where no drawn point lands; concatenated with the
RGB-D image it is the 2D network's ``C + 13``-channel input.

The rules, in order (all deterministic given the sampling generator)
--------------------------------------------------------------------
1. **Usable points**: valid (``point_valid``; a valid point with a non-finite coordinate or pixel
   is an error) and landing on the image once their exact pixel ``(u, v)`` (``point_pixels``,
   0-based) is rounded to the nearest pixel -- ``torch.round``, half to even like the reader's
   ``np.rint`` -- with ``0 <= u < W``, ``0 <= v < H``. Points off the image are dropped *before*
   sampling so that they never use up a proposal's budget of ``n``.
2. **Which points are drawn** -- two readings of the paper's two sentences ("we randomly sample a
   set of points contained within the box"; "we resolve this conflict by assigning each point to
   the highest confidence proposal it is in"), chosen by ``sampling``. Either way each usable point
   is *assigned* to the highest-confidence proposal that contains it (faces included,
   :func:`mtc.geometry.points_in_boxes`; equal confidences: the lower proposal index wins), and a
   drawn point carries the features of that proposal, so the assignment rule holds for every point
   in the map.

   - ``"assigned"`` (the default) -- assign, then sample: up to ``n`` points are drawn per proposal
     among the points *assigned* to it. A proposal keeps ``n`` points of its own even where better
     ones overlap it, and a map holds at most ``n`` points per proposal.
   - ``"contained"`` -- sample, then assign: every proposal draws up to ``n`` of *all* the usable
     points it contains, and each point drawn by any proposal is written with its assigned
     proposal's features. VoteNet's raw proposals overlap in clusters of tens, so the drawn points
     pile up: an object covered by many proposals is painted far more densely than ``n`` points.

   Which one the authors ran is not known. ``"assigned"`` is the default because every recorded
   result uses it; on the main job the two differ by less than the training seed moves them
   (docs/results.md).
3. **Sampling**: each scene draws one random permutation of its points from ``generator``
   (:func:`sampling_priorities`), its *priorities*. ``"assigned"``: a proposal takes the ``n`` of its
   assigned points of lowest priority value (all of them when it has fewer). ``"contained"``: the
   scene then draws one random permutation of its (point, proposal) containment pairs, and each
   proposal takes the ``n`` of its points first in it -- its own draw, independent of those of the
   proposals overlapping it (with one shared order, overlapping proposals would draw the same points).
4. **Pixel conflicts**: where drawn points share a pixel, the point of the higher-confidence
   (assigned) proposal wins, and within one proposal the point of lower priority value -- i.e. the
   first point in the order (confidence rank, priority).

Gradients flow to ``proposal_class_probs`` (through ``s_i``) and ``proposal_boxes`` (through
``g_i``); which points are drawn and where they land is a non-differentiable selection, computed
without autograd by :func:`select_fusion_points`.

All of it is vectorised torch over the batch and runs on whichever device the inputs are on; the
containment test runs scene by scene, on CPU as :func:`mtc.geometry.first_containing_box`'s compiled
loop (which stops at a point's first proposal) with the scenes in parallel.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from ..checks import is_whole_number
from ..geometry import BOX_DIM, GEOMETRIC_FEATURE_DIM, first_containing_box, geometric_features, points_in_boxes

FUSION_MODES = ("fuse", "zeros", "drop")
FUSION_SAMPLINGS = ("assigned", "contained")  # rule 2 of the module doc
DEFAULT_POINTS_PER_PROPOSAL = 512


class FusionSelection(NamedTuple):
    """The drawn points that write a pixel: one entry each, sorted by (scene, confidence rank, priority).

    ``batch``, ``point``, ``proposal`` index the inputs; ``pixel`` is the flat pixel ``v * W + u``.
    Pixels are unique within a scene.
    """

    batch: torch.Tensor
    point: torch.Tensor
    proposal: torch.Tensor
    pixel: torch.Tensor


def fusion_channels(num_classes: int) -> int:
    """Channels of the fusion map: C class probabilities + the 9 geometric features."""
    return num_classes + GEOMETRIC_FEATURE_DIM


def sampling_priorities(batch_size: int, num_points: int, generator: torch.Generator | None = None,
                        device: torch.device | str | None = None) -> torch.Tensor:
    """(B, N) int64: one random permutation of 0..N-1 per scene, drawn in scene order from ``generator``.

    Lower value = drawn first. Drawn on the generator's device and moved to ``device``, so a CPU
    generator reproduces the same draws for inputs on any device.
    """
    source = generator.device if generator is not None else device
    perms = [torch.randperm(num_points, generator=generator, device=source) for _ in range(batch_size)]
    if not perms:
        return torch.empty(0, num_points, dtype=torch.int64, device=device)
    return torch.stack(perms).to(device)


def _check_inputs(points_xyz, point_pixels, point_valid, proposal_boxes, proposal_class_probs,
                  proposal_confidence, image_hw, points_per_proposal, sampling="assigned") -> tuple[int, int]:
    def fail(message: str):
        raise ValueError(f"fusion_feature_map: {message}")

    if points_xyz.dim() != 3 or points_xyz.shape[-1] < 3:
        fail(f"points_xyz must be (B, N, 3+), got shape {tuple(points_xyz.shape)}")
    batch, num_points = points_xyz.shape[:2]
    if tuple(point_pixels.shape) != (batch, num_points, 2):
        fail(f"point_pixels must be (B, N, 2) = ({batch}, {num_points}, 2), got shape {tuple(point_pixels.shape)}")
    if point_valid is not None and (tuple(point_valid.shape) != (batch, num_points) or point_valid.dtype != torch.bool):
        fail(f"point_valid must be a bool (B, N) = ({batch}, {num_points}) tensor or None, got "
             f"{point_valid.dtype} of shape {tuple(point_valid.shape)}")
    if proposal_boxes.dim() != 3 or proposal_boxes.shape[0] != batch or proposal_boxes.shape[-1] != BOX_DIM:
        fail(f"proposal_boxes must be (B, K, 7) with B = {batch}, got shape {tuple(proposal_boxes.shape)}")
    num_proposals = proposal_boxes.shape[1]
    if (proposal_class_probs.dim() != 3 or tuple(proposal_class_probs.shape[:2]) != (batch, num_proposals)
            or proposal_class_probs.shape[-1] < 1):
        fail(f"proposal_class_probs must be (B, K, C) = ({batch}, {num_proposals}, C), got shape "
             f"{tuple(proposal_class_probs.shape)}")
    if tuple(proposal_confidence.shape) != (batch, num_proposals):
        fail(f"proposal_confidence must be (B, K) = ({batch}, {num_proposals}), got shape "
             f"{tuple(proposal_confidence.shape)}")
    if len(image_hw) != 2 or not all(is_whole_number(s, 1) for s in image_hw):
        fail(f"image_hw must be two positive integers (H, W), got {image_hw!r}")
    if not is_whole_number(points_per_proposal, 1):
        fail(f"points_per_proposal must be a positive integer, got {points_per_proposal!r}")
    if sampling not in FUSION_SAMPLINGS:
        fail(f"sampling must be one of {FUSION_SAMPLINGS}, got {sampling!r}")
    for name, tensor in (("proposal_boxes", proposal_boxes), ("proposal_class_probs", proposal_class_probs),
                         ("proposal_confidence", proposal_confidence)):
        if not torch.isfinite(tensor).all():
            fail(f"{name} holds NaN or infinite values")
    for name, tensor in (("points_xyz", points_xyz[..., :3]), ("point_pixels", point_pixels)):
        finite = torch.isfinite(tensor).all(-1)
        if point_valid is not None:
            finite |= ~point_valid
        if not finite.all():
            fail(f"{name} holds NaN or infinite values for {int((~finite).sum())} valid points "
                 "(mark padding points invalid with point_valid)")
    return int(image_hw[0]), int(image_hw[1])


@torch.no_grad()
def select_fusion_points(points_xyz: torch.Tensor, point_pixels: torch.Tensor, point_valid: torch.Tensor | None,
                         proposal_boxes: torch.Tensor, proposal_confidence: torch.Tensor, image_hw: Sequence[int],
                         points_per_proposal: int = DEFAULT_POINTS_PER_PROPOSAL,
                         generator: torch.Generator | None = None, sampling: str = "assigned") -> FusionSelection:
    """Rules 1-4 of the module doc: which point writes which pixel, for which proposal (no autograd).

    Shapes as :func:`fusion_feature_map`. Inputs are assumed checked by it.
    """
    height, width = image_hw
    batch, num_points = points_xyz.shape[:2]
    num_proposals = proposal_boxes.shape[1]
    device = points_xyz.device
    priority = sampling_priorities(batch, num_points, generator, device)
    empty = torch.empty(0, dtype=torch.int64, device=device)
    if batch == 0 or num_proposals == 0 or num_points == 0:
        return FusionSelection(empty, empty, empty, empty)

    # Proposals of each scene in preference order (confidence descending, ties by index): column r
    # of the containment matrix is the proposal of rank r, so the first True of a row is the
    # highest-confidence proposal containing that point.
    order = torch.sort(proposal_confidence, dim=1, descending=True, stable=True).indices  # (B, K)
    ranked_boxes = torch.gather(proposal_boxes, 1, order[..., None].expand(-1, -1, BOX_DIM))
    contained, rank = _best_ranked_boxes(points_xyz[..., :3], ranked_boxes)  # (B, N): in one, rank of the best

    pixel_uv = torch.round(point_pixels) if point_pixels.is_floating_point() else point_pixels
    u, v = pixel_uv[..., 0], pixel_uv[..., 1]
    usable = contained & (u >= 0) & (u < width) & (v >= 0) & (v < height)  # NaN compares False
    if point_valid is not None:
        usable &= point_valid
    if sampling == "contained":  # rule 2: the points that some proposal draws among all it contains
        usable = _drawn_by_some_proposal(points_xyz[..., :3], usable, proposal_boxes, points_per_proposal, generator)
    scene, point = usable.nonzero(as_tuple=True)
    group = scene * num_proposals + rank[scene, point]  # (scene, proposal rank): the preference order
    # Priorities are a permutation per scene, so the keys are unique and the order total.
    key = group * num_points + priority[scene, point]
    by_key = torch.argsort(key)
    scene, point, group = scene[by_key], point[by_key], group[by_key]

    if sampling == "assigned":  # rule 3: keep the first n of every (scene, proposal) group
        drawn = _first_of_each_group(group, batch * num_proposals, points_per_proposal)
        scene, point, group = scene[drawn], point[drawn], group[drawn]

    # Rule 4: the first drawn point (in the preference order) on a pixel wins it.
    pixel = (v[scene, point] * width + u[scene, point]).long()
    global_pixel = scene * (height * width) + pixel
    sorted_pixel, by_pixel = torch.sort(global_pixel, stable=True)
    first = torch.ones_like(sorted_pixel, dtype=torch.bool)
    first[1:] = sorted_pixel[1:] != sorted_pixel[:-1]
    winners = torch.zeros_like(first)
    winners[by_pixel[first]] = True  # a mask, so that the winners stay in the preference order
    scene, point, group, pixel = scene[winners], point[winners], group[winners], pixel[winners]
    proposal = order[scene, group - scene * num_proposals]
    return FusionSelection(scene, point, proposal, pixel)


def _best_ranked_boxes(xyz: torch.Tensor, ranked_boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N) bool: the point is in a proposal; (B, N) int64: the rank of the first (best) one.
    Scene by scene (:func:`mtc.geometry.first_containing_box`'s compiled loop on CPU, in parallel on
    the ops thread pool: it releases the GIL)."""
    from ..ops.sampling import run_tasks

    batch = xyz.shape[0]
    per_scene: list = [None] * batch

    # Each task returns new tensors and the caller stacks them: the pool's threads do not inherit
    # torch's inference mode, so writing into a tensor made under it (validation) would be refused.
    def scene(b: int) -> None:
        per_scene[b] = first_containing_box(xyz[b], ranked_boxes[b])

    tasks = [functools.partial(scene, b) for b in range(batch)]
    if xyz.device.type == "cpu":
        run_tasks(tasks)
    else:
        for task in tasks:
            task()
    contained = torch.stack([in_any for in_any, _ in per_scene]).to(xyz.device)
    rank = torch.stack([first for _, first in per_scene]).to(xyz.device)
    return contained, rank


def _first_of_each_group(group: torch.Tensor, num_groups: int, limit: int) -> torch.Tensor:
    """Mask of the first ``limit`` entries of every group, for ``group`` ids sorted ascending."""
    counts = torch.bincount(group, minlength=num_groups)
    within = torch.arange(len(group), device=group.device) - (torch.cumsum(counts, 0) - counts)[group]
    return within < limit


def _drawn_by_some_proposal(xyz: torch.Tensor, usable: torch.Tensor, boxes: torch.Tensor, points_per_proposal: int,
                            generator: torch.Generator | None) -> torch.Tensor:
    """(B, N) bool: the usable points that some proposal draws when each draws up to
    ``points_per_proposal`` of all the usable points it contains, at random and independently of
    the other proposals (rules 2-3, ``"contained"``). One random permutation of a scene's
    (point, proposal) containment pairs from ``generator``, scene by scene."""
    drawn = torch.zeros_like(usable)
    for b in range(xyz.shape[0]):
        candidates = usable[b].nonzero()[:, 0]
        point, proposal = points_in_boxes(xyz[b, candidates], boxes[b]).nonzero(as_tuple=True)
        point, proposal = point.to(xyz.device), proposal.to(xyz.device)
        source = generator.device if generator is not None else xyz.device
        key = torch.randperm(len(point), generator=generator, device=source).to(xyz.device)
        by_key = torch.argsort(proposal * len(point) + key)  # per proposal, its pairs in random order
        point, proposal = point[by_key], proposal[by_key]
        drawn[b, candidates[point[_first_of_each_group(proposal, boxes.shape[1], points_per_proposal)]]] = True
    return drawn


def fusion_feature_map(points_xyz: torch.Tensor, point_pixels: torch.Tensor, point_valid: torch.Tensor | None,
                       proposal_boxes: torch.Tensor, proposal_class_probs: torch.Tensor,
                       proposal_confidence: torch.Tensor, image_hw: Sequence[int],
                       points_per_proposal: int = DEFAULT_POINTS_PER_PROPOSAL,
                       generator: torch.Generator | None = None, sampling: str = "assigned") -> torch.Tensor:
    """The 3D-to-2D fusion map ``F^{3D-to-2D}`` of Eq. 1.

    Args:
        points_xyz: (B, N, 3+) upright-depth points (extra channels ignored).
        point_pixels: (B, N, 2) each point's exact 0-based pixel (u, v) in the (padded) image.
        point_valid: (B, N) bool, False for padding points (their values may be anything), or None.
        proposal_boxes: (B, K, 7) proposals in the box convention of :mod:`mtc.geometry.boxes`.
        proposal_class_probs: (B, K, C) class distributions ``s``.
        proposal_confidence: (B, K) the confidence that resolves overlaps (e.g. objectness).
        image_hw: (H, W) of the map.
        points_per_proposal: ``n``, the most points drawn per proposal.
        generator: the random source of the sampling (None: torch's global one).
        sampling: which points are drawn, ``"assigned"`` or ``"contained"`` (rule 2 of the module doc).

    Returns (B, C + 9, H, W) in the dtype of the probabilities / boxes: channels ``[s (C), g (9)]``
    with ``g`` in :func:`mtc.geometry.geometric_features`' order, zero where no drawn point lands.
    Differentiable with respect to ``proposal_class_probs`` and ``proposal_boxes``.
    """
    height, width = _check_inputs(points_xyz, point_pixels, point_valid, proposal_boxes, proposal_class_probs,
                                  proposal_confidence, image_hw, points_per_proposal, sampling)
    selection = select_fusion_points(points_xyz, point_pixels, point_valid, proposal_boxes, proposal_confidence,
                                     (height, width), points_per_proposal, generator, sampling)
    batch, num_classes = points_xyz.shape[0], proposal_class_probs.shape[-1]
    dtype = torch.promote_types(proposal_class_probs.dtype, proposal_boxes.dtype)
    # index_select, not proposal_class_probs[batch, proposal]: thousands of pixels read one proposal,
    # and the CPU backward of advanced indexing sums their gradients with float atomics from every
    # thread (>= 32768 values), in an order that changes from run to run. index_select's backward
    # (index_add_) adds them in a fixed order, and is ~3x faster here.
    flat_proposal = selection.batch * proposal_boxes.shape[1] + selection.proposal
    semantic = proposal_class_probs.flatten(0, 1).index_select(0, flat_proposal).to(dtype)  # (S, C)
    points = points_xyz[selection.batch, selection.point, :3].to(dtype)  # (S, 3)
    boxes = proposal_boxes.flatten(0, 1).index_select(0, flat_proposal).to(dtype)  # (S, 7)
    geometric = geometric_features(points[:, None, :], boxes)[:, 0]  # (S, 9)
    features = torch.cat([semantic, geometric], -1)

    out = torch.zeros(batch, fusion_channels(num_classes), height * width, dtype=dtype, device=points_xyz.device)
    # Pixels are unique per scene, so this write is deterministic (and so is its backward).
    out[selection.batch, :, selection.pixel] = features
    return out.view(batch, fusion_channels(num_classes), height, width)


class ProposalFusion(nn.Module):
    """The 3D-to-2D fusion as a module, with the switch of the paper's Table 5 ablation.

    Args:
        points_per_proposal: ``n``, the most points drawn per proposal.
        eval_points_per_proposal: ``n`` in evaluation (eval mode); None: ``points_per_proposal``. The
            paper draws 512 in training and evaluates its Tables 1, 5, 6 and 8 with 2048 (Table 4's row),
            as the Refiner's ``eval_points_per_roi``.
        enabled: False switches the fusion off; the output is then ``"zeros"`` (or ``"drop"`` if
            ``mode="drop"``). Shorthand for ``mode="zeros"``.
        sampling: which points are drawn, ``"assigned"`` or ``"contained"`` (rule 2 of the module doc).
        mode: ``"fuse"`` -- the map of :func:`fusion_feature_map`; ``"zeros"`` -- zeros of the same
            shape (the 2D network keeps its C + 13 input channels, fed RGB-D only); ``"drop"`` -- a
            (B, 0, H, W) tensor, so concatenating it leaves the 4 RGB-D channels.
        gradient: False detaches the proposals the map is made of, so the 2D stage's loss does not
            reach the Proposer through it (a diagnostic; the paper trains end to end, True).

    :meth:`out_channels` says how many channels to add to the 2D network's input.
    """

    def __init__(self, points_per_proposal: int = DEFAULT_POINTS_PER_PROPOSAL, enabled: bool = True,
                 mode: str = "fuse", sampling: str = "assigned", eval_points_per_proposal: int | None = None,
                 gradient: bool = True):
        super().__init__()
        if mode not in FUSION_MODES:
            raise ValueError(f"fusion mode must be one of {FUSION_MODES}, got {mode!r}")
        if sampling not in FUSION_SAMPLINGS:
            raise ValueError(f"fusion sampling must be one of {FUSION_SAMPLINGS}, got {sampling!r}")
        self.sampling = sampling
        counts = {"points_per_proposal": points_per_proposal}
        if eval_points_per_proposal is not None:  # None: the training's n
            counts["eval_points_per_proposal"] = eval_points_per_proposal
        for name, value in counts.items():
            if not is_whole_number(value, 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.points_per_proposal = points_per_proposal
        self.eval_points_per_proposal = eval_points_per_proposal
        self.mode = mode if enabled or mode != "fuse" else "zeros"
        self.gradient = bool(gradient)

    @property
    def drawn_per_proposal(self) -> int:
        """``n`` of this mode: training's, or evaluation's where it is set."""
        if self.training or self.eval_points_per_proposal is None:
            return self.points_per_proposal
        return self.eval_points_per_proposal

    def out_channels(self, num_classes: int) -> int:
        return 0 if self.mode == "drop" else fusion_channels(num_classes)

    def extra_repr(self) -> str:
        evaluation = ("" if self.eval_points_per_proposal is None
                      else f", eval_points_per_proposal={self.eval_points_per_proposal}")
        return (f"points_per_proposal={self.points_per_proposal}{evaluation}, mode={self.mode!r}, "
                f"sampling={self.sampling!r}{'' if self.gradient else ', gradient=False'}")

    def forward(self, points_xyz: torch.Tensor, point_pixels: torch.Tensor, point_valid: torch.Tensor | None,
                proposal_boxes: torch.Tensor, proposal_class_probs: torch.Tensor, proposal_confidence: torch.Tensor,
                image_hw: Sequence[int], generator: torch.Generator | None = None) -> torch.Tensor:
        """Arguments and result as :func:`fusion_feature_map` (result per ``mode``)."""
        if not self.gradient:
            proposal_boxes, proposal_class_probs = proposal_boxes.detach(), proposal_class_probs.detach()
            proposal_confidence = proposal_confidence.detach()
        if self.mode == "fuse":
            return fusion_feature_map(points_xyz, point_pixels, point_valid, proposal_boxes, proposal_class_probs,
                                      proposal_confidence, image_hw, self.drawn_per_proposal, generator,
                                      self.sampling)
        height, width = _check_inputs(points_xyz, point_pixels, point_valid, proposal_boxes, proposal_class_probs,
                                      proposal_confidence, image_hw, self.drawn_per_proposal)
        dtype = torch.promote_types(proposal_class_probs.dtype, proposal_boxes.dtype)
        channels = self.out_channels(proposal_class_probs.shape[-1])
        return torch.zeros(points_xyz.shape[0], channels, height, width, dtype=dtype, device=points_xyz.device)

    def forward_batch(self, batch: dict, proposals: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """The map for a batch dict (:mod:`mtc.data.batch`) and the Proposer's outputs.

        Uses ``points[..., :3]``, ``point_pixels``, the size of ``image``, and ``proposal_boxes``,
        ``proposal_class_probs`` with ``proposal_objectness`` as the confidence.
        """
        from ..data import batch as keys
        from .proposer import PROPOSAL_BOXES, PROPOSAL_CLASS_PROBS, PROPOSAL_OBJECTNESS

        height, width = batch[keys.IMAGE].shape[-2:]
        return self(batch[keys.POINTS][..., keys.POINT_XYZ], batch[keys.POINT_PIXELS], None,
                    proposals[PROPOSAL_BOXES], proposals[PROPOSAL_CLASS_PROBS], proposals[PROPOSAL_OBJECTNESS],
                    (int(height), int(width)), generator)
