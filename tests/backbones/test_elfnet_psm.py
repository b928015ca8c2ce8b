"""ELFNet-PSM: the attention branch on given features, the trunk shared by both branches, and the
cached-feature training recipe (exact resume, the short-run cache equal to the full one)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.validation import StereoInputError
from evidential_fusion_backbones.elfnet.psm import build_elfnet_psm
from evidential_fusion_backbones.elfnet.train_psm import PSMRecipe, read_log, scenes_of_steps, train, training_batch
from evidential_fusion_backbones.psmnet import build_psmnet
from evidential_fusion_backbones.sttr.feature_branch import FeatureSTTRBranch
from evidential_fusion_backbones.sttr.regression import Sampling

TINY = {"psmnet": {"max_disp": 32}, "sttr": {"hidden_dim": 16, "num_heads": 2, "num_attn_layers": 1,
                                             "cal_num_blocks": 1, "uncertainty_dim": 8}}


def tiny_branch(**kwargs) -> FeatureSTTRBranch:
    torch.manual_seed(0)
    return FeatureSTTRBranch(feature_channels=8, hidden_dim=16, num_heads=2, num_attn_layers=1, cal_num_blocks=1,
                             uncertainty_dim=8, **kwargs).eval()


def test_sampling_start_zero_picks_the_token_centres_of_a_stride_four_network():
    x = torch.arange(16.0).view(1, 16)
    assert Sampling(4, start=0)(x[None]).flatten().tolist() == [0.0, 4.0, 8.0, 12.0]
    assert Sampling(4).offset == 2 and Sampling(4, start=0).count(16) == 4


def test_feature_branch_gives_each_sample_of_a_batch_its_own_result():
    branch = tiny_branch()
    torch.manual_seed(1)
    left, right = torch.rand(2, 3, 32, 48), torch.rand(2, 3, 32, 48)
    features = (torch.rand(2, 8, 8, 12), torch.rand(2, 8, 8, 12))
    with torch.no_grad():
        both = branch(left, right, features=features).nig
        for index in range(2):
            alone = branch(left[index:index + 1], right[index:index + 1],
                           features=tuple(f[index:index + 1] for f in features)).nig
            for field in ("delta", "gamma", "alpha", "beta"):
                torch.testing.assert_close(getattr(both, field)[index], getattr(alone, field)[0], rtol=1e-5, atol=1e-5)


def test_feature_branch_pads_like_psmnet_and_crops_back():
    branch = tiny_branch()
    left, right = torch.rand(1, 3, 30, 45), torch.rand(1, 3, 30, 45)
    features = (torch.rand(1, 8, 8, 12), torch.rand(1, 8, 8, 12))  # of the pair padded to 32x48
    with torch.no_grad():
        out = branch(left, right, features=features)
    assert out.nig.delta.shape == (1, 30, 45) and out.extras["occ_pred"].shape == (1, 30, 45)
    assert torch.isfinite(out.nig.delta).all() and (out.nig.alpha > 1).all()


def test_feature_branch_names_the_problem_with_wrong_features_or_padded_ground_truth():
    branch = tiny_branch()
    left = torch.rand(1, 3, 32, 48)
    with pytest.raises(StereoInputError, match="features must be"):
        branch(left, left, features=(torch.rand(1, 8, 4, 12), torch.rand(1, 8, 4, 12)))
    odd = torch.rand(1, 3, 30, 48)
    with pytest.raises(StereoInputError, match="multiples of 16"):
        branch(odd, odd, disp=torch.rand(1, 30, 48), features=(torch.rand(1, 8, 8, 12),) * 2)
    with pytest.raises(ValueError, match="without a feature function"):
        branch(left, left)


def test_composition_computes_the_shared_features_once_and_matches_each_branch_alone():
    torch.manual_seed(0)
    model = build_elfnet_psm(TINY).eval()
    calls = []
    extractor = model.branch("psmnet").psmnet.feature_extraction
    handle = extractor.register_forward_hook(lambda module, args, output: calls.append(args[0].shape[0]))
    left, right = torch.rand(1, 3, 40, 60), torch.rand(1, 3, 40, 60)
    with torch.no_grad():
        out = model(left, right)
        assert calls == [2]  # one batched call on (left, right)
        psm_alone = model.branch("psmnet")(left, right).nig  # computes its own features
        sttr_alone = model.branch("sttr")(left, right).nig  # with the function it was built with
    handle.remove()
    torch.testing.assert_close(out.branches["psmnet"].nig.delta, psm_alone.delta)
    torch.testing.assert_close(out.branches["sttr"].nig.delta, sttr_alone.delta)
    assert set(model.state_dict()) == {f"psmnet.{k}" for k in model.branch("psmnet").state_dict()} | \
        {f"sttr.{k}" for k in model.branch("sttr").state_dict()}


def test_psmnet_given_its_own_features_is_unchanged():
    torch.manual_seed(0)
    branch = build_psmnet(max_disp=32).eval()
    left, right = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        features = (branch.psmnet.feature_extraction(left), branch.psmnet.feature_extraction(right))
        torch.testing.assert_close(branch(left, right, features=features).nig.gamma, branch(left, right).nig.gamma)


RECIPE = PSMRecipe(scenes=6, height=64, width=128, crop_height=32, steps=4, batch_size=2, shard_size=3,
                   checkpoint_every=2, warmup_steps=2)


def _train(folder, recipe: PSMRecipe, max_steps=None):
    return train(folder, recipe, max_steps=max_steps, log=lambda _: None, psmnet_weights=True, config=TINY)


@pytest.mark.slow  # 8 s: three training runs
def test_training_resumes_exactly_and_a_short_run_caches_only_the_scenes_it_draws(tmp_path):
    whole = _train(tmp_path / "whole", RECIPE)
    _train(tmp_path / "cut", RECIPE, max_steps=2)
    assert not list((tmp_path / "cut" / "cache").glob("*.pt"))  # the short run cached only what it drew
    resumed = _train(tmp_path / "cut", RECIPE)
    assert read_log(tmp_path / "cut" / "log.jsonl") == [
        {**r, "time_s": c["time_s"]} for r, c in zip(read_log(tmp_path / "whole" / "log.jsonl"),
                                                      read_log(tmp_path / "cut" / "log.jsonl"))]
    for (key, a), (_, b) in zip(whole.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), key
    # the layout run folders in progress hold (a later version resumes them): keep it, or read it too
    saved = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert set(saved) == {"step", "model", "optimizer", "recipe", "rng"} and saved["step"] == RECIPE.steps
    assert set(saved["model"]) == {k for k in whole.state_dict() if k.startswith("sttr.")}


@pytest.mark.parametrize("damage", ["random bytes", "a list", "a step that is text", "no optimiser"])
def test_a_damaged_run_checkpoint_is_one_line_and_exit_2(tmp_path, capsys, damage):
    from evidential_fusion_backbones.elfnet import train_psm

    run = tmp_path / "run"
    run.mkdir()
    good = {"step": 1, "model": {}, "optimizer": {"state": {}, "param_groups": []},
            "recipe": dataclasses.asdict(RECIPE), "rng": {}}
    payload = {"a list": [1, 2], "a step that is text": {**good, "step": "1"},
               "no optimiser": {k: v for k, v in good.items() if k != "optimizer"}}.get(damage)
    if payload is None:
        (run / "checkpoint.pt").write_bytes(np.random.default_rng(0).bytes(3000))
    else:
        torch.save(payload, run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match=r"checkpoint\.pt"):
        train_psm.read_checkpoint(run / "checkpoint.pt")
    threads = str(torch.get_num_threads())  # main sets the process's thread count: keep it
    assert train_psm.main(["--output-dir", str(run), "--max-steps", "1", "--threads", threads]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 1 and "checkpoint.pt" in errors[0] and "Traceback" not in errors[0], errors


def test_training_batches_are_a_function_of_the_step_and_stay_aligned():
    from evidential_fusion_backbones.elfnet.train_psm import SceneCache

    recipe = dataclasses.replace(RECIPE, scenes=3)
    fields = {"left": torch.arange(3 * 64 * 128, dtype=torch.float32).view(3, 1, 64, 128),
              "feat_left": torch.arange(3 * 16 * 32, dtype=torch.float32).view(3, 1, 16, 32)}
    cache = SceneCache.of(fields, range(3), 3)
    first, again = training_batch(cache, recipe, 5), training_batch(cache, recipe, 5)
    assert torch.equal(first["left"], again["left"])
    top = int(first["left"][0, 0, 0, 0]) % (64 * 128) // 128
    assert top % 16 == 0 and first["left"].shape[-2] == 32 and first["feat_left"].shape[-2] == 8
    assert int(first["feat_left"][0, 0, 0, 0]) % (16 * 32) // 32 == top // 4
    assert set(scenes_of_steps(recipe, 0, 50)) <= {0, 1, 2}


def test_fusion_stage_trains_only_the_evidence_heads_and_its_pixels_match_the_full_maps(tmp_path):
    from evidential_fusion.data.synthetic import SyntheticSceneConfig, synthetic_item
    from evidential_fusion_backbones.elfnet.psm_fusion_stage import (
        FusionStageRecipe,
        cache_fusion_scenes,
        train_fusion_stage,
    )

    torch.manual_seed(0)
    model = build_elfnet_psm(TINY, psmnet_weights=True).eval()
    config = SyntheticSceneConfig(height=60, width=100, disparity_range=(1.0, 20.0))  # padded to 64x112
    stage = FusionStageRecipe(scenes=2, pixels_per_scene=500, epochs=2)
    scenes = cache_fusion_scenes(model, lambda index, transform: synthetic_item(config, 0, index, transform), stage,
                                 None, log=lambda _: None)
    for scene in scenes:  # the heads at the cached tokens give the full-resolution maps' values
        gamma, alpha, beta = model.branch("sttr").evidence_at(scene.tokens, scene.token_rows, scene.token_cols)
        torch.testing.assert_close(torch.stack([gamma, alpha, beta]), torch.stack(scene.attention[1:]))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    history = train_fusion_stage(model, scenes, stage, log=lambda _: None)
    assert len(history) == 2 and all(torch.isfinite(torch.tensor(h["loss"])) for h in history)
    heads = ("psmnet.evidence_head.", "sttr.uncertainty_head_")
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith(heads) for k in changed)
    assert any(k.startswith(heads[0]) for k in changed) and any(k.startswith(heads[1]) for k in changed)


@pytest.mark.slow  # 5 s on the AMD kind: photo scenes and the stage
def test_the_photo_recipe_runs_its_stage_on_fresh_training_photo_scenes_with_reset_attention_heads(tmp_path):
    from evidential_fusion.checkpoint import load_safely
    from evidential_fusion_backbones.elfnet.psm_fusion_stage import FusionStageRecipe
    from evidential_fusion_backbones.elfnet.psm_report import PHOTO_FUSION_STAGE
    from evidential_fusion_backbones.elfnet.train_psm import FUSION_STAGE_FILE, PHOTO_STAGE, run_fusion_stage, stage_of

    assert stage_of(PSMRecipe(scene_kind="photo")) is PHOTO_STAGE and stage_of(PSMRecipe()) is None
    assert PHOTO_FUSION_STAGE.split == "train" and PHOTO_FUSION_STAGE.seed not in (2104, 3001, 3002)
    torch.manual_seed(0)
    model = build_elfnet_psm(TINY, psmnet_weights=True).eval()
    last_layers = [getattr(model.branch("sttr"), f"uncertainty_head_{i}")[-1] for i in (1, 2, 3)]
    with torch.no_grad():
        for layer in last_layers:  # a collapsed head: logits far below zero, softplus without gradient
            layer.bias.fill_(-200.0)
    stage = FusionStageRecipe(scenes=1, pixels_per_scene=256, epochs=1, reset_attention_heads=True)
    record = run_fusion_stage(tmp_path, model, PSMRecipe(scene_kind="photo"), stage, log=lambda _: None)
    assert record["scenes"]["seed"] == PHOTO_FUSION_STAGE.seed and record["scenes"]["split"] == "train"
    assert all(float(layer.bias.detach().abs().max()) < 10 for layer in last_layers)
    saved = load_safely(tmp_path / FUSION_STAGE_FILE)
    assert saved["record"]["recipe"]["reset_attention_heads"] is True
    assert torch.equal(saved["heads"]["sttr.uncertainty_head_1.6.bias"], last_layers[0].bias.detach())


def test_the_recorded_run_is_the_whole_recipe():
    from evidential_fusion_backbones.elfnet.train_psm import RECORD_DIR

    log = read_log(RECORD_DIR / "training_log.jsonl")
    assert [record["step"] for record in log] == list(range(1, PSMRecipe().steps + 1))
    assert all(math.isfinite(record["loss"]) for record in log)
    card = (RECORD_DIR / "MODEL_CARD.md").read_text(encoding="utf-8")
    assert json.dumps(dataclasses.asdict(PSMRecipe())) in card


@pytest.mark.slow  # 70 s: six recipe steps of ELFNet-PSM
def test_the_recipe_reproduces_the_recorded_curve(tmp_path):
    """The first steps of the recipe from the same seed (only the scenes they draw are rendered and run
    through PSMNet): equal to float32 rounding (kernels differ slightly across CPUs); another seed or
    learning rate misses by far."""
    from evidential_fusion_backbones.elfnet.train_psm import RECORD_DIR

    steps = 6
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the recorded run's thread count
    try:
        train(tmp_path, PSMRecipe(), max_steps=steps, log=lambda _: None)
    finally:
        torch.set_num_threads(threads)
    rerun = read_log(tmp_path / "log.jsonl")
    recorded = read_log(RECORD_DIR / "training_log.jsonl")[:steps]
    assert [r["step"] for r in rerun] == list(range(1, steps + 1))
    for mine, theirs in zip(rerun, recorded):
        for key in ("loss", "epe_local", "epe_global", "epe_fused"):
            assert mine[key] == pytest.approx(theirs[key], rel=1e-3, abs=1e-3), (mine["step"], key)


def test_recipes_draw_photo_scenes_when_asked():
    from evidential_fusion_backbones.psmnet.train_head import HeadRecipe

    for recipe in (PSMRecipe(scene_kind="photo", height=64, width=96, max_disparity=12.0),
                   HeadRecipe(scene_kind="photo", height=64, width=96, max_disparity=12.0)):
        sample = recipe.scene(3)
        assert sample.meta["dataset"] == "photo_scenes" and sample.left.shape == (64, 96, 3)
        assert sample.disparity.max() < 12.0
        np.testing.assert_array_equal(sample.left, recipe.scene(3).left)
    with pytest.raises(ValueError, match="scene_kind"):
        PSMRecipe(scene_kind="mesh").scene(0)
