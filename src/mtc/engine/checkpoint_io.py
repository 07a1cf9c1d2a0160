"""``AtomicCheckpointIO``: Lightning checkpoints written so that a crash never truncates a good one.

Lightning's ``TorchCheckpointIO`` serialises into memory and then writes through an fsspec
transaction, whose local implementation writes a temporary file in the *system* temp folder and
``shutil.move``-s it onto the target. When the temp folder is on another file system than the run
(a tmpfs ``/tmp``, a cluster's scratch disk) that move is a copy onto the target, and a job killed
during it leaves a truncated ``last.ckpt`` where a good one stood; nothing is fsync'ed either.

This plugin writes local checkpoints with :func:`mtc.io.atomic_write`: a temporary file in the
target's own folder, flushed and fsync'ed, then ``os.replace``-d over the target in one step. A
failure at any point (serialisation error, full disk, a kill) leaves the previous file untouched
and removes the temporary one (a ``kill -9`` can leave a ``.NAME.*.tmp`` beside it, never a bad
target). Remote fsspec paths (``s3://...``) keep Lightning's transaction, which object stores
commit atomically.

``build_trainer`` installs it unless one of the configured ``plugins`` is a CheckpointIO itself.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from fsspec.implementations.local import LocalFileSystem
from lightning_fabric.utilities.cloud_io import get_filesystem
from pytorch_lightning.plugins.io import TorchCheckpointIO

from ..io import atomic_write


def is_local_path(path: str | Path) -> bool:
    """Whether fsspec resolves ``path`` to the local file system (plain paths and ``file://``)."""
    return isinstance(get_filesystem(str(path)), LocalFileSystem)


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` whose local saves are atomic (see the module docstring)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | Path,
                        storage_options: Any | None = None) -> None:
        if storage_options is not None or not is_local_path(path):
            # Lightning's own checks and its transaction for remote file systems.
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        local = Path(str(path).removeprefix("file://"))
        with atomic_write(local, "wb") as stream:
            torch.save(checkpoint, stream)
