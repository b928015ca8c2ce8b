"""PCWNet evidential branch of ELFNet, registered as the backbone ``"pcwnet"``."""

from __future__ import annotations

from typing import Any

from evidential_fusion.registry import register_backbone

from .model import PCWNetBranch


@register_backbone("pcwnet")
def build_pcwnet(**config: Any) -> PCWNetBranch:
    """Build :class:`PCWNetBranch` (keyword arguments as its constructor; defaults are ELFNet's)."""
    return PCWNetBranch(**config)


__all__ = ["PCWNetBranch", "build_pcwnet"]
