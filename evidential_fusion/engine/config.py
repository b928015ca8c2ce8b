"""Training configuration: one frozen dataclass, plain data in and out (dict / JSON).

The defaults are a complete recipe with one parameter group: AdamW with weight decay 1e-4, base
learning rate 2e-4, gradient-norm clipping at 0.1, MultiStepLR ×0.5 at epochs 4, 8, 10 and 12, 16
epochs. Per-module learning rates are :class:`ParamGroupRule` data in recipe files that a model's
package registers (:func:`register_recipes`), so the engine itself knows no module names.

Batch sizes: ``batch_size`` is the micro-batch of **one process**; one optimiser step consumes
``batch_size × grad_accum_steps × world_size`` samples (the *global batch*). The same script therefore
runs unchanged under ``torchrun`` and the global batch grows with the number of processes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Literal

SchedulerInterval = Literal["epoch", "step"]


@dataclass(frozen=True)
class ParamGroupRule:
    """Parameters whose qualified name starts with one of ``prefixes`` get their own optimiser group.

    Rules are tried in order and the first match wins; unmatched parameters go to a ``default`` group
    with the base learning rate and weight decay. ``lr``/``weight_decay`` of ``None`` inherit them.
    """

    name: str
    prefixes: tuple[str, ...]
    lr: float | None = None
    weight_decay: float | None = None

    def __post_init__(self) -> None:
        prefixes = (self.prefixes,) if isinstance(self.prefixes, str) else tuple(self.prefixes)
        object.__setattr__(self, "prefixes", prefixes)
        if not self.name or self.name == "default":
            raise ValueError(f"a parameter group rule needs a name other than 'default', got {self.name!r}")
        if not prefixes or not all(isinstance(p, str) and p for p in prefixes):
            raise ValueError(f"rule {self.name!r}: prefixes must be non-empty strings, got {self.prefixes!r}")
        for key in ("lr", "weight_decay"):
            value = getattr(self, key)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"rule {self.name!r}: {key} must be a finite number >= 0, got {value}")

    def matches(self, parameter_name: str) -> bool:
        return parameter_name.startswith(self.prefixes)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ParamGroupRule:
        return cls(**_checked_keys(cls, data, "parameter group rule"))


@dataclass(frozen=True)
class TrainConfig:
    """Everything the trainer needs besides the model, objective and data.

    Attributes:
        epochs: passes over the dataset (each drops the last incomplete global batch).
        max_steps: stop after this many optimiser steps in total (``None``: ``epochs`` decide).
        batch_size: micro-batch per process; ``grad_accum_steps`` micro-batches make one step.
        lr, weight_decay, betas, eps: AdamW settings of the default parameter group.
        param_groups: :class:`ParamGroupRule` s giving some parameters their own lr / weight decay.
        clip_grad_norm: max total gradient 2-norm (``None``: no clipping).
        lr_milestones, lr_gamma, scheduler_interval: MultiStepLR; the milestones count epochs
            (``"epoch"``, stepped at the end of every epoch) or optimiser steps (``"step"``).
        bf16: run the model and objective under ``torch.autocast(device.type, dtype=torch.bfloat16)``.
        seed: seeds the global RNGs, the per-epoch shuffling and every sample's augmentation.
        shuffle: shuffle the sample order each epoch (a fixed permutation of ``seed`` and the epoch).
        output_dir: where ``log.jsonl``, TensorBoard events and ``checkpoints/`` go (``None``: nowhere).
        checkpoint_every: save every N optimiser steps (and always at the end when ``output_dir`` is set).
        keep_checkpoints: keep only the newest N step checkpoints (``None``: keep all).
        log_every: write a JSONL record every N steps (values averaged over those steps' micro-batches
            and processes at that step).
        progress: show progress on stderr (rank 0): a live bar on a terminal, plain periodic lines elsewhere.
        tensorboard: also write TensorBoard scalars (needs the ``tensorboard`` package).
        num_workers: DataLoader worker processes (0 = load in the training process).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``...; ``None`` picks CUDA when available.
        deterministic: ask PyTorch for deterministic kernels (``torch.use_deterministic_algorithms``,
            no cuDNN autotuning), needed for bit-exact resume on GPUs; on CPU results are already
            reproducible for a fixed number of threads.
        find_unused_parameters: passed to DistributedDataParallel.
        dist_timeout_s: timeout of collective operations across processes.
    """

    epochs: int = 16
    max_steps: int | None = None
    batch_size: int = 1
    grad_accum_steps: int = 1
    lr: float = 2e-4
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    param_groups: tuple[ParamGroupRule, ...] = ()
    clip_grad_norm: float | None = 0.1
    lr_milestones: tuple[int, ...] = (4, 8, 10, 12)
    lr_gamma: float = 0.5
    scheduler_interval: SchedulerInterval = "epoch"
    bf16: bool = False
    seed: int = 0
    shuffle: bool = True
    output_dir: str | None = None
    checkpoint_every: int | None = None
    keep_checkpoints: int | None = None
    log_every: int = 1
    progress: bool = True
    tensorboard: bool = False
    num_workers: int = 0
    device: str | None = None
    deterministic: bool = False
    find_unused_parameters: bool = False
    dist_timeout_s: float = 1800.0

    def __post_init__(self) -> None:
        rules = tuple(r if isinstance(r, ParamGroupRule) else ParamGroupRule.from_dict(r) for r in self.param_groups)
        object.__setattr__(self, "param_groups", rules)
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        object.__setattr__(self, "lr_milestones", tuple(int(m) for m in self.lr_milestones))
        if self.output_dir is not None:
            object.__setattr__(self, "output_dir", str(self.output_dir))
        self._validate()

    def _validate(self) -> None:
        positive_ints = {"epochs": self.epochs, "batch_size": self.batch_size,
                         "grad_accum_steps": self.grad_accum_steps, "log_every": self.log_every}
        for optional in ("max_steps", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, optional) is not None:
                positive_ints[optional] = getattr(self, optional)
        for name, value in positive_ints.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"TrainConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("lr", "weight_decay", "eps", "lr_gamma"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"TrainConfig.{name} must be a finite number >= 0, got {value!r}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"TrainConfig.betas must be two numbers in [0, 1), got {self.betas}")
        if self.clip_grad_norm is not None and not self.clip_grad_norm > 0:
            raise ValueError(f"TrainConfig.clip_grad_norm must be > 0 or None, got {self.clip_grad_norm}")
        if self.scheduler_interval not in ("epoch", "step"):
            raise ValueError(
                f"TrainConfig.scheduler_interval must be 'epoch' or 'step', got {self.scheduler_interval!r}"
            )
        if any(m < 1 for m in self.lr_milestones) or list(self.lr_milestones) != sorted(self.lr_milestones):
            raise ValueError(f"TrainConfig.lr_milestones must be increasing integers >= 1, got {self.lr_milestones}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"TrainConfig.seed must be an integer >= 0, got {self.seed!r}")
        if self.num_workers < 0:
            raise ValueError(f"TrainConfig.num_workers must be >= 0, got {self.num_workers}")
        names = [rule.name for rule in self.param_groups]
        if len(set(names)) != len(names):
            raise ValueError(f"TrainConfig.param_groups have repeated names: {names}")

    # ------------------------------------------------------------------ plain-data round trip
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists); :meth:`from_dict` inverts it."""
        data = dataclasses.asdict(self)
        return json.loads(json.dumps(data))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], **overrides: Any) -> TrainConfig:
        """Build from a mapping (unknown keys raise, naming the known ones); ``overrides`` win."""
        merged = {**_checked_keys(cls, data, "TrainConfig"), **overrides}
        for key in ("betas", "lr_milestones"):
            if key in merged:
                merged[key] = tuple(merged[key])
        if "param_groups" in merged:
            merged["param_groups"] = tuple(
                r if isinstance(r, ParamGroupRule) else ParamGroupRule.from_dict(r) for r in merged["param_groups"]
            )
        return cls(**merged)

    @classmethod
    def from_json(cls, path: str | Path, **overrides: Any) -> TrainConfig:
        """Read a JSON file written by :meth:`to_json` (or by hand; keys starting with ``_`` are comments)."""
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        return cls.from_dict({k: v for k, v in data.items() if not k.startswith("_")}, **overrides)

    def to_json(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        return path

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)


RECIPE_ENTRY_POINT_GROUP = "evidential_fusion.recipes"
_recipe_folders: list[Path] = []


def register_recipes(folder: str | Path) -> None:
    """Make the ``*.json`` recipes in ``folder`` loadable by name (a model's package registers its own;
    another distribution can advertise a module that does so in the entry-point group
    ``evidential_fusion.recipes``)."""
    folder = Path(folder)
    if folder not in _recipe_folders:
        _recipe_folders.append(folder)


def _recipe_files() -> dict[str, Path]:
    for ep in metadata.entry_points(group=RECIPE_ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as err:  # a broken package must not hide the other recipes
            warnings.warn(f"recipe entry point {ep.value!r} failed to load: {type(err).__name__}: {err}",
                          stacklevel=3)
    found: dict[str, Path] = {}
    for folder in _recipe_folders:
        for path in sorted(folder.glob("*.json")):
            found.setdefault(path.stem, path)
    return found


def list_recipes() -> list[str]:
    """Names of the registered recipes (JSON files in the folders given to :func:`register_recipes`)."""
    return sorted(_recipe_files())


def load_recipe(name: str | os.PathLike, **overrides: Any) -> TrainConfig:
    """A registered recipe by name, or a recipe JSON file by path, as a :class:`TrainConfig`
    (``load_recipe("my_recipe", output_dir="runs/x")``; without any recipe the :class:`TrainConfig`
    defaults are a complete recipe with one parameter group)."""
    path = Path(name)
    if not (path.suffix == ".json" and path.is_file()):
        recipes = _recipe_files()
        if str(name) not in recipes:
            raise ValueError(f"unknown training recipe {str(name)!r}; the recipes are {sorted(recipes)} (or give a "
                             "recipe .json file)")
        path = recipes[str(name)]
    return TrainConfig.from_json(path, **overrides)


def _checked_keys(cls: type, data: Mapping[str, Any], what: str) -> dict[str, Any]:
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {what} key(s) {unknown}; the keys are {sorted(known)}")
    return dict(data)
