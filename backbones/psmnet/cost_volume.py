"""PSMNet's concatenation cost volume; the code is shared with PCWNet in :mod:`backbones.common`."""

from __future__ import annotations

from backbones.common.cost_volume import concatenation_volume

__all__ = ["concatenation_volume"]
