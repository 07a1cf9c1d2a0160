"""What every stage LightningModule shares: the step protocol, and the optimiser's parameter groups.

The protocol (OpenPCDet's: one batch dictionary through an ordered list of stages):

* ``forward(batch) -> dict`` reads the keys it needs (:mod:`mtc.data.batch`, or keys an earlier
  stage added) and returns the keys it adds;
* ``compute_loss(batch) -> {"loss": ..., ...}`` on the batch *with* those keys merged in;
* ``update_metrics(batch, split)`` / ``compute_metrics(split) -> {name: float}`` accumulate and
  return the stage's epoch metrics (``split`` is ``"train"`` or ``"val"``).

A stage is trained, checkpointed and logged by :class:`mtc.models.cascade.CascadeModule`, which
calls these methods stage after stage; a stage trains alone as a one-stage cascade (``cascade=3d``,
``cascade=2d``). Stages never pickle their injected parts (``save_hyperparameters`` is not used), so
checkpoints stay ``torch.load(weights_only=True)``-safe.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable

import pytorch_lightning as pl
import torch
from torch import nn

from ..seeding import stream_seed

DEFAULT_WEIGHT_DECAY = {"3d": 0.01, "2d": 1e-4}

# Added by CascadeModule to the batch of each evaluation-only recursive pass: 1, 2, ... (absent: 0).
RECURSION_PASS = "cascade_pass"


def evaluation_generator(seed: int, stream: str, batch: dict | None = None) -> torch.Generator:
    """A CPU generator for one module's evaluation-mode draws, seeded from ``seed``, the module's
    ``stream`` name and the batch's recursive pass (:data:`RECURSION_PASS`).

    Seg3Dto2D's fusion and the Refiner both begin with a permutation of the same N points
    (:func:`mtc.models.fusion.sampling_priorities`). Seeded alike, the Refiner's RoI points were the
    very points the fusion map had written for each proposal, and every recursive pass drew the
    first pass's points again: couplings that training, whose draws follow one another on one
    global stream, never has.
    """
    recursion = int(batch.get(RECURSION_PASS, 0)) if batch is not None else 0
    return torch.Generator().manual_seed(stream_seed(seed, zlib.crc32(stream.encode()), recursion))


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
    """Base of the stage modules. ``NAME`` names the stage; ``MODALITY`` says which weight decay its
    parameters take in the cascade's optimiser."""

    MODALITY = "3d"
    NAME = "stage"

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
