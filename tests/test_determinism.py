"""Repeatable trainings: the default mode on CPU, trainer.deterministic=true and its NaN fill.

Without deterministic mode a CPU training repeats bitwise only if no kernel of its step sums in an
order that depends on thread timing. The one such kernel a cascade used was the backward of advanced
indexing with repeated indices (``probs[batch, proposal]``: float atomics from every thread); a scan
of a real training step keeps it out.

``fill_uninitialized_memory: false`` is only safe if no step of a cascade reads memory it never wrote:
then the fill cannot change a single bit. Two deterministic trainings of every stage type (Proposer,
Seg3Dto2D with its fusion map, Refiner), one with the fill and one without, must end with the same
weights.

On a GPU deterministic mode refuses every kernel that has only an atomic-add implementation; a scan
of a painted cascade's training and evaluation, with :mod:`mtc.models.deterministic` acting as on
CUDA, keeps the cascades off all of them."""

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


class OpScan(TorchDispatchMode):
    """Runs every op, and records those :meth:`flagged` picks, with the autograd node they ran in."""

    def __init__(self):
        super().__init__()
        self.found: list[str] = []

    def flagged(self, func, args: tuple, kwargs: dict) -> str | None:
        """None to let ``func`` pass unrecorded, else the detail to record with it."""
        raise NotImplementedError

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        detail = self.flagged(func, args, kwargs)
        if detail is not None:
            node = torch._C._current_autograd_node()
            self.found.append(f"{func} in {node.name() if node is not None else 'forward'}{detail}")
        return func(*args, **kwargs)


def _argument(args: tuple, kwargs: dict, index: int, name: str, default=None):
    """An op's argument, passed by position or by name."""
    return args[index] if len(args) > index else kwargs.get(name, default)


class AccumulatingIndexWrites(OpScan):
    """Records every float ``index_put`` with ``accumulate=True`` whose indices repeat. On CPU, PyTorch
    adds those with float atomics from every thread once a call has >= 32768 values: the order of the
    sum, and so its last bits, then changes from run to run."""

    def flagged(self, func, args, kwargs):
        if not func.__name__.startswith(("index_put", "_index_put_impl")):
            return None
        target, indices, values = args[:3]
        if _argument(args, kwargs, 3, "accumulate", False) and values.is_floating_point() and _repeats(indices, target):
            return f", target {tuple(target.shape)}, values {tuple(values.shape)}"
        return None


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
    scan = AccumulatingIndexWrites()
    run = train_painted_cascade_under(scan, tmp_path)
    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert scan.found == [], "\n".join(scan.found)


def train_painted_cascade_under(scan: TorchDispatchMode, root: Path, extra: tuple[str, ...] = (),
                                evaluate: bool = False) -> Path:
    """One training step of tiny 2d3d2d3d (its Painter one step too), optionally evaluated, inside ``scan``."""
    from mtc.engine.train import train

    dropped = {"trainer.deterministic=true", "evaluate=false"}
    overrides = [o.replace("3d2d3d", "2d3d2d3d") for o in TINY_3D2D3D if o not in dropped]
    cfg = compose_run([*overrides, f"evaluate={str(evaluate).lower()}", "trainer.max_steps=1",
                       "+painter_run.trainer.max_steps=1", *extra], root_dir=root, output_dir=root / "run")
    with scan:
        train(cfg, summary=False)
    return root / "run"


# What PyTorch's CUDA backend refuses in deterministic mode (torch.use_deterministic_algorithms'
# documentation, 2.14): aten op name prefixes, for the backward ones as their autograd kernels run.
CUDA_REFUSED = ("avg_pool3d_backward", "_adaptive_avg_pool2d_backward", "_adaptive_avg_pool3d_backward",
                "adaptive_max_pool2d_backward", "fractional_max_pool2d_backward", "fractional_max_pool3d_backward",
                "max_unpool2d", "max_unpool3d", "upsample_linear1d_backward", "upsample_bilinear2d_backward",
                "_upsample_bilinear2d_aa_backward", "upsample_bicubic2d_backward", "upsample_trilinear3d_backward",
                "reflection_pad1d_backward", "reflection_pad2d_backward", "reflection_pad3d_backward",
                "_ctc_loss_backward", "put", "put_", "histc", "median", "nanmedian", "grid_sampler_2d_backward",
                "grid_sampler_3d_backward")


class CudaRefusedKernels(OpScan):
    """Records every op that would raise 'does not have a deterministic implementation' on a GPU in
    deterministic mode."""

    def flagged(self, func, args, kwargs):
        name = func.__name__.split(".")[0]
        refused = name in CUDA_REFUSED
        if name == "nll_loss2d_forward":  # refused with the mean or sum reduction (atomics)
            refused = _argument(args, kwargs, 3, "reduction", 1) != 0
        elif name == "bincount":  # refused with weights
            refused = _argument(args, kwargs, 1, "weights") is not None
        elif name == "scatter_reduce":
            refused = _argument(args, kwargs, 3, "reduce") == "prod"
        elif name == "_embedding_bag_backward":
            refused = _argument(args, kwargs, 7, "mode") == 2  # mode "max"
        return "" if refused else None


def test_the_cuda_scan_sees_the_kernels_deterministic_mode_refuses():
    import torch.nn.functional as F

    maps = torch.randn(2, 3, 4, 5, requires_grad=True)
    scan = CudaRefusedKernels()
    with scan:
        F.interpolate(maps, size=(8, 10), mode="bilinear", align_corners=False).sum().backward()
        F.cross_entropy(maps, torch.zeros(2, 4, 5, dtype=torch.long))
        F.cross_entropy(maps, torch.zeros(2, 4, 5, dtype=torch.long), reduction="none")  # allowed
        F.grid_sample(maps, torch.zeros(2, 3, 1, 2), align_corners=False).sum().backward()
        torch.bincount(torch.tensor([0, 1, 1]))  # allowed
    assert [entry.split(".")[1] for entry in scan.found] == [
        "upsample_bilinear2d_backward", "nll_loss2d_forward", "grid_sampler_2d_backward"], scan.found


def test_a_deterministic_cascade_training_runs_no_kernel_a_gpu_would_refuse(tmp_path, monkeypatch):
    """trainer.deterministic=true on a GPU: a painted cascade that fuses the DL3 features into its Refiner,
    trained and evaluated, with mtc.models.deterministic acting as on CUDA, reaches no kernel PyTorch
    refuses there (on the native path it reached three: the 2D networks' bilinear resizing backward,
    the 2D loss's reduced nll_loss2d, the Refiner's grid_sample backward)."""
    from mtc.models import deterministic

    monkeypatch.setattr(deterministic, "native_kernel_refused", lambda tensor: True)
    scan = CudaRefusedKernels()
    run = train_painted_cascade_under(scan, tmp_path, ("refiner.fusion_train=dl3_features",
                                                       "refiner.fusion_test=dl3_features", "eval.seeds=[0]",
                                                       "eval.pictures=0", "viz.num_scenes=0"), evaluate=True)
    assert (run / "evaluation" / "metrics.json").is_file()
    assert scan.found == [], "\n".join(scan.found)
