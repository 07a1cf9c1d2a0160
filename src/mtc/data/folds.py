"""Folds of the training split, for cross-fitted painting (:mod:`mtc.engine.pointpainting`).

A network's predictions on the scenes it was trained on are better than on any other scene (the
Painter: 42 against 24 mIoU on the synthetic rooms, docs/results.md). A Proposer trained on such
paint learns to trust it more than test-time paint deserves. Cross-fitting paints every training
scene with a Painter that never saw it: the split is cut into K folds, and the Painter that paints
fold k was trained on the other K - 1.

Fold ``k`` of ``K`` holds the scenes at positions ``k, k + K, k + 2K, ...`` of the split file. The
stride, not contiguous blocks, so that every fold mixes whatever the file's order groups together
(SUN RGB-D's lists run sensor by sensor); the assignment depends on the split file alone, not on a
seed, so every run and every tool that names fold k means the same scenes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from ..checks import is_whole_number

CONFIG_KEY = "data.held_out_fold"


@dataclass(frozen=True)
class HeldOutFold:
    """Fold ``index`` of ``folds``, left out of training."""

    index: int
    folds: int

    def __post_init__(self) -> None:
        if not is_whole_number(self.folds, 2):
            raise ValueError(f"{CONFIG_KEY}.folds must be an integer >= 2, got {self.folds!r}")
        if not is_whole_number(self.index, 0) or self.index >= self.folds:
            raise ValueError(f"{CONFIG_KEY}.index must be an integer in [0, {self.folds}), got {self.index!r}")

    @classmethod
    def from_value(cls, value: HeldOutFold | Mapping | None) -> HeldOutFold | None:
        """None, a HeldOutFold, or a mapping ``{index: k, folds: K}`` (a ValueError names bad keys)."""
        if value is None or isinstance(value, HeldOutFold):
            return value
        if not isinstance(value, Mapping):
            raise ValueError(f"{CONFIG_KEY} must be null or {{index: k, folds: K}}, got {value!r}")
        keys = set(value)
        if keys != {"index", "folds"}:
            raise ValueError(f"{CONFIG_KEY} takes exactly the keys index and folds, got {sorted(map(str, keys))}")
        return cls(index=value["index"], folds=value["folds"])

    def held_out(self, scene_ids: Sequence[str]) -> list[str]:
        """The scenes of this fold."""
        return list(scene_ids)[self.index::self.folds]

    def training(self, scene_ids: Sequence[str]) -> list[str]:
        """The scenes of every other fold, in split-file order."""
        return [scene for position, scene in enumerate(scene_ids) if position % self.folds != self.index]

