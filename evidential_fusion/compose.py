"""Evidential fusion of any registered branches: run each, fuse their NIGs with ⊕, return everything.

This module knows nothing about particular networks. A *branch* is any ``nn.Module`` whose
``forward(left, right, **kwargs)`` returns a :class:`BranchOutput`; ELFNet is
``EvidentialFusion({"pcwnet": ..., "sttr": ...})``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from torch import Tensor, nn

from .fusion import MoNIG
from .nig import NIG
from .registry import create_backbone
from .validation import validate_stereo_pair


@dataclass
class BranchOutput:
    """What one branch returns: its final NIG at input resolution (fields (B, H, W)) and its extras
    (branch-specific tensors or NIGs, e.g. occlusion, per-stage NIGs, attention)."""

    nig: NIG
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass
class FusionOutput:
    """The fused prediction and every branch's own output.

    ``fused`` is the ⊕ of the branches' NIGs in ``branches`` order; ``disparity``, ``aleatoric`` and
    ``epistemic`` are its δ, β/(α−1) and β/(γ(α−1)), each (B, H, W).
    """

    fused: NIG
    branches: dict[str, BranchOutput]

    @property
    def disparity(self) -> Tensor:
        return self.fused.delta

    @property
    def aleatoric(self) -> Tensor:
        return self.fused.aleatoric

    @property
    def epistemic(self) -> Tensor:
        return self.fused.epistemic

    def __getitem__(self, branch: str) -> BranchOutput:
        return self.branches[branch]


BranchSpec = nn.Module | str | Mapping[str, Any]
_RESERVED = {"fusion", "branch_names"}


def _build_branch(name: str, spec: BranchSpec) -> nn.Module:
    if isinstance(spec, nn.Module):
        return spec
    if isinstance(spec, str):
        return create_backbone(spec)
    if isinstance(spec, Mapping):
        config = dict(spec)
        backbone = config.pop("backbone", name)
        return create_backbone(backbone, **config)
    raise TypeError(
        f"branch {name!r}: expected an nn.Module, a registered backbone name or a config mapping "
        f"({{'backbone': name, **cfg}}), got {type(spec).__name__}"
    )


class EvidentialFusion(nn.Module):
    """Run several stereo branches on one pair and fuse their NIGs with MoNIG (inter fusion).

    Args:
        branches: ordered mapping ``name -> branch``, where a branch is an ``nn.Module``, the name of a
            registered backbone, or a mapping ``{"backbone": registered_name, **config}``. Each branch
            becomes a submodule under its name, so state-dict keys are ``<name>.<branch key>``.
        fusion: the ⊕ operator to use (default :class:`MoNIG`).

    ``forward(left, right, **kwargs)`` takes (B, 3, H, W) images and passes ``kwargs`` (e.g. ground
    truth some branches use) to every branch; it returns a :class:`FusionOutput`.
    """

    def __init__(self, branches: Mapping[str, BranchSpec], fusion: MoNIG | None = None) -> None:
        super().__init__()
        if not branches:
            raise ValueError("EvidentialFusion needs at least one branch")
        names = list(branches)
        for name in names:
            if not name.isidentifier() or name in _RESERVED or "." in name:
                raise ValueError(f"branch name {name!r} must be a Python identifier other than {sorted(_RESERVED)}")
            self.add_module(name, _build_branch(name, branches[name]))
        self.branch_names: tuple[str, ...] = tuple(names)
        self.fusion = fusion if fusion is not None else MoNIG()

    def branch(self, name: str) -> nn.Module:
        if name not in self.branch_names:
            raise KeyError(f"no branch {name!r}; branches are {list(self.branch_names)}")
        return getattr(self, name)

    @property
    def min_input_size(self) -> tuple[int, int]:
        """Smallest (H, W) every branch accepts (branches declare ``min_input_size``; default 1×1)."""
        sizes = [getattr(self.branch(n), "min_input_size", (1, 1)) for n in self.branch_names]
        return max(s[0] for s in sizes), max(s[1] for s in sizes)

    def forward(self, left: Tensor, right: Tensor, **kwargs: Any) -> FusionOutput:
        validate_stereo_pair(left, right, min_size=self.min_input_size)
        outputs = {name: self.branch(name)(left, right, **kwargs) for name in self.branch_names}
        for name, out in outputs.items():
            if not isinstance(out, BranchOutput):
                raise TypeError(f"branch {name!r} returned {type(out).__name__}; branches must return BranchOutput")
        fused = self.fusion([outputs[n].nig for n in self.branch_names])
        return FusionOutput(fused=fused, branches=outputs)
