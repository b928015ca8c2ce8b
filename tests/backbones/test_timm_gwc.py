"""The generic group-wise-correlation evidential branch ("timm_gwc").

Two parts:

* everything but timm itself — the correlation volume against its definition, level selection, input
  re-normalisation, the branch on a small stand-in encoder (shapes, padding, batch independence,
  gradients), the missing-dependency error and the lazy import — runs in every environment;
* the real timm encoders (``TestWithTimm``) run wherever timm is installed. The main environment has no
  timm (its torch build has no matching torchvision), so there they are skipped; CI runs this file a
  second time in the timm environment with ``EVIDENTIAL_FUSION_REQUIRE_TIMM=1``, which turns a missing
  timm into a failure instead of a skip.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest
import torch
from torch import nn

from evidential_fusion import EvidentialLoss, create_backbone
from evidential_fusion.data.optional import MissingOptionalDependencyError
from evidential_fusion_backbones.timm_gwc import GwcEvidentialBranch, StereoFeatureEncoder, select_levels
from evidential_fusion_backbones.timm_gwc.cost_volume import groupwise_correlation_volume
from evidential_fusion_backbones.timm_gwc.encoder import IMAGENET_MEAN, IMAGENET_STD, TIMM_PINS

REQUIRE_TIMM = os.environ.get("EVIDENTIAL_FUSION_REQUIRE_TIMM") == "1"
HAVE_TIMM = importlib.util.find_spec("timm") is not None  # looks for timm without importing it


class TinyPyramid(nn.Module):
    """A features_only-style stand-in: (B, 3, H, W) → [stride-4 map (16 ch), stride-8 map (24 ch)]."""

    def __init__(self) -> None:
        super().__init__()
        self.quarter = nn.Sequential(nn.Conv2d(3, 8, 3, 2, 1), nn.ReLU(), nn.Conv2d(8, 16, 3, 2, 1))
        self.eighth = nn.Conv2d(16, 24, 3, 2, 1)

    def forward(self, image):
        quarter = self.quarter(image)
        return [quarter, self.eighth(quarter)]


def tiny_branch(seed: int = 0) -> GwcEvidentialBranch:
    torch.manual_seed(seed)
    encoder = StereoFeatureEncoder(TinyPyramid(), strides=(4, 8), channels=(16, 24), out_channels=16)
    return GwcEvidentialBranch(encoder, max_disp=32, num_groups=4, volume_channels=8)


# ----------------------------------------------------------------------------- without timm
def test_groupwise_correlation_matches_its_definition():
    torch.manual_seed(0)
    left, right = torch.randn(2, 6, 3, 5), torch.randn(2, 6, 3, 5)
    volume = groupwise_correlation_volume(left, right, num_disparities=7, num_groups=3)
    assert volume.shape == (2, 3, 7, 3, 5)
    for g in range(3):
        channels = slice(2 * g, 2 * g + 2)
        for d in range(7):
            for x in range(5):
                expected = (left[:, channels, :, x] * right[:, channels, :, x - d]).mean(1) if x >= d else 0.0
                torch.testing.assert_close(volume[:, g, d, :, x], torch.as_tensor(expected).expand(2, 3))
    with pytest.raises(ValueError, match="equal groups"):
        groupwise_correlation_volume(left, right, 4, num_groups=4)


def test_level_selection_keeps_strides_4_to_16():
    assert select_levels([2, 4, 8, 16, 32]) == [1, 2, 3]
    assert select_levels([4, 8, 16, 32]) == [0, 1, 2]
    assert select_levels([16, 16, 16]) == [0, 1, 2]
    assert select_levels([1, 2]) == [1]
    with pytest.raises(ValueError, match="stride <= 16"):
        select_levels([32, 64])


def test_encoder_renormalises_imagenet_inputs_for_its_backbone():
    seen = []

    class Recorder(nn.Module):
        def forward(self, image):
            seen.append(image)
            return [image[:, :, ::4, ::4].repeat(1, 2, 1, 1)]

    encoder = StereoFeatureEncoder(Recorder(), strides=(4,), channels=(6,), out_channels=8, mean=(0.5,) * 3,
                                   std=(0.5,) * 3)
    raw = torch.rand(1, 3, 16, 16)
    mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    assert encoder((raw - mean) / std).shape == (1, 8, 4, 4)
    torch.testing.assert_close(seen[0], (raw - 0.5) / 0.5)


def test_branch_shapes_padding_and_batch_independence():
    branch = tiny_branch().double().eval()
    torch.manual_seed(1)
    left, right = torch.randn(2, 3, 27, 41, dtype=torch.float64), torch.randn(2, 3, 27, 41, dtype=torch.float64)
    with torch.no_grad():
        out = branch(left, right, disp=torch.zeros(2, 27, 41))  # ground truth for other branches: ignored
        alone = branch(left[1:], right[1:])
    out.nig.validate()
    assert out.nig.shape == (2, 27, 41) and out.extras["volume"].shape == (2, 4, 8, 8, 12)
    assert float(out.nig.delta.min()) >= 0 and float(out.nig.delta.max()) <= 31
    for batched, single in zip(out.nig[1:].as_tuple(), alone.nig.as_tuple()):
        torch.testing.assert_close(batched, single, atol=1e-10, rtol=1e-10)


def test_branch_trains_end_to_end():
    branch = tiny_branch().train()
    torch.manual_seed(2)
    left, right, target = torch.randn(2, 3, 32, 32), torch.randn(2, 3, 32, 32), torch.rand(2, 32, 32) * 30
    loss = EvidentialLoss(tau=0.05)(branch(left, right).nig, target)
    loss.backward()
    missing = [name for name, p in branch.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing


def test_missing_timm_gives_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "timm", None)  # what an environment without timm looks like
    with pytest.raises(MissingOptionalDependencyError) as caught:
        create_backbone("timm_gwc", encoder="resnet18")
    message = str(caught.value)
    assert "pip install evidential-fusion[timm]" in message and TIMM_PINS in message


def test_importing_the_package_does_not_import_timm():
    code = ("import sys, evidential_fusion_backbones.timm_gwc; "
            "assert 'timm' not in sys.modules and 'torchvision' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------- with timm
@pytest.mark.skipif(
    not (HAVE_TIMM or REQUIRE_TIMM),
    reason="timm is not installed here; CI runs this file in the timm venv with EVIDENTIAL_FUSION_REQUIRE_TIMM=1",
)
class TestWithTimm:
    @pytest.mark.parametrize("encoder", ["resnet18", "convnext_atto", "efficientnet_b0"])
    def test_any_timm_encoder_becomes_an_evidential_branch(self, encoder):
        torch.manual_seed(0)
        branch = create_backbone("timm_gwc", encoder=encoder, max_disp=32, feature_channels=32).eval()
        assert branch.encoder.strides == (4, 8, 16)  # ResNet/EfficientNet start at stride 2, ConvNeXt at 4
        left, right = torch.randn(1, 3, 40, 72), torch.randn(1, 3, 40, 72)
        with torch.no_grad():
            nig = branch(left, right).nig.validate()
        assert nig.shape == (1, 40, 72)

    def test_its_contract_round_trips_and_normalises_as_every_shipped_model(self):
        from test_model_cards import check_shipped_contract

        from evidential_fusion.zoo import create_model

        check_shipped_contract(create_model("timm_gwc"))

    def test_gradients_reach_the_timm_backbone(self):
        torch.manual_seed(0)
        branch = create_backbone("timm_gwc", encoder="resnet18", max_disp=32, feature_channels=32).train()
        left, right, target = torch.randn(2, 3, 32, 48), torch.randn(2, 3, 32, 48), torch.rand(2, 32, 48) * 30
        EvidentialLoss(tau=0.05)(branch(left, right).nig, target).backward()
        stem = dict(branch.encoder.backbone.named_parameters())["conv1.weight"]
        assert stem.grad is not None and stem.grad.abs().sum() > 0

    def test_explicit_levels_and_timm_arguments_pass_through(self):
        branch = create_backbone("timm_gwc", encoder="resnet18", out_indices=(2,), max_disp=32,
                                 timm_kwargs={"output_stride": 8})
        assert branch.encoder.strides == (8,)
