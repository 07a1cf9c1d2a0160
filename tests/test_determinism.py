"""trainer.deterministic=true and the NaN fill of new tensors that PyTorch adds to it.

``fill_uninitialized_memory: false`` is only safe if no step of a cascade reads memory it never wrote:
then the fill cannot change a single bit. Two deterministic trainings of every stage type (Proposer,
Seg3Dto2D with its fusion map, Refiner), one with the fill and one without, must end with the same
weights."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tiny_runs import TINY_IMAGES, TINY_PROPOSER

from mtc.engine.build import build_trainer, compose_run

TINY_3D2D3D = [
    "cascade=3d2d3d",
    *TINY_PROPOSER,
    *TINY_IMAGES,
    "logger=none",
    "data.synthesize.train=4",
    "data.synthesize.val=2",
    "trainer.max_steps=2",
    "trainer.accelerator=cpu",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
    "trainer.deterministic=true",
    "evaluate=false",
]


@pytest.fixture
def restore_torch_flags():
    """Lightning's deterministic mode and the fill are process-wide: give the next test the defaults."""
    yield
    torch.use_deterministic_algorithms(False)
    torch.utils.deterministic.fill_uninitialized_memory = True


def final_weights(root: Path, name: str, fill: bool) -> dict[str, torch.Tensor]:
    from mtc.engine.train import train

    cfg = compose_run([*TINY_3D2D3D, f"fill_uninitialized_memory={str(fill).lower()}"], root_dir=root,
                      output_dir=root / name)
    train(cfg, summary=False)
    assert torch.are_deterministic_algorithms_enabled()
    assert torch.utils.deterministic.fill_uninitialized_memory is fill
    return torch.load(root / name / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]


def test_the_nan_fill_changes_no_bit_of_a_deterministic_training(tmp_path, restore_torch_flags):
    filled = final_weights(tmp_path, "filled", fill=True)
    unfilled = final_weights(tmp_path, "unfilled", fill=False)
    assert filled.keys() == unfilled.keys()
    assert any(key.endswith("weight") for key in filled), "no parameters in the checkpoint"
    for key in filled:
        assert torch.equal(filled[key], unfilled[key]), key
        assert torch.isfinite(filled[key].float()).all(), key   # a NaN read would have spread into the weights


def test_build_trainer_sets_the_fill_from_the_configuration(tmp_path, restore_torch_flags):
    for fill in (False, True):
        cfg = compose_run([*TINY_3D2D3D, f"fill_uninitialized_memory={str(fill).lower()}"], root_dir=tmp_path,
                          output_dir=tmp_path / "run")
        build_trainer(cfg)
        assert torch.utils.deterministic.fill_uninitialized_memory is fill
