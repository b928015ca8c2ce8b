"""The real ELFNet (both branches at full width, reduced disparity range and attention depth) trains
with the official objective through the engine: loss and fused EPE go down on a synthetic scene."""

import pytest
import torch

from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset, collate_stereo
from evidential_fusion.engine import BatchObjective, load_recipe, train
from evidential_fusion_backbones.elfnet import ELFNetLoss, build_elfnet


@pytest.mark.slow  # 80 s on the AMD kind: a reduced ELFNet trained to overfit a scene
def test_reduced_elfnet_overfits_one_synthetic_scene(tmp_path):
    torch.manual_seed(0)
    model = build_elfnet(pcwnet={"max_disp": 48}, sttr={"num_attn_layers": 2})
    scenes = SyntheticStereoDataset(
        length=1, config=SyntheticSceneConfig(height=128, width=128, disparity_range=(2.0, 30.0)), seed=5
    )
    batch = collate_stereo([scenes[0]])

    def fused_epe() -> float:
        model.eval()
        with torch.no_grad():
            disparity = model(batch["left"], batch["right"]).disparity
        valid = batch["valid"] & (batch["disparity"] < 48)
        return float((disparity - batch["disparity"]).abs()[valid].mean())

    before = fused_epe()
    config = load_recipe("elfnet", output_dir=str(tmp_path), epochs=8, lr_milestones=(), progress=False, seed=0)
    result = train(model, BatchObjective(ELFNetLoss.preset("paper", validation_max_disp=48)), scenes, config)
    losses = [record["loss"] for record in result.history]
    assert len(losses) == 8 and all(map(lambda v: v == v, losses))
    assert sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3, losses
    assert fused_epe() < 0.8 * before
