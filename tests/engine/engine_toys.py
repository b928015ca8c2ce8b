"""A tiny two-branch evidential stereo model, its objective and data, shared by the engine tests and by
the torchrun worker script (``ddp_worker.py``). Small enough to train in seconds on one CPU core."""

from __future__ import annotations

import random

import numpy as np
import torch
from torch import Tensor, nn

from evidential_fusion import BranchOutput, CostVolumeNIGHead, EvidentialFusion, EvidentialLoss, NIGHead
from evidential_fusion.data import (
    ColourShift,
    Compose,
    GaussianNoise,
    HorizontalFlipSwap,
    RandomCrop,
    SyntheticSceneConfig,
    SyntheticStereoDataset,
)

MAX_DISP = 16
SCENE = SyntheticSceneConfig(height=40, width=80, num_objects=(4, 8), disparity_range=(1.0, 14.0),
                             object_radius=(0.25, 0.5),
                             texture_kinds=("value_noise", "stripes", "checker"))
CROP = (32, 64)


def matching_volume(left: Tensor, right: Tensor, left_image: Tensor, right_image: Tensor, max_disp: int) -> Tensor:
    """(B, 2, D, H, W): feature correlation and negative mean absolute colour difference at each disparity
    (zero where ``x − d < 0``). Features (B, C, H, W), images (B, 3, H, W)."""
    batch, _, height, width = left.shape
    volume = left.new_zeros(batch, 2, max_disp, height, width)
    for d in range(max_disp):
        volume[:, 0, d, :, d:] = (left[..., d:] * right[..., : width - d]).mean(1)
        volume[:, 1, d, :, d:] = -(left_image[..., d:] - right_image[..., : width - d]).abs().mean(1)
    return volume


class CostVolumeBranch(nn.Module):
    """2-D features → correlation + colour-difference volume → two 3-D convs → CostVolumeNIGHead."""

    def __init__(self, max_disp: int = MAX_DISP, channels: int = 8, dropout: float = 0.0) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, channels, 3, padding=1),
            nn.ReLU(),
            nn.Dropout2d(dropout),
            nn.Conv2d(channels, channels, 3, padding=1),
        )
        # No bias in the last conv: a constant added to the cost channel leaves the softmax unchanged, so
        # its gradient is exactly 0 and Adam would turn rounding noise into ±lr steps (which makes
        # equivalence tests between two summation orders meaningless for that one parameter).
        self.aggregation = nn.Sequential(
            nn.Conv3d(2, 4, 3, padding=1), nn.ReLU(), nn.Conv3d(4, 4, 3, padding=1, bias=False)
        )
        self.head = CostVolumeNIGHead(max_disp=max_disp)
        self.max_disp = max_disp

    def forward(self, left: Tensor, right: Tensor, **_: object) -> BranchOutput:
        volume = matching_volume(self.features(left), self.features(right), left, right, self.max_disp)
        return BranchOutput(self.head(self.aggregation(volume), output_size=tuple(left.shape[-2:])))


class DirectBranch(nn.Module):
    """A NIGHead on the stacked pair, regressing δ directly (a weak second opinion to fuse)."""

    def __init__(self, hidden: int = 8) -> None:
        super().__init__()
        self.head = NIGHead(6, hidden_channels=hidden, num_layers=2)

    def forward(self, left: Tensor, right: Tensor, **_: object) -> BranchOutput:
        return BranchOutput(self.head(torch.cat([left, right], 1)))


def build_model(seed: int = 0, dropout: float = 0.0, direct: bool = True) -> EvidentialFusion:
    """The cost-volume branch, fused with the direct branch when ``direct``; weights drawn from ``seed``."""
    torch.manual_seed(seed)
    branches: dict[str, nn.Module] = {"volume": CostVolumeBranch(dropout=dropout)}
    if direct:
        branches["direct"] = DirectBranch()
    return EvidentialFusion(branches)


class ToyObjective:
    """Σ_branches L_U + L_U(fused) with the core EvidentialLoss, plus EPE of the fused δ (a metric).

    With ``stochastic=True`` it also draws from Python's and NumPy's global RNGs (a random 90 % of the
    valid pixels, a random weight jitter), standing in for user code that relies on those streams.
    """

    def __init__(self, max_disp: int = MAX_DISP, stochastic: bool = False) -> None:
        self.loss = EvidentialLoss(tau=0.5)
        self.max_disp = max_disp
        self.stochastic = stochastic

    def __call__(self, output, batch) -> dict[str, Tensor]:
        disp = batch["disparity"]
        valid = batch["valid"] & (disp > 0) & (disp < self.max_disp)
        weight = 1.0
        if self.stochastic:
            keep = torch.from_numpy(np.random.random_sample(tuple(disp.shape)) < 0.9).to(disp.device)
            valid = valid & keep
            weight = 1.0 + 0.01 * random.random()
        terms = {name: self.loss(out.nig, disp, valid) for name, out in output.branches.items()}
        fused = self.loss(output.fused, disp, valid)
        error = (output.fused.delta - disp).abs()
        epe = torch.where(valid, error, torch.zeros_like(error)).sum() / valid.sum().clamp_min(1)
        return {"aggregated": weight * (fused + sum(terms.values())), "fused": fused, "epe": epe.detach(), **terms}


def augmentation(flip: bool = True) -> Compose:
    """Random flip-and-swap, random crop, colour shift and noise (all keep every pixel valid)."""
    steps = [HorizontalFlipSwap(p=0.5)] if flip else []
    return Compose([*steps, RandomCrop(*CROP), ColourShift(shift=10.0, p_asym=0.3), GaussianNoise(p=0.5)])


def train_dataset(length: int = 16, seed: int = 0) -> SyntheticStereoDataset:
    return SyntheticStereoDataset(length, SCENE, seed=seed)


def eval_batch(count: int = 4, seed: int = 1000) -> dict[str, Tensor]:
    """A fixed held-out batch (centre crops, no augmentation)."""
    from evidential_fusion.data import collate_stereo

    dataset = SyntheticStereoDataset(count, SCENE, seed=seed)
    top, left = (SCENE.height - CROP[0]) // 2, (SCENE.width - CROP[1]) // 2
    samples = []
    for i in range(count):
        s = dataset[i]
        rows, cols = slice(top, top + CROP[0]), slice(left, left + CROP[1])
        samples.append(s.replace(left=np.ascontiguousarray(s.left[rows, cols]),
                                 right=np.ascontiguousarray(s.right[rows, cols]),
                                 disparity=np.ascontiguousarray(s.disparity[rows, cols]),
                                 valid=np.ascontiguousarray(s.valid[rows, cols]),
                                 occlusion=None, disparity_right=None, valid_right=None, occlusion_right=None))
    return collate_stereo(samples)


def fused_epe(model: nn.Module, batch: dict[str, Tensor]) -> float:
    """Pooled EPE of the fused disparity on ``batch`` (eval mode, no gradient)."""
    from evidential_fusion.metrics.disparity import end_point_error

    model.eval()
    with torch.no_grad():
        output = model(batch["left"], batch["right"])
    return end_point_error(output.disparity, batch["disparity"], batch["valid"])


def parameter_snapshot(model: nn.Module) -> dict[str, Tensor]:
    return {name: value.detach().clone() for name, value in model.state_dict().items()}


def ddp_config(output_dir, batch_size: int, grad_accum_steps: int = 1, max_steps: int = 6):
    """The run compared across process counts: 16 samples, global batch 4 (4 steps per epoch), so 6
    steps cross an epoch boundary and a reshuffle."""
    from evidential_fusion.engine import TrainConfig

    return TrainConfig(epochs=2, max_steps=max_steps, batch_size=batch_size, grad_accum_steps=grad_accum_steps,
                       lr=1e-3, lr_milestones=(1,), seed=3, output_dir=str(output_dir), progress=False, device="cpu",
                       dist_timeout_s=60.0)


class PairHead(nn.Module):
    """A 1x1 evidential head on the stacked pair: the smallest branch the tool can run (wiring, not accuracy)."""

    def __init__(self, width: int = 4) -> None:
        super().__init__()
        self.head = NIGHead(6, hidden_channels=width, num_layers=0)

    def forward(self, left: Tensor, right: Tensor, **unused) -> BranchOutput:
        return BranchOutput(self.head(torch.cat([left, right], 1)))


def run_tool(argv: list[str]) -> int:
    """``evidential-fusion ARGV`` in this process; its exit status (argparse's errors exit through SystemExit)."""
    from evidential_fusion.tool import main as tool

    try:
        return tool(argv)
    except SystemExit as stop:
        return int(stop.code or 0)
