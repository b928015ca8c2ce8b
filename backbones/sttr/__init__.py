"""STTR evidential branch of ELFNet, registered as the backbone ``"sttr"``."""

from __future__ import annotations

from typing import Any

from evidential_fusion.registry import register_backbone

from .model import STTRBranch


@register_backbone("sttr")
def build_sttr(**config: Any) -> STTRBranch:
    """Build :class:`STTRBranch` (keyword arguments as its constructor; defaults are ELFNet's)."""
    return STTRBranch(**config)


__all__ = ["STTRBranch", "build_sttr"]
