"""PSMNet as an evidential branch: the pretrained network, the evidence head and the core's regression.

    branch = EvidentialPSMNet()
    load_official_weights(branch.psmnet, "pretrained_model_KITTI2015.tar")
    out = branch(left, right)          # BranchOutput; out.nig fields (B, H, W)

Forward: zero-pad the pair at the top and on the right to a multiple of 16 (PSMNet's own test-time
convention), run :class:`~.network.PSMNet`, let :class:`~.evidence_head.EvidenceVolumeHead` add the
(γ, α, β) logit volumes behind PSMNet's final matching scores, regress the 4-channel volume with the
core's :class:`~evidential_fusion.heads.CostVolumeNIGHead` at the padded size, and crop back. δ is
PSMNet's own soft-argmin disparity, unchanged by the head.

With ``freeze_psmnet=True`` (the default: post-hoc evidential training) PSMNet's parameters do not
require gradients, it stays in eval mode (running BatchNorm statistics) even when the branch is put
in training mode, and it runs without building an autograd graph; only the head trains.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from evidential_fusion.compose import BranchOutput
from evidential_fusion.contract import InputContract
from evidential_fusion.heads import DEFAULT_MIN_EVIDENCE, CostVolumeNIGHead
from evidential_fusion.validation import validate_stereo_pair
from evidential_fusion_backbones.common.contracts import stereo_contract
from evidential_fusion_backbones.common.padding import pad_top_right as pad_pair_image

from .evidence_head import EvidenceVolumeHead
from .network import SIZE_MULTIPLE, PSMNet


def pad_top_right(image: Tensor, multiple: int = SIZE_MULTIPLE) -> tuple[Tensor, int, int]:
    """PSMNet's test-time padding: :func:`evidential_fusion_backbones.common.padding.pad_top_right` to multiples
    of 16."""
    return pad_pair_image(image, multiple)


class EvidentialPSMNet(nn.Module):
    """PSMNet with an evidential head: stereo pair → :class:`~evidential_fusion.compose.BranchOutput`.

    Args:
        max_disp: disparity range (192 for the public weights); a multiple of 16.
        head_channels: width of the evidence head's 3-D convolutions.
        min_evidence: floor added after softplus in the NIG activation.
        freeze_psmnet: keep PSMNet fixed (no gradients, eval-mode BatchNorm); see the module docstring.

    Submodules: ``psmnet`` (key-compatible with the public checkpoints), ``evidence_head`` and
    ``regression``.
    """

    min_input_size = (1, 1)

    @property
    def input_contract(self) -> InputContract:
        """ImageNet-normalised input (as PSMNet's public weights were trained), its range ``max_disp``,
        the Scene Flow augmentation."""
        return stereo_contract(self.psmnet.max_disp)

    def __init__(
        self,
        max_disp: int = 192,
        head_channels: int = 8,
        min_evidence: float = DEFAULT_MIN_EVIDENCE,
        freeze_psmnet: bool = True,
    ) -> None:
        super().__init__()
        self.psmnet = PSMNet(max_disp)
        self.evidence_head = EvidenceVolumeHead(in_channels=32, hidden_channels=head_channels)
        self.regression = CostVolumeNIGHead(max_disp=max_disp, min_evidence=min_evidence)
        self.freeze_psmnet = bool(freeze_psmnet)
        if self.freeze_psmnet:
            self.psmnet.requires_grad_(False)
            self.psmnet.eval()

    @property
    def max_disp(self) -> int:
        return self.psmnet.max_disp

    def train(self, mode: bool = True) -> EvidentialPSMNet:
        super().train(mode)
        if self.freeze_psmnet:
            self.psmnet.eval()
        return self

    def forward(self, left: Tensor, right: Tensor, features: tuple[Tensor, Tensor] | None = None,
                **_: Any) -> BranchOutput:
        """Normalised images (B, 3, H, W) → ``BranchOutput(nig, extras)``.

        ``nig`` has fields (B, H, W). ``extras["cost"]`` is PSMNet's final matching-score volume
        (B, 1, max_disp/4, Hp/4, Wp/4) at the padded size (Hp, Wp), the padding being at the top and
        on the right. ``features`` are PSMNet's ``feature_extraction`` outputs for the padded pair when
        the caller already computed them (see :class:`PSMNetFeatures`). Keyword arguments meant for
        other branches (ground truth) are ignored.
        """
        validate_stereo_pair(left, right, min_size=self.min_input_size)
        height, width = left.shape[-2:]
        left, top, _ = pad_top_right(left)
        right, _, _ = pad_top_right(right)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_psmnet):
            volumes = self.psmnet(left, right, features)
        cost = volumes.final_cost
        logits = self.evidence_head(volumes.aggregated, cost)
        nig = self.regression(torch.cat([cost, logits], dim=1), output_size=tuple(left.shape[-2:]))
        nig = nig[:, top : top + height, :width]
        return BranchOutput(nig=nig, extras={"cost": cost})


class PSMNetFeatures(nn.Module):
    """PSMNet's feature tower as a trunk that other branches share: (left, right) (B, 3, H, W) →
    the features of the pair padded like :class:`EvidentialPSMNet` pads it, each (B, 32, Hp/4, Wp/4).

    It holds no parameters of its own: ``extractor`` is the PSMNet branch's ``feature_extraction``.
    Pass its output to the branches as ``features=`` (``EvidentialFusion(..., shared=PSMNetFeatures(...))``
    does that once per pair).
    """

    def __init__(self, extractor: nn.Module) -> None:
        super().__init__()
        self.__dict__["extractor"] = extractor  # owned (and saved) by the PSMNet branch

    def forward(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        left, _, _ = pad_top_right(left)
        right, _, _ = pad_top_right(right)
        trainable = any(p.requires_grad for p in self.extractor.parameters())
        with torch.set_grad_enabled(torch.is_grad_enabled() and trainable):
            both = self.extractor(torch.cat([left, right], dim=0))
        return both.chunk(2, dim=0)
