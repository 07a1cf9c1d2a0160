"""What every stage LightningModule shares: the step protocol, the optimiser recipe, the checkpointed config.

The protocol (OpenPCDet's: one batch dictionary through an ordered list of stages):

* ``forward(batch) -> dict`` reads the keys it needs (:mod:`mtc.data.batch`, or keys an earlier
  stage added) and returns the keys it adds;
* ``compute_loss(batch) -> {"loss": ..., ...}`` on the batch *with* those keys merged in;
* ``update_metrics(batch, split)`` / ``compute_metrics(split) -> {name: float}`` accumulate and
  return the stage's epoch metrics (``split`` is ``"train"`` or ``"val"``).

The same module trains alone (the steps below) or inside :class:`mtc.models.cascade.CascadeModule`,
which calls the same four methods stage after stage; losses and metrics are logged as
``<split>/<stage NAME>/<name>`` either way.

Checkpoints stay ``torch.load(weights_only=True)``-safe: the stage never pickles its injected parts
(``save_hyperparameters`` is not used); the entry point stores the run's resolved configuration as
plain containers under ``checkpoint["mtc_config"]``, and :func:`mtc.engine.checkpoint.load_model`
rebuilds the model from it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import pytorch_lightning as pl
import torch
from torch import nn

DEFAULT_WEIGHT_DECAY = {"3d": 0.01, "2d": 1e-4}


def batch_size(batch: dict) -> int:
    from ..data.batch import SCENE_ID

    return len(batch[SCENE_ID])


def modality_parameter_groups(parts: Iterable[tuple[str, nn.Module]], weight_decay: dict[str, float]) -> list[dict]:
    """One optimiser parameter group per modality: the paper decays 3D parameters by 0.01, 2D by 1e-4."""
    groups: dict[str, list[nn.Parameter]] = {}
    seen: set[int] = set()
    for modality, module in parts:
        if modality not in weight_decay:
            raise KeyError(f"no weight decay configured for modality {modality!r} (have {sorted(weight_decay)})")
        for parameter in module.parameters():
            if parameter.requires_grad and id(parameter) not in seen:
                seen.add(id(parameter))
                groups.setdefault(modality, []).append(parameter)
    return [{"params": params, "weight_decay": float(weight_decay[m]), "name": m} for m, params in groups.items()]


def configure_modality_optimizers(module, parts: Iterable[tuple[str, nn.Module]]):
    """``configure_optimizers`` of a module with ``optimizer_factory``, ``scheduler_factory`` and
    ``weight_decay`` (a stage or a cascade): one parameter group per modality, epoch-wise scheduler."""
    if module.optimizer_factory is None:
        raise RuntimeError(f"{type(module).__name__} was built without an optimizer: pass one "
                           "(the training entry point takes it from the recipe config group)")
    optimizer = module.optimizer_factory(modality_parameter_groups(parts, module.weight_decay))
    if module.scheduler_factory is None:
        return optimizer
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": module.scheduler_factory(optimizer),
                                                     "interval": "epoch"}}


class Stage(pl.LightningModule):
    """Base of the stage modules. ``MODALITY`` says which weight decay its parameters take."""

    MODALITY = "3d"
    NAME = "stage"

    def __init__(self, optimizer: Callable[..., torch.optim.Optimizer] | None = None,
                 scheduler: Callable[..., Any] | None = None, weight_decay: dict[str, float] | None = None):
        super().__init__()
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.weight_decay = dict(DEFAULT_WEIGHT_DECAY if weight_decay is None else weight_decay)
        self.mtc_config: dict | None = None  # set by the entry point; saved in every checkpoint

    # -- the protocol (subclasses define forward and compute_loss; metrics are optional) -------------
    def compute_loss(self, batch: dict) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def update_metrics(self, batch: dict, split: str) -> None:
        """Accumulate this batch into the ``split`` metrics (nothing by default)."""

    def compute_metrics(self, split: str) -> dict[str, float]:
        """The ``split`` metrics of the epoch, resetting them (none by default)."""
        return {}

    def run(self, batch: dict) -> dict:
        """The batch with this stage's outputs merged in."""
        return {**batch, **self(batch)}

    def training_step(self, batch: dict, batch_index: int) -> torch.Tensor:
        outputs = self.run(batch)
        losses = self.compute_loss(outputs)
        self.log_losses("train", losses, batch_size=batch_size(batch))
        self.update_metrics(outputs, "train")
        return losses["loss"]

    def validation_step(self, batch: dict, batch_index: int) -> None:
        outputs = self.run(batch)
        self.log_losses("val", self.compute_loss(outputs), batch_size=batch_size(batch))
        self.update_metrics(outputs, "val")

    def on_train_epoch_end(self) -> None:
        self.log_metrics("train", self.compute_metrics("train"))

    def on_validation_epoch_end(self) -> None:
        self.log_metrics("val", self.compute_metrics("val"))

    def log_metrics(self, split: str, metrics: dict[str, float]) -> None:
        if metrics:
            # Already reduced over ranks by the torchmetrics states.
            self.log_dict({f"{split}/{self.NAME}/{key}": float(value) for key, value in metrics.items()})

    def parameter_parts(self) -> list[tuple[str, nn.Module]]:
        return [(self.MODALITY, self)]

    def configure_optimizers(self):
        return configure_modality_optimizers(self, self.parameter_parts())

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if self.mtc_config is not None:
            checkpoint["mtc_config"] = self.mtc_config

    def log_losses(self, prefix: str, losses: dict[str, torch.Tensor], batch_size: int) -> None:
        self.log_dict({f"{prefix}/{self.NAME}/{key}": value.detach() for key, value in losses.items()},
                      batch_size=batch_size, on_step=prefix == "train", on_epoch=True,
                      prog_bar=False, sync_dist=prefix != "train")
