"""``mtc-train``: compose the configuration (conf/train.yaml) and run :func:`mtc.engine.train.train`."""

from __future__ import annotations

import logging
import sys

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="pkg://mtc.conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from ..data.errors import DataError
    from ..engine.build import ConfigError, overrides_that_change_nothing
    from ..engine.checkpoint import CheckpointError
    from ..engine.logging import quiet_library_notices
    from ..engine.train import train

    quiet_library_notices()
    # Presets may set keys of stages a row lacks; a command line that does so is likely a slip.
    for message in overrides_that_change_nothing(cfg, list(HydraConfig.get().overrides.task)):
        logging.getLogger("mtc-train").warning(message)
    try:
        return train(cfg, refuse_earlier_run=HydraConfig.get().mode != RunMode.MULTIRUN)
    except (ConfigError, CheckpointError, DataError) as error:
        # Input the user can fix: one line naming the key, file or scene, not a traceback. A sweep's
        # job raises on, so that Hydra records it as failed and the sweep goes on (failures.json).
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            raise
        print(f"mtc-train: error: {error}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
