"""ResNet backbones for the 2D segmentation networks: torchvision's ResNets, dilated, any input channels.

The DeepLabV3+ networks of MTC-RCNN (paper §3.3, §4.0) use a ResNet whose last two stages (C4, C5)
keep their resolution: the stride-2 subsampling is replaced by dilation, so the features come out at
1/8 of the input (output stride 8). torchvision does that for ``Bottleneck`` ResNets
(``replace_stride_with_dilation``) but refuses it for ``BasicBlock`` (ResNet18/34), so
:func:`dilate_basic_layer` does it for them with the same rule.

The dilation rule (the *à trous* equivalence)
---------------------------------------------
In a layer whose stride is removed, the first block's first 3x3 conv -- the one that carried the
stride -- still sees the input grid of the layer and keeps the *previous* dilation; every later 3x3
conv runs on what used to be the subsampled grid and is dilated by the new factor; the 1x1
downsample conv loses its stride. With these settings the dilated network's features, read every
2nd (C4) / 4th (C5) pixel, equal the strided network's exactly (zero padding included), so
ImageNet weights keep their meaning. ``tests/test_deeplab.py`` checks that equality.

Input channels and pretrained weights
-------------------------------------
``conv1`` takes ``in_channels`` (4 for RGB-D; C + 13 for the fusion network). When weights are
loaded, its first 3 input channels get the ImageNet RGB filters and the extra channels are set by
``extra_channel_init``:

* ``"zeros"`` (default): the extra filters start at zero, so at initialisation the network answers
  exactly as the pretrained RGB network does whatever the depth / fusion channels hold. Those
  channels (depth in [0, 1], class probabilities, distances in metres) have nothing like
  ImageNet-normalised RGB statistics; copying RGB filters onto them would shift every
  activation that the pretrained BatchNorm statistics were measured on. Zero filters still get
  gradients (the gradient of a weight is input x upstream gradient), so they learn from step one.
* ``"mean"``: each extra channel gets the mean of the three RGB filters -- the common RGB-D choice
  that treats an extra channel like a grey image.

Where weights come from (``pretrained``)
----------------------------------------
* ``None``: random initialisation (torchvision's); nothing is read or downloaded.
* ``"imagenet"``: torchvision's ``ResNet{18,34,50,101}_Weights.IMAGENET1K_V1`` through its own
  mechanism (``torch.hub`` cache at ``$TORCH_HOME/hub/checkpoints/<file>``, downloaded once). This
  is the *only* value that may touch the network; if the file is not cached and cannot be
  downloaded, :class:`PretrainedWeightsError` names the cache path and the URL to fetch by hand.
* a path to a local ``.pth`` state dict (torchvision's file, or a backbone saved by mtc), loaded
  with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import urlparse

import torch
import torchvision
from torch import nn
from torchvision.models.resnet import BasicBlock

from ..checks import is_whole_number

RESNET_BUILDERS = {
    18: (torchvision.models.resnet18, torchvision.models.ResNet18_Weights.IMAGENET1K_V1),
    34: (torchvision.models.resnet34, torchvision.models.ResNet34_Weights.IMAGENET1K_V1),
    50: (torchvision.models.resnet50, torchvision.models.ResNet50_Weights.IMAGENET1K_V1),
    101: (torchvision.models.resnet101, torchvision.models.ResNet101_Weights.IMAGENET1K_V1),
}
# Which of layer2/3/4 trade their stride for dilation, per output stride (torchvision's argument).
DILATED_STAGES = {8: (False, True, True), 16: (False, False, True), 32: (False, False, False)}
EXTRA_CHANNEL_INITS = ("zeros", "mean")
IMAGENET = "imagenet"
RGB_CHANNELS = 3
# The keys of torchvision's classifier, which a backbone does not have.
CLASSIFIER_PREFIX = "fc."
STAGE_NAMES = ("c2", "c3", "c4", "c5")


class PretrainedWeightsError(RuntimeError):
    """Pretrained weights that cannot be obtained or do not fit; the message says what to do."""


def dilate_basic_layer(layer: nn.Sequential, previous_dilation: int, dilation: int) -> None:
    """Turn a stride-2 layer of ``BasicBlock`` s into a stride-1 dilated one, in place (rule above)."""
    for index, block in enumerate(layer):
        if not isinstance(block, BasicBlock):
            raise TypeError(f"dilate_basic_layer expects BasicBlocks, got {type(block).__name__}")
        first_dilation = previous_dilation if index == 0 else dilation
        _set_dilation(block.conv1, first_dilation)
        _set_dilation(block.conv2, dilation)
        block.stride = 1
        if block.downsample is not None:
            block.downsample[0].stride = (1, 1)


def _set_dilation(conv: nn.Conv2d, dilation: int) -> None:
    # A 3x3 conv keeps its output size at stride 1 with padding = dilation.
    conv.stride = (1, 1)
    conv.dilation = (dilation, dilation)
    conv.padding = (dilation, dilation)


def imagenet_cache_path(depth: int) -> Path:
    """Where torch.hub keeps (or would download) the ImageNet weights of ResNet-``depth``."""
    url = RESNET_BUILDERS[depth][1].url
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(urlparse(url).path)


def load_imagenet_state_dict(depth: int, progress: bool = True) -> dict[str, torch.Tensor]:
    """torchvision's ImageNet state dict of ResNet-``depth``, from the torch.hub cache or downloaded."""
    weights = RESNET_BUILDERS[depth][1]
    cached = imagenet_cache_path(depth)
    was_cached = cached.is_file()
    try:
        return weights.get_state_dict(progress=progress, check_hash=True, weights_only=True, map_location="cpu")
    except Exception as error:  # download (URLError, OSError, hash RuntimeError) or unreadable cache
        if was_cached:
            raise PretrainedWeightsError(
                f"the cached ImageNet weights {cached} cannot be read ({type(error).__name__}: {error}); delete "
                f"the file so that it is downloaded again, or fetch {weights.url} by hand to that path") from error
        raise PretrainedWeightsError(
            f"pretrained=imagenet needs the ResNet{depth} ImageNet weights ({weights}), which are not in the "
            f"torch.hub cache and could not be downloaded ({type(error).__name__}: {error}). Either download "
            f"{weights.url} and save it as {cached} (the cache follows $TORCH_HOME, now "
            f"{torch.hub.get_dir()}), or set pretrained to the local path of that file") from error


def load_local_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict saved with ``torch.save``; also unwraps ``{"state_dict": ...}`` checkpoints."""
    path = Path(path)
    if not path.is_file():
        raise PretrainedWeightsError(f"pretrained weights file {path} does not exist (pretrained is neither "
                                     f"null, {IMAGENET!r} nor the path of an existing .pth file)")
    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise PretrainedWeightsError(f"pretrained weights file {path} cannot be loaded as a weights-only state "
                                     f"dict ({type(error).__name__}: {error})") from error
    if isinstance(loaded, dict) and isinstance(loaded.get("state_dict"), dict):
        loaded = loaded["state_dict"]
    if not isinstance(loaded, dict) or not all(isinstance(v, torch.Tensor) for v in loaded.values()):
        raise PretrainedWeightsError(f"pretrained weights file {path} does not hold a state dict "
                                     f"(name -> tensor), got {type(loaded).__name__}")
    return loaded


def adapt_first_conv(weight: torch.Tensor, in_channels: int, extra_channel_init: str) -> torch.Tensor:
    """(64, 3, 7, 7) RGB conv1 filters -> (64, in_channels, 7, 7), extra channels per ``extra_channel_init``."""
    if weight.shape[1] == in_channels:
        return weight
    if weight.shape[1] != RGB_CHANNELS:
        raise PretrainedWeightsError(f"pretrained conv1.weight has {weight.shape[1]} input channels; expected "
                                     f"{RGB_CHANNELS} (RGB) or {in_channels} (the backbone's in_channels)")
    if in_channels < RGB_CHANNELS:
        raise PretrainedWeightsError(f"in_channels={in_channels} < 3 cannot take the RGB filters of pretrained "
                                     "weights: put RGB first in the input, or train from scratch (pretrained=null)")
    extra = in_channels - RGB_CHANNELS
    if extra_channel_init == "zeros":
        filler = weight.new_zeros(weight.shape[0], extra, *weight.shape[2:])
    else:
        filler = weight.mean(1, keepdim=True).expand(-1, extra, -1, -1)
    return torch.cat([weight, filler], 1)


class ResNetBackbone(nn.Module):
    """A torchvision ResNet without its classifier, returning C2..C5.

    Args:
        depth: 18, 34, 50 or 101.
        in_channels: channels of the input image (RGB first when ``pretrained`` is set).
        pretrained: ``None``, ``"imagenet"`` or the path of a local state dict (see the module doc).
        output_stride: 8 (C4 and C5 dilated, DeepLabV3+'s setting), 16 (C5 dilated) or 32 (plain).
        extra_channel_init: ``"zeros"`` or ``"mean"``: conv1's filters for channels beyond RGB when
            weights are loaded (ignored at random init).
        progress: show torch.hub's download progress bar.

    ``forward(image)`` takes (B, in_channels, H, W) and returns ``{"c2", "c3", "c4", "c5"}``: the
    outputs of layer1..layer4 at strides 4, 8, ``min(16, output_stride)``, ``output_stride`` (any H, W:
    sizes are ``ceil(H / stride)``). Module names match torchvision's, so its state dicts load as is.
    """

    def __init__(self, depth: int = 18, in_channels: int = 4, pretrained: str | Path | None = None,
                 output_stride: int = 8, extra_channel_init: str = "zeros", progress: bool = True):
        super().__init__()
        if depth not in RESNET_BUILDERS:
            raise ValueError(f"backbone depth must be one of {sorted(RESNET_BUILDERS)}, got {depth!r}")
        if output_stride not in DILATED_STAGES:
            raise ValueError(f"output_stride must be one of {sorted(DILATED_STAGES)}, got {output_stride!r}")
        if not is_whole_number(in_channels, 1):
            raise ValueError(f"in_channels must be a positive integer, got {in_channels!r}")
        if extra_channel_init not in EXTRA_CHANNEL_INITS:
            raise ValueError(f"extra_channel_init must be one of {EXTRA_CHANNEL_INITS}, got {extra_channel_init!r}")
        self.depth = depth
        self.in_channels = in_channels
        self.output_stride = output_stride
        self.extra_channel_init = extra_channel_init

        builder, _ = RESNET_BUILDERS[depth]
        dilate = DILATED_STAGES[output_stride]
        bottleneck = depth >= 50
        # weights=None: torchvision never downloads here; weights are loaded below, only when asked.
        resnet = builder(weights=None, replace_stride_with_dilation=list(dilate) if bottleneck else None)
        if not bottleneck:
            dilation = 1
            for layer, dilated in zip((resnet.layer2, resnet.layer3, resnet.layer4), dilate):
                if dilated:
                    dilate_basic_layer(layer, previous_dilation=dilation, dilation=dilation * 2)
                    dilation *= 2
        self.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        nn.init.kaiming_normal_(self.conv1.weight, mode="fan_out", nonlinearity="relu")  # torchvision's init
        self.bn1, self.relu, self.maxpool = resnet.bn1, resnet.relu, resnet.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4
        expansion = 4 if bottleneck else 1
        self.channels = {name: width * expansion for name, width in zip(STAGE_NAMES, (64, 128, 256, 512))}
        self.strides = {"c2": 4, "c3": 8, "c4": min(16, output_stride), "c5": output_stride}

        if pretrained is not None:
            self.load_pretrained(pretrained, progress=progress)

    def load_pretrained(self, pretrained: str | Path, progress: bool = True) -> None:
        """Load ``"imagenet"`` or a local state dict (torchvision's keys; its ``fc.*`` are dropped)."""
        if str(pretrained) == IMAGENET:
            state, source = load_imagenet_state_dict(self.depth, progress), f"ImageNet ResNet{self.depth}"
        else:
            state, source = load_local_state_dict(pretrained), str(pretrained)
        state = {k: v for k, v in state.items() if not k.startswith(CLASSIFIER_PREFIX)}
        if "conv1.weight" in state:
            state["conv1.weight"] = adapt_first_conv(state["conv1.weight"], self.in_channels, self.extra_channel_init)
        expected = self.state_dict()
        # torchvision's ImageNet files predate BatchNorm's num_batches_tracked; its own loader fills
        # the counter in, and so do we (it only matters for momentum=None).
        for key in expected:
            if key.endswith("num_batches_tracked"):
                state.setdefault(key, expected[key])
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        if missing or unexpected:
            raise PretrainedWeightsError(
                f"{source} does not fit a ResNet{self.depth} backbone: {len(missing)} missing keys "
                f"{missing[:5]}, {len(unexpected)} unexpected keys {unexpected[:5]}")
        wrong = [k for k, v in state.items() if v.shape != expected[k].shape]
        if wrong:
            raise PretrainedWeightsError(
                f"{source} does not fit a ResNet{self.depth} backbone: shape mismatch for {wrong[:5]} "
                f"(e.g. {wrong[0]}: {tuple(state[wrong[0]].shape)} vs {tuple(expected[wrong[0]].shape)})")
        self.load_state_dict(state)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        if image.dim() != 4 or image.shape[1] != self.in_channels:
            raise ValueError(f"image must be (B, {self.in_channels}, H, W) for this backbone "
                             f"(in_channels={self.in_channels}); got shape {tuple(image.shape)}")
        x = self.maxpool(self.relu(self.bn1(self.conv1(image))))
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return {"c2": c2, "c3": c3, "c4": c4, "c5": c5}
