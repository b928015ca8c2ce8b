"""The training loop: any model, any objective, any map-style dataset, one or N processes.

    from evidential_fusion.engine import TrainConfig, train
    result = train(model, objective, dataset, TrainConfig(epochs=16, output_dir="runs/mine"))

* ``model(left, right, **ground_truth)`` is called on each micro-batch, with the ground truth the model's
  input contract declares (``ground_truth_inputs``: keyword → batch field, see :func:`model_inputs_for`);
  batches of :class:`~evidential_fusion.data.StereoSample` s are keyed by the sample's field names
  (``disparity``, ``valid``, ``occlusion``, ...) and their images normalised as the contract says.
* ``objective(output, batch)`` returns a 0-dim loss tensor, or a mapping with the loss under
  ``"aggregated"`` (or ``"loss"``) and any other 0-dim values, which are logged as metrics; an
  objective's ``log_aliases`` ({name: key}) logs some of them under a second, explicit name as well.
* Before the first step the run says (stderr, rank 0, with ``progress``) how many steps it takes and
  where it resumes from; one that stops short of ``max_steps`` because its epochs ended says so.
* One optimiser step (:class:`.optim_loop.OptimiserLoop`, the project's one optimiser loop) =
  ``grad_accum_steps`` micro-batches (losses divided by that count, gradients summed; under DDP the
  gradients are averaged over processes as well, synchronised on the last micro-batch only), then
  gradient clipping and AdamW. A step whose gradient norm is not finite is
  skipped (no update, a warning, ``skipped: 1`` in the log).
* Divergence stops the run with :class:`TrainingDivergedError` (the step, the learning rates, the last
  finite checkpoint): weights that are not finite after an update, a model output that is not finite
  after one, or :data:`DIVERGENCE_PATIENCE` skipped steps in a row. A checkpoint is written only with
  finite weights, is "finite" once the next step's loss is finite, and pruning keeps the newest finite one.
* The LR schedule is stepped at the end of each epoch (or after each step, ``scheduler_interval``).
* Checkpoints (every ``checkpoint_every`` steps and at the end) hold the whole state of
  :mod:`.state`; ``fit(resume=path)`` continues bit-exactly where that checkpoint was written — given
  the same code, process count, device and number of CPU threads (float reductions depend on them),
  and on GPUs ``deterministic=True``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import random
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

# the module itself, so that its functions can be replaced (a test replaces barrier); named in full, as
# `from . import distributed` would take it from this package, whose __init__ imports this module
import evidential_fusion.engine.distributed as dist_utils
from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.compose import NonFiniteOutputError
from evidential_fusion.contract import contract_of, ground_truth_inputs

from .config import TrainConfig
from .logging import JsonlLog, TensorBoardLog, truncate_jsonl
from .optim import build_optimizer, build_scheduler, group_learning_rates
from .optim_loop import OptimiserLoop, StepOutcome
from .progress import ProgressDisplay
from .sampling import BatchPlan, Collate, SampleTransform, collate_samples, derive_seed, epoch_loader
from .state import (
    Progress,
    apply_training_state,
    build_training_state,
    capture_rng_state,
    load_training_state,
    restore_rng_state,
    save_training_state,
)

#: The ground-truth entries of a batch of :class:`~evidential_fusion.data.StereoSample` s that
#: :class:`BatchObjective` passes by default: disparity, left-view and right-view occlusion masks.
GROUND_TRUTH_KEYS = ("disparity", "occlusion", "occlusion_right")
CHECKPOINT_DIR = "checkpoints"
LOG_FILE = "log.jsonl"
_GLOBAL_RNG_STREAM = 3
# Config fields that change the training trajectory: a resume with other values is not exact.
_TRAJECTORY_KEYS = ("batch_size", "grad_accum_steps", "seed", "shuffle", "lr", "weight_decay", "betas", "eps",
                    "param_groups", "clip_grad_norm", "lr_milestones", "lr_gamma", "scheduler_interval", "bf16")

#: Skipped steps (non-finite gradients) in a row that make a run diverged, not a few bad batches.
DIVERGENCE_PATIENCE = 3

ModelInputs = Callable[[Mapping[str, Any]], tuple[tuple[Any, ...], dict[str, Any]]]


class RunFolderInUseError(FileExistsError):
    """A fresh run (no ``resume``) into an ``output_dir`` that holds an earlier run's log or checkpoints,
    without ``overwrite=True``: the new run would mix its steps with the old and prune the old checkpoints.

    Example:
        >>> str(RunFolderInUseError("runs/a", ["log.jsonl"]))[:60]
        'output_dir runs/a holds an earlier run (log.jsonl); continue'
    """

    def __init__(self, output_dir: str | Path, held: list[str]) -> None:
        self.output_dir, self.held = Path(output_dir), held
        super().__init__(f"output_dir {output_dir} holds an earlier run ({', '.join(held)}); continue it with "
                         "resume='latest', start afresh with overwrite=True (removes its log and checkpoints), or "
                         "give another output_dir")


class TrainingDivergedError(RuntimeError):
    """Training diverged: ``step`` (where it began), the ``learning_rates`` in use ({group: lr}) and
    the last finite ``checkpoint`` (``None`` when none was written) are attributes and in the message.

    Example:
        >>> err = TrainingDivergedError(7, "the loss was not finite", {"default": 1e9}, None)
        >>> str(err)[:73]
        'training diverged at step 7: the loss was not finite; learning rate 1e+09'
    """

    def __init__(self, step: int, reason: str, learning_rates: Mapping[str, float], checkpoint: Path | None) -> None:
        self.step, self.reason = step, reason
        self.learning_rates, self.checkpoint = dict(learning_rates), checkpoint
        rates = ", ".join(f"{rate:g} (group {name!r})" for name, rate in self.learning_rates.items())
        kept = (f"last finite checkpoint: {checkpoint} (start from its weights: resuming it would restore its "
                "learning rate)") if checkpoint is not None else "no finite checkpoint was written: start afresh"
        super().__init__(f"training diverged at step {step}: {reason}; learning rate {rates}: lower the learning "
                         f"rate (lr, e.g. 10x smaller) and train again; {kept}")
Objective = Callable[[Any, Mapping[str, Any]], "Tensor | Mapping[str, Any]"]


def default_model_inputs(batch: Mapping[str, Any], ground_truth: Mapping[str, str] | None = None
                         ) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """``(left, right)`` positionally, and for each ``keyword: field`` of ``ground_truth`` the batch's
    ``field`` (where present) as the keyword argument ``keyword`` (a model that needs the truth in its
    forward, e.g. to compute a training-only target).

    Example:
        >>> batch = {"left": 1, "right": 2, "disparity": 3, "occlusion": 4}
        >>> default_model_inputs(batch, {"truth": "disparity", "hidden": "occlusion_right"})
        ((1, 2), {'truth': 3})
    """
    try:
        args = (batch["left"], batch["right"])
    except (KeyError, TypeError):
        raise TypeError(
            "the default model inputs need batches with 'left' and 'right' entries; pass model_inputs= "
            "to map your batches to model arguments"
        ) from None
    return args, {keyword: batch[name] for keyword, name in (ground_truth or {}).items() if name in batch}


def model_inputs_for(model: nn.Module) -> ModelInputs:
    """:func:`default_model_inputs` with the ground truth ``model``'s input contract declares
    (``ground_truth_inputs``, ``{keyword: batch field}``; none when it declares nothing)."""
    return functools.partial(default_model_inputs, ground_truth=ground_truth_inputs(model))


def collate_for(model: nn.Module) -> Collate:
    """:func:`~.sampling.collate_samples` with the images normalised as ``model``'s input contract says
    (picklable, for data-loading workers).

    Example:
        >>> import numpy as np
        >>> from torch import nn
        >>> from evidential_fusion.contract import InputContract
        >>> from evidential_fusion.data import StereoSample
        >>> class Raw(nn.Identity):
        ...     input_contract = InputContract(mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))
        >>> image = np.full((2, 2, 3), 255, np.uint8)
        >>> round(float(collate_for(Raw())([StereoSample(image, image)])["left"].max()), 5)
        1.0
    """
    contract = contract_of(model)
    return functools.partial(collate_samples, mean=contract.mean, std=contract.std)


def move_to_device(value: Any, device: torch.device, non_blocking: bool = False) -> Any:
    """Tensors inside dicts/lists/tuples moved to ``device``; everything else unchanged."""
    if isinstance(value, Tensor):
        return value.to(device, non_blocking=non_blocking)
    if isinstance(value, Mapping):
        return {k: move_to_device(v, device, non_blocking) for k, v in value.items()}
    if isinstance(value, tuple) and hasattr(value, "_fields"):  # a namedtuple
        return type(value)(*(move_to_device(v, device, non_blocking) for v in value))
    if isinstance(value, list | tuple):
        return type(value)(move_to_device(v, device, non_blocking) for v in value)
    return value


def checkpoint_path(output_dir: str | Path, step: int) -> Path:
    return Path(output_dir) / CHECKPOINT_DIR / f"step_{step:08d}.pt"


def list_checkpoints(output_dir: str | Path) -> list[Path]:
    """Step checkpoints in ``output_dir`` sorted by step (oldest first)."""
    folder = Path(output_dir) / CHECKPOINT_DIR
    return sorted(folder.glob("step_*.pt")) if folder.is_dir() else []


def latest_checkpoint(output_dir: str | Path) -> Path | None:
    found = list_checkpoints(output_dir)
    return found[-1] if found else None


def _step_of(path: Path) -> int:
    """The step a ``step_NNNNNNNN.pt`` name carries (-1 for a name that carries none)."""
    digits = path.stem.removeprefix("step_")
    return int(digits) if digits.isdigit() else -1


#: What a run writes into its folder (:func:`run_entries`, :func:`remove_run`).
RUN_ENTRIES = (LOG_FILE, CHECKPOINT_DIR, "tensorboard")
_TRASH_PREFIX = ".overwritten-"


def run_entries(output_dir: str | Path) -> list[Path]:
    """The entries of a run in ``output_dir`` (its log, checkpoints, TensorBoard events) that exist."""
    return [Path(output_dir) / name for name in RUN_ENTRIES if os.path.lexists(Path(output_dir) / name)]


def remove_run(output_dir: str | Path) -> list[str]:
    """Remove the run in ``output_dir`` (see :data:`RUN_ENTRIES`; other files stay) to start a fresh one;
    returns the names removed. The checkpoints go first, each entry by one rename into a hidden
    folder that is then deleted, so a crash leaves the old run's entries or none of them in place,
    never a mix of old and new (a trash folder a crash left is deleted the next time).

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     checkpoint_path(folder, 3).parent.mkdir()
        ...     _ = Path(folder, LOG_FILE).write_text("{}")
        ...     _ = Path(folder, "notes.txt").write_text("mine")
        ...     removed = remove_run(folder)
        ...     left = sorted(p.name for p in Path(folder).iterdir())
        >>> removed, left
        (['checkpoints', 'log.jsonl'], ['notes.txt'])
    """
    import shutil
    import tempfile

    folder = Path(output_dir)
    for stale in folder.glob(f"{_TRASH_PREFIX}*"):
        shutil.rmtree(stale, ignore_errors=True)
    entries = sorted(run_entries(folder), key=lambda p: p.name != CHECKPOINT_DIR)  # the resumable part first
    if not entries:
        return []
    trash = Path(tempfile.mkdtemp(prefix=_TRASH_PREFIX, dir=folder))
    for entry in entries:
        os.replace(entry, trash / entry.name)
    shutil.rmtree(trash, ignore_errors=True)
    return [entry.name for entry in entries]


@dataclass
class TrainResult:
    """What :meth:`Trainer.fit` returns (``history`` holds this process's logged records)."""

    step: int
    epoch: int
    metrics: dict[str, Any]
    history: list[dict[str, Any]] = field(default_factory=list)
    checkpoint: Path | None = None


class Trainer:
    """Train ``model`` on ``dataset`` with ``objective`` under ``config`` (see the module docstring).

    Args:
        model: any ``nn.Module``; moved to the chosen device and wrapped in DDP under ``torchrun``.
        objective: ``(output, batch) -> loss tensor | mapping`` (see :func:`.optim_loop.split_objective_output`).
        dataset: a map-style dataset (``len`` and ``[i]``) of :class:`StereoSample` s, dicts of tensors, …
        config: a :class:`TrainConfig`.
        transform: ``transform(sample, rng)`` applied to every loaded item with a per-(epoch, item)
            generator, e.g. the paper's augmentations.
        collate_fn: list of items → batch (default :func:`collate_for` the model: :func:`.sampling.collate_samples`
            with its contract's normalisation).
        model_inputs: batch → ``(args, kwargs)`` for the model (default :func:`model_inputs_for` the model).
        context: a :class:`.distributed.DistributedContext` (default: from the environment).
    """

    def __init__(
        self,
        model: nn.Module,
        objective: Objective,
        dataset: Dataset,
        config: TrainConfig | None = None,
        *,
        transform: SampleTransform | None = None,
        collate_fn: Collate | None = None,
        model_inputs: ModelInputs | None = None,
        context: dist_utils.DistributedContext | None = None,
    ) -> None:
        self.config = config or TrainConfig()
        if self.config.deterministic:
            use_deterministic_kernels()
        self._owns_context = context is None
        self.context = context or dist_utils.setup_distributed(self.config.device, self.config.dist_timeout_s)
        self.device = self.context.device
        self.model = model.to(self.device)
        self.objective = objective
        # Names the objective gives some of its logged values as well ({new name: logged key}), e.g.
        # explicit names beside terse ones that older readers of the log still use.
        self.log_aliases: dict[str, str] = dict(getattr(objective, "log_aliases", None) or {})
        self.dataset = dataset
        self.transform = transform
        self.collate_fn = collate_fn or collate_for(model)
        self.model_inputs = model_inputs or model_inputs_for(model)
        self.optimizer = build_optimizer(self.model, self.config)
        self.scheduler = build_scheduler(self.optimizer, self.config)
        self.network = dist_utils.wrap_model(self.model, self.context, self.config.find_unused_parameters)
        #: The optimiser steps (accumulation, clipping, AdamW, skipping a non-finite step, the schedule).
        self.loop = OptimiserLoop(self.optimizer, self._micro_batch_loss, parameters=self.model.parameters(),
                                  clip_grad_norm=self.config.clip_grad_norm, scheduler=self.scheduler,
                                  scheduler_interval=self.config.scheduler_interval,
                                  micro_batches=self.config.grad_accum_steps, micro_context=self._sync_context,
                                  skip_non_finite=True)
        self.plan = BatchPlan(
            dataset_length=len(dataset),
            batch_size=self.config.batch_size,
            grad_accum_steps=self.config.grad_accum_steps,
            world_size=self.context.world_size,
            rank=self.context.rank,
            seed=self.config.seed,
            shuffle=self.config.shuffle,
        )
        self.progress = Progress()
        self.history: list[dict[str, Any]] = []
        self.last_checkpoint: Path | None = None
        self._finite_checkpoint: Path | None = None  # newest checkpoint whose next step's loss was finite
        self._unverified_checkpoint: Path | None = None  # written, its next step not yet taken
        self._skipped_in_a_row = 0
        self._updates = 0  # optimiser updates made by this trainer (before one, nothing can diverge)
        seed_global_rngs(derive_seed(self.config.seed, self.context.rank, _GLOBAL_RNG_STREAM))

    # ------------------------------------------------------------------ sizes
    @property
    def steps_per_epoch(self) -> int:
        return self.plan.steps_per_epoch

    @property
    def total_steps(self) -> int:
        """Optimiser steps of the whole run: ``epochs × steps_per_epoch``, capped by ``max_steps``."""
        total = self.config.epochs * self.steps_per_epoch
        return total if self.config.max_steps is None else min(total, self.config.max_steps)

    @property
    def output_dir(self) -> Path | None:
        return None if self.config.output_dir is None else Path(self.config.output_dir)

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, path: str | Path | None = None) -> Path | None:
        """Write the full training state (rank 0 writes; every rank must call this together).

        Returns the path on rank 0, ``None`` elsewhere.
        """
        rng_states = dist_utils.all_gather_objects(capture_rng_state(self.device), self.context)
        if not self.context.is_main:
            return None
        if path is None:
            if self.output_dir is None:
                raise ValueError("save_checkpoint needs a path when TrainConfig.output_dir is None")
            path = checkpoint_path(self.output_dir, self.progress.step)
        if not self._weights_finite():  # never a poisoned checkpoint (the loop stops before; a caller may not)
            raise self._diverged(self.progress.step, "the weights are not finite, so no checkpoint was written")
        payload = build_training_state(
            self.model, self.optimizer, self.scheduler, self.progress, rng_states, self.config.to_dict()
        )
        written = save_training_state(payload, path)
        self.last_checkpoint = self._unverified_checkpoint = written
        self._prune_checkpoints()
        return written

    def load_checkpoint(self, path: str | Path) -> Progress:
        """Restore model, optimiser, scheduler, data position and this process's RNG states."""
        payload = load_training_state(path, map_location="cpu")
        if int(payload["progress"]["step_in_epoch"]) > self.steps_per_epoch:
            raise CheckpointError(
                f"checkpoint {str(path)!r} is at step {payload['progress']['step_in_epoch']} of an epoch but this "
                f"dataset and batch give {self.steps_per_epoch} steps per epoch"
            )
        self.progress = apply_training_state(payload, self.model, self.optimizer, self.scheduler, str(path))
        self._warn_config_changes(payload.get("config", {}), path)
        rng_states = payload["rng"]
        if len(rng_states) == self.context.world_size:
            try:
                restore_rng_state(rng_states[self.context.rank], self.device)
            except CheckpointError as err:
                raise CheckpointError(f"training checkpoint {str(path)!r}: {err}") from None
        else:
            warnings.warn(
                f"checkpoint {str(path)!r} was written by {len(rng_states)} process(es), this run has "
                f"{self.context.world_size}: the RNG states are re-seeded, so the resume is not bit-exact",
                stacklevel=2,
            )
            seed_global_rngs(derive_seed(self.config.seed, self.context.rank, self.progress.step, _GLOBAL_RNG_STREAM))
        return self.progress

    def _claim_output_dir(self, overwrite: bool) -> None:
        """Refuse (or, with ``overwrite``, remove on the main process) an earlier run in ``output_dir``.
        Every process of a torchrun job looks before any of them writes (the barrier), so that none
        mistakes the main process's first log line for an earlier run, and none writes before the removal."""
        held = [path.name for path in run_entries(self.output_dir)]
        if held and not overwrite:
            raise RunFolderInUseError(self.output_dir, held)
        if held and self.context.is_main:
            remove_run(self.output_dir)
        dist_utils.barrier(self.context)

    def _resolve_resume(self, resume: str | Path | None) -> Path | None:
        if resume is None:
            return None
        if str(resume) == "latest":
            if self.output_dir is None:
                raise ValueError("resume='latest' needs TrainConfig.output_dir")
            return latest_checkpoint(self.output_dir)
        return Path(resume)

    def _previous_checkpoint_hint(self, broken: Path) -> str:
        """Where to resume from instead of the unreadable newest checkpoint ``broken``."""
        for candidate in reversed(list_checkpoints(self.output_dir)):
            if candidate == broken:
                continue
            try:
                load_training_state(candidate)
            except CheckpointError:
                continue
            return f"the newest intact checkpoint is {candidate}: resume from it with --resume {candidate}"
        return "no earlier intact checkpoint exists: delete the broken one to start afresh"

    def _prune_checkpoints(self) -> None:
        """Keep the newest ``keep_checkpoints``: the one just written and the newest finite one always,
        then the latest others below this run's step (a higher step is another run's, so it goes first)."""
        keep = self.config.keep_checkpoints
        if keep is None or self.output_dir is None:
            return
        step = self.progress.step
        kept = {path for path in (self.last_checkpoint, self._finite_checkpoint) if path is not None}
        others = [path for path in list_checkpoints(self.output_dir) if path not in kept]
        others.sort(key=lambda path: (_step_of(path) <= step, _step_of(path)))
        for old in others[:max(0, len(others) - max(0, keep - len(kept)))]:
            old.unlink(missing_ok=True)

    def _warn_config_changes(self, saved: Mapping[str, Any], path: str | Path) -> None:
        current = self.config.to_dict()
        changed = [key for key in _TRAJECTORY_KEYS if key in saved and not _same_value(saved[key], current[key])]
        if changed:
            warnings.warn(
                f"resuming from {str(path)!r} with other {changed} than it was trained with: the continuation "
                "is not the run the checkpoint came from",
                stacklevel=3,
            )

    # ------------------------------------------------------------------ the loop
    def fit(self, resume: str | Path | None = None, overwrite: bool = False) -> TrainResult:
        """Train until :attr:`total_steps`; ``resume``: a checkpoint path or ``"latest"`` (newest in
        ``output_dir``, or a fresh start when there is none). A fresh run into an ``output_dir`` that
        holds an earlier run is refused (:class:`RunFolderInUseError`) unless ``overwrite``, which
        removes that run's log and checkpoints first (:func:`remove_run`)."""
        if resume is None and self.output_dir is not None:
            self._claim_output_dir(overwrite)
        elif overwrite:
            raise ValueError("overwrite=True starts afresh and resume continues: give one of them")
        resume_path = self._resolve_resume(resume)
        if resume_path is not None:
            try:
                self.load_checkpoint(resume_path)
            except CheckpointError as err:
                if str(resume) != "latest":
                    raise
                raise CheckpointError(f"{err}; {self._previous_checkpoint_hint(resume_path)}") from None
            self.last_checkpoint = resume_path  # what the run stands on until it writes one
            self._unverified_checkpoint = resume_path
        self._say(self._opening_line(resume, resume_path))
        jsonl, board, bar = self._open_logs()
        record: dict[str, Any] = {}

        def after_step(outcome: StepOutcome) -> None:
            nonlocal record
            logged = self._account_step(outcome)
            if logged:
                record = logged
                self.history.append(record)
                if jsonl is not None:
                    jsonl.write(record)
                if board is not None:
                    board.write(record["step"], record)
            bar.update(self.progress.step, record)
            last = self.progress.step == self.total_steps
            if self._checkpoint_due() and (not self._skipped_in_a_row or last):
                self.save_checkpoint()  # a skipped step's weights gave a non-finite loss: not kept

        batches = self._batches()
        try:
            self.loop.steps_done = self.progress.step
            self.loop.run(batches, stop=self.total_steps, on_step=after_step)
            if not self._skipped_in_a_row:
                self._verify_checkpoint()  # the run ended on a finite step: its last checkpoint stands
        finally:
            batches.close()
            bar.close()
            if jsonl is not None:
                jsonl.close()
            if board is not None:
                board.close()
        note = self._stopped_by_epochs_note()
        if note is not None:
            self._say(note)
        return TrainResult(self.progress.step, self.progress.epoch, dict(record), list(self.history),
                           self.last_checkpoint)

    def _say(self, message: str) -> None:
        """One line on stderr beside the progress display (rank 0, when progress is on)."""
        if self.context.is_main and self.config.progress:
            print(message, file=sys.stderr, flush=True)

    def _opening_line(self, resume: str | Path | None, resume_path: Path | None) -> str:
        """What the run is about to do, said before its first step: the steps, the data and the device,
        and whether (from which checkpoint and step) it resumes."""
        plan = (f"{self.total_steps} steps ({_count(self.config.epochs, 'epoch')} of {self.steps_per_epoch} steps, "
                f"{self.plan.global_batch_size} samples per step, {len(self.dataset)} samples) on {self.device}")
        if resume_path is not None:
            return f"resuming from {resume_path} at step {self.progress.step} (epoch {self.progress.epoch}) of {plan}"
        if resume is not None:  # "latest" in a folder without a checkpoint yet
            return f"no checkpoint in {self.output_dir} to resume from yet: training {plan} from step 0"
        return f"training {plan}"

    def _stopped_by_epochs_note(self) -> str | None:
        """Why a run with ``max_steps`` stopped short of it (its epochs ended first), and the fix."""
        wanted = self.config.max_steps
        if wanted is None or self.progress.step >= wanted:
            return None
        epochs = math.ceil(wanted / self.steps_per_epoch)
        return (f"stopped at step {self.progress.step}, not max_steps {wanted}: the run's "
                f"{_count(self.config.epochs, 'epoch')} of {self.steps_per_epoch} steps ended first; for {wanted} "
                f"steps set epochs to {epochs} (--epochs {epochs}) or give more samples")

    def _epoch_loader(self):
        return epoch_loader(
            self.dataset,
            self.plan,
            self.progress.epoch,
            self.progress.step_in_epoch,
            transform=self.transform,
            collate_fn=self.collate_fn,
            num_workers=self.config.num_workers,
            pin_memory=self.device.type == "cuda",
        )

    def _batches(self) -> Iterator[Any]:
        """This process's micro-batches from the data position on, epoch after epoch: each epoch's loader
        is made as the epoch begins, from the position the steps have reached (an epoch without batches ends them)."""
        while True:
            empty = True
            for batch in self._epoch_loader():
                empty = False
                yield batch
            if empty:
                return

    def _checkpoint_due(self) -> bool:
        if self.output_dir is None:
            return False
        every = self.config.checkpoint_every
        step = self.progress.step
        return step == self.total_steps or (every is not None and step % every == 0)

    def _open_logs(self) -> tuple[JsonlLog | None, TensorBoardLog | None, ProgressDisplay]:
        main = self.context.is_main
        jsonl = board = None
        if main and self.output_dir is not None:
            log_path = self.output_dir / LOG_FILE
            truncate_jsonl(log_path, self.progress.step)
            jsonl = JsonlLog(log_path)
            if self.config.tensorboard:
                board = TensorBoardLog(self.output_dir / "tensorboard")
        bar = ProgressDisplay(self.total_steps, initial=self.progress.step, desc="train", unit="step",
                              keys=("loss", "epe*"), enabled=main and self.config.progress)
        return jsonl, board, bar

    def _autocast(self) -> contextlib.AbstractContextManager:
        if not self.config.bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def _micro_batch_loss(self, batch: Any) -> Tensor | Mapping[str, Any]:
        """The objective's value on one micro-batch (moved to the device, under bf16 autocast if configured)."""
        self.network.train()
        batch = move_to_device(batch, self.device, non_blocking=True)
        with self._autocast():
            args, kwargs = self.model_inputs(batch)
            return self.objective(self._forward(args, kwargs), batch)

    def _sync_context(self, micro: int) -> contextlib.AbstractContextManager:
        """Under DDP, ``no_sync`` on every micro-batch of a step but its last (one gradient all-reduce per step)."""
        syncing = micro == self.config.grad_accum_steps - 1 or not self.context.distributed
        return contextlib.nullcontext() if syncing else self.network.no_sync()

    def _account_step(self, outcome: StepOutcome) -> dict[str, Any]:
        """After one step of :attr:`loop`: divergence checks, the data position (and an epoch's schedule
        step), then the log record if one is due (else ``{}``)."""
        if outcome.updated:
            self._after_update(outcome.learning_rates)
        else:
            warnings.warn(
                f"step {self.progress.step + 1}: gradient norm is {float(outcome.grad_norm)}; the update is skipped",
                stacklevel=2,
            )
            self._after_skip(outcome.learning_rates)
        epoch = self.progress.epoch
        self._advance()
        if self.progress.step % self.config.log_every and self.progress.step != self.total_steps:
            return {}
        names = sorted(outcome.values)
        values = [outcome.values[name].to(self.device) for name in names]
        values.append(outcome.grad_norm.to(self.device, torch.float64))
        reduced = dist_utils.all_reduce_mean(torch.stack(values), self.context).cpu().tolist()
        elapsed = time.perf_counter() - outcome.started
        record: dict[str, Any] = {"step": self.progress.step, "epoch": epoch}
        record.update({name: value for name, value in zip(names, reduced[:-1])})
        record.update({alias: record[key] for alias, key in self.log_aliases.items()
                       if key in record and alias not in record})
        record["grad_norm"] = reduced[-1]
        record.update({f"lr/{name}": lr for name, lr in outcome.learning_rates.items()})
        if not outcome.updated:
            record["skipped"] = 1
        record["time_s"] = elapsed
        record["samples_per_s"] = self.plan.global_batch_size / elapsed if elapsed > 0 else math.inf
        return record

    def _forward(self, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        """The network's output; one that is not finite after an update is divergence."""
        try:
            return self.network(*args, **kwargs)
        except NonFiniteOutputError as err:
            if self._updates == 0:
                raise  # the starting weights or the data, not the training
            raise self._diverged(self.progress.step + 1, f"the model's output ({err.source}) was not finite after "
                                 f"{_count(self._updates, 'update')}") from None

    def _after_update(self, learning_rates: Mapping[str, float]) -> None:
        """An update was made: the last checkpoint (whose weights gave this step's finite loss) is a
        finite one; divergence if the weights are no longer finite."""
        self._updates += 1
        self._skipped_in_a_row = 0
        self._verify_checkpoint()
        if not self._weights_finite():
            raise self._diverged(self.progress.step + 1, "the weights became NaN or infinite in its update",
                                 learning_rates)

    def _after_skip(self, learning_rates: Mapping[str, float]) -> None:
        """A step was skipped: divergence after :data:`DIVERGENCE_PATIENCE` in a row."""
        self._skipped_in_a_row += 1
        if self._skipped_in_a_row >= DIVERGENCE_PATIENCE and self._updates:
            first = self.progress.step + 2 - self._skipped_in_a_row
            raise self._diverged(first, f"the loss or its gradient was NaN or infinite on {self._skipped_in_a_row} "
                                 f"steps in a row (steps {first}-{self.progress.step + 1})", learning_rates)

    def _verify_checkpoint(self) -> None:
        """The checkpoint written last gave a finite step: it becomes the finite one pruning keeps."""
        if self._unverified_checkpoint is not None:
            self._finite_checkpoint, self._unverified_checkpoint = self._unverified_checkpoint, None
            if self.context.is_main:
                self._prune_checkpoints()

    def _weights_finite(self) -> bool:
        """Whether every floating parameter and buffer is finite (one pass, one synchronisation)."""
        tensors = [t.detach() for t in (*self.model.parameters(), *self.model.buffers()) if t.is_floating_point()]
        return not tensors or bool(torch.isfinite(torch.nn.utils.get_total_norm(tensors, float("inf"))))

    def _diverged(self, step: int, reason: str, learning_rates: Mapping[str, float] | None = None
                  ) -> TrainingDivergedError:
        """The error of a run that diverged at ``step``, naming the newest finite checkpoint that exists."""
        rates = group_learning_rates(self.optimizer) if learning_rates is None else learning_rates
        finite = self._finite_checkpoint if self._finite_checkpoint is not None and \
            self._finite_checkpoint.is_file() else None
        return TrainingDivergedError(step, reason, rates, finite)

    def _advance(self) -> None:
        """Count the step and roll the epoch over (the loop steps a per-step schedule, this an epoch's)."""
        self.progress.step += 1
        self.progress.step_in_epoch += 1
        if self.progress.step_in_epoch == self.steps_per_epoch:
            self.progress.epoch += 1
            self.progress.step_in_epoch = 0
            self.loop.end_epoch()

    def close(self) -> None:
        """Leave the process group if this trainer joined it."""
        if self._owns_context:
            dist_utils.teardown_distributed(self.context)


def _same_value(saved: Any, current: Any) -> bool:
    """``saved == current`` for a value read from a checkpoint (one of another type, e.g. a tensor in a
    corrupt file, compares as changed instead of raising)."""
    try:
        return bool(saved == current)
    except (RuntimeError, TypeError, ValueError):
        return False


def _count(number: int, noun: str) -> str:
    """``3 epochs``, ``1 epoch``."""
    return f"{number} {noun}{'' if number == 1 else 's'}"


def use_deterministic_kernels() -> None:
    """Deterministic PyTorch kernels (warn, not fail, where an op has none) and no cuDNN autotuning."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.benchmark = False


class BatchObjective:
    """Adapt a loss taking ``(output, *targets)`` to the trainer's ``(output, batch)`` protocol.

    ``BatchObjective(my_loss, keys)`` calls ``loss(output, *(batch.get(key) for key in keys))``; entries
    missing from the batch are ``None``. ``keys`` are batch fields (by default :data:`GROUND_TRUTH_KEYS`);
    a model passes those its input contract maps its loss's arguments to (``ground_truth_inputs``).

    Example:
        >>> objective = BatchObjective(lambda output, d, o: (output, d, o), keys=("disparity", "occlusion"))
        >>> objective("out", {"disparity": 1.0})
        ('out', 1.0, None)
    """

    def __init__(self, loss: Callable[..., Any], keys: tuple[str, ...] = GROUND_TRUTH_KEYS) -> None:
        self.loss = loss
        self.keys = tuple(keys)

    def __call__(self, output: Any, batch: Mapping[str, Any]) -> Any:
        return self.loss(output, *(batch.get(key) for key in self.keys))

    @property
    def log_aliases(self) -> dict[str, str]:
        """The loss's own ``log_aliases`` (explicit names of logged values, see :class:`Trainer`)."""
        return dict(getattr(self.loss, "log_aliases", None) or {})

    def __repr__(self) -> str:
        return f"BatchObjective({self.loss!r}, keys={self.keys})"


def seed_global_rngs(seed: int) -> None:
    """Seed Python's, NumPy's and PyTorch's global RNGs (all devices) from one integer."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def train(
    model: nn.Module,
    objective: Objective,
    dataset: Dataset,
    config: TrainConfig | None = None,
    *,
    resume: str | Path | None = None,
    transform: SampleTransform | None = None,
    collate_fn: Collate | None = None,
    model_inputs: ModelInputs | None = None,
    overwrite: bool = False,
) -> TrainResult:
    """Train ``model`` (one process, or each process of a ``torchrun`` job); see :class:`Trainer`.

    ``resume``: a training checkpoint path, or ``"latest"`` to continue from the newest one in
    ``config.output_dir`` if any. Without it, an ``output_dir`` that holds an earlier run is refused
    (:class:`RunFolderInUseError`) unless ``overwrite=True``, which removes that run first. Under
    ``torchrun`` the process group is joined at the start and left at the end.
    """
    trainer = Trainer(model, objective, dataset, config, transform=transform, collate_fn=collate_fn,
                      model_inputs=model_inputs)
    try:
        return trainer.fit(resume=resume, overwrite=overwrite)
    finally:
        trainer.close()
