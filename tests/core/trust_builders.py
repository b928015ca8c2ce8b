"""Builders that tests name as ``trust_builders:FUNCTION`` (this folder is on ``sys.path`` under pytest,
and on ``PYTHONPATH`` for the tests' subprocesses): a small real model, one that raises, and one whose
branch returns a bare tensor."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from evidential_fusion import BranchOutput, EvidentialFusion, NIGHead


class TinyBranch(nn.Module):
    """A 3x3 evidential head on the stacked pair (wiring, not accuracy)."""

    def __init__(self, width: int = 4) -> None:
        super().__init__()
        self.head = NIGHead(6, hidden_channels=width, num_layers=1)

    def forward(self, left: Tensor, right: Tensor, **unused: object) -> BranchOutput:
        return BranchOutput(self.head(torch.cat([left, right], 1)))


def build_tiny(width: int = 4) -> EvidentialFusion:
    """A two-branch composition of :class:`TinyBranch` (a few hundred weights)."""
    return EvidentialFusion({"a": TinyBranch(width), "b": TinyBranch(width)})


def build_raises(width: int = 4) -> nn.Module:
    """A builder with a bug."""
    raise RuntimeError(f"the builder failed on purpose (width {width})")


class TensorBranch(nn.Module):
    """A branch that forgets the evidential head: its forward returns a plain tensor."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(6, 1, 1)

    def forward(self, left: Tensor, right: Tensor, **unused: object) -> Tensor:
        return self.conv(torch.cat([left, right], 1))[:, 0]


def build_tensor_branch() -> EvidentialFusion:
    """A composition whose only branch returns a tensor, not a BranchOutput."""
    return EvidentialFusion({"plain": TensorBranch()})
