"""The Refiner stage: LiDAR-RCNN-style refinement of the 3D proposals (paper §3.4, losses Eq. 4-6).

Reads ``points`` (xyz = ``[..., :3]``), the Proposer's ``proposal_boxes`` (B, K, 7),
``proposal_class_probs`` (B, K, C), ``proposal_objectness`` (B, K); with 2D-to-3D fusion also
``point_pixels`` and the segmentation stage's logits / features; for the loss ``gt_boxes``,
``gt_labels``, ``gt_valid``. Adds:

==========================  ======================  ==============================================
key                         shape                   meaning
==========================  ======================  ==============================================
``refined_boxes``           (B, K, 7)               each proposal decoded with its predicted residuals
``refined_class_probs``     (B, K, C)               P(class | object): softmax of the C object logits
``refined_iou``             (B, K)                  the IoU branch, an estimate of Eq. 6's
                                                    ``y = clip(2 IoU - 0.3, 0, 1)``, in [0, 1]
``refined_confidence``      (B, K)                  the detection score (``score_mode``, below)
``refiner``                 dict                    the raw tensors the loss needs: ``residuals``,
                                                    ``class_logits`` (C + 1, background last),
                                                    ``iou_logits``, ``roi_valid`` (B, K) bool
==========================  ======================  ==============================================

Per proposal (all vectorised over (B, K)):

1. **RoI**: the proposal enlarged to ``sizes * enlarge_ratio + 2 * enlarge_margin`` (ratio relative,
   margin in metres per side; :func:`mtc.geometry.enlarge_boxes`; LiDAR-RCNN uses a margin) for
   context; ``points_per_roi`` points are drawn inside it in training, ``eval_points_per_roi`` in
   evaluation (Table 4: 512 / 1024 / 2048), without replacement when enough are inside and with
   replacement otherwise (:func:`mtc.models.refiner_points.sample_roi_points`).
2. **Geometric features**: each drawn point's 9-d feature (§3.3, :func:`mtc.geometry.geometric_features`)
   with respect to the **un-enlarged** proposal, so the signed face distances say where the proposal's
   faces are (context points outside it get negative distances). Differentiable in ``proposal_boxes``:
   the Refiner's loss trains the Proposer through them (§3.4: "gradients propagated through the
   per-point geometric features back to the first stage 3D network").
3. **2D-to-3D fusion** (``segmentation_stage`` set): the 2D stage's prediction at each drawn point's
   pixel is appended (9 + C, C = 11 with background). What is fused (Table 2): ``fusion_train`` in
   training, ``fusion_test`` in evaluation -- ``aux`` / ``dl3`` (softmax of that head) or ``dl3+aux``
   (mean of both heads' probabilities), read at the nearest pixel; or ``dl3_features``, the 128-d DL3
   feature map interpolated bilinearly at the exact pixel (then in both training and evaluation).
   Points off the image read zeros. **Fusion dropout** (supplement): in training the 2D values of a
   random ``fusion_dropout`` share of the batch's scenes are zeroed -- exactly half of an even batch,
   see :func:`mtc.models.painting.fusion_dropout_mask`. Gradients flow into the 2D stage (the
   paper trains end to end); ``fusion_gradient=false`` detaches the fused values, so the Refiner's
   loss no longer trains the 2D stage (nor, through its fusion map, the Proposer) -- the frozen-2D
   practice of PointPainting and ImVoteNet, as an ablation.
   Two evaluation-only diagnostics of what the 2D input is worth to a trained Refiner (no retraining:
   ``mtc-eval CKPT refiner.fusion_test=zeros``): ``zeros`` fuses zeros, what a dropped scene gets in
   training -- the Refiner without its 2D input; ``gt`` fuses the one-hot ground-truth segmentation
   (``seg_gt``; ignored pixels read zeros) at the nearest pixel -- the Refiner with a perfect 2D stage.
   ``zeros`` goes with every ``fusion_train``; ``gt`` with the probability sources.
4. **PointNet** (:class:`mtc.models.refiner_network.RefinerPointNet`) -> residuals, C + 1 class
   logits, IoU logit. Residuals are LiDAR-RCNN's, in the proposal's canonical frame
   (:mod:`mtc.models.refiner_targets`, heading modulo pi).

**Empty RoIs** (no point inside the enlarged proposal): their features are zeros, the network is
not run on them (their zeros would skew BatchNorm) and they take no part in the loss; their outputs
are the proposal unchanged (``refined_boxes`` = ``proposal_boxes``, ``refined_class_probs`` =
``proposal_class_probs``), ``refined_iou`` 0 and confidence 0, so post-processing drops them.

**Detection score** (``score_mode``): ``objectness_iou`` (default) = the Proposer's objectness x the
IoU estimate: the box quality the IoU branch predicts (§3.4) re-weights the Proposer's confidence that
there is an object, and the class (the label and, with VoteNet's per-class proposals, the per-class
scores) comes from the Refiner's class head. ``class_iou`` = P(foreground) x IoU estimate, where
P(foreground) = 1 - P(background) of the C + 1 class head; ``class`` = P(foreground); ``iou`` = the IoU
estimate alone. objectness_iou is the default because it measured best on every cascade we trained
(synthetic, CPU recipe; mAP): 3d3d 17.1 vs 16.6 (class_iou), 16.0 (class), 16.6 (iou); 3d2d3d 16.8 vs
15.3, 14.7, 15.3 (docs/results.md).

**Class** (``class_source``, evaluation-time: the loss always trains the class head): ``refiner``
labels each refined box with the Refiner's class head, P(class | object) over the C object classes:
the paper's PointNet "predicts residuals for the box parameters as well the box's class type"
(§3.4), as LiDAR-RCNN's does; ``proposer`` keeps the Proposer's class probabilities; ``product``
their normalised product, so both heads must agree. The Refiner's head sees the RoI's points and
their 2D classes, the Proposer's the whole vote cluster: on the synthetic rooms the Refiner's alone
relabels toilets as chairs, the Proposer's alone loses the night stands the 2D input finds, and the
product is above both (+0.1 to +2.1 mAP over ``refiner`` on each of the 18 checkpoints of the two
CPU benchmarks, +0.8 to +2.0 on 200 held-out rooms, docs/results.md). So
``conf/refiner/pointnet_small.yaml``, the synthetic presets' Refiner, selects ``product``, and
``conf/refiner/pointnet.yaml``, the paper presets', the paper's ``refiner`` (``product`` is not
measured on SUN RGB-D). The constructor's default, ``refiner``, is also what a checkpoint written
before the option existed evaluates with, as it was evaluated then.

**Loss** (Eq. 4): ``box_weight * L_box + cls_weight * L_cls + iou_weight * L_iou`` over the non-empty
RoIs: ``L_box`` the sum over the 7 residuals of smooth-L1 (Eq. 5), averaged over the positive RoIs
(zero, with finite gradients, when there is none); ``L_cls`` cross-entropy over C + 1 classes (every
RoI has a target: negatives are background); ``L_iou`` binary cross-entropy against Eq. 6, averaged
over the RoIs. Targets: :func:`mtc.models.refiner_targets.refiner_targets` (3D IoU matching).

Sampling is random: in training from torch's global generator, in evaluation from a generator seeded
with ``eval_sampling_seed`` at every forward pass (an evaluation is reproducible, as Seg3Dto2D's;
each a stream of its own per recursive pass, :func:`mtc.models.stage.evaluation_generator`, so the
RoI points are not the ones the fusion map wrote, which training's one global stream never makes them).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F

from ..checks import is_whole_number
from ..data import batch as keys
from ..data.classes import CLASS_NAMES, NUM_SEG_CLASSES
from ..geometry import BOX_DIM, GEOMETRIC_FEATURE_DIM, enlarge_boxes, geometric_features
from .postprocess import ProposalPostprocess
from .detector import DetectionStage
from .proposer import PROPOSAL_BOXES, PROPOSAL_CLASS_PROBS, PROPOSAL_OBJECTNESS
from .painting import bilinear_pixel_values, fusion_dropout_mask, nearest_pixel_values
from .refiner_network import RefinerPointNet
from .refiner_points import sample_roi_points
from .refiner_targets import decode_residuals, refiner_targets
from .segmenter import PROBABILITY_SOURCES, head_probabilities, segmentation_keys
from .stage import evaluation_generator

REFINED_BOXES = "refined_boxes"
REFINED_CLASS_PROBS = "refined_class_probs"
REFINED_IOU = "refined_iou"
REFINED_CONFIDENCE = "refined_confidence"
RAW = "refiner"

DL3_FEATURES_SOURCE = "dl3_features"
FUSION_TRAIN_SOURCES = ("aux", "dl3", DL3_FEATURES_SOURCE)
# Evaluation-only diagnostics (module doc): the 2D input withheld, or the ground truth in its place.
ZEROS_SOURCE = "zeros"
GT_SOURCE = "gt"
FUSION_TEST_SOURCES = PROBABILITY_SOURCES + (DL3_FEATURES_SOURCE, ZEROS_SOURCE, GT_SOURCE)
SCORE_MODES = ("class_iou", "class", "iou", "objectness_iou")
CLASS_SOURCES = ("refiner", "proposer", "product")
# RoI points per chunk of the evaluation PointNet (its 1024-wide layer: 1 GB of float32 a chunk). On
# the 2-core CPU, one scene x 256 RoIs x 4096 points ran in 8.0-8.2 s and 3.3 GB peak in chunks of
# 2^18, against 11.9-13.8 s and 10.0 GB in one call (the same outputs).
EVAL_CHUNK_POINTS = 2 ** 18
PROPOSAL_KEYS = (PROPOSAL_BOXES, PROPOSAL_CLASS_PROBS, PROPOSAL_OBJECTNESS)


def fused_channels(segmentation_stage: str | None, fusion_train: str, num_seg_classes: int = NUM_SEG_CLASSES,
                   dl3_feature_channels: int = 128) -> int:
    """Per-point channels the 2D-to-3D fusion appends to the 9 geometric ones (0: 3D only)."""
    if segmentation_stage is None:
        return 0
    return dl3_feature_channels if fusion_train == DL3_FEATURES_SOURCE else num_seg_classes


class RoIFeatures(NamedTuple):
    """What the PointNet sees, for tests and inspection (shapes with n the points per RoI).

    ``features`` (B, K, n, 9 + F): geometric features, then the fused 2D values (F = 0 without fusion);
    zeros for empty RoIs. ``point_index`` (B, K, n) the drawn points; ``point_count`` (B, K) points in the
    enlarged box; ``valid`` (B, K) ``point_count > 0``; ``fused_source`` what was fused (None: nothing);
    ``fusion_kept`` (B,) bool, the scenes whose 2D values were fused (None without fusion).
    """

    features: torch.Tensor
    point_index: torch.Tensor
    point_count: torch.Tensor
    valid: torch.Tensor
    fused_source: str | None
    fusion_kept: torch.Tensor | None


class Refiner(DetectionStage):
    """Args:
        network: the PointNet; its ``in_channels`` must be 9 (+ the fused channels).
        postprocess: NMS and per-class expansion of the refined boxes (as the Proposer's).
        points_per_roi / eval_points_per_roi: points drawn per RoI in training / evaluation.
        enlarge_ratio / enlarge_margin: RoI = proposal sizes x ratio + 2 x margin (metres per side).
        positive_iou: proposals with a 3D IoU at least this to a GT box get its class and box targets.
        segmentation_stage: NAME of the 2D stage whose predictions are fused (``seg3dto2d``,
            ``painter``), or None for the 3D-only Refiner.
        fusion_train / fusion_test: what is fused in training / evaluation (module doc, Table 2).
        fusion_dropout: share of each training batch's scenes fused with zeros instead.
        fusion_gradient: whether the Refiner's loss reaches the 2D stage through what it fuses.
        num_seg_classes / dl3_feature_channels: channels of the fused probabilities / DL3 features.
        score_mode: the detection score (module doc).
        class_source: whose class probabilities label the refined boxes (module doc).
        box_weight / cls_weight / iou_weight: weights of Eq. 4's terms (the paper: 1, 1, 1).
        smooth_l1_beta: the smooth-L1 transition point of Eq. 5.
        eval_sampling_seed: seeds the point draws of every evaluation-mode forward pass.
        eval_chunk_points: in evaluation the PointNet runs over chunks of at most this many RoI points
            (RoIs x points per RoI), which bounds its memory (default 2^18: the paper's 8 scenes x 256
            RoIs x 512 points in 4 chunks, Table 4's 4096 points in 32).
        class_names: the C object classes (the network predicts C + 1).
        eval_iou_thresholds: IoU thresholds of the validation AP (None: 0.25:0.95:0.05).
    """

    NAME = "refiner"

    def __init__(self, network: RefinerPointNet, postprocess: ProposalPostprocess | None = None,
                 points_per_roi: int = 512, eval_points_per_roi: int = 512, enlarge_ratio: float = 1.2,
                 enlarge_margin: float = 0.0, positive_iou: float = 0.25, segmentation_stage: str | None = None,
                 fusion_train: str = "aux", fusion_test: str = "dl3+aux", fusion_dropout: float = 0.5,
                 fusion_gradient: bool = True,
                 num_seg_classes: int = NUM_SEG_CLASSES, dl3_feature_channels: int = 128,
                 score_mode: str = "objectness_iou", class_source: str = "refiner", box_weight: float = 1.0,
                 cls_weight: float = 1.0, iou_weight: float = 1.0, smooth_l1_beta: float = 1.0,
                 eval_sampling_seed: int = 0, eval_chunk_points: int = EVAL_CHUNK_POINTS,
                 class_names: Sequence[str] = CLASS_NAMES,
                 eval_iou_thresholds: Sequence[float] | None = None):
        super().__init__(postprocess, class_names, eval_iou_thresholds)
        for name, value in (("points_per_roi", points_per_roi), ("eval_points_per_roi", eval_points_per_roi),
                            ("eval_chunk_points", eval_chunk_points)):
            if not is_whole_number(value, 1):
                raise ValueError(f"Refiner: {name} must be a positive integer, got {value!r}")
        if enlarge_ratio <= 0 or enlarge_margin < 0:
            raise ValueError(f"Refiner: enlarge_ratio must be > 0 and enlarge_margin >= 0, got {enlarge_ratio}, "
                             f"{enlarge_margin}")
        if not 0.0 < positive_iou <= 1.0:
            raise ValueError(f"Refiner: positive_iou must be in (0, 1], got {positive_iou}")
        if fusion_train not in FUSION_TRAIN_SOURCES:
            raise ValueError(f"Refiner: fusion_train must be one of {FUSION_TRAIN_SOURCES}, got {fusion_train!r}")
        if fusion_test not in FUSION_TEST_SOURCES:
            raise ValueError(f"Refiner: fusion_test must be one of {FUSION_TEST_SOURCES}, got {fusion_test!r}")
        features_train, features_test = fusion_train == DL3_FEATURES_SOURCE, fusion_test == DL3_FEATURES_SOURCE
        if fusion_test != ZEROS_SOURCE and features_train != features_test:
            if fusion_test == GT_SOURCE:
                raise ValueError(f"Refiner: fusion_test={GT_SOURCE!r} fuses class probabilities (the one-hot ground "
                                 f"truth), but fusion_train={fusion_train!r} trained the Refiner on DL3 features")
            raise ValueError(f"Refiner: fusion_train={fusion_train!r} and fusion_test={fusion_test!r} fuse different "
                             f"channels; {DL3_FEATURES_SOURCE!r} must be used in both or neither (Table 2)")
        if not 0.0 <= fusion_dropout <= 1.0:
            raise ValueError(f"Refiner: fusion_dropout must be in [0, 1], got {fusion_dropout}")
        if not isinstance(fusion_gradient, bool):
            raise ValueError(f"Refiner: fusion_gradient must be true or false, got {fusion_gradient!r}")
        if score_mode not in SCORE_MODES:
            raise ValueError(f"Refiner: score_mode must be one of {SCORE_MODES}, got {score_mode!r}")
        if class_source not in CLASS_SOURCES:
            raise ValueError(f"Refiner: class_source must be one of {CLASS_SOURCES}, got {class_source!r}")
        if network.num_classes != len(class_names):
            raise ValueError(f"Refiner: the network predicts {network.num_classes} classes (+ background) but "
                             f"{len(class_names)} class names are given: set refiner.network.num_classes")
        self.network = network
        self.points_per_roi = points_per_roi
        self.eval_points_per_roi = eval_points_per_roi
        self.enlarge_ratio = float(enlarge_ratio)
        self.enlarge_margin = float(enlarge_margin)
        self.positive_iou = float(positive_iou)
        self.segmentation_stage = segmentation_stage
        self.fusion_train = fusion_train
        self.fusion_test = fusion_test
        self.fusion_dropout = float(fusion_dropout)
        self.fusion_gradient = fusion_gradient
        self.num_seg_classes = int(num_seg_classes)
        self.dl3_feature_channels = int(dl3_feature_channels)
        self.score_mode = score_mode
        self.class_source = class_source
        self.loss_weights = {"box": float(box_weight), "cls": float(cls_weight), "iou": float(iou_weight)}
        self.smooth_l1_beta = float(smooth_l1_beta)
        self.eval_sampling_seed = int(eval_sampling_seed)
        self.eval_chunk_points = eval_chunk_points
        expected = GEOMETRIC_FEATURE_DIM + self.fused_channels
        if network.in_channels != expected:
            raise ValueError(f"Refiner with segmentation_stage={segmentation_stage!r}, fusion_train={fusion_train!r} "
                             f"feeds {expected} channels per point but its network takes {network.in_channels}: set "
                             f"refiner.network.in_channels={expected}")

    # -- what goes into the PointNet ------------------------------------------------------------------
    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def fused_channels(self) -> int:
        return fused_channels(self.segmentation_stage, self.fusion_train, self.num_seg_classes,
                              self.dl3_feature_channels)

    def fused_source(self) -> str | None:
        """What the current mode fuses: ``fusion_train`` in training, ``fusion_test`` in evaluation."""
        if self.segmentation_stage is None:
            return None
        return self.fusion_train if self.training else self.fusion_test

    def _check_inputs(self, batch: dict) -> None:
        missing = [key for key in PROPOSAL_KEYS if key not in batch]
        if missing:
            raise ValueError(f"the Refiner refines 3D proposals, but the batch has no {missing}: put a proposer "
                             "stage before the refiner in cascade.stages")
        if keys.POINTS not in batch:
            raise ValueError("the Refiner needs the batch's 'points' (B, N, 3+)")
        points, boxes = batch[keys.POINTS], batch[PROPOSAL_BOXES]
        if points.dim() != 3 or points.shape[-1] < 3:
            raise ValueError(f"Refiner: points must be (B, N, 3+), got {tuple(points.shape)}")
        batch_size = points.shape[0]
        if boxes.dim() != 3 or boxes.shape[0] != batch_size or boxes.shape[-1] != BOX_DIM:
            raise ValueError(f"Refiner: proposal_boxes must be (B, K, 7) with B = {batch_size}, got "
                             f"{tuple(boxes.shape)}")
        num_proposals = boxes.shape[1]
        probs, objectness = batch[PROPOSAL_CLASS_PROBS], batch[PROPOSAL_OBJECTNESS]
        if tuple(probs.shape) != (batch_size, num_proposals, self.num_classes):
            raise ValueError(f"Refiner: proposal_class_probs must be (B, K, C) = ({batch_size}, {num_proposals}, "
                             f"{self.num_classes}), got {tuple(probs.shape)}")
        if tuple(objectness.shape) != (batch_size, num_proposals):
            raise ValueError(f"Refiner: proposal_objectness must be (B, K) = ({batch_size}, {num_proposals}), got "
                             f"{tuple(objectness.shape)}")
        for name, tensor in ((PROPOSAL_BOXES, boxes), (PROPOSAL_CLASS_PROBS, probs),
                             (PROPOSAL_OBJECTNESS, objectness), (keys.POINTS, points[..., :3])):
            if not torch.isfinite(tensor).all():
                raise ValueError(f"Refiner: {name} holds NaN or infinite values (from the stage before the refiner)")
        if (boxes[..., 3:6] <= 0).any():
            raise ValueError("Refiner: proposal_boxes have sizes <= 0; proposals must have positive sizes")

    def _fusion_maps(self, batch: dict, source: str) -> torch.Tensor:
        """(B, N, F) values of ``source`` at every scene point (zeros off the image)."""
        if source == ZEROS_SOURCE:
            points = batch[keys.POINTS]
            return points.new_zeros(*points.shape[:2], self.fused_channels)
        if source == GT_SOURCE:
            return self._ground_truth_maps(batch)
        stage_keys = segmentation_keys(self.segmentation_stage)
        needed = [stage_keys.dl3_features] if source == DL3_FEATURES_SOURCE else [stage_keys.dl3_logits,
                                                                                    stage_keys.aux_logits]
        missing = [key for key in needed + [keys.POINT_PIXELS] if key not in batch]
        if missing:
            raise ValueError(f"the Refiner fuses the {self.segmentation_stage!r} stage's predictions ({source}), but "
                             f"the batch has no {missing}: put the {self.segmentation_stage} stage before the "
                             "refiner in cascade.stages, or set refiner.segmentation_stage=null")
        pixels = self._checked_pixels(batch)
        if source == DL3_FEATURES_SOURCE:
            features = batch[stage_keys.dl3_features]
            image_hw = tuple(int(s) for s in batch[keys.IMAGE].shape[-2:]) if keys.IMAGE in batch else None
            if image_hw is None:
                raise ValueError("Refiner: fusing dl3_features needs the batch's 'image' for the full image size")
            if features.dim() != 4 or features.shape[1] != self.dl3_feature_channels:
                raise ValueError(f"Refiner: {stage_keys.dl3_features} must be (B, {self.dl3_feature_channels}, h, w), "
                                 f"got {tuple(features.shape)}: set refiner.dl3_feature_channels")
            return bilinear_pixel_values(features, pixels, image_hw)
        logits = batch[stage_keys.dl3_logits]
        if logits.dim() != 4 or logits.shape[1] != self.num_seg_classes:
            raise ValueError(f"Refiner: {stage_keys.dl3_logits} must be (B, {self.num_seg_classes}, H, W), got "
                             f"{tuple(logits.shape)}: set refiner.num_seg_classes")
        return nearest_pixel_values(head_probabilities(logits, batch[stage_keys.aux_logits], source), pixels)

    @staticmethod
    def _checked_pixels(batch: dict) -> torch.Tensor:
        """The batch's ``point_pixels``, refused unless (B, N, 2) for its (B, N) points and finite."""
        pixels, points = batch[keys.POINT_PIXELS], batch[keys.POINTS]
        if tuple(pixels.shape) != (*points.shape[:2], 2):
            raise ValueError(f"Refiner: point_pixels must be (B, N, 2) = ({points.shape[0]}, {points.shape[1]}, 2), "
                             f"got {tuple(pixels.shape)}")
        if not torch.isfinite(pixels).all():
            raise ValueError("Refiner: point_pixels holds NaN or infinite values")
        return pixels

    def _ground_truth_maps(self, batch: dict) -> torch.Tensor:
        """(B, N, C) one-hot ``seg_gt`` at every point's nearest pixel: zeros off the image and on
        ignored pixels (overlaps, no depth, padding), which a 2D stage would not have labelled either."""
        missing = [key for key in (keys.SEG_GT, keys.POINT_PIXELS) if key not in batch]
        if missing:
            raise ValueError(f"Refiner: fusion_test={GT_SOURCE!r} fuses the ground-truth segmentation, but the batch "
                             f"has no {missing}")
        seg_gt, pixels, points = batch[keys.SEG_GT], self._checked_pixels(batch), batch[keys.POINTS]
        if seg_gt.dim() != 3 or seg_gt.shape[0] != points.shape[0]:
            raise ValueError(f"Refiner: seg_gt must be (B, H, W) with B = {points.shape[0]}, got {tuple(seg_gt.shape)}")
        classes = self.num_seg_classes
        # Every label outside 0..C-1 (the ignore value 255) becomes an extra class whose channel is dropped.
        labels = torch.where((seg_gt >= 0) & (seg_gt < classes), seg_gt, torch.full_like(seg_gt, classes))
        one_hot = F.one_hot(labels, classes + 1)[..., :classes].permute(0, 3, 1, 2).to(points.dtype)
        return nearest_pixel_values(one_hot, pixels)

    def _generator(self, generator: torch.Generator | None, batch: dict) -> torch.Generator | None:
        if generator is not None or self.training:
            return generator
        return evaluation_generator(self.eval_sampling_seed, "refiner", batch)

    def roi_features(self, batch: dict, generator: torch.Generator | None = None) -> RoIFeatures:
        """The PointNet input of every proposal (steps 1-3 of the module doc).

        ``generator`` overrides the random source (default: global in training, seeded in evaluation).
        """
        self._check_inputs(batch)
        generator = self._generator(generator, batch)
        points = batch[keys.POINTS][..., keys.POINT_XYZ]
        proposals = batch[PROPOSAL_BOXES]
        rois = enlarge_boxes(proposals.detach(), self.enlarge_ratio, self.enlarge_margin)
        num_samples = self.points_per_roi if self.training else self.eval_points_per_roi
        sample = sample_roi_points(points, rois, num_samples, generator)
        batch_size, num_proposals = proposals.shape[:2]
        flat_index = sample.index.view(batch_size, -1)  # (B, K n)
        drawn = torch.gather(points, 1, flat_index[..., None].expand(-1, -1, 3))
        drawn = drawn.view(batch_size, num_proposals, num_samples, 3).to(proposals.dtype)
        parts = [geometric_features(drawn, proposals)]  # (B, K, n, 9), w.r.t. the un-enlarged proposal
        source, kept = self.fused_source(), None
        if source is not None:
            values = self._fusion_maps(batch, source)  # (B, N, F)
            if not self.fusion_gradient:
                values = values.detach()
            fused = torch.gather(values, 1, flat_index[..., None].expand(-1, -1, values.shape[-1]))
            # The width named, not -1: with K = 0 proposals an empty tensor cannot infer it.
            fused = fused.view(batch_size, num_proposals, num_samples, values.shape[-1]).to(proposals.dtype)
            if self.training and self.fusion_dropout > 0:
                kept = fusion_dropout_mask(batch_size, self.fusion_dropout, generator, fused.device)
            else:
                kept = torch.ones(batch_size, dtype=torch.bool, device=fused.device)
            parts.append(torch.where(kept[:, None, None, None], fused, torch.zeros_like(fused)))
        valid = sample.count > 0
        features = torch.cat(parts, -1)
        features = torch.where(valid[..., None, None], features, torch.zeros_like(features))
        return RoIFeatures(features, sample.index, sample.count, valid, source, kept)

    def _run_network(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        """The PointNet over (R, n, F) RoI features. In evaluation, in chunks of at most
        ``eval_chunk_points`` points (R x n): its activations are R x n x 1024 floats per layer, 34 GB
        for Table 4's 8 scenes x 256 RoIs x 4096 points. In evaluation BatchNorm normalises each
        value by its running statistics, so the chunks give what one call gives; in training it takes
        its statistics over every RoI, so training runs one call."""
        per_chunk = max(1, self.eval_chunk_points // features.shape[1])
        if self.training or features.shape[0] <= per_chunk:
            return self.network(features)
        outputs = [self.network(chunk) for chunk in features.split(per_chunk)]
        return {key: torch.cat([output[key] for output in outputs]) for key in outputs[0]}

    # -- the protocol ----------------------------------------------------------------------------------
    def forward(self, batch: dict) -> dict:
        rois = self.roi_features(batch)
        proposals = batch[PROPOSAL_BOXES]
        batch_size, num_proposals = proposals.shape[:2]
        features, valid = rois.features, rois.valid
        dtype = features.dtype
        residuals = features.new_zeros(batch_size, num_proposals, 7)
        class_logits = features.new_zeros(batch_size, num_proposals, self.num_classes + 1)
        iou_logits = features.new_zeros(batch_size, num_proposals)
        if valid.any():
            out = self._run_network(features[valid])
            residuals = residuals.index_put((valid,), out["residuals"].to(dtype))
            class_logits = class_logits.index_put((valid,), out["class_logits"].to(dtype))
            iou_logits = iou_logits.index_put((valid,), out["iou_logits"].to(dtype))
        probs = class_logits.softmax(-1)
        foreground = 1.0 - probs[..., -1]
        refined_iou = torch.where(valid, torch.sigmoid(iou_logits), torch.zeros_like(iou_logits))
        confidence = {"class_iou": foreground * refined_iou, "class": foreground, "iou": refined_iou,
                      "objectness_iou": batch[PROPOSAL_OBJECTNESS].to(dtype) * refined_iou}[self.score_mode]
        proposal_probs = batch[PROPOSAL_CLASS_PROBS].to(dtype)
        head_probs = class_logits[..., :-1].softmax(-1)
        if self.class_source == "proposer":
            labelling_probs = proposal_probs
        elif self.class_source == "product":
            product = head_probs * proposal_probs
            labelling_probs = product / product.sum(-1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
        else:
            labelling_probs = head_probs
        refined_class_probs = torch.where(valid[..., None], labelling_probs, proposal_probs)
        return {
            REFINED_BOXES: torch.where(valid[..., None], decode_residuals(residuals, proposals), proposals),
            REFINED_CLASS_PROBS: refined_class_probs,
            REFINED_IOU: refined_iou,
            REFINED_CONFIDENCE: torch.where(valid, confidence, torch.zeros_like(confidence)),
            RAW: {"residuals": residuals, "class_logits": class_logits, "iou_logits": iou_logits, "roi_valid": valid},
        }

    def compute_loss(self, batch: dict) -> dict[str, torch.Tensor]:
        needed = (RAW, PROPOSAL_BOXES, keys.GT_BOXES, keys.GT_LABELS, keys.GT_VALID)
        missing = [key for key in needed if key not in batch]
        if missing:
            raise ValueError(f"Refiner.compute_loss: the batch has no {missing} (run the refiner's forward on a batch "
                             "with ground truth first)")
        raw = batch[RAW]
        valid = raw["roi_valid"]
        targets = refiner_targets(batch[PROPOSAL_BOXES], batch[keys.GT_BOXES], batch[keys.GT_LABELS],
                                  batch[keys.GT_VALID], self.num_classes, self.positive_iou)
        positive = targets.positive & valid
        box = F.smooth_l1_loss(raw["residuals"], targets.residual_target.to(raw["residuals"].dtype), reduction="none",
                               beta=self.smooth_l1_beta).sum(-1)  # Eq. 5: summed over the 7 residuals
        cls = F.cross_entropy(raw["class_logits"].flatten(0, 1), targets.class_target.flatten(),
                              reduction="none").view_as(valid)
        iou = F.binary_cross_entropy_with_logits(raw["iou_logits"], targets.iou_target.to(raw["iou_logits"].dtype),
                                                 reduction="none")

        def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
            # where, not a product, and a mean over at least one: a zero with gradients when nothing counts.
            return torch.where(mask, values, torch.zeros_like(values)).sum() / mask.sum().clamp_min(1)

        loss_box, loss_cls, loss_iou = masked_mean(box, positive), masked_mean(cls, valid), masked_mean(iou, valid)
        w = self.loss_weights
        total = w["box"] * loss_box + w["cls"] * loss_cls + w["iou"] * loss_iou
        if not valid.any():
            # No RoI reached the network: keep its parameters in the graph (DDP, a refiner-only backward).
            total = total + 0.0 * sum(p.view(-1)[0] for p in self.network.parameters())
        return {"loss": total, "loss_box": loss_box, "loss_cls": loss_cls, "loss_iou": loss_iou,
                "positive_ratio": (positive.sum() / valid.sum().clamp_min(1)).detach().to(total.dtype)}

    def candidates(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The refined boxes scored by ``refined_confidence`` (per class: x P(class), in post-processing)."""
        return batch[REFINED_BOXES], batch[REFINED_CONFIDENCE], batch[REFINED_CLASS_PROBS]
