"""What the two 2D stages (Painter, Seg3Dto2D) share: their batch keys, the loss of Eq. 3, the heads' mIoU.

A 2D stage runs a :class:`~mtc.models.deeplab.DeepLabV3Plus` on an input it builds from the batch
(:meth:`SegmentationStage.network_input`: RGB-D for the Painter, RGB-D + the 3D-to-2D fusion map
for Seg3Dto2D) and adds, under its own name ``NAME``:

===============================  ======================  ========================================
key                              shape                   meaning
===============================  ======================  ========================================
``<NAME>_dl3_logits``            (B, C, H, W)            the DeepLabV3+ head ("DL3")
``<NAME>_aux_logits``            (B, C, H, W)            the auxiliary FCN head on C4 ("Aux")
``<NAME>_dl3_features``          (B, 128, H/4, W/4)      the DL3 head's features (Table 2)
===============================  ======================  ========================================

``C`` = 11 (background + the 10 classes, :data:`mtc.data.classes.SEG_CLASS_NAMES`), ``H x W`` the
batch's padded image. Prefixing by the stage name keeps the two 2D stages of ``2d3d2d3d`` apart in
one batch dictionary.

Loss (Eq. 3): ``CE(DL3, Y) + 0.4 CE(Aux, Y)``, pixels labelled 255 ignored (overlaps, no depth,
padding). A batch without one labelled pixel contributes a zero loss (plain cross-entropy would
return NaN there and poison the weights).

Metrics: the dataset-level mIoU of each head -- ``dl3``, ``aux`` and their ensemble ``dl3+aux``
(mean of the two heads' probabilities, the paper's test-time choice) -- on the validation split and,
from the training forward passes, on the training split (the train / test gap of Table 2). The
training figure is measured with dropout and augmentation on, as the network sees those scenes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from ..data import batch as keys
from ..data.classes import NUM_SEG_CLASSES, SEG_CLASS_NAMES, SEG_IGNORE
from ..evaluation.metrics import SegmentationIoU
from ..evaluation.segmentation import label_map
from .deeplab import DeepLabV3Plus
from .deterministic import cross_entropy_mean
from .stage import Stage

AUX_WEIGHT = 0.4
HEADS = ("dl3", "aux")
# What the probabilities handed on can come from: one head, or the mean of both heads' probabilities.
PROBABILITY_SOURCES = HEADS + ("dl3+aux",)
HEADLINE_METRICS = ("mIoU", "mIoU_objects", "pixel_accuracy")


class SegmentationKeys(NamedTuple):
    dl3_logits: str
    aux_logits: str
    dl3_features: str


def segmentation_keys(stage_name: str) -> SegmentationKeys:
    """The batch keys a 2D stage named ``stage_name`` adds."""
    return SegmentationKeys(f"{stage_name}_dl3_logits", f"{stage_name}_aux_logits", f"{stage_name}_dl3_features")


def _ensemble(dl3_probabilities: torch.Tensor, aux_probabilities: torch.Tensor) -> torch.Tensor:
    return 0.5 * (dl3_probabilities + aux_probabilities)


def head_probabilities(dl3_logits: torch.Tensor, aux_logits: torch.Tensor, source: str) -> torch.Tensor:
    """(B, C, H, W) class probabilities from ``source`` in :data:`PROBABILITY_SOURCES`."""
    if source == "dl3":
        return dl3_logits.softmax(1)
    if source == "aux":
        return aux_logits.softmax(1)
    if source == "dl3+aux":
        return _ensemble(dl3_logits.softmax(1), aux_logits.softmax(1))
    raise ValueError(f"unknown segmentation head {source!r}: choose one of {PROBABILITY_SOURCES}")


def every_head_probabilities(dl3_logits: torch.Tensor, aux_logits: torch.Tensor) -> dict[str, torch.Tensor]:
    """:func:`head_probabilities` of every source in :data:`PROBABILITY_SOURCES`, each head's softmax
    taken once (the ensemble reuses both): the same tensors, two full-image softmaxes fewer."""
    dl3, aux = dl3_logits.softmax(1), aux_logits.softmax(1)
    return {"dl3": dl3, "aux": aux, "dl3+aux": _ensemble(dl3, aux)}


class SegmentationLoss(nn.Module):
    """Eq. 3: ``CE(DL3, Y) + aux_weight * CE(Aux, Y)``, mean over the labelled pixels of the batch,
    times ``weight`` in the cascade's summed loss (Eq. 7).

    ``weight=0`` takes the 2D supervision away: the network then learns only through what later
    stages take from it -- Table 2's row 2, the DL3 features fused "without 2D supervision". The
    two cross-entropies are still returned (``loss_dl3``, ``loss_aux``) to be logged.
    """

    def __init__(self, aux_weight: float = AUX_WEIGHT, ignore_index: int = SEG_IGNORE, weight: float = 1.0):
        super().__init__()
        if aux_weight < 0:
            raise ValueError(f"aux_weight must be >= 0, got {aux_weight}")
        if not weight >= 0:
            raise ValueError(f"weight must be >= 0, got {weight}")
        self.aux_weight = float(aux_weight)
        self.ignore_index = int(ignore_index)
        self.weight = float(weight)

    def extra_repr(self) -> str:
        return f"aux_weight={self.aux_weight}, ignore_index={self.ignore_index}, weight={self.weight}"

    def _cross_entropy(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if not (target != self.ignore_index).any():
            return logits.sum() * 0.0  # keeps the graph (and DDP's gradient bookkeeping) intact
        return cross_entropy_mean(logits, target, self.ignore_index)

    def forward(self, dl3_logits: torch.Tensor, aux_logits: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        if dl3_logits.shape != aux_logits.shape or dl3_logits.shape[-2:] != target.shape[-2:]:
            raise ValueError(f"SegmentationLoss: logits {tuple(dl3_logits.shape)} / {tuple(aux_logits.shape)} and "
                             f"target {tuple(target.shape)} must share (B, H, W)")
        target = target.long()
        dl3 = self._cross_entropy(dl3_logits, target)
        aux = self._cross_entropy(aux_logits, target)
        loss = dl3 + self.aux_weight * aux
        if self.weight != 1.0:  # the default adds no multiplication: the same bits as Eq. 3 alone
            loss = self.weight * loss  # 0 keeps the graph, so DDP still sees every parameter used
        return {"loss": loss, "loss_dl3": dl3, "loss_aux": aux}


class SegmentationStage(Stage):
    """Base of the 2D stages: a DeepLabV3+ on an input the subclass builds, the Eq. 3 loss, the mIoUs.

    Args:
        network: the segmentation network; its ``in_channels`` must match :meth:`network_input`.
        loss: Eq. 3.
        output_head: where :meth:`probabilities` takes the class probabilities it hands on (painting,
            2D-to-3D fusion) when the caller does not say: ``dl3``, ``aux`` or ``dl3+aux``.
        class_names: the segmentation labels, background first.
    """

    MODALITY = "2d"

    def __init__(self, network: DeepLabV3Plus, loss: SegmentationLoss | None = None, output_head: str = "dl3",
                 class_names: Sequence[str] = SEG_CLASS_NAMES):
        super().__init__()
        if output_head not in PROBABILITY_SOURCES:
            raise ValueError(f"{type(self).__name__}: output_head must be one of {PROBABILITY_SOURCES}, "
                             f"got {output_head!r}")
        if network.num_classes != len(class_names):
            raise ValueError(f"{type(self).__name__}: the network predicts {network.num_classes} classes but "
                             f"{len(class_names)} class names are given")
        self.network = network
        self.loss = loss if loss is not None else SegmentationLoss()
        self.output_head = output_head
        self.class_names = tuple(class_names)
        self.keys = segmentation_keys(self.NAME)
        num_classes = len(self.class_names)
        self.train_iou = nn.ModuleDict({"dl3": SegmentationIoU(num_classes, class_names=self.class_names),
                                        "aux": SegmentationIoU(num_classes, class_names=self.class_names)})
        self.val_iou = nn.ModuleDict({source: SegmentationIoU(num_classes, class_names=self.class_names)
                                      for source in PROBABILITY_SOURCES})
        self.last_validation: dict[str, dict[str, float]] = {}

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def network_input(self, batch: dict) -> torch.Tensor:
        """(B, in_channels, H, W): what the network sees. Subclasses define it."""
        raise NotImplementedError

    def forward(self, batch: dict) -> dict:
        out = self.network(self.network_input(batch))
        return {self.keys.dl3_logits: out["dl3_logits"], self.keys.aux_logits: out["aux_logits"],
                self.keys.dl3_features: out["dl3_features"]}

    def compute_loss(self, batch: dict) -> dict[str, torch.Tensor]:
        return self.loss(batch[self.keys.dl3_logits], batch[self.keys.aux_logits], batch[keys.SEG_GT])

    def probabilities(self, batch: dict, head: str | None = None) -> torch.Tensor:
        """(B, C, H, W) class probabilities of an output batch (one that holds this stage's logits)."""
        return head_probabilities(batch[self.keys.dl3_logits], batch[self.keys.aux_logits], head or self.output_head)

    # -- metrics (called by Stage's and CascadeModule's steps) --------------------------------------
    def update_metrics(self, batch: dict, split: str) -> None:
        target = batch[keys.SEG_GT]
        dl3, aux = batch[self.keys.dl3_logits].detach(), batch[self.keys.aux_logits].detach()
        if split == "train":
            self.train_iou["dl3"].update(label_map(dl3), target)
            self.train_iou["aux"].update(label_map(aux), target)
            return
        for source, probabilities in every_head_probabilities(dl3, aux).items():
            self.val_iou[source].update(label_map(probabilities), target)

    def reset_metrics(self, split: str) -> None:
        for metric in (self.train_iou if split == "train" else self.val_iou).values():
            metric.reset()

    def compute_metrics(self, split: str) -> dict[str, float]:
        """``{"<head>/mIoU": ..., ...}`` of the epoch, and resets the metrics of ``split``; the full
        per-label values of the validation metrics stay in ``last_validation``."""
        metrics = self.train_iou if split == "train" else self.val_iou
        flat: dict[str, float] = {}
        full: dict[str, dict[str, float]] = {}
        for name, metric in metrics.items():
            if not metric.update_called:
                continue
            values = {key: float(value) for key, value in metric.compute().items()}
            metric.reset()
            full[name] = values
            flat.update({f"{name}/{key}": values[key] for key in HEADLINE_METRICS})
        if split != "train":
            self.last_validation = full
        return flat
