"""ELFNet-lite: the reduced ELFNet this project trains on two CPU cores and ships as its default.

Same architecture and composition as ELFNet (PCWNet ⊕ STTR, three PCWNet stages fused inside the
branch), with fewer channels and layers so that it trains in about an hour and a half on a 2-core
CPU and runs the bundled demo in seconds:

=====================  =====================  ==========================================
setting                ELFNet (official)       ELFNet-lite
=====================  =====================  ==========================================
PCWNet ``max_disp``    192                     48
PCWNet 1/8, 1/16 widths 192, 256               128, 128
PCWNet 3-D width       32                      16
PCWNet refinement      128, 96, 64, 32         32, 32, 32, 32
PCWNet trunk           Mish, trained           ReLU, PSMNet's KITTI 2015 weights, frozen
STTR ``hidden_dim``    128 (8 heads)           64 (4 heads)
STTR attention layers  6                       2
=====================  =====================  ==========================================

The PCWNet feature trunk (``firstconv`` and ``layer1``–``layer4``) has exactly the shapes of PSMNet's
(and GwcNet's) trunk; with ReLU activations it *is* PSMNet's trunk, so the lite model starts from the
public PSMNet KITTI 2015 weights there (:func:`load_psmnet_trunk`) and keeps them fixed. Everything else
starts from the official random initialisation.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.compose import EvidentialFusion

from .model import build_elfnet

LITE_CONFIG: dict[str, dict[str, Any]] = {
    "pcwnet": {
        "max_disp": 48,
        "pyramid_channels": [128, 128],
        "volume_channels": 16,
        "refine_widths": [32, 32, 32, 32],
        "trunk_activation": "relu",
        "freeze_trunk": True,
    },
    "sttr": {"hidden_dim": 64, "num_heads": 4, "num_attn_layers": 2},
}
TRUNK_PREFIXES = tuple(f"feature_extraction.{name}." for name in ("firstconv", "layer1", "layer2", "layer3", "layer4"))


def build_elfnet_lite(config: Mapping[str, Mapping[str, Any]] | None = None) -> EvidentialFusion:
    """ELFNet-lite with random weights (``config`` defaults to :data:`LITE_CONFIG`)."""
    config = LITE_CONFIG if config is None else config
    return build_elfnet(pcwnet=dict(config["pcwnet"]), sttr=dict(config["sttr"]), recipe="elfnet_lite")


def psmnet_trunk_state_dict(psmnet_state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The trunk tensors of a PSMNet state dict (keys with or without ``module.``), PCWNet-named."""
    trunk = {}
    for key, value in psmnet_state.items():
        name = key.removeprefix("module.")
        if name.startswith(TRUNK_PREFIXES):
            trunk[name] = value
    return trunk


def load_psmnet_trunk(model: EvidentialFusion, psmnet_checkpoint: str | os.PathLike | Mapping[str, Tensor]) -> int:
    """Copy PSMNet's trunk (``firstconv``, ``layer1``–``layer4``) into ``model``'s PCWNet branch.

    Args:
        model: an ELFNet whose PCWNet trunk uses ReLU (``trunk_activation="relu"``).
        psmnet_checkpoint: the official PSMNet ``.tar`` (``{"state_dict": ...}``) or its state dict.

    Returns the number of tensors copied. Every trunk tensor of the model must be found with its shape,
    or :class:`CheckpointError` names the ones that are missing or mis-shaped.
    """
    branch = model.branch("pcwnet")
    if not isinstance(branch.feature_extraction.firstconv[1], torch.nn.ReLU):
        raise ValueError("PSMNet's trunk was trained with ReLU; build the PCWNet branch with trunk_activation='relu'")
    if isinstance(psmnet_checkpoint, Mapping):
        state: Mapping[str, Tensor] = psmnet_checkpoint
    else:
        try:
            loaded = torch.load(psmnet_checkpoint, map_location="cpu", weights_only=True)
        except Exception as err:
            raise CheckpointError(f"cannot read the PSMNet checkpoint {psmnet_checkpoint}: {err}") from err
        state = loaded.get("state_dict", loaded) if isinstance(loaded, Mapping) else {}
    trunk = psmnet_trunk_state_dict(state)
    target = {  # BatchNorm step counters are absent from PSMNet's (pre-1.0 PyTorch) checkpoint
        key: value
        for key, value in branch.state_dict().items()
        if key.startswith(TRUNK_PREFIXES) and not key.endswith("num_batches_tracked")
    }
    missing = sorted(set(target) - set(trunk))
    wrong = sorted(k for k in set(target) & set(trunk) if trunk[k].shape != target[k].shape)
    if missing or wrong:
        raise CheckpointError(
            f"not a PSMNet checkpoint with a compatible trunk: {len(missing)} trunk tensors missing "
            f"(e.g. {missing[:3]}), {len(wrong)} with other shapes (e.g. {wrong[:3]})"
        )
    branch.load_state_dict({key: trunk[key] for key in target}, strict=False)
    return len(target)
