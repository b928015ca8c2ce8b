"""Train ELFNet-PSM (``backbones/elfnet/psm.py``) on synthetic scenes with PSMNet's outputs cached.

    python -m evidential_fusion_backbones.elfnet.train_psm --output-dir runs/psm           # the whole recipe, resumable
    python -m evidential_fusion_backbones.elfnet.train_psm --output-dir /tmp/r --max-steps 200  # its first 200 steps

PSMNet (public KITTI 2015 weights and shipped evidence head) is frozen, so what it computes for a
training scene never changes. The recipe therefore runs it **once per scene** and keeps, per scene,
its features of both images (the attention branch's input) and its NIG at full resolution (the local
side of the fused objective), next to the images and the ground truth (``<run>/cache/``, written in
shards, reused on resume). Training then costs only the attention branch: many more steps and scenes
in the same time than running PSMNet at every step.

Objective: ELFNet's (``ELFNetLoss``, preset ``official_pretrain``) with PSMNet as the local branch:
STTR's relative-response, low-resolution Smooth-L1 and occlusion terms, the evidential loss of the
attention branch, and the evidential loss of the MoNIG ⊕ of both branches (weight 2), which trains the
attention branch's evidence *against* PSMNet's: γ high where it is right and PSMNet is not.

Everything is determined by :class:`PSMRecipe` and the seed: scene ``i`` of stream ``scene_seed``
(:func:`~evidential_fusion.data.synthetic.synthetic_item`), the batch of step ``s`` drawn from a
generator seeded by ``(seed, s)``, so a resumed run continues exactly. Checkpoints are atomic.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from evidential_fusion.checkpoint import CheckpointError, load_safely, save_atomic
from evidential_fusion.compose import BranchOutput, EvidentialFusion, FusionOutput
from evidential_fusion.data.generated import generated_item
from evidential_fusion.data.photo_scenes import PhotoSceneConfig
from evidential_fusion.data.sample import StereoSample
from evidential_fusion.data.synthetic import SyntheticSceneConfig
from evidential_fusion.engine.logging import JsonlLog, truncate_jsonl
from evidential_fusion.engine.optim_loop import OptimiserLoop, StepOutcome
from evidential_fusion.engine.state import capture_rng_state, restore_rng_state
from evidential_fusion_backbones.psmnet.train_head import photometric_augmentation

from .objective import ELFNetLoss
from .psm import CLASSICAL, GLOBAL, LOCAL, PSM_CONFIG, build_elfnet_psm
from .psm_fusion_stage import FusionStageRecipe, cache_fusion_scenes, fusion_stage_record, train_fusion_stage

LOG_NAME = "log.jsonl"
MODEL_NAME = "elfnet_psm"
MODEL_FILE_NAME = "elfnet_psm_synthetic.pt"
#: The record of the measured run of the recipe (its card and training log; the weights are not shipped).
RECORD_DIR = Path(__file__).with_name("psm_run")
COMMAND = "python -m evidential_fusion_backbones.elfnet.train_psm --output-dir RUN --export"
FUSION_STAGE_FILE = "fusion_stage.pt"
SHIPPED_HEAD = "backbones/psmnet/evidence_head_kitti2015.pt"
CACHE_FIELDS = ("left", "right", "feat_left", "feat_right", "psm", "disp", "occ", "occ_right")


@dataclass(frozen=True)
class PSMRecipe:
    """Everything that determines a trained ELFNet-PSM besides PSMNet's weights."""

    scenes: int = 800
    scene_seed: int = 0
    height: int = 128
    width: int = 256
    disparity_low: float = 1.0
    disparity_high: float = 44.0
    steps: int = 2500
    batch_size: int = 4
    crop_height: int = 64
    learning_rate: float = 4e-4
    weight_decay: float = 1e-4
    clip_grad_norm: float = 1.0
    warmup_steps: int = 100
    loss_preset: str = "official_pretrain"
    seed: int = 0
    shard_size: int = 100
    checkpoint_every: int = 250
    #: ``"flat"``: flat textured layers (disparities ``disparity_low``–``disparity_high``); ``"photo"``: pairs
    #: made from the training split's photographs (:mod:`evidential_fusion.data.photo_scenes`, below
    #: ``max_disparity``).
    scene_kind: str = "flat"
    max_disparity: float = 48.0
    #: PSMNet's evidence-head file (``save_evidence_head``); empty: the head shipped with backbones/psmnet.
    psmnet_head: str = ""

    def scene_config(self) -> SyntheticSceneConfig:
        return SyntheticSceneConfig(height=self.height, width=self.width,
                                    disparity_range=(self.disparity_low, self.disparity_high))

    def scene(self, index: int, transform: Callable | None = None) -> StereoSample:
        """Training scene ``index`` of the recipe, augmented by ``transform``."""
        photo = PhotoSceneConfig(height=self.height, width=self.width, max_disparity=self.max_disparity)
        return generated_item(self.scene_kind, self.scene_seed, index, flat=self.scene_config(), photo=photo,
                              transform=transform)

    def evaluation_scenes(self) -> tuple[Any, Any]:
        """(calibration scenes, held-out scenes) of the export, both of the recipe's scene kind at the demo's
        size: photo scenes fit on training photographs (seed 2104) and score on held-out ones (seed 3002)."""
        from .calibrate import SCENES
        from .psm_report import HELD_OUT, PHOTO_CALIBRATION, PHOTO_HELD_OUT

        return (PHOTO_CALIBRATION, PHOTO_HELD_OUT) if self.scene_kind == "photo" else (SCENES, HELD_OUT)

    def describe_scenes(self) -> str:
        """The training scenes in words, for the model card."""
        if self.scene_kind == "photo":
            return (f"{self.scenes} photo-based scenes ({self.height}x{self.width}, disparities below "
                    f"{self.max_disparity:g} px, seed {self.scene_seed}, training photographs; docs/photo_scenes.md)")
        return (f"{self.scenes} synthetic scenes ({self.height}x{self.width}, disparities "
                f"{self.disparity_low:g}-{self.disparity_high:g} px, seed {self.scene_seed})")

    def title(self) -> str:
        """The exported model's name."""
        return "ELFNet-PSM (photo scenes)" if self.scene_kind == "photo" else "ELFNet-PSM (synthetic)"

    def model_file_name(self) -> str:
        """The exported model file's name."""
        return "elfnet_psm_photo.pt" if self.scene_kind == "photo" else MODEL_FILE_NAME

    def command(self) -> str:
        """The command that runs this recipe and exports it: its fields that differ from the defaults as flags."""
        flags = [f"--{field.name.replace('_', '-')} {getattr(self, field.name)}" for field in dataclasses.fields(self)
                 if getattr(self, field.name) != field.default]
        return " ".join([COMMAND.removesuffix(" --export"), *flags, "--export"])

    def make_target(self) -> str:
        """The Makefile target that runs it."""
        return "make default-model" if self.scene_kind == "photo" else "make psm-model"

    def head(self) -> str | None:
        """PSMNet's evidence head as :func:`~.psm.build_elfnet_psm` takes it (None: the shipped one)."""
        return self.psmnet_head or None

    def learning_rate_at(self, step: int) -> float:
        """Linear warm-up, then cosine decay to 5 % of the peak at ``steps``."""
        if step < self.warmup_steps:
            return self.learning_rate * (step + 1) / self.warmup_steps
        progress = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        return self.learning_rate * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


# ----------------------------------------------------------------------------- the scene cache
@torch.no_grad()
def cache_scenes(model: EvidentialFusion, recipe: PSMRecipe, indices: Sequence[int]) -> dict[str, Tensor]:
    """Render scenes ``indices`` and run the frozen PSMNet once on each → stacked fields (N, ...).

    ``left``/``right`` (N, 3, H, W) float16 normalised images, ``feat_left``/``feat_right``
    (N, 32, H/4, W/4) float16 PSMNet features, ``psm`` (N, 4, H, W) float32 PSMNet NIG (δ, γ, α, β),
    ``disp`` (N, H, W) float32, ``occ``/``occ_right`` (N, H, W) bool.
    """
    augmentation = photometric_augmentation()
    rows: dict[str, list[Tensor]] = {name: [] for name in CACHE_FIELDS}
    for index in indices:
        view = recipe.scene(index, augmentation).to_tensors()
        left, right = view["left"][None], view["right"][None]
        features = model.shared["features"](left, right)
        nig = model.branch(LOCAL)(left, right, features=features).nig
        if any(not bool(torch.isfinite(f.half()).all()) for f in features):
            raise ValueError("PSMNet's features overflow float16 (untrained weights?); the recipe expects the "
                             "public KITTI 2015 weights")
        for name, value in (("left", left[0].half()), ("right", right[0].half()),
                            ("feat_left", features[0][0].half()), ("feat_right", features[1][0].half()),
                            ("psm", torch.stack([nig.delta, nig.gamma, nig.alpha, nig.beta], 1)[0].float()),
                            ("disp", view["disparity"]), ("occ", view["occlusion"]),
                            ("occ_right", view["occlusion_right"])):
            rows[name].append(value)
    return {name: torch.stack(values) for name, values in rows.items()}


@dataclass
class SceneCache:
    """Cached fields of some scenes (``fields[name]`` (N, ...), see :func:`cache_scenes`) and the row
    of each scene index in them (``row_of`` (scenes,), −1 where a scene is not cached)."""

    fields: dict[str, Tensor]
    row_of: Tensor

    @classmethod
    def of(cls, fields: dict[str, Tensor], indices: Sequence[int], scenes: int) -> SceneCache:
        row_of = torch.full((scenes,), -1, dtype=torch.long)
        row_of[torch.as_tensor(list(indices), dtype=torch.long)] = torch.arange(len(indices))
        return cls(fields, row_of)

    def rows(self, scenes: Tensor) -> Tensor:
        rows = self.row_of[scenes]
        if bool((rows < 0).any()):
            raise KeyError(f"scenes {scenes[rows < 0].tolist()} are not cached")
        return rows


def scenes_of_steps(recipe: PSMRecipe, first: int, last: int) -> list[int]:
    """The scene indices the steps ``first`` … ``last − 1`` draw."""
    drawn = set()
    for step in range(first, last):
        drawn.update(int(i) for i in _draw(recipe, step)[0])
    return sorted(drawn)


def load_or_build_cache(model: EvidentialFusion, recipe: PSMRecipe, folder: Path,
                        log: Callable[[str], None] = print) -> SceneCache:
    """All scenes' cached fields, built shard by shard (each written atomically, reused on resume)."""
    folder.mkdir(parents=True, exist_ok=True)
    shards = []
    start = time.time()
    for first in range(0, recipe.scenes, recipe.shard_size):
        indices = range(first, min(recipe.scenes, first + recipe.shard_size))
        kind = "" if recipe.scene_kind == "flat" else f"{recipe.scene_kind}_"
        path = folder / f"scenes_{kind}{recipe.scene_seed}_{indices.start:06d}_{indices.stop:06d}.pt"
        if path.is_file():
            shards.append(read_scene_shard(path))
            continue
        shard = cache_scenes(model, recipe, indices)
        save_atomic(shard, path)
        shards.append(shard)
        log(f"cached scenes {indices.stop}/{recipe.scenes} ({time.time() - start:.0f} s)")
    fields = {name: torch.cat([shard[name] for shard in shards]) for name in CACHE_FIELDS}
    return SceneCache.of(fields, range(recipe.scenes), recipe.scenes)


# ----------------------------------------------------------------------------- one step
def fused_output(model: EvidentialFusion, batch: dict[str, Tensor]) -> FusionOutput:
    """The attention branch on cached features (with ground truth) ⊕ the cached PSMNet NIG."""
    from evidential_fusion.nig import NIG

    left, right = batch["left"].float(), batch["right"].float()
    attention = model.branch(GLOBAL)(left, right, disp=batch["disp"], occ_mask=batch["occ"],
                                     occ_mask_right=batch["occ_right"],
                                     features=(batch["feat_left"].float(), batch["feat_right"].float()))
    psm = batch["psm"]
    local = NIG(psm[:, 0], psm[:, 1], psm[:, 2], psm[:, 3], validate_values=False)
    fused = model.fusion([local, attention.nig])
    return FusionOutput(fused=fused, branches={LOCAL: BranchOutput(nig=local), GLOBAL: attention})


def _draw(recipe: PSMRecipe, step: int) -> tuple[Tensor, int]:
    generator = torch.Generator().manual_seed(recipe.seed * 1_000_003 + step)
    scenes = torch.randint(recipe.scenes, (recipe.batch_size,), generator=generator)
    top = 16 * int(torch.randint((recipe.height - recipe.crop_height) // 16 + 1, (1,), generator=generator))
    return scenes, top


def training_batch(cache: SceneCache, recipe: PSMRecipe, step: int) -> dict[str, Tensor]:
    """The batch of step ``step``: ``batch_size`` scenes and one band of ``crop_height`` rows (starting on
    a multiple of 16, so images and 1/4 features stay aligned), a fixed function of (seed, step): a
    resumed run draws the same batches."""
    scenes, top = _draw(recipe, step)
    rows = cache.rows(scenes)
    batch = {}
    for name, values in cache.fields.items():
        stride = 4 if name.startswith("feat_") else 1
        batch[name] = values[rows][..., top // stride : (top + recipe.crop_height) // stride, :]
    return batch


# ----------------------------------------------------------------------------- training
def trainable_parameters(model: EvidentialFusion) -> list[torch.nn.Parameter]:
    return [p for p in model.branch(GLOBAL).parameters() if p.requires_grad]


def _tensor_dict(value: Any) -> bool:
    return isinstance(value, dict) and all(isinstance(k, str) and isinstance(v, Tensor) for k, v in value.items())


def _read_checked(path: str | os.PathLike, fields: Mapping[str, Callable[[Any], bool]], what: str) -> dict[str, Any]:
    """``path`` loaded weights-only, refused in one line (CheckpointError) unless it is a dict whose
    ``fields`` each pass their check."""
    payload = load_safely(path)
    if not isinstance(payload, dict):
        raise CheckpointError(f"{str(path)!r} is not {what} (it holds a {type(payload).__name__}); delete it to "
                              "rebuild it, or use a new --output-dir")
    for name, valid in fields.items():
        if name not in payload or not valid(payload[name]):
            raise CheckpointError(f"{str(path)!r} is not {what} (its {name!r} entry is missing or malformed); "
                                  "delete it to rebuild it, or use a new --output-dir")
    return payload


#: What a run's checkpoint.pt holds (``save_checkpoint``), each with its check.
CHECKPOINT_FIELDS: dict[str, Callable[[Any], bool]] = {
    "step": lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
    "model": _tensor_dict,
    "optimizer": lambda v: isinstance(v, dict) and isinstance(v.get("state"), dict)
    and isinstance(v.get("param_groups"), list),
    "recipe": lambda v: isinstance(v, dict) and set(v) <= {f.name for f in dataclasses.fields(PSMRecipe)},
    "rng": lambda v: isinstance(v, dict),
}
#: What the fusion stage's file holds (``run_fusion_stage``).
FUSION_STAGE_FIELDS: dict[str, Callable[[Any], bool]] = {"heads": _tensor_dict, "record": lambda v: isinstance(v, dict)}


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A run's ``checkpoint.pt`` (step, weights of the attention branch, optimiser, recipe, RNG states),
    checked field by field; CheckpointError (one line) for anything else."""
    return _read_checked(path, CHECKPOINT_FIELDS, "a train_psm checkpoint")


def read_fusion_stage(path: str | os.PathLike) -> dict[str, Any]:
    """A run's fusion-stage file (the evidence heads and the stage's record), checked; CheckpointError otherwise."""
    return _read_checked(path, FUSION_STAGE_FIELDS, "a fusion-stage file")


def read_scene_shard(path: str | os.PathLike) -> dict[str, Tensor]:
    """One cached shard of scenes (:data:`CACHE_FIELDS`, tensors of one length), checked; CheckpointError otherwise."""
    shard = _read_checked(path, {name: lambda v: isinstance(v, Tensor) for name in CACHE_FIELDS}, "a scene shard")
    if len({int(shard[name].shape[0]) if shard[name].dim() else -1 for name in CACHE_FIELDS}) != 1:
        raise CheckpointError(f"{str(path)!r} is not a scene shard (its fields differ in length); delete it to "
                              "rebuild it")
    return shard


def save_checkpoint(path: Path, model: EvidentialFusion, optimizer: torch.optim.Optimizer, step: int,
                    recipe: PSMRecipe) -> None:
    state = {key: value for key, value in model.state_dict().items() if key.startswith(f"{GLOBAL}.")}
    save_atomic({"step": step, "model": state, "optimizer": optimizer.state_dict(),
                 "recipe": dataclasses.asdict(recipe), "rng": capture_rng_state()}, path)


def train(output_dir: str | os.PathLike, recipe: PSMRecipe = PSMRecipe(), max_steps: int | None = None,
          log: Callable[[str], None] = print, psmnet_weights: Any = True,
          config: Mapping[str, Mapping[str, Any]] = PSM_CONFIG) -> EvidentialFusion:
    """Run (or resume) the recipe in ``output_dir``; returns the model at the last step run.

    The steps are the engine's :class:`~evidential_fusion.engine.optim_loop.OptimiserLoop` (AdamW on the
    attention branch, the recipe's warm-up and cosine rate, gradient clipping) on the batches of
    :func:`training_batch`; each step appends its record to ``log.jsonl``, and every
    ``checkpoint_every`` steps and at the last one :func:`save_checkpoint` writes ``checkpoint.pt``
    (atomic), which :func:`resume` reads back. ``psmnet_weights`` and ``config`` are those of
    :func:`~.psm.build_elfnet_psm` (the shipped model: the public weights and :data:`~.psm.PSM_CONFIG`)."""
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(recipe.seed)
    model = build_elfnet_psm(config, psmnet_weights=psmnet_weights, psmnet_head=recipe.head())
    model.eval()
    optimizer = torch.optim.AdamW(trainable_parameters(model), lr=recipe.learning_rate,
                                  weight_decay=recipe.weight_decay)
    objective = ELFNetLoss.preset(recipe.loss_preset, local_branch=LOCAL, global_branch=GLOBAL)
    checkpoint = output_dir / "checkpoint.pt"
    log_path = output_dir / LOG_NAME
    step = resume(checkpoint, model, optimizer, recipe, log)
    truncate_jsonl(log_path, step)  # keep the log consistent with the checkpoint
    last = recipe.steps if max_steps is None else min(recipe.steps, max_steps)
    folder = output_dir / "cache"
    if last < recipe.steps and not any(folder.glob("scenes_*.pt")):  # a short run: only the scenes it draws
        drawn = scenes_of_steps(recipe, step, last)
        cache = SceneCache.of(cache_scenes(model, recipe, drawn), drawn, recipe.scenes)
    else:
        cache = load_or_build_cache(model, recipe, folder, log)

    def loss_of(numbered: tuple[int, dict[str, Tensor]]) -> dict[str, Tensor]:
        index, batch = numbered
        losses = objective(fused_output(model, batch), batch["disp"], batch["occ"], batch["occ_right"])
        if not bool(torch.isfinite(losses["aggregated"])):
            raise FloatingPointError(f"the loss of step {index + 1} is not finite; the last checkpoint "
                                     f"({checkpoint}) is unchanged")
        return losses

    def after_step(outcome: StepOutcome) -> None:
        values = outcome.values
        record = {"step": outcome.step, "loss": round(float(values["loss"]), 5),
                  "epe_local": round(float(values["epe_pcw"]), 4), "epe_global": round(float(values["epe"]), 4),
                  "epe_fused": round(float(values["epe_combine"]), 4), "lr": recipe.learning_rate_at(outcome.step - 1),
                  "time_s": round(time.perf_counter() - outcome.started, 3)}
        records.write(record)
        if outcome.step % 50 == 0:
            log(json.dumps(record))
        if outcome.step % recipe.checkpoint_every == 0 or outcome.step == last:
            save_checkpoint(checkpoint, model, optimizer, outcome.step, recipe)

    loop = OptimiserLoop(optimizer, loss_of, clip_grad_norm=recipe.clip_grad_norm,
                         learning_rate_at=recipe.learning_rate_at, step=step)
    model.branch(GLOBAL).train()
    records = JsonlLog(log_path)
    try:
        loop.run(((index, training_batch(cache, recipe, index)) for index in range(step, last)), stop=last,
                 on_step=after_step)
    finally:
        records.close()
    model.eval()
    return model


def resume(checkpoint: Path, model: EvidentialFusion, optimizer: torch.optim.Optimizer, recipe: PSMRecipe,
           log: Callable[[str], None] = print) -> int:
    """The step a run stands at: that of ``checkpoint`` (:func:`save_checkpoint`'s layout), whose attention
    branch, optimiser state and RNG states are then restored into ``model``, ``optimizer`` and the
    process; 0 when there is no checkpoint yet. A checkpoint of another recipe is a ``ValueError``."""
    if not checkpoint.is_file():
        return 0
    state = read_checkpoint(checkpoint)
    if state["recipe"] != dataclasses.asdict(recipe):
        raise ValueError(f"{checkpoint} was written by another recipe; use a new --output-dir")
    model.load_state_dict(state["model"], strict=False)
    optimizer.load_state_dict(state["optimizer"])
    restore_rng_state(state["rng"])
    step = int(state["step"])
    log(f"resumed at step {step}")
    return step


#: The photo recipe's second stage, chosen on held-out-photo selection scenes (seed 3001): without it the
#: attention branch's evidence sits at the floor and ⊕ returns PSMNet's disparity.
PHOTO_STAGE = FusionStageRecipe(scenes=48, pixels_per_scene=8192, epochs=4, tau=0.05, reset_attention_heads=True)


def stage_of(recipe: PSMRecipe) -> FusionStageRecipe | None:
    """The recipe's own second stage (the photo recipe's), or None where it is optional (``--fusion-stage``)."""
    return PHOTO_STAGE if recipe.scene_kind == "photo" else None


def run_fusion_stage(output_dir: str | os.PathLike, model: EvidentialFusion, recipe: PSMRecipe,
                     stage: FusionStageRecipe | None = None, log: Callable[[str], None] = print) -> dict:
    """The second stage (:mod:`.psm_fusion_stage`) on the trained ``model``, in place: both branches'
    evidence heads under the fused objective. Photo recipes train it on fresh scenes of the training
    photographs (:data:`~.psm_report.PHOTO_FUSION_STAGE`), flat ones on the first training scenes. Its
    result is kept in ``output_dir``/fusion_stage.pt (atomic) and reused when present. Returns its record."""
    from .psm_report import PHOTO_FUSION_STAGE

    stage = stage or stage_of(recipe) or FusionStageRecipe()
    path = Path(output_dir) / FUSION_STAGE_FILE
    if path.is_file():
        state = read_fusion_stage(path)
        load_evidence_heads(model, state["heads"])
        return state["record"]
    started = time.time()
    photo_scenes = dataclasses.replace(PHOTO_FUSION_STAGE, num_scenes=stage.scenes)
    if recipe.scene_kind == "photo":
        dataset = photo_scenes.dataset()
        scenes = cache_fusion_scenes(model.eval(), lambda index, _: dataset[index], stage, None, log)
    else:
        scenes = cache_fusion_scenes(model.eval(), recipe.scene, stage, photometric_augmentation(), log)
    cache_seconds = time.time() - started
    record = fusion_stage_record(stage, train_fusion_stage(model, scenes, stage, log), cache_seconds)
    if recipe.scene_kind == "photo":
        record["scenes"] = photo_scenes.describe()
    save_atomic({"heads": evidence_head_state(model), "record": record}, path)
    return record


EVIDENCE_PREFIXES = (f"{LOCAL}.evidence_head.", *(f"{GLOBAL}.uncertainty_head_{i}." for i in (1, 2, 3)),
                     f"{CLASSICAL}.evidence_head.")


def evidence_head_state(model: EvidentialFusion) -> dict[str, Tensor]:
    """The weights of every branch's evidence head (what the fusion stage trains; a classical branch's
    too, in a composition that has one)."""
    return {k: v for k, v in model.state_dict().items() if k.startswith(EVIDENCE_PREFIXES)}


def load_evidence_heads(model: EvidentialFusion, state: dict[str, Tensor]) -> None:
    missing = set(evidence_head_state(model)) - set(state)
    if missing:
        raise ValueError(f"the fusion-stage file lacks {sorted(missing)[:3]}")
    model.load_state_dict(state, strict=False)


# ----------------------------------------------------------------------------- export
def read_log(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of a run's ``log.jsonl``."""
    with open(path, encoding="utf-8") as handle:
        return [json.loads(line) for line in handle if line.strip()]


def export_run(run_dir: str | os.PathLike, destination: str | os.PathLike | None = None,
               log: Callable[[str], None] = print) -> Path:
    """Turn a finished run into ``destination`` (default ``run_dir``/export): the model file (float16
    weights, the post-hoc calibration fitted on held-out synthetic scenes, the held-out report and how
    it was all made), its training log and MODEL_CARD.md. Run it with ``--model FILE``."""
    from evidential_fusion.engine.calibrate import fit_on_synthetic_scenes
    from evidential_fusion.engine.provenance import git_commit, machine_description
    from evidential_fusion.model_file import load_model_file, write_model_file
    from evidential_fusion_backbones.psmnet.weights import WEIGHTS_SHA256

    from .psm_report import held_out_report

    run_dir = Path(run_dir)
    destination = run_dir / "export" if destination is None else Path(destination)
    state = read_checkpoint(run_dir / "checkpoint.pt")
    recipe = PSMRecipe(**state["recipe"])
    calibration_scenes, held_out_scenes = recipe.evaluation_scenes()
    records = read_log(run_dir / LOG_NAME)
    if state["step"] != recipe.steps or len(records) != recipe.steps:
        raise ValueError(f"the run in {run_dir} stopped at step {state['step']} of {recipe.steps}; resume it first")
    model = build_elfnet_psm(PSM_CONFIG, psmnet_weights=True, psmnet_head=recipe.head())
    model.load_state_dict(state["model"], strict=False)
    stage = read_fusion_stage(run_dir / FUSION_STAGE_FILE) if (run_dir / FUSION_STAGE_FILE).is_file() else None
    if stage is None and stage_of(recipe) is not None:
        raise ValueError(f"the run in {run_dir} has not run its fusion stage yet; run the training command again")
    if stage is not None:
        load_evidence_heads(model, stage["heads"])
    metadata: dict[str, Any] = {
        "name": recipe.title(), "file": recipe.model_file_name(), "scene_kind": recipe.scene_kind,
        "trained_on": recipe.describe_scenes(),
        "command": recipe.command(), "make_target": recipe.make_target(), "recipe": dataclasses.asdict(recipe),
        "seed": recipe.seed, "steps": recipe.steps,
        "training_seconds": round(sum(float(r["time_s"]) for r in records), 1),
        "psmnet_weights": f"PSMNet KITTI 2015 (pretrained_model_KITTI2015.tar, sha256 {WEIGHTS_SHA256}), frozen, "
                          f"with the evidence head {recipe.psmnet_head or SHIPPED_HEAD}",
        "fusion_stage": None if stage is None else stage["record"],
        "machine": machine_description(), "commit": git_commit(),
        "exported": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    raw_file = write_model_file(run_dir / "elfnet_psm_raw.pt", MODEL_NAME, PSM_CONFIG, model.state_dict(), metadata)
    model, _ = load_model_file(raw_file)  # the float16-rounded weights, as shipped
    log("fitting the post-hoc calibration")
    model.calibration, metadata["calibration"] = fit_on_synthetic_scenes(
        model, calibration_scenes, command="part of " + recipe.command(), log=log)
    log("scoring the held-out scenes")
    metadata["held_out"] = {"scenes": held_out_scenes.describe(), "report": held_out_report(model, held_out_scenes)}
    destination.mkdir(parents=True, exist_ok=True)
    written = write_model_file(destination / recipe.model_file_name(), MODEL_NAME, PSM_CONFIG, model.state_dict(),
                               metadata)
    save_atomic_text(destination / "training_log.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    save_atomic_text(destination / "MODEL_CARD.md", model_card(metadata, records))
    return written


def save_atomic_text(path: Path, text: str) -> None:
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text, encoding="utf-8")
    os.replace(partial, path)


def _window_mean(records: list[dict[str, Any]], end: int, key: str, width: int = 50) -> float:
    window = records[max(0, end - width) : end]
    return sum(r[key] for r in window) / len(window)


def _stage_row(record: dict[str, Any]) -> str:
    stage, scenes = record["recipe"], record.get("scenes")
    where = (f"{scenes['num_scenes']} fresh photo-based scenes of the training photographs (seed {scenes['seed']}, "
             f"{scenes['size'][0]}x{scenes['size'][1]})" if scenes else f"the first {stage['scenes']} training scenes")
    return (f"both branches' evidence heads under L_U(psmnet) + L_U(sttr) + {stage['fused_weight']:g}·L_U(fused), "
            f"τ = {stage['tau']:g}, every disparity frozen, on {stage['pixels_per_scene']} pixels of each of {where}, "
            f"{stage['epochs']} epochs" + (", the attention heads' last layers re-initialised first"
                                          if stage.get("reset_attention_heads") else "")
            + " (`backbones/elfnet/psm_fusion_stage.py`)")


def model_card(metadata: dict[str, Any], records: list[dict[str, Any]]) -> str:
    """MODEL_CARD.md: what the model is, how it was made, its training curve and held-out scores."""
    from .psm_report import report_table

    machine = metadata["machine"]
    where = (f"{machine['cpu']}, {machine['cores']} cores, {machine['torch_threads']} torch threads, "
             f"torch {machine['torch']}, Python {machine['python']}")
    recipe = metadata["recipe"]
    marks = sorted({1, *range(250, len(records) + 1, 250), len(records)})
    curve = "\n".join(
        f"| {records[i - 1]['step']} | " + " | ".join(
            f"{_window_mean(records, i, key):.2f}" for key in ("loss", "epe_local", "epe_global", "epe_fused")) + " |"
        for i in marks)
    held, calibration = metadata["held_out"], metadata["calibration"]["data"]
    photo = metadata.get("scene_kind") == "photo"
    file_name = metadata.get("file", MODEL_FILE_NAME)
    scene = held["scenes"]
    if "disparity_range" in scene:
        kind, disparities = "", f"disparities {scene['disparity_range'][0]:g}-{scene['disparity_range'][1]:g} px"
    else:
        kind = "photo-based "
        disparities = f"disparities below {scene['max_disparity']:g} px, {scene['split']} photographs"
    held_scenes = (f"{scene['num_scenes']} {kind}scenes of seed {scene['seed']} (never used in training, "
                   f"calibration or any choice), {scene['size'][0]}x{scene['size'][1]}, {disparities}")
    calibration_kind = "photo-based" if calibration.get("dataset") == "PhotoStereoDataset" else "synthetic"
    calibration_scenes = (f"{calibration['num_scenes']} {calibration_kind} scenes of seed {calibration['seed']} "
                          f"({calibration['size'][0]}x{calibration['size'][1]})")
    rows = [
        ("file", f"`{file_name}` (float16 weights, calibration maps float64, "
                 "`torch.load(..., weights_only=True)`)"),
        ("configuration", f"`{json.dumps(PSM_CONFIG)}`"),
        ("initialisation", f"{metadata['psmnet_weights']}; the attention branch from its fresh initialisation, "
                           f"seed {metadata['seed']}"),
        ("data", f"{metadata['trained_on']}, photometric augmentation of PSMNet's head recipe; "
                 + ("photographs listed in docs/photo_scenes.md (not Motorcycle)" if photo else
                    "textures include scikit-image's photographs (not Motorcycle)")),
        ("recipe", f"`PSMRecipe` in `backbones/elfnet/train_psm.py`: `{json.dumps(recipe)}`; ELFNet's loss preset "
                   f"`{recipe['loss_preset']}` with PSMNet as the local branch"),
        ("command", f"`{metadata.get('make_target', 'make psm-model')}` (= `{metadata['command']}`)"),
        ("training time", f"{metadata['training_seconds'] / 60:.0f} min of optimiser steps (plus one PSMNet forward "
                          "per scene, cached once)"),
        *([("second stage", _stage_row(metadata["fusion_stage"]))] if metadata.get("fusion_stage") else []),
        ("machine", where),
        ("exported at commit", f"`{metadata['commit']}`"),
    ]
    table = "\n".join(f"| {name} | {value} |" for name, value in rows)
    head = metadata["psmnet_weights"].rsplit("with the evidence head ", 1)[-1]
    seen = ("It was trained on stereo pairs made from single real photographs (docs/photo_scenes.md), never on a "
            "real stereo pair, nor on the Motorcycle evaluation pair." if photo else
            "It never saw a real image in training, nor the Motorcycle evaluation pair.")
    return f"""# {metadata['name']}

**Not the paper's model.** ELFNet's composition (a cost-volume branch ⊕ an attention branch, each
predicting a Normal-Inverse-Gamma, fused by MoNIG) built on the one real-image stereo network whose
weights are available offline (`backbones/elfnet/psm.py`):

* local branch `psmnet`: PSMNet with its public KITTI 2015 weights, **frozen**, and the evidence head
  `{head}` (trained post hoc with PSMNet frozen); its disparity is PSMNet's own;
* global branch `sttr`: STTR-lite (`backbones/sttr/feature_branch.py`: a small tokenizer, STTR's row
  transformer, optimal-transport regression, context adjustment and evidential heads) on PSMNet's
  1/4-resolution features, computed once per pair and shared by both branches; trained here.

{seen} The paper's model is the official Scene Flow checkpoint: `elfnet demo --checkpoint elfnet_pretrain.tar`.

| | |
|---|---|
{table}

Training curve (means of the 50 steps up to each mark, on the training crops; the full log is
`training_log.jsonl`; the local branch is frozen, so its EPE only shows which scenes were drawn):

| step | loss | EPE local (px) | EPE global (px) | EPE fused (px) |
|---|---|---|---|---|
{curve}

## Held-out {"photo-based" if photo else "synthetic"} scenes

{held_scenes}, pooled over the pixels with ground truth
(`python -m evidential_fusion_backbones.elfnet.psm_report --model {file_name}{" --scenes photo" if photo else ""}`):

{report_table(held['report'])}

## Post-hoc calibration

Quantile recalibration of each output's Student-t PIT (`evidential_fusion.engine.calibrate`), fitted on
{calibration_scenes}; it changes interval bounds, coverage and NLL only, never δ or the
uncertainty maps. Switch it off with `--raw-uncertainty`.
"""


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evidential_fusion_backbones.elfnet.train_psm", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output-dir", required=True, help="the run folder (cache/, checkpoint.pt, log.jsonl)")
    parser.add_argument("--max-steps", type=int, help="stop after this step (the first steps of the same run)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--fusion-stage", action="store_true",
                        help="then train both evidence heads under the fused objective (psm_fusion_stage). Part of "
                        "the photo recipe (--scene-kind photo) always; optional for flat scenes, where it did not "
                        "lower the fused EPE on held-out synthetic scenes")
    parser.add_argument("--export", nargs="?", const="", metavar="DIR",
                        help="after the last step, write the model file, log and card to DIR (default RUN/export)")
    for field in dataclasses.fields(PSMRecipe):
        parser.add_argument(f"--{field.name.replace('_', '-')}", type=type(field.default), default=field.default)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    recipe = PSMRecipe(**{f.name: getattr(args, f.name) for f in dataclasses.fields(PSMRecipe)})
    try:
        model = train(args.output_dir, recipe, args.max_steps)
        if (args.fusion_stage or stage_of(recipe)) and (args.max_steps is None or args.max_steps >= recipe.steps):
            run_fusion_stage(args.output_dir, model, recipe)
        if args.export is not None:
            print(f"exported {export_run(args.output_dir, args.export or None)}")
    except (CheckpointError, ValueError) as err:  # a damaged or foreign run file, another recipe's run folder
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
