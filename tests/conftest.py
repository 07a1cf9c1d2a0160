"""Shared fixtures: the four real SUN RGB-D scenes beside the checkout, and scratch copies of them."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUNRGBD_MINI = REPO.parent / "shared" / "data" / "sunrgbd_mini" / "sunrgbd_trainval"


@pytest.fixture(scope="session")
def sunrgbd_mini() -> Path:
    """The read-only real-format fixture (4 scenes). CI lays ../shared beside the checkout."""
    if not SUNRGBD_MINI.is_dir():
        raise FileNotFoundError(f"{SUNRGBD_MINI} is missing: tests need ../shared beside the checkout")
    return SUNRGBD_MINI


@pytest.fixture()
def writable_mini(tmp_path: Path, sunrgbd_mini: Path) -> Path:
    """A writable copy of the fixture, for tests that corrupt files or write caches."""
    target = tmp_path / "sunrgbd_trainval"
    shutil.copytree(sunrgbd_mini, target)
    for path in target.rglob("*"):
        path.chmod(0o755 if path.is_dir() else 0o644)
    target.chmod(0o755)
    return target
