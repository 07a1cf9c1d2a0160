"""OmegaConf resolvers that the configs use, registered when ``mtc.conf`` is imported.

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


def register_resolvers() -> None:
    if not OmegaConf.has_resolver("mtc_checkout"):
        OmegaConf.register_new_resolver("mtc_checkout", source_checkout)
