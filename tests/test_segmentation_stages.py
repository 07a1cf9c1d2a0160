"""The 2D stages (Painter, Seg3Dto2D), their loss and metrics, and the CascadeModule that joins them to the Proposer."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mtc.data.classes import NUM_CLASSES, NUM_SEG_CLASSES, SEG_IGNORE
from mtc.geometry import depth_to_pixel
from mtc.models.cascade import CascadeModule
from mtc.models.deeplab import build_deeplabv3plus
from mtc.models.fusion import ProposalFusion, fusion_feature_map
from mtc.models.painter import Painter
from mtc.models.postprocess import ProposalPostprocess
from mtc.models.proposer import Proposer
from mtc.models.seg3dto2d import Seg3Dto2D
from mtc.models.stage import evaluation_generator
from mtc.evaluation import confusion_matrix
from mtc.models.segmenter import (PROBABILITY_SOURCES, SegmentationLoss, every_head_probabilities,
                                  head_probabilities, segmentation_keys)
from mtc.models.votenet_loss import VoteNetLoss
from test_votenet import room_with_boxes, tiny_votenet

pytestmark = pytest.mark.usefixtures("single_torch_thread")

HEIGHT, WIDTH = 48, 64
FUSED_CHANNELS = 4 + NUM_CLASSES + 9


def camera_batch(seed: int = 0, batch: int = 2) -> dict:
    """The tiny room of test_votenet seen by a camera at the origin looking along +y, in the batch contract."""
    generator = torch.Generator().manual_seed(seed)
    points, gt_boxes, gt_labels, gt_valid = room_with_boxes(generator, batch=batch, points=768)
    K = torch.tensor([[40.0, 0.0, WIDTH / 2], [0.0, 40.0, HEIGHT / 2], [0.0, 0.0, 1.0]])
    Rtilt = torch.eye(3)
    pixels = depth_to_pixel(points[..., :3].double(), Rtilt.double(), K.double())[0].float()
    seg_gt = torch.randint(0, NUM_SEG_CLASSES, (batch, HEIGHT, WIDTH), generator=generator)
    seg_gt[:, :4] = SEG_IGNORE
    return {"points": points, "point_pixels": pixels, "image": torch.randn(batch, 4, HEIGHT, WIDTH, generator=generator),
            "seg_gt": seg_gt, "gt_boxes": gt_boxes, "gt_labels": gt_labels, "gt_valid": gt_valid,
            "calib_Rtilt": Rtilt.expand(batch, 3, 3), "calib_K": K.expand(batch, 3, 3),
            "scene_id": [f"{i:06d}" for i in range(batch)]}


def proposer() -> Proposer:
    return Proposer(tiny_votenet(), VoteNetLoss(), ProposalPostprocess())


def seg3dto2d(mode: str = "fuse", points_per_proposal: int = 64) -> Seg3Dto2D:
    channels = 4 if mode == "drop" else FUSED_CHANNELS
    return Seg3Dto2D(build_deeplabv3plus(18, channels), ProposalFusion(points_per_proposal, mode=mode))


# ------------------------------------------------------------------------------------------
# Loss and heads
# ------------------------------------------------------------------------------------------

def test_loss_is_eq3_and_ignores_unlabelled_pixels():
    generator = torch.Generator().manual_seed(0)
    dl3 = torch.randn(2, NUM_SEG_CLASSES, 5, 7, generator=generator)
    aux = torch.randn(2, NUM_SEG_CLASSES, 5, 7, generator=generator)
    target = torch.randint(0, NUM_SEG_CLASSES, (2, 5, 7), generator=generator)
    target[0, 0] = SEG_IGNORE
    losses = SegmentationLoss()(dl3, aux, target)
    keep = target != SEG_IGNORE
    # Reference: per-pixel log-softmax picked by hand over the labelled pixels only.
    def ce(logits):
        logp = logits.log_softmax(1).permute(0, 2, 3, 1)[keep]
        return -logp[torch.arange(len(logp)), target[keep]].mean()
    torch.testing.assert_close(losses["loss_dl3"], ce(dl3))
    torch.testing.assert_close(losses["loss"], ce(dl3) + 0.4 * ce(aux))


def test_loss_weight_scales_eq3_and_zero_takes_the_supervision_away():
    generator = torch.Generator().manual_seed(1)
    dl3 = torch.randn(2, NUM_SEG_CLASSES, 5, 7, generator=generator, requires_grad=True)
    aux = torch.randn(2, NUM_SEG_CLASSES, 5, 7, generator=generator, requires_grad=True)
    target = torch.randint(0, NUM_SEG_CLASSES, (2, 5, 7), generator=generator)
    plain = SegmentationLoss()(dl3, aux, target)
    half = SegmentationLoss(weight=0.5)(dl3, aux, target)
    torch.testing.assert_close(half["loss"], 0.5 * plain["loss"])
    unsupervised = SegmentationLoss(weight=0.0)(dl3, aux, target)
    assert unsupervised["loss"].item() == 0.0 and unsupervised["loss_dl3"].item() == plain["loss_dl3"].item() > 0
    unsupervised["loss"].backward()  # a graph all the same (DDP), with no gradient in it
    assert dl3.grad is not None and not dl3.grad.any() and not aux.grad.any()
    with pytest.raises(ValueError, match="weight must be >= 0"):
        SegmentationLoss(weight=-1.0)
    with pytest.raises(ValueError, match="weight must be >= 0"):
        SegmentationLoss(weight=float("nan"))


def test_batch_without_labels_gives_zero_loss_and_finite_gradients():
    dl3 = torch.randn(1, NUM_SEG_CLASSES, 3, 3, requires_grad=True)
    aux = torch.randn(1, NUM_SEG_CLASSES, 3, 3, requires_grad=True)
    target = torch.full((1, 3, 3), SEG_IGNORE)
    loss = SegmentationLoss()(dl3, aux, target)["loss"]
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(dl3.grad).all() and torch.isfinite(aux.grad).all()


def test_head_probabilities():
    dl3, aux = torch.randn(2, 3, 4, 4), torch.randn(2, 3, 4, 4)
    torch.testing.assert_close(head_probabilities(dl3, aux, "dl3+aux"), (dl3.softmax(1) + aux.softmax(1)) / 2)
    torch.testing.assert_close(head_probabilities(dl3, aux, "aux"), aux.softmax(1))
    with pytest.raises(ValueError, match="unknown segmentation head 'main'"):
        head_probabilities(dl3, aux, "main")
    every = every_head_probabilities(dl3, aux)
    assert list(every) == list(PROBABILITY_SOURCES)
    for source in PROBABILITY_SOURCES:
        assert torch.equal(every[source], head_probabilities(dl3, aux, source))  # bit for bit


def test_metric_updates_count_what_argmax_of_each_head_gives():
    """Old vs new: update_metrics (label_map, the softmaxes shared by the ensemble) against the
    confusion of ``head_probabilities(...).argmax(1)``, the computation it replaced, with tied logits."""
    painter = Painter(build_deeplabv3plus(18, 4))
    batch = camera_batch()
    generator = torch.Generator().manual_seed(3)
    dl3 = torch.randint(0, 3, (2, NUM_SEG_CLASSES, HEIGHT, WIDTH), generator=generator).float()
    aux = torch.randn(2, NUM_SEG_CLASSES, HEIGHT, WIDTH, generator=generator)
    outputs = {**batch, painter.keys.dl3_logits: dl3, painter.keys.aux_logits: aux}
    painter.update_metrics(outputs, "val")
    painter.update_metrics(outputs, "train")
    for source in PROBABILITY_SOURCES:
        expected = confusion_matrix(head_probabilities(dl3, aux, source).argmax(1), batch["seg_gt"])
        assert torch.equal(painter.val_iou[source].confusion, expected)
    for head, logits in (("dl3", dl3), ("aux", aux)):
        assert torch.equal(painter.train_iou[head].confusion, confusion_matrix(logits.argmax(1), batch["seg_gt"]))


# ------------------------------------------------------------------------------------------
# Painter
# ------------------------------------------------------------------------------------------

def test_painter_adds_both_heads_and_the_dl3_features():
    painter = Painter(build_deeplabv3plus(18, 4))
    outputs = painter.run(camera_batch())
    keys = segmentation_keys("painter")
    assert outputs[keys.dl3_logits].shape == outputs[keys.aux_logits].shape == (2, NUM_SEG_CLASSES, HEIGHT, WIDTH)
    assert outputs[keys.dl3_features].shape == (2, 128, HEIGHT // 4, WIDTH // 4)
    assert set(painter.compute_loss(outputs)) == {"loss", "loss_dl3", "loss_aux"}


def test_painter_refuses_a_network_that_is_not_rgbd():
    with pytest.raises(ValueError, match="in_channels=4"):
        Painter(build_deeplabv3plus(18, 23))


def test_metrics_report_every_head_and_reset():
    painter = Painter(build_deeplabv3plus(18, 4)).eval()
    batch = camera_batch()
    outputs = painter.run(batch)
    # A perfect DL3 head: its mIoU is 1 whatever the aux head does.
    perfect = F.one_hot(batch["seg_gt"].clamp(max=NUM_SEG_CLASSES - 1), NUM_SEG_CLASSES).permute(0, 3, 1, 2) * 10.0
    outputs[painter.keys.dl3_logits] = perfect.float()
    painter.update_metrics(outputs, "val")
    metrics = painter.compute_metrics("val")
    assert metrics["dl3/mIoU"] == pytest.approx(1.0) and metrics["aux/mIoU"] < 0.5
    assert {"dl3+aux/mIoU", "aux/pixel_accuracy"} <= set(metrics)
    assert painter.compute_metrics("val") == {}  # reset after computing
    painter.update_metrics(outputs, "train")
    assert set(painter.compute_metrics("train")) == {f"{h}/{m}" for h in ("dl3", "aux")
                                                     for m in ("mIoU", "mIoU_objects", "pixel_accuracy")}


# ------------------------------------------------------------------------------------------
# Seg3Dto2D
# ------------------------------------------------------------------------------------------

def with_proposals(batch: dict, seed: int = 1) -> dict:
    generator = torch.Generator().manual_seed(seed)
    boxes = batch["gt_boxes"].repeat(1, 3, 1) + 0.05 * torch.randn(2, 6, 7, generator=generator)
    boxes[..., 3:6] = boxes[..., 3:6].abs() + 0.2
    probs = torch.rand(2, 6, NUM_CLASSES, generator=generator).softmax(-1)
    return {**batch, "proposal_boxes": boxes, "proposal_class_probs": probs,
            "proposal_objectness": torch.rand(2, 6, generator=generator)}


def test_seg3dto2d_input_is_rgbd_and_the_fusion_map_of_eq1():
    stage = seg3dto2d().eval()
    batch = with_proposals(camera_batch())
    got = stage.network_input(batch)
    expected = fusion_feature_map(batch["points"], batch["point_pixels"], None, batch["proposal_boxes"],
                                  batch["proposal_class_probs"], batch["proposal_objectness"], (HEIGHT, WIDTH), 64,
                                  evaluation_generator(0, "seg3dto2d.fusion"))  # eval_sampling_seed 0
    assert got.shape == (2, FUSED_CHANNELS, HEIGHT, WIDTH)
    torch.testing.assert_close(got[:, :4], batch["image"], rtol=0, atol=0)
    torch.testing.assert_close(got[:, 4:], expected, rtol=0, atol=0)
    assert (expected != 0).any()  # the proposals do land on the image
    # Evaluation draws the same points every time.
    torch.testing.assert_close(stage.network_input(batch), got, rtol=0, atol=0)


def test_fusion_switch_feeds_rgbd_only():
    batch = with_proposals(camera_batch())
    zeros = seg3dto2d("zeros").network_input(batch)
    assert zeros.shape[1] == FUSED_CHANNELS and not zeros[:, 4:].any()
    torch.testing.assert_close(zeros[:, :4], batch["image"], rtol=0, atol=0)
    assert seg3dto2d("drop").network_input(camera_batch()).shape[1] == 4  # no proposals needed


def test_seg3dto2d_errors_name_what_to_change():
    with pytest.raises(ValueError, match="in_channels=23"):
        Seg3Dto2D(build_deeplabv3plus(18, 4), ProposalFusion(mode="fuse"))
    with pytest.raises(ValueError, match="put a proposer stage before it"):
        seg3dto2d().network_input(camera_batch())


def test_seg3dto2d_loss_trains_the_proposer_through_the_fusion_map():
    torch.manual_seed(0)
    cascade = CascadeModule({"proposer": proposer(), "seg3dto2d": seg3dto2d()})
    outputs = cascade(camera_batch())
    cascade.stages["seg3dto2d"].compute_loss(outputs)["loss"].backward()  # the 2D loss alone
    grads = {name: p.grad for name, p in cascade.stages["proposer"].named_parameters()}
    reached = [name for name, grad in grads.items() if grad is not None and grad.abs().sum() > 0]
    assert any("proposal_head" in name for name in reached), "no gradient reached the proposal head"
    assert any("backbone" in name for name in reached), "no gradient reached the point backbone"

    # Control: with the fusion switched off the 2D loss has no path into the Proposer.
    cascade = CascadeModule({"proposer": proposer(), "seg3dto2d": seg3dto2d("zeros")})
    outputs = cascade(camera_batch())
    cascade.stages["seg3dto2d"].compute_loss(outputs)["loss"].backward()
    assert all(p.grad is None for p in cascade.stages["proposer"].parameters())


# ------------------------------------------------------------------------------------------
# CascadeModule
# ------------------------------------------------------------------------------------------

def test_cascade_logs_each_stages_gradient_norm_before_clipping(tmp_path):
    """train/<stage>/grad_norm and train/grad_norm: the norms the clipping compares, measured before it."""
    import pytorch_lightning as pl
    from pytorch_lightning.callbacks import Callback

    class Record(Callback):
        def __init__(self):
            self.expected, self.logged = [], []

        def on_after_backward(self, trainer, module):  # before Lightning clips
            # In float64: a float32 norm of the 2D stage's 10^7 values is off by up to 0.2 %.
            self.expected.append({name: torch.linalg.vector_norm(torch.cat(
                [p.grad.double().flatten() for p in stage.parameters() if p.grad is not None])).item()
                for name, stage in module.stages.items()})

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_index):
            self.logged.append({key: float(value) for key, value in trainer.logged_metrics.items()
                                if "grad_norm" in key})

    torch.manual_seed(0)
    cascade = CascadeModule({"proposer": proposer(), "seg3dto2d": seg3dto2d()},
                            optimizer=lambda groups: torch.optim.AdamW(groups, lr=1e-3))
    record = Record()
    trainer = pl.Trainer(max_epochs=1, limit_val_batches=0, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, accelerator="cpu",
                         gradient_clip_val=1e-3, callbacks=[record], default_root_dir=tmp_path)
    batches = [camera_batch(seed) for seed in range(3)]
    trainer.fit(cascade, train_dataloaders=torch.utils.data.DataLoader(batches, batch_size=None))
    assert len(record.expected) == len(record.logged) == 3
    for expected, logged in zip(record.expected, record.logged):
        total = math.sqrt(sum(value ** 2 for value in expected.values()))
        assert total > 1e-2  # far above the clipping norm: a clipped gradient's norm would be 1e-3
        assert logged["train/grad_norm_step"] == pytest.approx(total, rel=1e-4)
        for name, value in expected.items():
            assert logged[f"train/{name}/grad_norm_step"] == pytest.approx(value, rel=1e-4)
    epoch = {key: float(value) for key, value in trainer.logged_metrics.items() if key.endswith("grad_norm_epoch")}
    assert epoch["train/grad_norm_epoch"] == pytest.approx(
        sum(math.sqrt(sum(v ** 2 for v in step.values())) for step in record.expected) / 3, rel=1e-4)
    assert epoch["train/seg3dto2d/grad_norm_epoch"] == pytest.approx(
        sum(step["seg3dto2d"] for step in record.expected) / 3, rel=1e-4)


@pytest.mark.parametrize("scope", ["global", "stage"])
def test_gradient_clipping_scales_all_stages_together_or_each_stage_alone(tmp_path, scope):
    """recipe.gradient_clip_scope: one norm over the cascade's gradients (the paper's), or one per stage."""
    import pytorch_lightning as pl

    clip = 1e-3  # far below every stage's norm, so clipping acts on every stage in both scopes
    clipped = {}

    class RecordingSGD(torch.optim.SGD):
        def step(self, closure=None):
            loss = closure()  # Lightning's closure runs the step, the backward and the clipping
            clipped.update({name: torch.nn.utils.get_total_norm(
                [p.grad for p in stage.parameters() if p.grad is not None]).item()
                for name, stage in cascade.stages.items()})
            super().step()
            return loss

    torch.manual_seed(0)
    cascade = CascadeModule({"proposer": proposer(), "seg3dto2d": seg3dto2d()}, gradient_clip_scope=scope,
                            optimizer=lambda groups: RecordingSGD(groups, lr=1e-6))
    trainer = pl.Trainer(max_steps=1, limit_val_batches=0, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, accelerator="cpu",
                         gradient_clip_val=clip, default_root_dir=tmp_path)
    trainer.fit(cascade, train_dataloaders=torch.utils.data.DataLoader([camera_batch(0)], batch_size=None))
    before = {name: float(trainer.logged_metrics[f"train/{name}/grad_norm_step"]) for name in clipped}
    assert min(before.values()) > 10 * clip
    if scope == "stage":
        assert clipped == pytest.approx({name: clip for name in clipped}, rel=1e-3)
    else:  # one factor for all: the stages keep their ratios and the whole gradient has the clipping norm
        assert math.sqrt(sum(value ** 2 for value in clipped.values())) == pytest.approx(clip, rel=1e-3)
        assert clipped["proposer"] / clipped["seg3dto2d"] == pytest.approx(
            before["proposer"] / before["seg3dto2d"], rel=1e-3)


def test_an_unknown_gradient_clip_scope_is_refused():
    with pytest.raises(ValueError, match="gradient_clip_scope must be one of"):
        CascadeModule({"proposer": proposer()}, gradient_clip_scope="per_stage")


def test_clipping_each_stage_refuses_gradients_still_scaled_for_a_fused_optimiser():
    """Under a loss scale (16-mixed), a fused optimiser unscales inside its step: Lightning refuses
    to clip before it, and so does the per-stage clipping, rather than clip scaled gradients."""
    from types import SimpleNamespace

    cascade = CascadeModule({"proposer": proposer()}, gradient_clip_scope="stage")
    for p in cascade.parameters():
        p.grad = torch.ones_like(p)
    fused = torch.optim.AdamW(cascade.parameters(), fused=True)
    cascade.trainer = SimpleNamespace(precision_plugin=SimpleNamespace(scaler=object()))
    with pytest.raises(RuntimeError, match="unscales the gradients inside its step"):
        cascade.configure_gradient_clipping(fused, 10.0, "norm")
    cascade.trainer = SimpleNamespace(precision_plugin=SimpleNamespace())  # no loss scale: clipped
    cascade.configure_gradient_clipping(fused, 10.0, "norm")
    assert torch.nn.utils.get_total_norm([p.grad for p in cascade.parameters()]).item() == pytest.approx(10.0, rel=1e-4)


def test_cascade_total_loss_is_the_sum_of_the_stage_losses_and_groups_decay_by_modality():
    torch.manual_seed(0)
    optimizer = lambda groups: torch.optim.AdamW(groups, lr=1e-3)  # noqa: E731
    cascade = CascadeModule({"proposer": proposer(), "seg3dto2d": seg3dto2d()}, optimizer=optimizer,
                            weight_decay={"3d": 0.01, "2d": 1e-4})
    outputs = cascade(camera_batch())
    assert {"proposal_boxes", "seg3dto2d_dl3_logits"} <= set(outputs)
    losses = cascade.compute_losses(outputs)
    assert set(losses) == {"proposer", "seg3dto2d"}
    # The step's total, which the optimiser minimises: every stage's loss, not the first one's alone.
    seen = {}
    compute_losses = cascade.compute_losses
    cascade.compute_losses = lambda outputs: seen.setdefault("losses", compute_losses(outputs))
    cascade.log_dict = lambda *args, **kwargs: None   # no Trainer to log to
    _, total = cascade._step(camera_batch(), "val")
    stage_losses = [stage["loss"].item() for stage in seen["losses"].values()]
    assert len(stage_losses) == 2 and min(stage_losses) > 0
    assert total.item() == pytest.approx(sum(stage_losses), rel=1e-6)
    groups = {g["name"]: g for g in cascade.configure_optimizers().param_groups}
    assert groups["3d"]["weight_decay"] == 0.01 and groups["2d"]["weight_decay"] == 1e-4
    n3d = sum(p.numel() for p in cascade.stages["proposer"].parameters())
    assert sum(p.numel() for p in groups["3d"]["params"]) == n3d
    assert cascade.makes_detections and len(cascade.detections(outputs)) == 2
    painter_only = CascadeModule({"painter": Painter(build_deeplabv3plus(18, 4))})
    assert not painter_only.makes_detections
    with pytest.raises(ValueError, match="no 3D stage"):
        painter_only.detections({})
