"""Any timm feature extractor (``features_only=True``) as a 1/4-resolution stereo feature map.

timm is optional (the extra ``timm``) and is imported only when an encoder is built, never when this
package is imported. The levels of the encoder whose stride lies in [4, 16] are projected to a common
width, resized to 1/4 of the input and summed (a light feature-pyramid merge), so CNNs whose first
level has stride 2 (ResNet, EfficientNet, RegNet, ...) and those starting at stride 4 (ConvNeXt, ...)
give the same kind of map.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion.data.optional import MissingOptionalDependencyError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
TIMM_PINS = "torch==2.14.1 torchvision==0.29.1"
MIN_STRIDE, MAX_STRIDE = 4, 16


def import_timm():
    """``import timm`` or raise :class:`MissingOptionalDependencyError` with the install command."""
    try:
        import timm
    except Exception as err:  # ImportError, or torchvision failing to load beside this torch build
        raise MissingOptionalDependencyError(
            "the 'timm_gwc' backbone needs timm, an optional dependency: pip install evidential-fusion[timm]. "
            f"timm imports torchvision, which must match torch; use the tested pair {TIMM_PINS} "
            f"(pip install {TIMM_PINS} timm). Import failed with {type(err).__name__}: {err}"
        ) from err
    return timm


def select_levels(strides: Sequence[int]) -> list[int]:
    """Positions in ``strides`` of the levels to use: those with stride in [4, 16].

    An encoder with no such level but finer ones uses its coarsest level finer than 4 (resized down to
    1/4); one whose levels are all coarser than 16 is refused.
    """
    chosen = [i for i, s in enumerate(strides) if MIN_STRIDE <= s <= MAX_STRIDE]
    if chosen:
        return chosen
    finer = [i for i, s in enumerate(strides) if s < MIN_STRIDE]
    if finer:
        return [finer[-1]]
    raise ValueError(
        f"the encoder's feature strides {list(strides)} are all coarser than {MAX_STRIDE}; "
        "a stereo cost volume at 1/4 resolution needs a level of stride <= 16"
    )


class PyramidMerge(nn.Module):
    """Feature maps of several strides → one (B, out_channels, H/4, W/4) map.

    Each level: 1×1 conv to ``out_channels``; bilinear resize to 1/4 (``align_corners=False``); sum;
    then a 3×3 conv-BN-ReLU.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.smooth = nn.Sequential(
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, levels: Sequence[Tensor], size: tuple[int, int]) -> Tensor:
        merged = None
        for project, level in zip(self.lateral, levels, strict=True):
            level = project(level)
            if level.shape[-2:] != size:
                level = F.interpolate(level, size=size, mode="bilinear", align_corners=False)
            merged = level if merged is None else merged + level
        return self.smooth(merged)


class StereoFeatureEncoder(nn.Module):
    """A ``features_only`` backbone plus :class:`PyramidMerge`: (B, 3, H, W) → (B, C, H/4, W/4).

    Args:
        backbone: a module returning a list of feature maps (timm ``features_only=True`` models do).
        strides, channels: stride and channels of each map it returns.
        out_channels: width C of the merged map.
        mean, std: the normalisation the backbone expects. Inputs arrive ImageNet-normalised (the
            project's convention) and are re-normalised when these differ.

    H and W must be multiples of the largest stride used (the branch pads for it).
    """

    def __init__(
        self,
        backbone: nn.Module,
        strides: Sequence[int],
        channels: Sequence[int],
        out_channels: int = 64,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ) -> None:
        super().__init__()
        if len(strides) != len(channels) or not strides:
            raise ValueError(f"need one stride per channel count, got strides {strides} and channels {channels}")
        self.backbone = backbone
        self.strides = tuple(int(s) for s in strides)
        self.merge = PyramidMerge(channels, out_channels)
        self.out_channels = int(out_channels)
        # x_backbone = x_imagenet·scale + shift, so that (x·std_in + mean_in − mean) / std = x·scale + shift.
        scale = torch.tensor(IMAGENET_STD) / torch.tensor(std)
        shift = (torch.tensor(IMAGENET_MEAN) - torch.tensor(mean)) / torch.tensor(std)
        self.register_buffer("input_scale", scale.view(1, 3, 1, 1), persistent=False)
        self.register_buffer("input_shift", shift.view(1, 3, 1, 1), persistent=False)

    @property
    def size_multiple(self) -> int:
        return max(16, *self.strides)

    def forward(self, image: Tensor) -> Tensor:
        image = image * self.input_scale.to(image.dtype) + self.input_shift.to(image.dtype)
        levels = self.backbone(image)
        if len(levels) != len(self.strides):
            raise RuntimeError(f"the backbone returned {len(levels)} feature maps, expected {len(self.strides)}")
        size = (image.shape[-2] // 4, image.shape[-1] // 4)
        return self.merge(levels, size)


def create_timm_encoder(
    name: str,
    pretrained: bool = False,
    out_channels: int = 64,
    out_indices: Sequence[int] | None = None,
    **timm_kwargs,
) -> StereoFeatureEncoder:
    """Build ``timm.create_model(name, features_only=True, ...)`` wrapped as a :class:`StereoFeatureEncoder`.

    ``out_indices`` picks the levels (default: those of stride 4–16, see :func:`select_levels`);
    ``pretrained=True`` lets timm load its weights (from its cache or the hub). Extra keyword arguments
    go to ``timm.create_model``.
    """
    timm = import_timm()
    if out_indices is None:
        probe = timm.create_model(name, pretrained=False, features_only=True, **timm_kwargs).feature_info
        available = list(getattr(probe, "out_indices", range(len(probe.reduction()))))
        out_indices = [available[i] for i in select_levels(probe.reduction())]
    backbone = timm.create_model(
        name, pretrained=pretrained, features_only=True, out_indices=tuple(out_indices), **timm_kwargs
    )
    info = backbone.feature_info
    config = getattr(backbone, "pretrained_cfg", None) or {}
    return StereoFeatureEncoder(
        backbone,
        strides=info.reduction(),
        channels=info.channels(),
        out_channels=out_channels,
        mean=tuple(config.get("mean", IMAGENET_MEAN)),
        std=tuple(config.get("std", IMAGENET_STD)),
    )
