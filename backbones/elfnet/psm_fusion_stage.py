"""ELFNet-PSM's second stage: the evidence heads of both branches trained together, under the fused
objective.

After the attention branch has been trained (``train_psm``, its evidence against PSMNet's fixed head),
this stage freezes every disparity (δ of both branches) and trains only the evidence heads: PSMNet's
evidence head and, with ``attention_heads``, the attention branch's three evidential heads, on

    L = L_U(psmnet) + L_U(sttr) + 2 · L_U(psmnet ⊕ sttr),    L_U = NLL + τ·|y − δ|·(2γ + α)

(ELFNet's weights of the local, global and fused terms; the sttr term only when its heads train), so
that each branch's γ is high exactly where it is right and the other is not. The disparities are fixed
functions of the scene here, so per scene the stage renders it, runs the whole model once and keeps,
at ``pixels_per_scene`` random pixels with ground truth, what PSMNet's head regression needs (its
volumes, δ and matching weights: :mod:`evidential_fusion_backbones.psmnet.pixel_regression`), the attention branch's δ
there and its final tokens; each step is then only the heads on one scene.

The photo recipe runs it on fresh scenes of its training photographs at the demo's size: on the first
stage's own training scenes the attention branch is far better than on new ones, and heads fitted
there learn to trust it too much.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from evidential_fusion.compose import EvidentialFusion
from evidential_fusion.data.sample import StereoSample
from evidential_fusion.engine.optim_loop import EpochMeans, OptimiserLoop, shuffled_epochs
from evidential_fusion.losses import EvidentialLoss
from evidential_fusion.nig import NIG
from evidential_fusion_backbones.psmnet.model import pad_top_right
from evidential_fusion_backbones.psmnet.train_head import CachedScene, cache_scene, scene_nig

from .psm import CLASSICAL, GLOBAL, LOCAL


@dataclass(frozen=True)
class FusionStageRecipe:
    """What determines the stage (its scenes are the first ``scenes`` of the training stream)."""

    scenes: int = 160
    pixels_per_scene: int = 8192
    epochs: int = 4
    learning_rate: float = 1e-3
    tau: float = 0.5
    fused_weight: float = 2.0
    attention_heads: bool = True
    #: Start the attention branch's heads from their last layer's fresh initialisation: after the first
    #: stage their softplus logits can sit so far below zero (γ, β at the floor) that no gradient is left.
    reset_attention_heads: bool = False
    seed: int = 0


@dataclass(frozen=True)
class ClassicalStageRecipe(FusionStageRecipe):
    """The stage of a composition with a classical (SGBM) branch, whose evidence head trains too (its
    L_U with weight 1, the fused term over all three branches)."""

    #: The weight of L_U(psmnet ⊕ sttr): the two learnt branches' own fusion stays a good one.
    local_global_weight: float = 1.0


@dataclass
class FusionScene:
    """One scene for the stage: PSMNet's cached volumes and pixels; the attention branch's NIG there
    (δ, γ, α, β each (P,)), its final tokens (1, 2C, h, w) and the token of each pixel (P,) ×2."""

    local: CachedScene
    attention: tuple[Tensor, Tensor, Tensor, Tensor]
    tokens: Tensor
    token_rows: Tensor
    token_cols: Tensor
    #: With a classical branch: its disparity (P,) and cues (P, C) at the pixels; else None.
    classical: tuple[Tensor, Tensor] | None = None


@torch.no_grad()
def cache_fusion_scenes(model: EvidentialFusion, scene: Callable[[int, Callable | None], StereoSample],
                        recipe: FusionStageRecipe, augmentation: Callable | None,
                        log: Callable[[str], None] = print) -> list[FusionScene]:
    """Render the stage's scenes (``scene(index, augmentation)`` for index < ``recipe.scenes``, e.g. a
    recipe's :meth:`~evidential_fusion_backbones.elfnet.train_psm.PSMRecipe.scene`) and run both (frozen)
    branches once on each."""
    generator = torch.Generator().manual_seed(recipe.seed)
    scenes, started = [], time.time()
    for index in range(recipe.scenes):
        view = scene(index, augmentation).to_tensors()
        left, right = view["left"][None], view["right"][None]
        local = cache_scene(model.branch(LOCAL), left, right, view["disparity"], view["valid"], recipe.pixels_per_scene,
                            generator)
        attention = model.branch(GLOBAL)(left, right, features=model.shared["features"](left, right))
        nig = attention.nig
        at_pixels = tuple(field.reshape(-1)[local.pixels] for field in (nig.delta, nig.gamma, nig.alpha, nig.beta))
        _, top, _ = pad_top_right(left)
        width, stride = left.shape[-1], model.branch(GLOBAL).stride
        token_rows, token_cols = (local.pixels // width + top) // stride, (local.pixels % width) // stride
        classical = None
        if CLASSICAL in model.branch_names:
            disparity, cues = model.branch(CLASSICAL).match(left, right)
            classical = (disparity.reshape(-1)[local.pixels], cues.flatten(2)[0, :, local.pixels].T.contiguous())
        scenes.append(FusionScene(local, at_pixels, attention.extras["tokens"], token_rows, token_cols, classical))
        if (index + 1) % 20 == 0:
            log(f"fusion stage: cached {index + 1}/{recipe.scenes} scenes ({time.time() - started:.0f} s)")
    return scenes


def _nigs_at_pixels(model: EvidentialFusion, scene: FusionScene, attention_heads: bool) -> dict[str, NIG]:
    """Each branch's NIG at the scene's pixels, from the heads as they are now, and ``fused`` (all
    branches); with a classical branch also ``fused_local_global`` (psmnet ⊕ sttr)."""
    local = scene_nig(model.branch(LOCAL), scene.local)
    if attention_heads:
        gamma, alpha, beta = model.branch(GLOBAL).evidence_at(scene.tokens, scene.token_rows, scene.token_cols)
        attention = NIG(scene.attention[0], gamma, alpha, beta, validate_values=False)
    else:
        attention = NIG(*scene.attention, validate_values=False)
    if scene.classical is None:
        return {LOCAL: local, GLOBAL: attention, "fused": model.fusion([local, attention])}
    disparity, cues = scene.classical
    gamma, alpha, beta = model.branch(CLASSICAL).evidence(cues.T[None, :, :, None])
    classical = NIG(disparity.to(gamma.dtype), gamma.reshape(-1), alpha.reshape(-1), beta.reshape(-1),
                    validate_values=False)
    return {LOCAL: local, GLOBAL: attention, CLASSICAL: classical, "fused": model.fusion([local, attention, classical]),
            "fused_local_global": model.fusion([local, attention])}


def evidence_parameters(model: EvidentialFusion, recipe: FusionStageRecipe) -> list[torch.nn.Parameter]:
    """What the stage trains: PSMNet's evidence head, the attention branch's evidential heads and, in a
    composition with a classical branch, its evidence head."""
    modules = [model.branch(LOCAL).evidence_head]
    if recipe.attention_heads:
        attention = model.branch(GLOBAL)
        modules += [attention.uncertainty_head_1, attention.uncertainty_head_2, attention.uncertainty_head_3]
    if CLASSICAL in model.branch_names:
        modules.append(model.branch(CLASSICAL).evidence_head)
    return [p for module in modules for p in module.parameters()]


def fusion_stage_loss(model: EvidentialFusion, scene: FusionScene, recipe: FusionStageRecipe,
                      loss_fn: EvidentialLoss) -> Tensor:
    """The stage's loss on one scene (0-dim): L_U(psmnet) + fused_weight·L_U(fused), plus L_U(sttr) when the
    attention heads train, plus, with a classical branch, L_U(classical) and (a :class:`ClassicalStageRecipe`'s
    ``local_global_weight``) · L_U(psmnet ⊕ sttr)."""
    nigs = _nigs_at_pixels(model, scene, recipe.attention_heads)
    target = scene.local.target
    loss = loss_fn(nigs[LOCAL], target) + recipe.fused_weight * loss_fn(nigs["fused"], target)
    if recipe.attention_heads:
        loss = loss + loss_fn(nigs[GLOBAL], target)
    if CLASSICAL in nigs:
        partial = recipe.local_global_weight if isinstance(recipe, ClassicalStageRecipe) else 0.0
        loss = loss + loss_fn(nigs[CLASSICAL], target) + partial * loss_fn(nigs["fused_local_global"], target)
    return loss


def train_fusion_stage(model: EvidentialFusion, scenes: list[FusionScene], recipe: FusionStageRecipe,
                       log: Callable[[str], None] = print) -> list[dict[str, float]]:
    """Train ``model``'s evidence heads (:func:`evidence_parameters`) in place on ``scenes``, one scene per
    step (Adam, cosine schedule over the run, each epoch in a permutation of ``recipe.seed``); returns one
    record per epoch (:class:`~evidential_fusion.engine.optim_loop.EpochMeans`)."""
    torch.manual_seed(recipe.seed)
    if recipe.reset_attention_heads:
        attention = model.branch(GLOBAL)
        for head in (attention.uncertainty_head_1, attention.uncertainty_head_2, attention.uncertainty_head_3):
            head[-1].reset_parameters()
    loss_fn = EvidentialLoss(tau=recipe.tau)
    optimizer = torch.optim.Adam(evidence_parameters(model, recipe), lr=recipe.learning_rate)
    steps = recipe.epochs * len(scenes)
    loop = OptimiserLoop(optimizer, lambda scene: fusion_stage_loss(model, scene, recipe, loss_fn),
                         scheduler=torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps))
    means = EpochMeans(len(scenes), recipe.epochs, "fusion stage: epoch {epoch}/{epochs}, loss {loss:.4f}", log)
    loop.run(shuffled_epochs(scenes, recipe.epochs, recipe.seed), stop=steps, on_step=means)
    return means.history


def fusion_stage_record(recipe: FusionStageRecipe, history: list[dict[str, float]], cache_seconds: float) -> dict:
    """The JSON record of the stage, for the model file's metadata."""
    return {"recipe": dataclasses.asdict(recipe), "epochs": history, "cache_seconds": round(cache_seconds, 1)}
