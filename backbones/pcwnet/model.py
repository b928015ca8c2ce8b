"""The PCWNet evidential branch of ELFNet (paper §3.1.2).

Pipeline for a stereo pair padded to a multiple of 16:

1. the shared 2-D :class:`~.features.FeatureExtractor` on each image;
2. matching volumes at 1/4, 1/8 and 1/16 (group-wise correlation + concatenation);
3. 3-D aggregation: a stem and residual block at 1/4, a pyramid hourglass that takes in the 1/8 and
   1/16 volumes, then two hourglasses, giving three stage volumes;
4. per stage, a classifier to 4 channels and the core's :class:`CostVolumeNIGHead` (trustworthy
   regression; its fused CPU readout, :mod:`evidential_fusion_backbones.common.regression`) to a NIG at full resolution;
5. intra fusion of the three stage NIGs with the core's ⊕, folded as ((s0 ⊕ s1) ⊕ s2) like the
   official code (⊕ is associative; this order also reproduces its rounding);
6. refinement: a residual added to the fused δ (γ, α, β stay those of the unrefined fusion).

Parameter names equal the official ``PCWNet_uncertainty`` ones (the ``pcwnet.`` part of an ELFNet
checkpoint without its prefix). In eval mode every BatchNorm uses its running statistics, so each
sample of a batch gets its batch-of-one result.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from evidential_fusion.compose import BranchOutput
from evidential_fusion.contract import InputContract
from evidential_fusion.fusion import moe_nig
from evidential_fusion.heads import DEFAULT_MIN_EVIDENCE
from evidential_fusion.nig import NIG
from evidential_fusion.validation import validate_stereo_pair
from evidential_fusion_backbones.common.contracts import stereo_contract
from evidential_fusion_backbones.common.layers import sum_into
from evidential_fusion_backbones.common.memory import LARGE_IMAGE_PIXELS, release_freed_heap
from evidential_fusion_backbones.common.regression import FusedCostVolumeNIGHead
from evidential_fusion_backbones.initialization import fan_out_normal_init_

from .aggregation import Hourglass, PyramidHourglass, residual_body_3d, stage_classifier, stem_3d
from .checkpointing import run_segment
from .cost_volume import matching_volume
from .features import CONCAT_CHANNELS, PYRAMID_CHANNELS, FeatureExtractor, PyramidFeatures
from .layers import use_channels_last
from .refinement import REFINE_WIDTHS, RefinementNet, disparity_embedding, refinement_input

SIZE_MULTIPLE = 16  # the 1/16 pyramid level and the hourglass strides need this
NUM_GROUPS = 40
VOLUME_CHANNELS = 32
LEVEL_STRIDES = (4, 8, 16)


def fuse_stages(stages: Sequence[NIG]) -> NIG:
    """Intra fusion ((s0 ⊕ s1) ⊕ s2 ...) of the stage NIGs, in the official order of operations."""
    return functools.reduce(lambda fused, stage: moe_nig([fused, stage]), stages)


class PCWNetBranch(nn.Module):
    """PCWNet with ELFNet's evidential stage heads: stereo pair → :class:`BranchOutput`.

    Args:
        max_disp: disparity range of the stage heads (192 in ELFNet); a multiple of 16.
        min_evidence: floor added after softplus in the stage heads (0 reproduces the official
            activation exactly; the default 1e-6 keeps γ > 0 where softplus underflows).
        gradient_checkpointing: recompute the feature extractor, the 3-D aggregation, the stage
            heads and the refinement net during backward instead of storing their activations. Only active in
            training mode with autograd on; it changes no value and no BatchNorm statistic.
        volume_channels: width of the 3-D aggregation (32 in ELFNet).
        refine_widths: widths of the refinement net (see :class:`~.refinement.RefinementNet`).
        pyramid_channels, trunk_activation, freeze_trunk: see :class:`~.features.FeatureExtractor` (``"relu"`` makes
            the feature trunk PSMNet's, for initialising it from PSMNet weights; see
            :func:`load_psmnet_trunk`).
    """

    min_input_size = (1, 1)
    # fp32 inference activations per input pixel, the largest measured by benchmarks/memory_per_pixel.py
    inference_bytes_per_pixel = 6500

    @property
    def input_contract(self) -> InputContract:
        """ImageNet-normalised input, its stage heads' range ``max_disp``, the Scene Flow augmentation."""
        return stereo_contract(self.max_disp)

    def __init__(
        self,
        max_disp: int = 192,
        min_evidence: float = DEFAULT_MIN_EVIDENCE,
        gradient_checkpointing: bool = False,
        volume_channels: int = VOLUME_CHANNELS,
        refine_widths: tuple[int, ...] = REFINE_WIDTHS,
        pyramid_channels: tuple[int, int] = PYRAMID_CHANNELS,
        trunk_activation: str = "mish",
        freeze_trunk: bool = False,
    ) -> None:
        super().__init__()
        if max_disp <= 0 or max_disp % SIZE_MULTIPLE:
            raise ValueError(f"max_disp must be a positive multiple of {SIZE_MULTIPLE}, got {max_disp}")
        self.max_disp = int(max_disp)
        self.gradient_checkpointing = bool(gradient_checkpointing)
        volume_in = NUM_GROUPS + 2 * CONCAT_CHANNELS

        self.feature_extraction = FeatureExtractor(trunk_activation, freeze_trunk, tuple(pyramid_channels))
        self.dres0 = stem_3d(volume_in, volume_channels)
        self.dres1 = residual_body_3d(volume_channels)
        self.combine1 = PyramidHourglass(volume_channels, volume_in)
        self.dres2 = Hourglass(volume_channels)
        self.dres3 = Hourglass(volume_channels)
        self.classif0 = stage_classifier(volume_channels)
        self.classif1 = stage_classifier(volume_channels)
        self.classif2 = stage_classifier(volume_channels)
        self.stage_head = FusedCostVolumeNIGHead(max_disp=self.max_disp, min_evidence=min_evidence)
        self.refinenet3 = RefinementNet(widths=tuple(refine_widths))
        self.dispupsample = disparity_embedding()
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """PCWNet's published initialisation
        (:func:`evidential_fusion_backbones.initialization.fan_out_normal_init_`)."""
        fan_out_normal_init_(self)

    # ------------------------------------------------------------------ stages
    def _checkpointed(self, function: Any, *inputs: Any, modules: list[nn.Module]) -> Any:
        enabled = self.gradient_checkpointing and self.training
        return run_segment(function, *inputs, modules=modules, enabled=enabled)

    def _features(self, image: Tensor) -> PyramidFeatures:
        extractor = self.feature_extraction
        return self._checkpointed(extractor, image, modules=[extractor])

    def _stage_volumes(self, volumes: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Matching volumes at 1/4, 1/8, 1/16 → the three (B, 4, D/4, H/4, W/4) classifier outputs.

        In float32 eval it consumes ``volumes`` (the list is emptied) so that no volume outlives its
        last use."""

        def aggregate(parts: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
            # Each volume and cost is dropped after its last use (the list is emptied, and a stage's
            # classifier runs as soon as its cost is final), so that none outlives it in inference.
            # Each hourglass gets its input handed over in a list and frees it once read.
            quarter, eighth, sixteenth = parts
            parts.clear()
            first, *rest = self.dres0
            cost0 = first(quarter)
            del quarter  # the widest volume goes after the stem's first layer
            for layer in rest:
                cost0 = layer(cost0)
            cost0 = sum_into(self.dres1(cost0), cost0)
            out0 = self.classif0(cost0)
            handed_over = [cost0]
            del cost0
            cost1 = self.dres2([self.combine1(handed_over, eighth, sixteenth)])
            del eighth, sixteenth
            out1 = self.classif1(cost1)
            handed_over = [cost1]
            del cost1
            return out0, out1, self.classif2(self.dres3(handed_over))

        modules = [self.dres0, self.dres1, self.combine1, self.dres2, self.dres3,
                   self.classif0, self.classif1, self.classif2]
        if not use_channels_last(self.training, volumes[0]):
            return self._checkpointed(lambda *parts: aggregate(list(parts)), *volumes, modules=modules)
        # Channels-last 3-D convolutions avoid oneDNN's layout reorders around every call. The forward
        # builds the volumes channels-last already (then this is a no-op; a default-layout volume is
        # replaced in the list, which frees it at once); the 4-channel classifier outputs go back to
        # the default layout for the NIG head. No checkpointing in eval: the list itself is handed over.
        for index in range(len(volumes)):
            volumes[index] = volumes[index].contiguous(memory_format=torch.channels_last_3d)
        return tuple(volume.contiguous() for volume in aggregate(volumes))

    def _stage_nigs(self, stage_volumes: tuple[Tensor, ...], size: tuple[int, int]) -> list[NIG]:
        """Classifier outputs (B, 4, D/4, H/4, W/4) → stage NIGs with fields (B, H, W)."""

        def regress(*volumes: Tensor) -> list[NIG]:
            return [self.stage_head(volume, output_size=size) for volume in volumes]

        return self._checkpointed(regress, *stage_volumes, modules=[])

    def _refinement_residual(self, disparity: Tensor, left: PyramidFeatures, right: PyramidFeatures) -> Tensor:
        """Fused δ (B, H, W) → residual (B, H, W) predicted by the refinement net."""
        size = disparity.shape[-2:]

        def refine(delta: Tensor, left_quarter: Tensor, right_quarter: Tensor) -> Tensor:
            left_full = F.interpolate(left_quarter, size=size, mode="bilinear", align_corners=True)
            right_full = F.interpolate(right_quarter, size=size, mode="bilinear", align_corners=True)
            delta = delta.unsqueeze(1)
            layout = torch.channels_last if use_channels_last(self.training, left_full) else torch.contiguous_format
            features = refinement_input(left_full, right_full, delta, self.dispupsample(delta), layout)
            del left_full, right_full
            handed_over = [features]  # emptied by the net: the input is freed after its first layer
            del features
            return self.refinenet3(handed_over)[:, 0]

        modules = [self.dispupsample, self.refinenet3]
        return self._checkpointed(refine, disparity, left.refine, right.refine, modules=modules)

    # ----------------------------------------------------------------- forward
    def forward(self, left: Tensor, right: Tensor, **_: Any) -> BranchOutput:
        """Stereo pair of normalised images (B, 3, H, W) → :class:`BranchOutput`.

        ``nig``: the refined PCWNet NIG at the input resolution, fields (B, H, W). ``extras``:
        ``"stage_nigs"`` (the three stage NIGs before fusion) and ``"fused_before_refine"`` (their
        ⊕), both at the padded resolution (Hp, Wp) = (H, W) rounded up to a multiple of 16 (crop
        with ``[:, :H, :W]``). Other keyword arguments (ground truth meant for other branches) are
        ignored.
        """
        validate_stereo_pair(left, right, min_size=self.min_input_size)
        release_freed_heap(left)  # what an earlier forward freed would add to this one's peak
        height, width = left.shape[-2:]
        pad = (0, -width % SIZE_MULTIPLE, 0, -height % SIZE_MULTIPLE)  # right, bottom
        if any(pad):
            left, right = F.pad(left, pad), F.pad(right, pad)
        padded_size = left.shape[-2:]

        if self.training:  # batch statistics: each image alone, as the official code does
            left_features, right_features = self._features(left), self._features(right)
        else:  # running statistics: one batched call gives each image its own result, faster
            left_features, right_features = self._features(torch.cat((left, right))).split(left.shape[0])
        # built in the layout the 3-D network will read them in (see _stage_volumes)
        channels_last = use_channels_last(self.training, left_features.correlation[0])
        layout = torch.channels_last_3d if channels_last else torch.contiguous_format
        volumes = [
            matching_volume(
                left_features.correlation[level],
                right_features.correlation[level],
                left_features.concat[level],
                right_features.concat[level],
                self.max_disp // stride,
                NUM_GROUPS,
                layout,
            )
            for level, stride in enumerate(LEVEL_STRIDES)
        ]
        stage_nigs = self._stage_nigs(self._stage_volumes(volumes), padded_size)
        fused = fuse_stages(stage_nigs)

        release_freed_heap(left, LARGE_IMAGE_PIXELS)  # the aggregation's freed blocks: under the refinement
        residual = self._refinement_residual(fused.delta, left_features, right_features)
        refined = NIG(fused.delta + residual, fused.gamma, fused.alpha, fused.beta, validate_values=False)
        return BranchOutput(
            nig=refined[:, :height, :width],
            extras={"stage_nigs": stage_nigs, "fused_before_refine": fused},
        )
