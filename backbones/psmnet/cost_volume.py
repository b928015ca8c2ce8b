"""PSMNet's concatenation cost volume; the code is shared with PCWNet in :mod:`evidential_fusion_backbones.common`."""

from __future__ import annotations

from evidential_fusion_backbones.common.cost_volume import concatenation_volume

__all__ = ["concatenation_volume"]
