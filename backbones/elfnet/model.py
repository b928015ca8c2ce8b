"""ELFNet = EvidentialFusion of the registered ``pcwnet`` and ``sttr`` branches (inter fusion by ⊕)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from evidential_fusion.compose import EvidentialFusion
from evidential_fusion.registry import create_backbone

from .checkpoint import load_official_checkpoint
from .reference_weights import make_reference_state_dict


def build_elfnet(
    pcwnet: Mapping[str, Any] | None = None,
    sttr: Mapping[str, Any] | None = None,
    checkpoint: str | os.PathLike | None = None,
    reference_seed: int | None = None,
) -> EvidentialFusion:
    """ELFNet with the official defaults (max disparity 192, STTR downsample 3, 6 attention layers).

    Args:
        pcwnet, sttr: keyword configuration for each branch's registered builder.
        checkpoint: an official ELFNet ``.tar``/``.pth`` (or one we saved in that layout) to load.
        reference_seed: instead of a checkpoint, load the deterministic reference weights of this seed
            (they prove numerical parity with the official code; they are not trained).

    The branches are fused in the official order, ``pcwnet ⊕ sttr``.
    """
    if checkpoint is not None and reference_seed is not None:
        raise ValueError("pass either checkpoint or reference_seed, not both")
    model = EvidentialFusion(
        {
            "pcwnet": create_backbone("pcwnet", **dict(pcwnet or {})),
            "sttr": create_backbone("sttr", **dict(sttr or {})),
        }
    )
    if checkpoint is not None:
        load_official_checkpoint(model, checkpoint)
    elif reference_seed is not None:
        load_official_checkpoint(model, make_reference_state_dict(reference_seed))
    return model
