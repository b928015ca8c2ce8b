"""The group-wise correlation cost volume of the timm branch (shared code:
:mod:`evidential_fusion_backbones.common`)."""

from __future__ import annotations

from evidential_fusion_backbones.common.cost_volume import groupwise_correlation_volume

__all__ = ["groupwise_correlation_volume"]
