"""OpenCV's semi-global matcher as an evidential branch: SGBM's disparity, and a small head that reads
SGBM's own cues (:mod:`.cues`) into the evidence of a Normal-Inverse-Gamma."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from evidential_fusion.baselines import fill_invalid_rows, sgbm_matches
from evidential_fusion.compose import BranchOutput
from evidential_fusion.contract import IMAGENET_MEAN, IMAGENET_STD, InputContract
from evidential_fusion.heads import NIGActivation
from evidential_fusion.nig import NIG
from evidential_fusion_backbones.common.contracts import SCENE_FLOW_AUGMENTATION

from .cues import CUE_NAMES, matching_cues


def _inverse_softplus(value: float) -> float:
    return value + math.log(-math.expm1(-value))


class CueEvidenceHead(nn.Module):
    """Cues (B, C, H, W) → evidence logits (B, 3, H, W) (γ, α, β), each pixel on its own: three 1×1
    convolutions with ReLU between them. The last starts at zero weight with biases that give γ = 1,
    α = 2, β = 1 everywhere, a neutral starting point."""

    def __init__(self, in_channels: int = len(CUE_NAMES), hidden_channels: int = 32) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(in_channels, hidden_channels, 1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden_channels, hidden_channels, 1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden_channels, 3, 1),
        )
        nn.init.zeros_(self.layers[-1].weight)
        with torch.no_grad():
            self.layers[-1].bias.fill_(_inverse_softplus(1.0))

    def forward(self, cues: Tensor) -> Tensor:
        return self.layers(cues)


def to_uint8_images(images: Tensor, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """Normalised (B, 3, H, W) network inputs back to (B, H, W, 3) uint8 RGB (what the matcher reads)."""
    mean_t = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    std_t = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    pixels = (images.detach().float().cpu() * std_t + mean_t) * 255
    return pixels.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


class SGBMBranch(nn.Module):
    """OpenCV SGBM (:func:`evidential_fusion.baselines.sgbm_matches`) with an evidential head.

    δ is SGBM's disparity with rejected matches filled along their row (as
    :func:`~evidential_fusion.baselines.sgbm_disparity`); γ, α, β come from :class:`CueEvidenceHead` on
    :func:`~.cues.matching_cues`. The matcher itself has no parameters and runs on the CPU (any input
    device: its results are moved back); only the head trains.

    Args:
        max_disparity: SGBM's search range in px (rounded up to a multiple of 16 by the matcher).
        hidden_channels: width of the head.
        mean, std: the normalisation of the images the branch receives (ImageNet's, as every branch of
            the composition gets them), undone before matching.

    Shape:
        left, right (B, 3, H, W) → :class:`~evidential_fusion.compose.BranchOutput` with NIG fields
        (B, H, W) and the extra ``"cues"`` (B, 7, H, W).

    Example:
        >>> from evidential_fusion.contract import contract_of
        >>> rng = np.random.default_rng(0)
        >>> right = rng.integers(0, 255, (48, 96, 3), dtype=np.uint8)
        >>> left = np.roll(right, 5, axis=1)
        >>> branch = SGBMBranch(max_disparity=16)
        >>> preprocess = contract_of(branch).preprocess  # its own normalisation, which it undoes
        >>> with torch.no_grad():
        ...     out = branch(preprocess(left), preprocess(right))
        >>> out.nig.delta.shape, float(out.nig.delta[0, 10:40, 30:90].median()), round(float(out.nig.alpha.mean()), 4)
        (torch.Size([1, 48, 96]), 5.0, 2.0)
    """

    def __init__(self, max_disparity: float = 64.0, hidden_channels: int = 32,
                 mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> None:
        super().__init__()
        if not max_disparity > 0:
            raise ValueError(f"max_disparity must be > 0, got {max_disparity}")
        self.max_disparity = float(max_disparity)
        self.mean, self.std = tuple(mean), tuple(std)
        self.evidence_head = CueEvidenceHead(len(CUE_NAMES), hidden_channels)
        self.activation = NIGActivation()

    @property
    def input_contract(self) -> InputContract:
        """The normalisation it undoes (``mean``, ``std``), its search range as its range, and the
        Scene Flow augmentation (for its evidence head's training)."""
        return InputContract(mean=self.mean, std=self.std, max_disparity=self.max_disparity,
                             augmentation=SCENE_FLOW_AUGMENTATION)

    def match(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        """(filled disparity (B, H, W), cues (B, 7, H, W)) on the inputs' device, float32."""
        lefts, rights = (to_uint8_images(x, self.mean, self.std) for x in (left, right))
        disparities, cues = [], []
        for left_image, right_image in zip(lefts, rights):
            matches = sgbm_matches(left_image, right_image, self.max_disparity)
            gray = cv2.cvtColor(left_image, cv2.COLOR_RGB2GRAY)
            filled = torch.from_numpy(fill_invalid_rows(matches))[None]
            disparities.append(filled)
            cues.append(matching_cues(torch.from_numpy(matches)[None], filled, torch.from_numpy(gray)[None],
                                      self.max_disparity))
        return torch.cat(disparities).to(left.device), torch.cat(cues).to(left.device)

    def evidence(self, cues: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(γ, α, β) from cues (B, 7, H, W) (or (1, 7, P, 1) cues at P chosen pixels), each (B, H, W)."""
        logits = self.evidence_head(cues)
        return self.activation(logits[:, 0], logits[:, 1], logits[:, 2])

    def forward(self, left: Tensor, right: Tensor, **_: Any) -> BranchOutput:
        disparity, cues = self.match(left, right)
        gamma, alpha, beta = self.evidence(cues)
        return BranchOutput(NIG(disparity.to(gamma.dtype), gamma, alpha, beta), {"cues": cues})
