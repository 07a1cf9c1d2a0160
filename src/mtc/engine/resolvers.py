"""OmegaConf resolvers that the configs use, registered when ``mtc.conf`` is imported.

``${mtc_root:}`` is where a run's data and outputs go (:func:`run_root`).

``${mtc_checkout:}`` is the folder of the checkout that mtc is installed from: the folder above
``src/mtc`` in an editable install. Without a checkout it is the working directory. Data that lives
beside the checkout, such as the four real scenes of ``../shared/data/sunrgbd_mini``, is then found
from any working directory.
"""

from __future__ import annotations

import os
from pathlib import Path

from omegaconf import OmegaConf


def source_checkout() -> str:
    """The checkout holding this package's source (``<checkout>/src/mtc``), else the working directory."""
    checkout = Path(__file__).resolve().parents[3]  # <checkout>/src/mtc/engine/resolvers.py
    if (checkout / "pyproject.toml").is_file() and (checkout / "src" / "mtc").is_dir():
        return str(checkout)
    return os.getcwd()


def run_root() -> str:
    """``$MTC_ROOT`` made absolute, else the folder mtc-train was started in (Hydra's ``runtime.cwd``).

    ``${oc.env:MTC_ROOT,${hydra:runtime.cwd}}`` said the same, but it resolves its default even
    where the variable is set, and Hydra's runtime is not yet set when a multirun instantiates its
    launcher: hydra-submitit-launcher's ``submitit_folder`` (under ``hydra.sweep.dir``, under this
    root) failed to resolve, and ``hydra/launcher=slurm`` could not start a sweep at all. Outside a
    Hydra run -- the launcher's instantiation -- the working directory is that folder too, since
    mtc-train never changes it (``hydra.job.chdir: false``)."""
    root = os.environ.get("MTC_ROOT")
    if root:  # absolute, so that a checkpoint's stored configuration finds its data from elsewhere
        return os.path.abspath(root)
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get().runtime.cwd if HydraConfig.initialized() else os.getcwd()


def register_resolvers() -> None:
    if not OmegaConf.has_resolver("mtc_checkout"):
        OmegaConf.register_new_resolver("mtc_checkout", source_checkout)
    if not OmegaConf.has_resolver("mtc_root"):
        OmegaConf.register_new_resolver("mtc_root", run_root)
