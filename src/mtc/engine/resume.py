"""Exact resume: what Lightning's checkpoint leaves out, stored by two callbacks.

``mtc-train ... ckpt_path=last`` after a kill continues as if the run had never stopped -- same
samples, same dropout masks, same final weights on CPU with a fixed seed -- when the checkpoint holds:

* weights, optimizer, LR scheduler, epoch and batch counters: Lightning's own checkpoint;
* where in the epoch the run was: :class:`DataPosition`. Lightning restores its batch counter
  but not the data loader (ours is not ``state_dict``-able), so it would restart the epoch's data
  from the beginning; ``DataPosition`` hands the DataModule the number of batches done, and its
  :class:`~mtc.data.dataset.EpochSampler` skips them (data are a pure function of seed, epoch
  and position);
* the global random state of torch (CPU, and CUDA when present), numpy and Python:
  :class:`RNGState`. Lightning does not save it; dropout and the fusion dropout of the 2D
  predictions draw from torch's global generator.

Both states are plain tensors, ints and lists, so checkpoints still load with
``torch.load(path, weights_only=True)``. ``build_trainer`` adds both callbacks to every trainer.

Under DDP each rank's checkpoint state is rank 0's (only rank 0 writes): every rank is seeded
alike by ``pl.seed_everything`` and runs the same operations, so their streams agree.
"""

from __future__ import annotations

import random
import warnings
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
from pytorch_lightning.callbacks import Callback
from pytorch_lightning.utilities import rank_zero_warn


def collect_rng_state() -> dict[str, Any]:
    """The global random states as weights-only-safe values (tensors, ints, lists, strings)."""
    kind, keys, position, has_gauss, cached_gauss = np.random.get_state()
    version, python_state, gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)), "position": int(position),
                  "has_gauss": int(has_gauss), "cached_gauss": float(cached_gauss)},
        "python": {"version": int(version), "state": list(python_state), "gauss": gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["torch_cuda"] = list(torch.cuda.get_rng_state_all())
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`collect_rng_state`."""
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state((numpy_state["kind"], numpy_state["keys"].numpy().astype(np.uint32),
                         numpy_state["position"], numpy_state["has_gauss"], numpy_state["cached_gauss"]))
    python_state = state["python"]
    random.setstate((python_state["version"], tuple(python_state["state"]), python_state["gauss"]))
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["torch_cuda"])


class RNGState(Callback):
    """Saves the global random states in every checkpoint; a resumed run sets them back just before
    its first training batch, the point of the stream where the interrupted run saved them (data
    loading between the two draws from per-sample generators, not from these)."""

    def __init__(self) -> None:
        self._pending: dict[str, Any] | None = None

    def state_dict(self) -> dict[str, Any]:
        return collect_rng_state()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._pending = state_dict

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        if self._pending is not None:
            restore_rng_state(self._pending)
            self._pending = None


class DataPosition(Callback):
    """Saves how many training batches of the current epoch are done; on resume, tells the
    DataModule (``resume_training(epoch, batches_done)``) before Lightning asks for the loader.

    The count is taken in ``on_train_batch_end``, which runs before ModelCheckpoint's (Lightning
    moves checkpoint callbacks last), so a step checkpoint counts the batch it follows.
    """

    def __init__(self) -> None:
        self.epoch = 0
        self.batches_done = 0
        self._trainer: pl.Trainer | None = None

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self._trainer = trainer

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.epoch, self.batches_done = trainer.current_epoch, 0

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        self.epoch, self.batches_done = trainer.current_epoch, batch_idx + 1

    def state_dict(self) -> dict[str, int]:
        return {"epoch": int(self.epoch), "batches_done": int(self.batches_done)}

    def load_state_dict(self, state_dict: dict[str, int]) -> None:
        self.epoch, self.batches_done = int(state_dict["epoch"]), int(state_dict["batches_done"])
        datamodule = getattr(self._trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is not None and hasattr(datamodule, "resume_training"):
            datamodule.resume_training(self.epoch, self.batches_done)
            # Lightning cannot see that the loader resumes (it is not state_dict-able) and says so.
            warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before the epoch")
        elif self.batches_done:
            rank_zero_warn(f"DataPosition: the checkpoint stopped after {self.batches_done} batches of epoch "
                           f"{self.epoch}, but the data module has no resume_training(); the epoch's data restart "
                           "from its beginning.")


def resume_callbacks() -> list[Callback]:
    """The callbacks an exactly resumable run needs (see the module docstring)."""
    return [RNGState(), DataPosition()]
