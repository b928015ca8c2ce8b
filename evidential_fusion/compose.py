"""Evidential fusion of any registered branches: run each, fuse their NIGs with ⊕, return everything.

This module knows nothing about particular networks. A *branch* is any ``nn.Module`` whose
``forward(left, right, **kwargs)`` returns a :class:`BranchOutput`; a local-global fusion is
``EvidentialFusion({"local": ..., "global": ...})``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from .contract import contract_of, min_input_size, model_config, model_name, model_tag
from .fusion import MoNIG
from .nig import NIG
from .pytree_nodes import register_node
from .registry import create_backbone
from .validation import all_hold, crop_spatial, pad_spatial, pair_values_checked, validate_stereo_pair

if TYPE_CHECKING:
    from .calibration import OutputCalibration


#: The end of a non-finite output's message: what to check.
CORRUPT_HINT = ("; its weights or its input are corrupt: check the checkpoint (e.g. retrain or re-download it) and "
                "the images")


class NonFiniteOutputError(RuntimeError):
    """A branch (or the fusion) produced NaN or Inf; ``source`` names it."""

    def __init__(self, source: str, counts: Mapping[str, int]) -> None:
        self.source = source
        fields = ", ".join(f"{name} {count}" for name, count in counts.items() if count)
        super().__init__(f"{source} produced non-finite values (NaN/Inf per field: {fields}){CORRUPT_HINT}")


def check_finite(source: str, nig: NIG) -> None:
    """Raise :class:`NonFiniteOutputError` naming ``source`` if a field of ``nig`` holds NaN/Inf (one
    device pass per field, one host synchronisation in all; under ``torch.compile``/``torch.export`` a
    run-time assertion in the graph, see :func:`~evidential_fusion.validation.all_hold`)."""
    fields = nig.as_tuple()
    finite = torch.stack([torch.isfinite(field).all() for field in fields])
    if not all_hold(finite, f"{source} produced non-finite values (NaN/Inf){CORRUPT_HINT}"):
        counts = {name: int((~torch.isfinite(field)).sum()) for name, field in zip(("delta", "gamma", "alpha", "beta"),
                                                                                    fields)}
        raise NonFiniteOutputError(source, counts)


@dataclass
class BranchOutput:
    """What one branch returns: its final NIG at input resolution (fields (B, H, W)), its extras
    (branch-specific tensors or NIGs, e.g. per-stage NIGs, attention) and, for a branch that predicts
    occlusion, ``occlusion``: the (B, H, W) probability that a pixel is occluded (seen by the left
    camera only), which the evaluation scores against the true occlusion mask.

    Example:
        >>> import torch
        >>> ones = torch.ones(1, 2, 3)
        >>> out = BranchOutput(NIG(ones, ones, 2 * ones, ones), occlusion=torch.zeros(1, 2, 3))
        >>> out.occlusion.shape, out.extras
        (torch.Size([1, 2, 3]), {})
    """

    nig: NIG
    extras: dict[str, Any] = field(default_factory=dict)
    occlusion: Tensor | None = None


@dataclass
class FusionOutput:
    """The fused prediction and every branch's own output.

    ``fused`` is the ⊕ of the branches' NIGs in ``branches`` order; ``disparity``, ``aleatoric`` and
    ``epistemic`` are its δ, β/(α−1) and β/(γ(α−1)), each (B, H, W). ``calibration`` is the model's
    :class:`~evidential_fusion.calibration.OutputCalibration` when it applied one (None otherwise): the
    NIGs stay the raw ones, and :meth:`predictive` gives each output's recalibrated predictive.
    """

    fused: NIG
    branches: dict[str, BranchOutput]
    calibration: OutputCalibration | None = None

    def predictive(self, name: str = "fused") -> Any:
        """The predictive distribution of output ``name`` (a branch or ``"fused"``): the NIG's Student-t,
        recalibrated when ``calibration`` has a map for that output (``cdf``, ``icdf``, ``log_prob``,
        ``interval``)."""
        nig = self.fused if name == "fused" else self.branches[name].nig
        return nig.predictive() if self.calibration is None else self.calibration.predictive(name, nig)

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


def _calibration_to_save(calibration: OutputCalibration | None) -> None:
    """A saved program's tree spec holds JSON, which an output's calibration module is not."""
    if calibration is not None:
        raise TypeError("the outputs of this program carry the model's OutputCalibration, which a saved program "
                        "cannot hold: export the model with model.calibration = None to save it, and recalibrate "
                        "its outputs with the calibration (calibration(output)) after loading")


def _branch_children(output: BranchOutput) -> tuple[str, ...]:
    """A branch output's pytree children: its NIG and extras, and its occlusion map when it has one (a
    ``None`` would be a leaf of its own)."""
    return ("nig", "extras", "occlusion") if output.occlusion is not None else ("nig", "extras")


# Pytree nodes (torch.export, tree_map): their NIGs, extras and occlusion maps are the children; whether
# a branch output has an occlusion map, and the calibration (a module), are static context.
register_node(BranchOutput, _branch_children, lambda children, has_occlusion: BranchOutput(*children),
              context=lambda output: output.occlusion is not None)
register_node(FusionOutput, ("fused", "branches"), lambda children, calibration: FusionOutput(*children, calibration),
              context=lambda output: output.calibration, dumpable_context=_calibration_to_save)


class BranchOutputError(TypeError):
    """A branch returned something other than a :class:`BranchOutput` (e.g. a bare disparity tensor)."""


BranchSpec = nn.Module | str | Mapping[str, Any]
_RESERVED = {"fusion", "branch_names", "calibration", "shared", "check_outputs"}


def is_branch_name(name: str) -> bool:
    """Whether ``name`` can name a branch: a Python identifier that is not an attribute of
    :class:`EvidentialFusion` (``branch``, ``forward``, ``fusion``, ``training``, ...).

    Example:
        >>> is_branch_name("local"), is_branch_name("branch"), is_branch_name("my-net")
        (True, False, False)
    """
    return (isinstance(name, str) and name.isidentifier() and name not in _RESERVED
            and not hasattr(EvidentialFusion, name) and name not in _MODULE_ATTRIBUTES)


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
        calibration: an :class:`~evidential_fusion.calibration.OutputCalibration` (the recalibration
            of each output's predictive), attached to every output as ``FusionOutput.calibration``
            (None: raw predictives). It is the submodule ``calibration`` (state-dict keys
            ``calibration.*``; none when it is None), settable later (``model.calibration =
            fit_calibration(model, data)``) and switched off by ``model.calibration.enabled = False``.
            It never changes a NIG: δ, the uncertainty maps and the ⊕ are the raw model's.
        shared: ``{keyword: module}`` computations several branches use (e.g. a shared feature
            trunk): each ``module(left, right)`` runs once per forward and its result is passed to
            every branch as ``keyword=``. Under ``shared.<keyword>`` in the module tree.

    ``forward(left, right, **kwargs)`` takes (B, 3, H, W) images and passes ``kwargs`` (e.g. ground
    truth some branches use) to every branch; it returns a :class:`FusionOutput`.

    Small inputs: a pair smaller than :attr:`min_input_size` is padded right/bottom (edge replication;
    tensor ``kwargs`` of the image size with zeros, i.e. invalid ground truth) and every output of the
    padded size is cropped back, so any size runs; such results are unreliable near the padding.
    Outputs: each branch's NIG and the fused one are checked for NaN/Inf (``check_outputs``); a
    :class:`NonFiniteOutputError` names the branch that produced them.

    Example:
        >>> import torch
        >>> from evidential_fusion import BranchOutput, NIGHead
        >>> class Tiny(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.head = NIGHead(6, num_layers=0)
        ...     def forward(self, left, right, **kwargs):
        ...         return BranchOutput(self.head(torch.cat([left, right], 1)))
        >>> model = EvidentialFusion({"a": Tiny(), "b": Tiny()})
        >>> out = model(torch.rand(2, 3, 16, 24), torch.rand(2, 3, 16, 24))
        >>> out.disparity.shape, out.aleatoric.shape
        (torch.Size([2, 16, 24]), torch.Size([2, 16, 24]))
    """

    #: The name of its one branch when it is the one-branch fusion of a single network
    #: (:func:`as_composition`), so that saving and loading it wrap that network again; else ``None``.
    model_branch: str | None = None

    def __init__(self, branches: Mapping[str, BranchSpec], fusion: MoNIG | None = None,
                 check_outputs: bool = True, *, calibration: OutputCalibration | None = None,
                 shared: Mapping[str, nn.Module] | None = None) -> None:
        super().__init__()
        if not branches:
            raise ValueError("EvidentialFusion needs at least one branch")
        names = list(branches)
        for name in names:
            if not is_branch_name(name):
                raise ValueError(f"branch name {name!r} must be a Python identifier that is not an attribute of "
                                 f"EvidentialFusion (such as {', '.join(sorted(_RESERVED | {'branch', 'forward'}))})")
            self.add_module(name, _build_branch(name, branches[name]))
        self.branch_names: tuple[str, ...] = tuple(names)
        # read once, here, into a plain attribute: the forward (also under torch.compile) and the
        # contract module read the tuple, not code of this module
        sizes = [min_input_size(self.branch(name)) for name in names]
        #: Smallest (H, W) every branch accepts (each branch's input contract's, default 1×1).
        self.min_input_size: tuple[int, int] = (max(s[0] for s in sizes), max(s[1] for s in sizes))
        self.fusion = fusion if fusion is not None else MoNIG()
        self.register_module("calibration", calibration)
        self.shared = nn.ModuleDict(dict(shared or {}))
        self.check_outputs = check_outputs

    def branch(self, name: str) -> nn.Module:
        if name not in self.branch_names:
            raise KeyError(f"no branch {name!r}; branches are {list(self.branch_names)}")
        return getattr(self, name)

    def forward(self, left: Tensor, right: Tensor, **kwargs: Any) -> FusionOutput:
        validate_stereo_pair(left, right)
        size = (left.shape[-2], left.shape[-1])
        padded = (max(size[0], self.min_input_size[0]), max(size[1], self.min_input_size[1]))
        if padded != size:
            left, right = pad_spatial(left, padded, "replicate"), pad_spatial(right, padded, "replicate")
            kwargs = {k: pad_spatial(v, padded) if _has_size(v, size) else v for k, v in kwargs.items()}
        for keyword, module in self.shared.items():
            kwargs[keyword] = module(left, right)
        with pair_values_checked():  # checked once above, not again by every branch
            outputs = {name: self.branch(name)(left, right, **kwargs) for name in self.branch_names}
        for name, out in outputs.items():
            if not isinstance(out, BranchOutput):
                raise BranchOutputError(
                    f"branch {name!r} ({type(self.branch(name)).__name__}) returned {type(out).__name__}, not a "
                    "BranchOutput; a branch's forward must return BranchOutput(nig, extras): put an evidential head "
                    "(e.g. NIGHead) on the network, or give a model of the zoo")
            if self.check_outputs:
                check_finite(f"branch {name!r}", out.nig)
        fused = self.fusion([outputs[n].nig for n in self.branch_names])
        if self.check_outputs:
            check_finite("the fusion", fused)
        if padded != size:
            fused = fused.map(lambda f: crop_spatial(f, size))
            outputs = {name: _crop_output(out, padded, size) for name, out in outputs.items()}
        output = FusionOutput(fused=fused, branches=outputs)
        calibration = self.calibration
        if calibration is not None and getattr(calibration, "enabled", True):
            output = calibration(output)
        return output


#: What every module has as an instance attribute (``training``, ``_parameters``, ...): no branch names.
_MODULE_ATTRIBUTES = frozenset(vars(nn.Module()))


def _has_size(value: Any, size: tuple[int, int]) -> bool:
    return isinstance(value, Tensor) and value.dim() >= 2 and tuple(value.shape[-2:]) == size


def _crop_output(output: BranchOutput, padded: tuple[int, int], size: tuple[int, int]) -> BranchOutput:
    """The branch output with its NIG, its occlusion map and every extra of the padded size cropped back
    to ``size``."""
    def crop(value: Any) -> Any:
        if isinstance(value, NIG) and tuple(value.shape[-2:]) == padded:
            return value.map(lambda f: crop_spatial(f, size))
        return crop_spatial(value, size) if _has_size(value, padded) else value

    return BranchOutput(crop(output.nig), {key: crop(value) for key, value in output.extras.items()},
                        crop(output.occlusion))


def branch_name(model: nn.Module) -> str:
    """The name a single network gets as the branch of a one-branch fusion (its outputs' label): its
    zoo name, or its builder's function name (``my_pkg.nets:build_stereo`` → ``stereo``), else ``net``.

    Example:
        >>> model = nn.Identity()
        >>> model.model_name = "my_pkg.nets:build_stereo"
        >>> branch_name(model), branch_name(nn.Identity())
        ('stereo', 'net')
    """
    name = model_name(model) or "net"
    if ":" in name:
        name = name.partition(":")[2].removeprefix("build_")
    return name if is_branch_name(name) else "net"


def as_composition(model: nn.Module, name: str | None = None, *,
                   calibration: OutputCalibration | None = None) -> EvidentialFusion:
    """``model`` itself when it is a composition; a single branch runs as the one-branch fusion
    ``EvidentialFusion({name: model})`` (``name``: default :func:`branch_name`), with ``calibration``.

    The wrapper records what rebuilds it: the branch's ``model_name``, ``model_tag`` and
    ``model_config`` (what :func:`~evidential_fusion.zoo.create_model` set) and ``model_branch``, the
    name the branch has in it; a model file or training checkpoint of the wrapper stores them, so that
    loading it builds the branch and wraps it again under that name. It carries the branch's resolved
    input contract too (``model_contract``), so it is normalised and fed as the branch is.

    Example:
        >>> branch = nn.Identity()
        >>> branch.model_name, branch.model_config = "my_pkg:build_tiny", {"width": 2}
        >>> model = as_composition(branch)
        >>> model.branch_names, model.model_name, model.model_config, model.model_branch
        (('tiny',), 'my_pkg:build_tiny', {'width': 2}, 'tiny')
    """
    if isinstance(model, EvidentialFusion):
        return model
    name = name or branch_name(model)
    wrapper = EvidentialFusion({name: model}, calibration=calibration)
    wrapper.model_branch = name
    wrapper.model_contract = contract_of(model)
    if model_name(model) is not None:
        wrapper.model_name = model_name(model)
        wrapper.model_tag = model_tag(model)
        wrapper.model_config = model_config(model)
    return wrapper


CHECKPOINTING_CHOICES = ("default", "all", "none")


def set_gradient_checkpointing(model: nn.Module, choice: str) -> None:
    """Switch activation recomputation in backward for every part of ``model`` that offers it (a
    ``gradient_checkpointing`` attribute): ``"all"`` on, ``"none"`` off, ``"default"`` leaves each part's
    own setting. It trades memory for time (benchmarks/HISTORY.md has the measured trade).

    Example:
        >>> layer = nn.Linear(2, 2)
        >>> layer.gradient_checkpointing = False
        >>> set_gradient_checkpointing(nn.Sequential(layer), "all")
        >>> layer.gradient_checkpointing
        True
    """
    if choice not in CHECKPOINTING_CHOICES:
        raise ValueError(f"gradient checkpointing must be one of {', '.join(CHECKPOINTING_CHOICES)}, got {choice!r}")
    if choice == "default":
        return
    for module in model.modules():
        if hasattr(module, "gradient_checkpointing"):
            module.gradient_checkpointing = choice == "all"
