"""CascadeModule: the stages of a cascade run in order over one batch dictionary, trained jointly.

``stages`` is an ordered mapping ``{name: Stage}`` (``cascade.stages`` of the config, each built from
the config group of the same name). Every step:

1. ``outputs = batch``; for each stage in order, ``outputs.update(stage(outputs))`` -- a stage sees
   the data and everything the stages before it added (the Seg3Dto2D stage reads the Proposer's
   proposals), and autograd connects them, so
2. the total loss, the sum of the stages' ``compute_loss(outputs)["loss"]`` (Eq. 7's sum of the
   stage losses), trains every stage end to end (Seg3Dto2D's loss reaches the Proposer through the
   fusion map's class distributions and boxes).

Logged per stage under its cascade name: ``<split>/<name>/<loss>`` every step (``train/loss`` is
the total; in training as ``..._step``, the rank's own, and ``..._epoch``, the mean over every
rank's batches), and ``<split>/<name>/<metric>`` every epoch from the stage's own metrics (3D AP of
the 3D stages on ``val``; mIoU of every 2D head on ``train`` and ``val``). Each optimiser step also
logs the gradients' 2-norm before clipping, ``train/<name>/grad_norm`` per stage and
``train/grad_norm`` over all of them -- the norms ``trainer.gradient_clip_val`` is compared with
(the latter, or with ``gradient_clip_scope="stage"`` each stage's) -- as ``..._step`` and, averaged
over the epoch's optimiser steps, ``..._epoch``: how often clipping engages, and whose gradients it
is that engage it.

**Recursion** (§3.5, ``recursions = k > 1``; evaluation only): after a pass, the 2D stage named by
``repaint_from`` (Seg3Dto2D) repaints the points with its class probabilities (head
``repaint_head``, :func:`mtc.models.painting.paint_points`), and the same stages run again on the
repainted points (the batch of pass k > 1 carries ``cascade_pass = k - 1``, so the stages' seeded
evaluation draws differ from pass to pass: :func:`mtc.models.stage.evaluation_generator`). The
detections are the ensemble of every pass's final candidates: all passes'
scored boxes go through the last 3D stage's post-processing (per-class NMS) together. Training
always runs one pass -- the paper trains the cascade once and applies it recursively -- so a
checkpoint evaluates at any depth: ``mtc-eval CKPT cascade.recursions=2``. It needs painted
points (the Proposer must read the paint it is given).

The optimiser gets one parameter group per modality over all stages (weight decay 0.01 for 3D,
1e-4 for 2D: supplement). Gradient-norm clipping (``trainer.gradient_clip_val``) acts on the norm of
all the cascade's gradients together, as the paper's (``gradient_clip_scope="global"``), or on each
stage's on its own (``"stage"``): the Proposer's norm is tens to thousands where the later stages'
is about 1, so with one global norm it is the Proposer's that sets every stage's scale factor
(what each scope trains to: docs/results.md). The run's configuration is stored in every checkpoint
(``checkpoint["mtc_config"]``) as plain containers, so checkpoints load with ``weights_only=True``.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import pytorch_lightning as pl
import torch
from pytorch_lightning.utilities.enums import GradClipAlgorithmType
from pytorch_lightning.utilities.warnings import PossibleUserWarning
from torch import nn

from ..checks import is_whole_number
from ..data import batch as keys
from .detector import DetectionStage
from .painting import paint_points
from .segmenter import PROBABILITY_SOURCES, SegmentationStage
from .stage import DEFAULT_WEIGHT_DECAY, RECURSION_PASS, Stage, batch_size, configure_modality_optimizers

# Added by a recursive forward: (boxes, scores, class probabilities) of every pass, concatenated over K.
ENSEMBLE_CANDIDATES = "cascade_candidates"

# What trainer.gradient_clip_val's norm is taken over: all the cascade's gradients, or each stage's.
GRADIENT_CLIP_SCOPES = ("global", "stage")

_HUSHED_SYNC_ADVICE: set[str] = set()


def hush_sync_dist_advice(names: Iterable[str]) -> None:
    """Silences Lightning's advice to log ``names`` with ``sync_dist=True``, for figures already
    reduced over every rank when they are logged. Lightning gives that advice (a PossibleUserWarning,
    35 of them in a painted 2d3d2d3d DDP run) for every epoch-level tensor it has not reduced itself,
    and cannot know these were; a filter per exact name, so its advice on any other figure remains."""
    for name in names:
        if name not in _HUSHED_SYNC_ADVICE:
            _HUSHED_SYNC_ADVICE.add(name)
            warnings.filterwarnings("ignore", category=PossibleUserWarning,
                                    message=re.escape(f"It is recommended to use `self.log({name!r}, ..., sync_dist=True)`"))


class CascadeModule(pl.LightningModule):
    def __init__(self, stages: Mapping[str, Stage], optimizer: Callable[..., torch.optim.Optimizer] | None = None,
                 scheduler: Callable[..., Any] | None = None, weight_decay: dict[str, float] | None = None,
                 name: str = "cascade", recursions: int = 1, repaint_from: str | None = None,
                 repaint_head: str = "dl3+aux", gradient_clip_scope: str = "global"):
        super().__init__()
        if not stages:
            raise ValueError("a cascade needs at least one stage")
        if gradient_clip_scope not in GRADIENT_CLIP_SCOPES:
            raise ValueError(f"gradient_clip_scope must be one of {GRADIENT_CLIP_SCOPES}, got {gradient_clip_scope!r}")
        if not is_whole_number(recursions, 1):
            raise ValueError(f"cascade.recursions must be a positive integer, got {recursions!r}")
        if recursions > 1:
            if repaint_from not in stages or not isinstance(stages[repaint_from], SegmentationStage):
                raise ValueError(f"cascade.recursions={recursions} repaints the points from a 2D stage of the cascade: "
                                 f"cascade.repaint_from={repaint_from!r} is not one of its 2D stages "
                                 f"{[n for n, s in stages.items() if isinstance(s, SegmentationStage)]}")
            if repaint_head not in PROBABILITY_SOURCES:
                raise ValueError(f"cascade.repaint_head must be one of {PROBABILITY_SOURCES}, got {repaint_head!r}")
        self.stages = nn.ModuleDict(dict(stages))
        self.recursions = recursions
        self.repaint_from = repaint_from
        self.repaint_head = repaint_head
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.weight_decay = dict(DEFAULT_WEIGHT_DECAY if weight_decay is None else weight_decay)
        self.gradient_clip_scope = gradient_clip_scope
        self.name = name
        self.mtc_config: dict | None = None
        # This rank's sums over the epoch's training batches: loss x batch size per key, and scenes.
        self._epoch_loss_sums: dict[str, torch.Tensor] = {}
        self._epoch_scenes = 0
        # This epoch's sums of the gradient norms over its optimiser steps (the same on every rank:
        # the gradients are reduced before the optimiser step), and the steps.
        self._epoch_grad_norm_sums: dict[str, torch.Tensor] = {}
        self._epoch_optimizer_steps = 0

    def __getitem__(self, name: str) -> Stage:
        return self.stages[name]

    @property
    def class_names(self) -> tuple[str, ...]:
        detector = self._detector(required=False)
        return detector[1].class_names if detector else ()

    def _detector(self, required: bool = True):
        """The stage whose boxes are the cascade's detections: the last one that makes detections."""
        found = [(name, stage) for name, stage in self.stages.items() if isinstance(stage, DetectionStage)]
        if not found and required:
            raise ValueError(f"cascade {self.name!r} has no 3D stage; its stages {list(self.stages)} make no detections")
        return found[-1] if found else None

    @property
    def makes_detections(self) -> bool:
        return self._detector(required=False) is not None

    def run_stages(self, batch: dict) -> dict:
        outputs = dict(batch)
        for stage in self.stages.values():
            outputs.update(stage(outputs))
        return outputs

    def forward(self, batch: dict) -> dict:
        outputs = self.run_stages(batch)
        passes = 1 if self.training else self.recursions
        if passes == 1:
            return outputs
        detector = self._detector()[1]
        candidates = [detector.candidates(outputs)]
        for recursion in range(1, passes):
            probabilities = self.stages[self.repaint_from].probabilities(outputs, self.repaint_head)
            repainted = paint_points(batch[keys.POINTS], batch[keys.POINT_PIXELS], probabilities)
            if repainted.shape != batch[keys.POINTS].shape:
                raise ValueError(f"cascade.recursions repaints points of {batch[keys.POINTS].shape[-1]} channels with "
                                 f"{probabilities.shape[1]} probabilities: the recursion needs points painted with the "
                                 "same classes (a cascade with a painter, e.g. 2d3d2d3d)")
            # The pass number gives the stages' evaluation draws a stream of their own each pass.
            outputs = self.run_stages({**batch, keys.POINTS: repainted, RECURSION_PASS: recursion})
            candidates.append(detector.candidates(outputs))
        outputs[ENSEMBLE_CANDIDATES] = tuple(torch.cat(parts, 1) for parts in zip(*candidates))
        return outputs

    def detections(self, outputs: dict) -> list[dict[str, torch.Tensor]]:
        """The last 3D stage's detections; with recursion, of every pass's candidates together."""
        detector = self._detector()[1]
        if ENSEMBLE_CANDIDATES in outputs:
            boxes, scores, class_probs = outputs[ENSEMBLE_CANDIDATES]
            return detector.postprocess(boxes, scores, class_probs, outputs[keys.POINTS])
        return detector.detections(outputs)

    def compute_losses(self, outputs: dict) -> dict[str, dict[str, torch.Tensor]]:
        return {name: stage.compute_loss(outputs) for name, stage in self.stages.items()}

    # -- Lightning ----------------------------------------------------------------------------------
    def _step(self, batch: dict, split: str) -> tuple[dict, torch.Tensor]:
        # One pass, in validation too: the losses and each stage's AP are those of one pass, which
        # is what training optimises; the recursive passes and their ensemble (cascade.recursions)
        # are measured by the evaluation after the fit (mtc.engine.evaluate, mtc-eval), which would
        # otherwise pay for passes whose ensemble the stages' validation AP never sees.
        outputs = self.run_stages(batch)
        losses = self.compute_losses(outputs)
        total = torch.stack([stage_losses["loss"] for stage_losses in losses.values()]).sum()
        flat = {f"{split}/{name}/{key}": value.detach() for name, stage_losses in losses.items()
                for key, value in stage_losses.items()}
        flat[f"{split}/loss"] = total.detach()
        size = batch_size(batch)
        if split == "train":
            # Each step's value as this rank has it (a collective every step would cost more than the
            # figure is worth); the epoch's mean over every rank's batches is logged by
            # on_train_epoch_end. The names are those Lightning gives a value logged on both
            # (<key>_step, <key>_epoch), which the curves read.
            self.log_dict({f"{key}_step": value for key, value in flat.items()}, batch_size=size,
                          on_step=True, on_epoch=False)
            for key, value in flat.items():  # float32 as Lightning logged them: a bf16 sum stops growing
                self._epoch_loss_sums[key] = self._epoch_loss_sums.get(key, 0) + value.float() * size
            self._epoch_scenes += size
        else:
            self.log_dict(flat, batch_size=size, on_step=False, on_epoch=True, sync_dist=True)
        for stage in self.stages.values():
            stage.update_metrics(outputs, split)
        return outputs, total

    def training_step(self, batch: dict, batch_index: int) -> torch.Tensor:
        return self._step(batch, "train")[1]

    def validation_step(self, batch: dict, batch_index: int) -> None:
        self._step(batch, "val")

    def _log_epoch_metrics(self, split: str) -> None:
        for name, stage in self.stages.items():
            metrics = stage.compute_metrics(split)
            if metrics:  # torchmetrics states are already reduced over the DDP ranks
                self._log_reduced({f"{split}/{name}/{key}": float(value) for key, value in metrics.items()})

    def _log_reduced(self, figures: dict[str, float]) -> None:
        """Logs epoch figures that every rank already holds reduced over all ranks."""
        hush_sync_dist_advice(figures)
        self.log_dict(figures, on_step=False, on_epoch=True)

    def _reset_epoch_losses(self) -> None:
        self._epoch_loss_sums, self._epoch_scenes = {}, 0
        self._epoch_grad_norm_sums, self._epoch_optimizer_steps = {}, 0

    def gradient_norms(self) -> dict[str, torch.Tensor]:
        """``{"train/<stage>/grad_norm": 2-norm of that stage's gradients, ..., "train/grad_norm": of
        all}``; stages without gradients are left out (no entry at all when none has any)."""
        norms = {}
        for name, stage in self.stages.items():
            grads = [p.grad for p in stage.parameters() if p.grad is not None]
            if grads:
                norms[f"train/{name}/grad_norm"] = torch.nn.utils.get_total_norm(grads).detach().float()
        if norms:
            # The stages partition the parameters, so their norms make up the whole one.
            norms["train/grad_norm"] = torch.linalg.vector_norm(torch.stack(list(norms.values())))
        return norms

    def on_before_optimizer_step(self, optimizer) -> None:
        # Lightning calls this after the backward (and AMP's unscaling) and before it clips.
        norms = self.gradient_norms()
        if not norms:
            return
        self.log_dict({f"{key}_step": value for key, value in norms.items()}, on_step=True, on_epoch=False)
        for key, value in norms.items():
            self._epoch_grad_norm_sums[key] = self._epoch_grad_norm_sums.get(key, 0) + value
        self._epoch_optimizer_steps += 1

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None) -> None:
        # Lightning calls this after the backward (DDP's all-reduce and AMP's unscaling included), so
        # every rank clips the same gradients by the same factors.
        algorithm = GradClipAlgorithmType(gradient_clip_algorithm or GradClipAlgorithmType.NORM)
        if self.gradient_clip_scope == "global" or not gradient_clip_val or algorithm != GradClipAlgorithmType.NORM:
            # Clipping by value is per element: its scope changes nothing.
            self.clip_gradients(optimizer, gradient_clip_val, gradient_clip_algorithm)
            return
        if getattr(self.trainer.precision_plugin, "scaler", None) is not None and getattr(
                optimizer, "_step_supports_amp_scaling", False):
            # Lightning's own clipping refuses this too: such an optimiser (a fused one) unscales the
            # gradients inside its step, so they would be clipped while still multiplied by the loss scale.
            raise RuntimeError(f"recipe.gradient_clip_scope=stage: {type(optimizer).__name__} unscales the gradients "
                               "inside its step (a fused optimiser), so they cannot be clipped before it; "
                               "use a non-fused optimiser or precision without a loss scale (32, bf16-mixed)")
        for stage in self.stages.values():
            with_gradients = [p for p in stage.parameters() if p.grad is not None]
            if with_gradients:
                torch.nn.utils.clip_grad_norm_(with_gradients, float(gradient_clip_val))

    def on_train_start(self) -> None:
        self._reset_epoch_losses()  # a fit resumed mid-epoch skips on_train_epoch_start

    def on_train_epoch_start(self) -> None:
        self._reset_epoch_losses()

    def _log_epoch_losses(self) -> None:
        """The epoch's training losses, each the mean over every rank's scenes.

        Reduced here, not by Lightning's ``sync_dist``: Lightning reduces such a value when a
        figure is first asked for, and at an epoch's end the progress bar asks first -- on rank 0
        alone, before this hook -- so rank 0's all-reduce met the other ranks' gather of the train
        mIoU below, and a DDP run with a progress bar hung at the end of its first epoch. The
        module's collectives of the epoch's end are all in this hook, in the same order on every
        rank, and the training logs hold no ``sync_dist`` value for the bar to start one (a
        ``sync_dist=True, on_epoch=True`` log in ``training_step`` would bring the hang back). Every
        rank has these sums under the same keys: the sampler gives every rank as many batches, and
        every stage returns the same loss keys each step."""
        if not self._epoch_loss_sums:
            return
        names = sorted(self._epoch_loss_sums)
        sums = torch.stack([self._epoch_loss_sums[name] for name in names]
                           + [torch.tensor(float(self._epoch_scenes), device=self.device)])
        total = self.trainer.strategy.reduce(sums, reduce_op="sum")
        self._log_reduced({f"{name}_epoch": float(value) for name, value in zip(names, total[:-1] / total[-1])})
        if self._epoch_optimizer_steps:  # every rank's gradients are the same: no reduction
            self._log_reduced({f"{name}_epoch": float(value) / self._epoch_optimizer_steps
                               for name, value in self._epoch_grad_norm_sums.items()})
        self._reset_epoch_losses()

    def on_train_epoch_end(self) -> None:
        self._log_epoch_losses()
        self._log_epoch_metrics("train")

    def on_validation_epoch_end(self) -> None:
        self._log_epoch_metrics("val")

    def configure_optimizers(self):
        return configure_modality_optimizers(self, [(stage.MODALITY, stage) for stage in self.stages.values()])

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if self.mtc_config is not None:
            checkpoint["mtc_config"] = self.mtc_config
