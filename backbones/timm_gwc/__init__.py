"""Any timm encoder as an evidential stereo branch, registered as the backbone ``"timm_gwc"``.

    from evidential_fusion import create_backbone
    branch = create_backbone("timm_gwc", encoder="resnet18")            # or "convnext_atto", ...
    branch = create_backbone("timm_gwc", encoder="resnet18", pretrained=True)   # timm's ImageNet weights

timm is the optional extra ``timm`` (``pip install evidential-fusion[timm]``, with the pair
``torch==2.14.1 torchvision==0.29.1``); it is imported when a branch is built, not with this package.
The branch is untrained: train it like any other branch (e.g. with the core's ``EvidentialLoss``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from evidential_fusion.registry import register_backbone

from .encoder import StereoFeatureEncoder, create_timm_encoder, import_timm, select_levels
from .model import GwcEvidentialBranch


@register_backbone("timm_gwc")
def build_timm_gwc(
    encoder: str = "resnet18",
    pretrained: bool = False,
    feature_channels: int = 64,
    out_indices: Sequence[int] | None = None,
    timm_kwargs: dict[str, Any] | None = None,
    **config: Any,
) -> GwcEvidentialBranch:
    """Build a :class:`GwcEvidentialBranch` on ``timm.create_model(encoder, features_only=True)``.

    Args:
        encoder: any timm model name that supports ``features_only`` and has a level of stride ≤ 16.
        pretrained: let timm load its pretrained weights (needs them cached or the network).
        feature_channels: width of the merged 1/4-resolution feature map.
        out_indices: encoder levels to merge (default: all of stride 4–16).
        timm_kwargs: extra arguments for ``timm.create_model``.
        **config: :class:`GwcEvidentialBranch` arguments (``max_disp``, ``num_groups``,
            ``volume_channels``, ``min_evidence``).
    """
    features = create_timm_encoder(
        encoder, pretrained=pretrained, out_channels=feature_channels, out_indices=out_indices,
        **dict(timm_kwargs or {}),
    )
    return GwcEvidentialBranch(features, **config)


__all__ = [
    "GwcEvidentialBranch",
    "StereoFeatureEncoder",
    "build_timm_gwc",
    "create_timm_encoder",
    "import_timm",
    "select_levels",
]
