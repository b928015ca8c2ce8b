"""ELFNet = EvidentialFusion of the registered ``pcwnet`` and ``sttr`` branches (inter fusion by ⊕)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any, ClassVar

from evidential_fusion.compose import EvidentialFusion
from evidential_fusion.contract import InputContract
from evidential_fusion.engine.trainer import BatchObjective
from evidential_fusion.registry import create_backbone
from evidential_fusion_backbones.common.contracts import STTR_GROUND_TRUTH, stereo_contract

from .checkpoint import load_official_checkpoint
from .reference_weights import make_reference_state_dict

#: The batch fields :class:`~.objective.ELFNetLoss` takes after the output, in its argument order
#: (``disp``, ``occ_mask``, ``occ_mask_right``): what STTR's contract maps those keywords to.
LOSS_TARGETS = tuple(STTR_GROUND_TRUTH.values())


class ELFNet(EvidentialFusion):
    """PCWNet ⊕ STTR, an :class:`EvidentialFusion` that declares what the tool and the trainer need:
    its input contract (ImageNet-normalised input, the Scene Flow augmentation, PCWNet's range, and the
    ground truth its forward takes in training: STTR builds its attention target from ``disp`` and the
    occlusion masks), its loss presets, its training recipe and the names of its outputs.

    Args:
        branches: ``{"pcwnet": ..., "sttr": ...}`` (built by :func:`build_elfnet`).
        recipe: the registered training recipe it trains with by default (``elfnet`` or ``elfnet_lite``).
    """

    output_labels: ClassVar[dict[str, str]] = {"pcwnet": "local (pcwnet)", "sttr": "global (sttr)",
                                               "fused": "fused (ELFNet)"}
    default_objective = "official_pretrain"

    def __init__(self, branches: Mapping[str, Any], recipe: str = "elfnet", **fusion: Any) -> None:
        super().__init__(branches, **fusion)
        self.training_recipe = recipe

    @property
    def input_contract(self) -> InputContract:
        """ImageNet-normalised input, PCWNet's range ``max_disp`` (the cost-volume branch bounds the
        fused disparity), STTR's ground truth and the Scene Flow augmentation."""
        return stereo_contract(getattr(self.branch("pcwnet"), "max_disp", None), STTR_GROUND_TRUTH)

    @property
    def objective_presets(self) -> tuple[str, ...]:
        from .objective import PRESETS

        return tuple(sorted(PRESETS))

    def training_objective(self, preset: str | None = None) -> BatchObjective:
        """The official loss (``preset``: one of :attr:`objective_presets`, default
        ``official_pretrain``: the official terms with τ = 0.5) in the trainer's protocol, fed the batch
        fields its contract maps STTR's keywords to (disparity, then both occlusion masks)."""
        from .objective import ELFNetLoss

        return BatchObjective(ELFNetLoss.preset(preset or self.default_objective), keys=LOSS_TARGETS)


def build_elfnet(
    pcwnet: Mapping[str, Any] | None = None,
    sttr: Mapping[str, Any] | None = None,
    checkpoint: str | os.PathLike | None = None,
    reference_seed: int | None = None,
    recipe: str = "elfnet",
) -> ELFNet:
    """ELFNet with the official defaults (max disparity 192, STTR downsample 3, 6 attention layers).

    Args:
        pcwnet, sttr: keyword configuration for each branch's registered builder.
        checkpoint: an official ELFNet ``.tar``/``.pth`` (or one we saved in that layout) to load.
        reference_seed: instead of a checkpoint, load the deterministic reference weights of this seed
            (they prove numerical parity with the official code; they are not trained).
        recipe: the training recipe the composition declares (see :class:`ELFNet`).

    The branches are fused in the official order, ``pcwnet ⊕ sttr``.
    """
    if checkpoint is not None and reference_seed is not None:
        raise ValueError("pass either checkpoint or reference_seed, not both")
    model = ELFNet(
        {
            "pcwnet": create_backbone("pcwnet", **dict(pcwnet or {})),
            "sttr": create_backbone("sttr", **dict(sttr or {})),
        },
        recipe=recipe,
    )
    if checkpoint is not None:
        load_official_checkpoint(model, checkpoint)
    elif reference_seed is not None:
        load_official_checkpoint(model, make_reference_state_dict(reference_seed))
    return model
