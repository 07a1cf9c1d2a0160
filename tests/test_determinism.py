"""Repeatable trainings: the default mode on CPU, trainer.deterministic=true and its NaN fill.

Without deterministic mode a CPU training repeats bitwise only if no kernel of its step sums in an
order that depends on thread timing. The one such kernel a cascade used was the backward of advanced
indexing with repeated indices (``probs[batch, proposal]``: float atomics from every thread); a scan
of a real training step keeps it out.

``fill_uninitialized_memory: false`` is only safe if no step of a cascade reads memory it never wrote:
then the fill cannot change a single bit. Two deterministic trainings of every stage type (Proposer,
Seg3Dto2D with its fusion map, Refiner), one with the fill and one without, must end with the same
weights."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tiny_runs import TINY_IMAGES, TINY_PROPOSER
from torch.utils._python_dispatch import TorchDispatchMode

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


class AccumulatingIndexWrites(TorchDispatchMode):
    """Records every float ``index_put`` with ``accumulate=True`` whose indices repeat, with the autograd
    node it ran in. On CPU, PyTorch adds those with float atomics from every thread once a call has
    >= 32768 values: the order of the sum, and so its last bits, then changes from run to run."""

    def __init__(self):
        super().__init__()
        self.found: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func.__name__.startswith(("index_put", "_index_put_impl")):
            target, indices, values = args[:3]
            accumulate = kwargs.get("accumulate", args[3] if len(args) > 3 else False)
            if accumulate and values.is_floating_point() and _repeats(indices, target):
                node = torch._C._current_autograd_node()
                self.found.append(f"{func} in {node.name() if node is not None else 'forward'}, "
                                  f"target {tuple(target.shape)}, values {tuple(values.shape)}")
        return func(*args, **kwargs)


def _repeats(indices, target: torch.Tensor) -> bool:
    """Whether two index tuples of an index_put address the same element of the indexed dimensions."""
    used = [(dim, index) for dim, index in enumerate(indices) if index is not None]
    if not used:
        return False
    if used[0][1].dtype == torch.bool:
        return False  # a mask addresses each element once
    broadcast = torch.broadcast_tensors(*(index for _, index in used))
    flat = torch.zeros_like(broadcast[0])
    for (dim, _), index in zip(used, broadcast):
        flat = flat * target.shape[dim] + index % target.shape[dim]
    return bool(flat.unique().numel() < flat.numel())


def test_the_scan_sees_a_repeated_index_gather():
    table = torch.randn(4, 3, requires_grad=True)
    scan = AccumulatingIndexWrites()
    with scan:
        table[torch.tensor([0, 2, 0])].sum().backward()
    assert scan.found and "IndexBackward" in scan.found[0]
    scan = AccumulatingIndexWrites()
    with scan:
        table[torch.tensor([0, 2, 1])].sum().backward()  # a permutation: one writer per element
        table.index_select(0, torch.tensor([0, 2, 0])).sum().backward()
    assert scan.found == []


def test_no_backward_of_a_painted_recursive_cascade_sums_in_thread_order(tmp_path):
    """A training step of 2d3d2d3d (every stage type, the Painter, the recursion) must not accumulate
    through advanced indexing with repeated indices, whatever the tensor sizes."""
    from mtc.engine.train import train

    overrides = [o.replace("3d2d3d", "2d3d2d3d") for o in TINY_3D2D3D if o != "trainer.deterministic=true"]
    cfg = compose_run([*overrides, "trainer.max_steps=1", "+painter_run.trainer.max_steps=1"],
                      root_dir=tmp_path, output_dir=tmp_path / "run")
    scan = AccumulatingIndexWrites()
    with scan:
        train(cfg, summary=False)
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").is_file()
    assert scan.found == [], "\n".join(scan.found)
