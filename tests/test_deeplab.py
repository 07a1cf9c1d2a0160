"""DeepLabV3+ and its ResNet backbones: shapes, the dilation swap, pretrained weights (never downloaded), configs."""

from __future__ import annotations

import math
import urllib.error
from pathlib import Path

import pytest
import torch
import torchvision
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mtc.models.backbones import (
    PretrainedWeightsError,
    ResNetBackbone,
    imagenet_cache_path,
    load_imagenet_state_dict,
)
from mtc.models.deeplab import AUX_LOGITS, DL3_FEATURES, DL3_LOGITS, DeepLabV3Plus, build_deeplabv3plus

CONF = Path(__file__).resolve().parents[1] / "conf" / "backbone"
TORCHVISION = {18: torchvision.models.resnet18, 34: torchvision.models.resnet34, 50: torchvision.models.resnet50}


# Small tensors: one torch thread (see the fixture in conftest.py).
pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(autouse=True)
def no_downloads(monkeypatch, tmp_path):
    """Every test runs with an empty torch.hub cache and a download function that fails at once."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))

    def refuse(url, *args, **kwargs):
        raise urllib.error.URLError(f"downloads are disabled in the tests ({url})")

    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse)


def randomised(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Non-trivial BatchNorm statistics, so that eval-mode comparisons test more than identity BNs."""
    generator = torch.Generator().manual_seed(seed)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.copy_(torch.randn(module.num_features, generator=generator) * 0.1)
            module.running_var.copy_(torch.rand(module.num_features, generator=generator) + 0.5)
            module.weight.data.copy_(torch.rand(module.num_features, generator=generator) + 0.5)
            module.bias.data.copy_(torch.randn(module.num_features, generator=generator) * 0.1)
    return model.eval()


def torchvision_stages(model, image) -> dict[str, torch.Tensor]:
    x = model.maxpool(model.relu(model.bn1(model.conv1(image))))
    out = {}
    for name, layer in zip(("c2", "c3", "c4", "c5"), (model.layer1, model.layer2, model.layer3, model.layer4)):
        x = out[name] = layer(x)
    return out


def backbone_state(model) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.state_dict().items() if not k.startswith("fc.")}


# ------------------------------------------------------------------------------------------
# Output stride and the dilation swap
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("depth, output_stride", [(18, 8), (18, 16), (18, 32), (50, 8)])
def test_stage_sizes_follow_the_output_stride(depth, output_stride):
    backbone = ResNetBackbone(depth, in_channels=4, output_stride=output_stride).eval()
    height, width = 61, 90
    with torch.no_grad():
        stages = backbone(torch.randn(1, 4, height, width))
    for name, stride in backbone.strides.items():
        assert stages[name].shape[-2:] == (math.ceil(height / stride), math.ceil(width / stride)), name
        assert stages[name].shape[1] == backbone.channels[name]
    assert backbone.strides["c5"] == output_stride


# BasicBlock ResNets (dilated by mtc) at both strides; a Bottleneck one (dilated by torchvision) at 8.
@pytest.mark.parametrize("depth, output_stride", [(18, 8), (18, 16), (34, 8), (50, 8)])
def test_dilated_backbone_reads_the_strided_network_every_stride_pixels(depth, output_stride):
    # The a-trous equivalence: with the same weights, the dilated network's features sampled
    # every 2nd / 4th pixel are the strided network's features, borders included.
    # float64: the two conv layouts round differently, and float32 errors grow through 50 layers.
    strided = randomised(TORCHVISION[depth](weights=None)).double()
    dilated = ResNetBackbone(depth, in_channels=3, output_stride=output_stride).eval().double()
    dilated.load_state_dict(backbone_state(strided))
    image = torch.randn(1, 3, 61, 77, dtype=torch.float64)
    with torch.no_grad():
        expected, got = torchvision_stages(strided, image), dilated(image)
    torch.testing.assert_close(got["c2"], expected["c2"], rtol=0, atol=0)
    torch.testing.assert_close(got["c3"], expected["c3"], rtol=0, atol=0)
    c4_step = 2 if output_stride == 8 else 1
    torch.testing.assert_close(got["c4"][..., ::c4_step, ::c4_step], expected["c4"], rtol=1e-9, atol=1e-9)
    c5_step = 32 // output_stride
    torch.testing.assert_close(got["c5"][..., ::c5_step, ::c5_step], expected["c5"], rtol=1e-9, atol=1e-9)
    # ... and it is a denser map, not the strided one repeated.
    assert got["c5"].shape[-1] > expected["c5"].shape[-1]
    between = got["c5"][..., 1::c5_step, 1::c5_step]
    on_grid = got["c5"][..., ::c5_step, ::c5_step][..., :between.shape[-2], :between.shape[-1]]
    assert not torch.allclose(between, on_grid, atol=1e-3)


def test_basic_blocks_of_c4_and_c5_are_dilated_like_torchvision_bottlenecks():
    backbone = ResNetBackbone(18, output_stride=8)
    layer3, layer4 = backbone.layer3, backbone.layer4
    assert [(b.conv1.dilation[0], b.conv2.dilation[0]) for b in layer3] == [(1, 2), (2, 2)]
    assert [(b.conv1.dilation[0], b.conv2.dilation[0]) for b in layer4] == [(2, 4), (4, 4)]
    for block in list(layer3) + list(layer4):
        assert block.conv1.stride == (1, 1) and block.conv2.stride == (1, 1)
        assert block.conv1.padding == block.conv1.dilation and block.conv2.padding == block.conv2.dilation
    assert layer3[0].downsample[0].stride == (1, 1) and layer4[0].downsample[0].stride == (1, 1)
    # torchvision's own rule for Bottleneck ResNets: the 3x3 conv2 of the first block keeps the previous dilation.
    r50 = ResNetBackbone(50, output_stride=8)
    assert [b.conv2.dilation[0] for b in r50.layer4] == [2, 4, 4]


# ------------------------------------------------------------------------------------------
# The network
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("in_channels, size", [(4, (64, 64)), (23, (67, 93)), (17, (33, 41))])
def test_outputs_have_the_input_size_for_any_size(in_channels, size):
    network = build_deeplabv3plus(depth=18, in_channels=in_channels, num_classes=11).eval()
    with torch.no_grad():
        out = network(torch.randn(2, in_channels, *size))
    assert out[DL3_LOGITS].shape == (2, 11, *size)
    assert out[AUX_LOGITS].shape == (2, 11, *size)
    assert out[DL3_FEATURES].shape == (2, 128, math.ceil(size[0] / 4), math.ceil(size[1] / 4))


def test_feature_width_is_configurable_and_heads_differ():
    backbone = ResNetBackbone(18, in_channels=4)
    network = DeepLabV3Plus(backbone, num_classes=5, channels=64, low_level_channels=12, aux_channels=32).eval()
    with torch.no_grad():
        out = network(torch.randn(2, 4, 40, 48))
    assert out[DL3_FEATURES].shape[1] == 64 and out[DL3_LOGITS].shape[1] == 5
    assert not torch.allclose(out[DL3_LOGITS], out[AUX_LOGITS])
    assert network.aspp.branches[1][0][0].dilation == (12, 12)  # OS 8: rates 12 / 24 / 36
    assert [b[0][0].dilation[0] for b in network.aspp.branches[1:]] == [12, 24, 36]


def test_training_step_reaches_every_part_and_dropout_only_acts_in_training():
    network = build_deeplabv3plus(depth=18, in_channels=23, num_classes=11)
    image = torch.randn(2, 23, 33, 40)
    target = torch.randint(0, 11, (2, 33, 40))
    out = network(image)
    loss = torch.nn.functional.cross_entropy(out[DL3_LOGITS], target) + \
        0.4 * torch.nn.functional.cross_entropy(out[AUX_LOGITS], target)
    loss.backward()
    for name in ("backbone.conv1.weight", "backbone.layer4.1.conv2.weight", "aspp.image_pool.1.0.weight",
                 "low_level.0.weight", "decoder.1.1.0.weight", "dl3_classifier.1.weight", "aux_classifier.1.weight"):
        grad = dict(network.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    with torch.no_grad():  # in training, dropout draws anew each pass (batch statistics are the same)
        first, second = network(image), network(image)
    for logits in (DL3_LOGITS, AUX_LOGITS):
        assert not torch.allclose(first[logits], second[logits]), logits
    network.eval()
    with torch.no_grad():
        first, second = network(image), network(image)
    for logits in (DL3_LOGITS, AUX_LOGITS):
        torch.testing.assert_close(first[logits], second[logits], rtol=0, atol=0)


def test_bad_images_are_rejected_with_the_channel_count():
    network = build_deeplabv3plus(depth=18, in_channels=4).eval()
    with pytest.raises(ValueError, match=r"\(B, 4, H, W\)"):
        network(torch.randn(1, 3, 32, 32))
    with pytest.raises(ValueError, match=r"\(B, 4, H, W\)"):
        network(torch.randn(4, 32, 32))
    image = torch.randn(1, 4, 32, 32)
    image[0, 3, 5, 5] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        network(image)


@pytest.mark.parametrize("kwargs, match", [
    (dict(depth=19), "depth"), (dict(output_stride=4), "output_stride"), (dict(in_channels=0), "in_channels"),
    (dict(extra_channel_init="random"), "extra_channel_init"),
])
def test_bad_backbone_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ResNetBackbone(**kwargs)


# ------------------------------------------------------------------------------------------
# Pretrained weights
# ------------------------------------------------------------------------------------------

@pytest.fixture()
def rgb_resnet18(tmp_path) -> tuple[torch.nn.Module, Path]:
    """A torchvision ResNet18 with random weights, saved as torchvision's ImageNet file is: fc included,
    and without BatchNorm's num_batches_tracked (the file predates it; its size says so)."""
    torch.manual_seed(0)
    model = randomised(torchvision.models.resnet18(weights=None), seed=1)
    path = tmp_path / "resnet18.pth"
    torch.save({k: v for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}, path)
    return model, path


def test_local_file_zero_init_keeps_the_rgb_network(rgb_resnet18):
    model, path = rgb_resnet18
    backbone = ResNetBackbone(18, in_channels=6, pretrained=str(path), output_stride=32).eval()
    assert torch.equal(backbone.conv1.weight[:, :3], model.conv1.weight)
    assert not backbone.conv1.weight[:, 3:].any()
    rgb = torch.randn(1, 3, 40, 52)
    with torch.no_grad():
        got = backbone(torch.cat([rgb, torch.randn(1, 3, 40, 52) * 5], 1))
        expected = torchvision_stages(model, rgb)
    for name in expected:
        torch.testing.assert_close(got[name], expected[name], rtol=0, atol=0)
    # The zero filters still learn.
    backbone.train()
    backbone(torch.randn(2, 6, 24, 24))["c5"].sum().backward()
    assert backbone.conv1.weight.grad[:, 3:].abs().sum() > 0


def test_local_file_mean_init_and_exact_channel_count(rgb_resnet18, tmp_path):
    model, path = rgb_resnet18
    mean = ResNetBackbone(18, in_channels=5, pretrained=path, extra_channel_init="mean")
    for channel in (3, 4):
        torch.testing.assert_close(mean.conv1.weight[:, channel], model.conv1.weight.mean(1))
    # A backbone saved by mtc (conv1 already 5 channels, no fc) loads back as is.
    saved = tmp_path / "backbone.pth"
    torch.save({"state_dict": mean.state_dict()}, saved)
    again = ResNetBackbone(18, in_channels=5, pretrained=saved)
    for key, value in mean.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key


def test_imagenet_is_read_from_the_torch_hub_cache_without_downloading(rgb_resnet18):
    model, path = rgb_resnet18
    cached = imagenet_cache_path(18)
    assert cached.name == "resnet18-f37072fd.pth" and "torch_home" in str(cached)
    cached.parent.mkdir(parents=True)
    cached.write_bytes(path.read_bytes())
    backbone = ResNetBackbone(18, in_channels=4, pretrained="imagenet")
    assert torch.equal(backbone.layer4[1].conv2.weight, model.layer4[1].conv2.weight)
    assert torch.equal(backbone.conv1.weight[:, :3], model.conv1.weight)


def test_imagenet_without_cache_and_network_says_where_to_put_the_file():
    with pytest.raises(PretrainedWeightsError) as caught:
        ResNetBackbone(18, pretrained="imagenet")
    message = str(caught.value)
    assert str(imagenet_cache_path(18)) in message
    assert "https://download.pytorch.org/models/resnet18-f37072fd.pth" in message
    assert "downloads are disabled" in message  # the cause is kept
    assert not imagenet_cache_path(18).exists()


def test_unreadable_cached_imagenet_file_says_to_delete_it():
    cached = imagenet_cache_path(50)
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"not a checkpoint")
    with pytest.raises(PretrainedWeightsError, match="delete"):
        load_imagenet_state_dict(50)


def test_bad_local_files_are_named(tmp_path, rgb_resnet18):
    missing = tmp_path / "nothing.pth"
    with pytest.raises(PretrainedWeightsError, match="nothing.pth.*does not exist"):
        ResNetBackbone(18, pretrained=missing)
    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(b"\x00garbage")
    with pytest.raises(PretrainedWeightsError, match="corrupt.pth.*cannot be loaded"):
        ResNetBackbone(18, pretrained=corrupt)
    not_a_state_dict = tmp_path / "list.pth"
    torch.save([1, 2, 3], not_a_state_dict)
    with pytest.raises(PretrainedWeightsError, match="list.pth.*state dict"):
        ResNetBackbone(18, pretrained=not_a_state_dict)
    other_depth = tmp_path / "r34.pth"
    torch.save(torchvision.models.resnet34(weights=None).state_dict(), other_depth)
    with pytest.raises(PretrainedWeightsError, match="r34.pth.*unexpected keys"):
        ResNetBackbone(18, pretrained=other_depth)
    _, path = rgb_resnet18
    with pytest.raises(PretrainedWeightsError, match="in_channels=2"):
        ResNetBackbone(18, in_channels=2, pretrained=path)


# ------------------------------------------------------------------------------------------
# Hydra configs
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("depth", [18, 50, 101])
def test_backbone_configs_instantiate_standalone(depth):
    cfg = OmegaConf.load(CONF / f"resnet{depth}.yaml")
    assert cfg.pretrained is None and cfg.output_stride == 8  # never downloads unless asked
    backbone = instantiate(cfg, in_channels=23)
    assert isinstance(backbone, ResNetBackbone)
    assert (backbone.depth, backbone.in_channels, backbone.output_stride) == (depth, 23, 8)


def test_network_instantiates_from_the_backbone_config():
    cfg = OmegaConf.create({"_target_": "mtc.models.deeplab.DeepLabV3Plus", "num_classes": 11,
                            "backbone": OmegaConf.load(CONF / "resnet18.yaml")})
    network = instantiate(cfg).eval()
    with torch.no_grad():
        assert network(torch.randn(1, 4, 40, 40))[DL3_LOGITS].shape == (1, 11, 40, 40)
