"""OpenCV's semi-global block matcher as an evidential branch, registered as the backbone ``"sgbm"``.

    from evidential_fusion import create_backbone
    branch = create_backbone("sgbm", max_disparity=64)   # SGBM + an (untrained) evidence head
    out = branch(left, right)                            # BranchOutput, out.nig fields (B, H, W)

A classical matcher fails in the same ways on generated and on real images, and it says where (its
rejected matches, texture, depth edges: :mod:`.cues`), so its evidence is the third opinion the learnt
branches lack. Its disparity is SGBM's own; only the evidence head has weights.
"""

from __future__ import annotations

from typing import Any

from evidential_fusion.registry import register_backbone

from .branch import CueEvidenceHead, SGBMBranch
from .cues import CUE_NAMES, matching_cues

__all__ = ["CUE_NAMES", "CueEvidenceHead", "SGBMBranch", "build_sgbm", "matching_cues"]


@register_backbone("sgbm")
def build_sgbm(**config: Any) -> SGBMBranch:
    """:class:`SGBMBranch` with ``config`` (``max_disparity``, ``hidden_channels``, ``mean``, ``std``)."""
    return SGBMBranch(**config)
