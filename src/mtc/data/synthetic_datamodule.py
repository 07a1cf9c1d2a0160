"""The DataModule of the synthetic data: generates the dataset on first use, then reads it like SUN RGB-D."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

from ..checks import is_whole_number
from .datamodule import SUNRGBDDataModule
from .errors import DataError

log = logging.getLogger(__name__)

# data.synthesize's keys and the values a key left out takes (conf/data/synthetic.yaml gives them all).
SYNTHESIS_DEFAULTS = {"train": 200, "val": 50, "seed": 0, "height": 240, "width": 320, "workers": 1}


class SyntheticDataModule(SUNRGBDDataModule):
    """``SUNRGBDDataModule`` plus ``synthesize``: the ``mtc-data synth`` settings used when ``root``
    holds no dataset yet (``train``, ``val``, ``seed``, ``height``, ``width``, ``workers``). Data
    there of other settings are refused, and those of an older generator made afresh
    (:func:`mtc.data.synth.writer.ensure_dataset`).

    Generation happens in ``prepare_data`` -- once per machine, before any worker starts -- and is
    atomic, so an interrupted first run leaves nothing half-written at ``root``. The scene cache
    (``mtc-data cache``: points and 2D maps) is brought up to date there too; the synthetic sets are
    small, and the cache makes every later epoch's loading several times cheaper.
    """

    def __init__(self, root: str | Path, synthesize: Mapping | None = None, **kwargs):
        super().__init__(root, **kwargs)
        settings = dict(synthesize or {})
        unknown = set(settings) - set(SYNTHESIS_DEFAULTS)
        if unknown:
            raise ValueError(f"data.synthesize has unknown keys {sorted(unknown)} "
                             f"(known: {sorted(SYNTHESIS_DEFAULTS)})")
        for split in ("train", "val"):  # the writer would say num_train / num_val, not the key to change
            count = settings.get(split, SYNTHESIS_DEFAULTS[split])
            if not is_whole_number(count, 1):
                raise ValueError(f"data.synthesize.{split} must be a whole number of scenes >= 1, got {count!r}")
        self.synthesize = settings

    def dataset_exists(self) -> bool:
        return (Path(self.root) / "train_data_idx.txt").is_file()

    def prepare_data(self) -> None:
        if self.synthesize:
            from .synth.writer import GENERATOR_VERSION, ensure_dataset

            s = {**SYNTHESIS_DEFAULTS, **self.synthesize}
            if not self.dataset_exists():
                print(f"synthesising {s['train']} + {s['val']} scenes into {self.root} (first use)")
            outcome = ensure_dataset(self.root, s["train"], s["val"], s["seed"], height=s["height"],
                                     width=s["width"], num_workers=s["workers"])
            if outcome == "replaced":
                # Loud: a checkpoint trained or evaluated on the old scenes gives other figures on these.
                log.warning("re-synthesised %s: its scenes came from an older generator (now version %d); a "
                            "model trained or evaluated on the old scenes scores differently on these, so an "
                            "earlier run's table is not reproduced on them", self.root, GENERATOR_VERSION)
        if self.dataset_exists():
            from .tools import cache_dataset

            if cache_dataset(self.root, self.point_cache_dir, self.label_version, workers=1) != 0:
                raise DataError("some synthetic scenes cannot be read (listed above); regenerate the dataset",
                                path=self.root)
