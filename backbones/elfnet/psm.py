"""ELFNet-PSM: PSMNet's cost volume ⊕ STTR-lite attention, both on PSMNet's public features.

A local-global evidential fusion in ELFNet's sense, built from the one real-image stereo network whose
weights this project can obtain offline:

* the **local** branch ``psmnet`` is PSMNet (stacked hourglass) with its public KITTI 2015 weights,
  frozen, and its evidence head (:class:`~evidential_fusion_backbones.psmnet.model.EvidentialPSMNet`);
* the **global** branch ``sttr`` is :class:`~evidential_fusion_backbones.sttr.feature_branch.FeatureSTTRBranch`: STTR's
  row transformer, optimal-transport regression, context adjustment and evidential heads on PSMNet's
  32-channel 1/4-resolution SPP features;
* the features are computed once per pair (``shared={"features": PSMNetFeatures(...)}``) and fed to
  both branches; the two NIGs are fused with MoNIG.

Only the attention branch and the evidence heads are trained (``backbones/elfnet/train_psm.py``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any, ClassVar

from evidential_fusion.compose import EvidentialFusion
from evidential_fusion.contract import InputContract
from evidential_fusion.engine.trainer import BatchObjective
from evidential_fusion_backbones.common.contracts import STTR_GROUND_TRUTH, stereo_contract
from evidential_fusion_backbones.psmnet import build_psmnet
from evidential_fusion_backbones.psmnet.model import PSMNetFeatures
from evidential_fusion_backbones.sgbm import SGBMBranch
from evidential_fusion_backbones.sttr.feature_branch import FeatureSTTRBranch

from .model import LOSS_TARGETS

#: The shipped configuration: PSMNet as published, and the attention branch's size.
PSM_CONFIG: dict[str, dict[str, Any]] = {
    "psmnet": {"max_disp": 192},
    "sttr": {"hidden_dim": 96, "num_heads": 8, "num_attn_layers": 4, "cal_num_blocks": 4},
}
LOCAL, GLOBAL, CLASSICAL = "psmnet", "sttr", "classical"
#: ELFNet-PSM with OpenCV SGBM as a third, classical branch (``backbones/sgbm``).
PSM_SGBM_CONFIG: dict[str, dict[str, Any]] = {**PSM_CONFIG, CLASSICAL: {"max_disparity": 64.0}}


class ELFNetPSM(EvidentialFusion):
    """``psmnet ⊕ sttr`` with the shared feature trunk; declares its outputs' names, its input contract
    (ImageNet-normalised input, PSMNet's range, the ground truth its attention branch takes in
    training, the Scene Flow augmentation) and ELFNet's objective with PSMNet as the local branch."""

    output_labels: ClassVar[dict[str, str]] = {LOCAL: "local (psmnet)", GLOBAL: "global (sttr-lite)",
                                               "fused": "fused (ELFNet-PSM)"}
    default_objective = "official_pretrain"

    @property
    def input_contract(self) -> InputContract:
        """ImageNet-normalised input, PSMNet's range, STTR's ground truth, the Scene Flow augmentation."""
        return stereo_contract(self.branch(LOCAL).psmnet.max_disp, STTR_GROUND_TRUTH)

    @property
    def objective_presets(self) -> tuple[str, ...]:
        from .objective import PRESETS

        return tuple(sorted(PRESETS))

    def training_objective(self, preset: str | None = None) -> BatchObjective:
        """ELFNet's loss (``preset`` as for ELFNet) with ``psmnet`` as the local branch."""
        from .objective import ELFNetLoss

        loss = ELFNetLoss.preset(preset or self.default_objective, local_branch=LOCAL, global_branch=GLOBAL)
        return BatchObjective(loss, keys=LOSS_TARGETS)


def build_elfnet_psm(
    config: Mapping[str, Mapping[str, Any]] | None = None,
    psmnet_weights: bool | str | os.PathLike = False,
    psmnet_head: bool | str | os.PathLike | None = None,
) -> ELFNetPSM:
    """ELFNet-PSM with PSMNet's weights as given and a freshly initialised attention branch.

    Args:
        config: ``{"psmnet": EvidentialPSMNet kwargs, "sttr": FeatureSTTRBranch kwargs}``
            (default :data:`PSM_CONFIG`).
        psmnet_weights, psmnet_head: as ``pretrained`` and ``head`` of
            :func:`evidential_fusion_backbones.psmnet.build_psmnet`.

    Example:
        >>> import torch
        >>> model = build_elfnet_psm({"psmnet": {"max_disp": 16}, "sttr": {"hidden_dim": 16, "num_heads": 2,
        ...                            "num_attn_layers": 1}})
        >>> out = model(torch.rand(1, 3, 40, 60), torch.rand(1, 3, 40, 60))
        >>> out.disparity.shape, tuple(out.branches)
        (torch.Size([1, 40, 60]), ('psmnet', 'sttr'))
    """
    config = PSM_CONFIG if config is None else config
    local = build_psmnet(pretrained=psmnet_weights, head=psmnet_head, **dict(config.get(LOCAL, {})))
    extractor = local.psmnet.feature_extraction
    attention = FeatureSTTRBranch(feature_channels=32, stride=4, pad_multiple=16, features=extractor,
                                  **dict(config.get(GLOBAL, {})))
    return ELFNetPSM({LOCAL: local, GLOBAL: attention}, shared={"features": PSMNetFeatures(extractor)})


class ELFNetPSMSGBM(ELFNetPSM):
    """``psmnet ⊕ sttr ⊕ classical``: ELFNet-PSM with OpenCV's semi-global matcher and its evidence head as a
    third branch. Declares the two learnt branches' own fusion as a partial fusion, so that the demo can
    show what the classical branch adds."""

    output_labels: ClassVar[dict[str, str]] = {LOCAL: "local (psmnet)", GLOBAL: "global (sttr-lite)",
                                               CLASSICAL: "classical (sgbm)", "fused": "fused (three branches)"}
    #: ``{output name: (branches fused, label)}``: fusions of some of the branches that are worth scoring.
    partial_fusions: ClassVar[dict[str, tuple[tuple[str, ...], str]]] = {
        "fused_local_global": ((LOCAL, GLOBAL), "fused (psmnet ⊕ sttr)")}


def build_elfnet_psm_sgbm(
    config: Mapping[str, Mapping[str, Any]] | None = None,
    psmnet_weights: bool | str | os.PathLike = False,
    psmnet_head: bool | str | os.PathLike | None = None,
) -> ELFNetPSMSGBM:
    """ELFNet-PSM (:func:`build_elfnet_psm`) with an SGBM branch named ``classical`` (``config["classical"]``:
    :class:`SGBMBranch` keyword arguments; default :data:`PSM_SGBM_CONFIG`).

    Example:
        >>> import torch
        >>> model = build_elfnet_psm_sgbm({"psmnet": {"max_disp": 16}, "sttr": {"hidden_dim": 16, "num_heads": 2,
        ...                                 "num_attn_layers": 1}, "classical": {"max_disparity": 16}})
        >>> with torch.no_grad():
        ...     out = model(torch.rand(1, 3, 40, 60), torch.rand(1, 3, 40, 60))
        >>> out.disparity.shape, tuple(out.branches)
        (torch.Size([1, 40, 60]), ('psmnet', 'sttr', 'classical'))
    """
    config = PSM_SGBM_CONFIG if config is None else config
    two = build_elfnet_psm(config, psmnet_weights=psmnet_weights, psmnet_head=psmnet_head)
    branches = {LOCAL: two.branch(LOCAL), GLOBAL: two.branch(GLOBAL),
                CLASSICAL: SGBMBranch(**dict(config.get(CLASSICAL, {})))}
    return ELFNetPSMSGBM(branches, shared={"features": two.shared["features"]})
