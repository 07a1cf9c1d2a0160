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

**DDP.** ``pl.seed_everything`` seeds every rank alike, which the model's initialisation needs;
for training, :class:`RNGState` then gives each rank a stream of its own (rank 0 keeps the seed's,
rank ``r`` is reseeded from ``(seed, r)``), or every rank would draw the same dropout masks, fusion
dropout and point samplings for its different scenes. A checkpoint stores every rank's state
(gathered; only rank 0 writes the file), and each rank of a resume restores its own.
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

from ..data.dataset import distributed_world
from ..seeding import stream_seed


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
        # One state per GPU the saving process saw; a resume on a machine with fewer GPUs restores
        # those it has (set_rng_state_all indexed past them: an IndexError at the first batch).
        saved, present = state["torch_cuda"], torch.cuda.device_count()
        if len(saved) > present:
            rank_zero_warn(f"the checkpoint holds the CUDA random streams of {len(saved)} GPUs and this machine "
                           f"has {present}: those of GPUs {present}-{len(saved) - 1} are not restored")
        for index, device_state in enumerate(saved[:present]):
            torch.cuda.set_rng_state(device_state, device=index)


def seed_rank_stream(seed: int, rank: int, *salt: int) -> None:
    """Reseeds torch (every device), numpy and Python's global generators for ``rank``'s stream."""
    rank_seed = stream_seed(seed, rank, *salt)
    torch.manual_seed(rank_seed)
    np.random.seed(rank_seed & 0xFFFFFFFF)
    random.seed(rank_seed)


class RNGState(Callback):
    """The global random streams of training: one per rank, saved in every checkpoint and set back
    by a resume just before its first training batch, the point of the stream where the interrupted
    run saved them (data loading between the two draws from per-sample generators, not from these).

    A single process keeps the stream of the run's seed (``pl.seed_everything``; Lightning seeds it
    again when it sets DDP up), and so does rank 0 of DDP; rank ``r > 0`` is reseeded from
    ``(seed, r)`` when training starts. The checkpoint holds ``{"ranks": [state of rank 0, state of
    rank 1, ...]}`` (one written before the streams were per rank holds the one state every rank
    shared). A resume with as many processes restores each rank's own; with another number, the
    ranks the checkpoint has no state for start new streams, with a warning that the resume is not
    exact.

    ``state_dict`` gathers the states from every rank, so a checkpoint must be saved by all ranks
    together, as Lightning's own callbacks do; a save from one rank alone (a signal handler, an
    exception on one rank) would wait for the others -- as Lightning's ``save_checkpoint`` barrier
    already does.
    """

    def __init__(self) -> None:
        self._pending: dict[str, Any] | None = None
        self._world = (1, 0)

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self._world = distributed_world()  # the fit's process group, set up before this hook

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        world, rank = self._world
        if world > 1 and rank > 0:
            seed_rank_stream(torch.initial_seed(), rank)

    def state_dict(self) -> dict[str, Any]:
        state = collect_rng_state()
        world, _ = self._world
        if world == 1:
            return {"ranks": [state]}
        # A collective: Lightning builds a checkpoint's contents on every rank (save_checkpoint is
        # called by all of them) and writes it on rank 0 only.
        gathered: list[Any] = [None] * world
        torch.distributed.all_gather_object(gathered, state)
        return {"ranks": gathered}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._pending = state_dict

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        if self._pending is None:
            return
        stored, self._pending = self._pending, None
        states = stored["ranks"] if "ranks" in stored else [stored]
        world, rank = self._world
        if "ranks" not in stored and world > 1:
            rank_zero_warn("RNGState: the checkpoint was written before each DDP rank had a random stream of its own "
                           "(every rank drew rank 0's): the ranks other than 0 start new streams, so the resume is not "
                           "exact.")
        elif len(states) != world:
            rank_zero_warn(f"RNGState: the checkpoint holds the random streams of {len(states)} process(es) and "
                           f"this run has {world}: the ranks beyond them start new streams, so the resume is not "
                           "exact.")
        if rank < len(states):
            restore_rng_state(states[rank])
        else:
            # torch.initial_seed() is this rank's stream seed of on_train_start here; salted with the
            # step, so that the new stream is not the one this rank began the run with.
            seed_rank_stream(torch.initial_seed(), rank, trainer.global_step)


class DataPosition(Callback):
    """Saves how many training batches of the current epoch are done; on resume, tells the
    DataModule (``resume_training(epoch, batches_done)``) before Lightning asks for the loader.

    The count is taken in ``on_train_batch_end``, which runs before ModelCheckpoint's (Lightning
    moves checkpoint callbacks last), so a step checkpoint counts the batch it follows.

    The skip is ``batches_done`` batches of the epoch's order as the run drew it, so a mid-epoch
    resume must draw the same order: with the epoch's length the state keeps the number of
    processes and the DataModule's ``training_order()`` (scenes, seed, batch size), and a resume
    of a checkpoint that stopped mid-epoch with any of them changed is refused, naming them
    (another batch size skipped another number of scenes than were trained on; another seed or
    world, other scenes). mtc-train makes the same check before the fit
    (:func:`check_resumed_training_order`), so that a refused resume rewrites none of the run's files.

    *Mid-epoch* is Lightning's notion: a checkpoint written before the epoch's ``on_train_epoch_end``
    -- a step checkpoint, also on the epoch's last batch, or one written when a validation ends --
    is resumed *in* that epoch, at its batch counter (with another batch size, at the wrong scene
    even where every batch was done); only one written at or after ``on_train_epoch_end`` (this
    callback's runs first, ModelCheckpoint's last) starts the next epoch afresh, with any order.
    ``epoch_ended`` tells them apart; mtc's epoch checkpoints are written there
    (conf/callbacks: ``save_on_train_epoch_end``).
    """

    def __init__(self) -> None:
        self.epoch = 0
        self.batches_done = 0
        self.epoch_ended = False
        self.batches_in_epoch: int | None = None
        self.order: dict[str, int] | None = None
        self._trainer: pl.Trainer | None = None

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self._trainer = trainer

    def _take_order(self, trainer: pl.Trainer) -> None:
        batches = trainer.num_training_batches
        self.batches_in_epoch = int(batches) if batches != float("inf") else None
        self.order = training_order(trainer.world_size, getattr(trainer, "datamodule", None))

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # A resume in the middle of an epoch gets no on_train_epoch_start for it: the order taken
        # here (checked equal to the checkpoint's, or absent from an older one) is this run's.
        self._take_order(trainer)

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.epoch, self.batches_done, self.epoch_ended = trainer.current_epoch, 0, False
        self._take_order(trainer)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        self.epoch, self.batches_done, self.epoch_ended = trainer.current_epoch, batch_idx + 1, False

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # Lightning calls it also where trainer.max_steps (or an early stop) ends the fit mid-epoch.
        self.epoch_ended = self.batches_in_epoch is None or self.batches_done >= self.batches_in_epoch

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"epoch": int(self.epoch), "batches_done": int(self.batches_done),
                                 "epoch_ended": bool(self.epoch_ended)}
        if self.batches_in_epoch is not None:
            state["batches_in_epoch"] = self.batches_in_epoch
        if self.order is not None:
            state["order"] = dict(self.order)
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        # Checkpoints written before the epoch's length and order were stored hold neither.
        self.epoch, self.batches_done = int(state_dict["epoch"]), int(state_dict["batches_done"])
        self.epoch_ended = bool(state_dict.get("epoch_ended", False))
        self.batches_in_epoch = state_dict.get("batches_in_epoch")
        self.order = state_dict.get("order")
        datamodule = getattr(self._trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is not None and hasattr(datamodule, "resume_training"):
            # mtc-train checks this before the fit (check_resumed_training_order); a fit of one's own, here.
            check_same_training_order(state_dict, training_order(self._trainer.world_size, datamodule))
            datamodule.resume_training(self.epoch, self.batches_done)
            # Lightning cannot see that the loader resumes (it is not state_dict-able) and says so.
            warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before the epoch")
        elif self.batches_done:
            rank_zero_warn(f"DataPosition: the checkpoint stopped after {self.batches_done} batches of epoch "
                           f"{self.epoch}, but the data module has no resume_training(); the epoch's data restart "
                           "from its beginning.")


def stopped_mid_epoch(position: dict[str, Any]) -> bool:
    """Whether Lightning resumes a :class:`DataPosition` state's checkpoint inside an epoch some of
    whose batches were done: one written before the epoch's end (see the class)."""
    return int(position["batches_done"]) > 0 and not position.get("epoch_ended", False)


def order_to_keep(position: dict[str, Any] | None) -> dict[str, int] | None:
    """The training order a resume of a :class:`DataPosition` state must draw: the stored one of a
    checkpoint that stopped mid-epoch; None at an epoch's end, or for a state older than the order."""
    return position.get("order") if position is not None and stopped_mid_epoch(position) else None


def training_order(world_size: int, datamodule: Any) -> dict[str, int] | None:
    """The number of processes and the DataModule's ``training_order()`` (None without one):
    what, with the epoch, fixes the scenes of each training batch (:class:`DataPosition`)."""
    if datamodule is None or not hasattr(datamodule, "training_order"):
        return None
    return {"processes": int(world_size), **datamodule.training_order()}


def check_resumed_training_order(position: dict[str, Any] | None, world_size: int, datamodule: Any,
                                 named: str = "ckpt_path") -> None:
    """mtc-train's check, before the fit and before the run's config.yaml is rewritten, of the
    :class:`DataPosition` state ``position`` of the checkpoint it resumes
    (:func:`check_same_training_order`); sets the DataModule's training split up to read its order,
    only where the checkpoint stopped mid-epoch. ``named``: how the refusal names the resume."""
    if order_to_keep(position) is None:
        return
    if hasattr(datamodule, "training_order"):
        datamodule.setup("fit")
    check_same_training_order(position, training_order(world_size, datamodule), named)


def check_resumed_epoch_end(position: dict[str, Any] | None, max_steps: int, named: str = "ckpt_path") -> None:
    """A checkpoint written at an epoch's end, resumed with ``trainer.max_steps`` set: Lightning 2.6
    then restarts every fit (``_FitLoop.restarting`` under iteration-based training), runs that
    epoch's end once more and counts the epoch twice, so the resumed run ended an epoch early, with
    other weights than the uninterrupted one. ConfigError naming the key, before the fit."""
    if position is None or not position.get("epoch_ended") or int(max_steps) == -1:
        return
    from .build import ConfigError

    raise ConfigError(f"{named}: the checkpoint was written at the end of epoch {position['epoch']}, and Lightning "
                      f"resumes such a checkpoint with trainer.max_steps={max_steps} by running that epoch's end again "
                      "and counting the epoch twice (the run would end an epoch early); bound the resumed run with "
                      "trainer.max_epochs instead (trainer.max_steps=-1)")


# What a user changes to change each entry of a training order, for the refusal's words.
ORDER_SETTINGS = {"processes": "trainer.devices x trainer.num_nodes", "batch_size": "data.batch_size",
                  "seed": "seed / data.seed", "scenes": "the training split", "scene_ids_crc32": "the training split"}


def check_same_training_order(position: dict[str, Any], now: dict[str, int] | None,
                              named: str = "ckpt_path") -> None:
    """ConfigError naming every entry of the training order ``now`` (:func:`training_order`) that
    differs from the one a checkpoint that stopped mid-epoch was trained with (its
    :class:`DataPosition` state ``position``); an entry only one side has is not compared (an order
    entry newer than the run). Nothing to check at an epoch's end, or without a stored order."""
    stored = order_to_keep(position)
    if now is None or stored is None:
        return
    epoch, batches_done, batches_in_epoch = (position["epoch"], position["batches_done"],
                                             position.get("batches_in_epoch"))
    changed = [key for key in stored if key in now and int(now[key]) != int(stored[key])]
    if "scenes" in changed:  # another count: the ids differ too, and saying so adds nothing
        changed = [key for key in changed if key != "scene_ids_crc32"]
    if not changed:
        return
    from .build import ConfigError

    def said(key: str) -> str:
        if key == "scene_ids_crc32":
            return f"{ORDER_SETTINGS[key]}: other scene ids, as many as the checkpoint's"
        return f"{ORDER_SETTINGS[key]}: {key.replace('_', ' ')} {now[key]} (the checkpoint's: {stored[key]})"

    if batches_in_epoch is not None and int(batches_done) >= int(batches_in_epoch):
        where = (f"was written before epoch {epoch} ended (after all its {batches_done} batches: at a step "
                 "checkpoint, or when a validation ended), so Lightning resumes it inside that epoch")
    else:
        of = f" of {batches_in_epoch}" if batches_in_epoch is not None else ""
        where = f"stopped mid-epoch, after {batches_done}{of} batches of epoch {epoch}"
    raise ConfigError(
        f"{named}: the checkpoint {where}, and this run would not continue that epoch's data where it "
        f"stopped: {'; '.join(said(key) for key in changed)}. "
        "Resume with the checkpoint's values until the epoch ends, or resume from a checkpoint "
        "written at an epoch's end (ckpt_path=<run>/checkpoints/epochNNN.ckpt), whose next epoch starts afresh "
        "with any of them")


def resume_callbacks() -> list[Callback]:
    """The callbacks an exactly resumable run needs (see the module docstring)."""
    return [RNGState(), DataPosition()]
