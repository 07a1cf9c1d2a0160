"""What every stage LightningModule shares: the optimiser recipe and the checkpointed configuration.

A stage reads the keys of the batch dictionary it needs and returns the keys it adds (see
:mod:`mtc.data.batch`); the same module trains alone (``training_step``) or inside a cascade.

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

    def parameter_parts(self) -> list[tuple[str, nn.Module]]:
        return [(self.MODALITY, self)]

    def configure_optimizers(self):
        if self.optimizer_factory is None:
            raise RuntimeError(f"{type(self).__name__} was built without an optimizer: pass one "
                               "(the training entry point takes it from the recipe config group)")
        optimizer = self.optimizer_factory(modality_parameter_groups(self.parameter_parts(), self.weight_decay))
        if self.scheduler_factory is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": self.scheduler_factory(optimizer),
                                                         "interval": "epoch"}}

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if self.mtc_config is not None:
            checkpoint["mtc_config"] = self.mtc_config

    def log_losses(self, prefix: str, losses: dict[str, torch.Tensor], batch_size: int) -> None:
        self.log_dict({f"{prefix}/{self.NAME}/{key}": value.detach() for key, value in losses.items()},
                      batch_size=batch_size, on_step=prefix == "train", on_epoch=True,
                      prog_bar=False, sync_dist=prefix != "train")
