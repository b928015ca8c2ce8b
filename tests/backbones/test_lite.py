"""ELFNet-lite: the reduced configuration, its PSMNet-initialised frozen trunk and model files."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import evidential_fusion_backbones.pcwnet
import evidential_fusion_backbones.sttr  # noqa: F401
from evidential_fusion import create_model
from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.model_file import load_model_file, save_model
from evidential_fusion_backbones.elfnet.lite import LITE_CONFIG, TRUNK_PREFIXES, build_elfnet_lite, load_psmnet_trunk
from evidential_fusion_backbones.elfnet.pretrained import export_model, is_model_file, load_model, read_model_file
from evidential_fusion_backbones.pcwnet import PCWNetBranch
from evidential_fusion_backbones.psmnet.model import EvidentialPSMNet


def random_psmnet_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """A PSMNet state dict in the public checkpoint's layout (``module.`` keys, no BatchNorm step
    counters) with random BatchNorm statistics, so that every tensor matters."""
    torch.manual_seed(seed)
    psmnet = EvidentialPSMNet(max_disp=32).psmnet
    for module in psmnet.modules():
        if isinstance(module, torch.nn.BatchNorm2d | torch.nn.BatchNorm3d):
            module.running_mean.uniform_(-0.2, 0.2)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.1, 0.1)
    return {f"module.{k}": v.clone() for k, v in psmnet.state_dict().items() if "num_batches_tracked" not in k}


def psmnet_trunk_outputs(state: dict[str, torch.Tensor], image: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """layer2, layer3 and layer4 of PSMNet's own feature extractor (our PSMNet implementation)."""
    branch = EvidentialPSMNet(max_disp=32)
    branch.psmnet.load_state_dict({k.removeprefix("module."): v for k, v in state.items()}, strict=False)
    features = branch.psmnet.feature_extraction.eval()
    with torch.no_grad():
        quarter_a = features.layer2(features.layer1(features.firstconv(image)))
        quarter_b = features.layer3(quarter_a)
        return quarter_a, quarter_b, features.layer4(quarter_b)


def test_relu_trunk_loaded_from_psmnet_computes_psmnets_features():
    state = random_psmnet_state()
    model = build_elfnet_lite().eval()
    copied = load_psmnet_trunk(model, state)
    image = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        ours = model.branch("pcwnet").feature_extraction.trunk(image)
    reference = psmnet_trunk_outputs(state, image)
    assert copied == sum(1 for k in state if k.removeprefix("module.").startswith(TRUNK_PREFIXES))
    for mine, theirs in zip(ours, reference):
        # random weights make activations reach ~1e5; eval folds BatchNorm into the convolutions,
        # so the two differ by rounding only: the parity criterion max|Δ| <= 2e-5 max|reference|
        assert (mine - theirs).abs().max() <= 2e-5 * theirs.abs().max()


def test_psmnet_trunk_refuses_a_mish_trunk_and_a_foreign_checkpoint():
    official = build_elfnet_lite({"pcwnet": {"max_disp": 48}, "sttr": LITE_CONFIG["sttr"]})
    with pytest.raises(ValueError, match="trunk_activation='relu'"):
        load_psmnet_trunk(official, random_psmnet_state())
    state = random_psmnet_state()
    del state["module.feature_extraction.layer3.1.conv2.0.weight"]
    with pytest.raises(CheckpointError, match="1 trunk tensors missing"):
        load_psmnet_trunk(build_elfnet_lite(), state)


def test_frozen_trunk_gets_no_gradient_and_keeps_its_statistics():
    branch = PCWNetBranch(**{**LITE_CONFIG["pcwnet"], "max_disp": 16}).train()
    trunk = {k: v.clone() for k, v in branch.state_dict().items() if k.startswith(TRUNK_PREFIXES)}
    left, right = torch.randn(1, 3, 64, 64), torch.randn(1, 3, 64, 64)
    branch(left, right).nig.delta.mean().backward()
    for name, parameter in branch.named_parameters():
        if name.startswith(TRUNK_PREFIXES):
            assert not parameter.requires_grad and parameter.grad is None
    assert branch.feature_extraction.layer5[0].conv1[0][0].weight.grad is not None
    after = branch.state_dict()
    assert all(torch.equal(after[k], v) for k, v in trunk.items())  # running stats untouched
    assert not branch.feature_extraction.layer2.training and branch.feature_extraction.layer5.training


def test_lite_configuration_is_what_its_documentation_says():
    model = build_elfnet_lite()
    pcwnet, sttr = model.branch("pcwnet"), model.branch("sttr")
    assert pcwnet.max_disp == 48 and sttr.hidden_dim == 64
    assert len(sttr.transformer.self_attn_layers) == len(sttr.transformer.cross_attn_layers) == 2
    assert pcwnet.feature_extraction.layer7[0].conv2[0].out_channels == 128
    assert pcwnet.dres0[0][0].out_channels == 16
    assert pcwnet.refinenet3.conv1[0][0].out_channels == 32
    assert sum(p.numel() for p in model.parameters()) < 12_500_000  # < 25 MB in fp16


@pytest.mark.slow  # 23 s on the AMD kind: ELFNet-lite forwards and a file round trip
def test_model_file_round_trip_in_fp16_and_clear_errors(tmp_path):
    torch.manual_seed(1)
    model = build_elfnet_lite().eval()
    path = export_model(model, LITE_CONFIG, tmp_path / "lite.pt", metadata={"seed": 1})
    loaded, metadata = load_model(path)
    assert metadata == {"seed": 1} and is_model_file(path)
    stored = read_model_file(path)["state_dict"]
    assert all(v.dtype == torch.float16 for v in stored.values() if v.is_floating_point())
    for key, value in model.state_dict().items():
        if value.is_floating_point():
            torch.testing.assert_close(loaded.state_dict()[key], value.half().float(), rtol=0, atol=0)
        else:
            assert torch.equal(loaded.state_dict()[key], value)
    # the one format of the core: the same file rebuilds through the zoo, with the lite recipe
    again, _ = load_model_file(path)
    assert again.model_name == "elfnet_lite" and again.training_recipe == "elfnet_lite"
    assert all(torch.equal(again.state_dict()[k], v) for k, v in loaded.state_dict().items())
    # the format written before the core's is gone (issue 25 item 2: one file format): refused in one line
    legacy = {"format": "evidential_fusion.elfnet_model", "version": 1, "config": LITE_CONFIG,
              "state_dict": stored, "metadata": {"seed": 1}}
    torch.save(legacy, tmp_path / "legacy.pt")
    with pytest.raises(CheckpointError, match="is not a model file") as refused:
        load_model(tmp_path / "legacy.pt")
    assert "\n" not in str(refused.value)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    assert not is_model_file(other)
    with pytest.raises(CheckpointError, match="is not a model file"):
        load_model(other)
    foreign = save_model(torch.nn.Linear(2, 1), tmp_path / "linear.pt", name="some_net")
    with pytest.raises(CheckpointError, match="model file of 'some_net', not of ELFNet"):
        load_model(foreign)
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "missing.pt")


@pytest.mark.slow  # 11 s on the AMD kind: CLI runs
def test_elfnet_commands_load_model_files_and_lite_training_checkpoints(tmp_path):
    from evidential_fusion.engine.config import TrainConfig
    from evidential_fusion.engine.optim import build_optimizer, build_scheduler
    from evidential_fusion.engine.state import Progress, build_training_state, capture_rng_state, save_training_state
    from evidential_fusion.tool import UsageError
    from evidential_fusion.tool import load_model as load_model_for_tool
    from evidential_fusion_backbones.elfnet.cli import PROFILE

    torch.manual_seed(2)
    model = build_elfnet_lite().eval()
    model_file = export_model(model, LITE_CONFIG, tmp_path / "lite.pt")
    from_file = load_model_for_tool(PROFILE, None, str(model_file), log=None)
    assert from_file.branch("pcwnet").max_disp == 48

    def training_checkpoint(model: torch.nn.Module, path: Path) -> Path:
        config = TrainConfig()
        optimizer = build_optimizer(model, config)
        scheduler = build_scheduler(optimizer, config)
        return save_training_state(build_training_state(model, optimizer, scheduler, Progress(),
                                                        [capture_rng_state()]), path)

    torch.manual_seed(3)
    named = create_model("elfnet_lite")  # records its name: the checkpoint rebuilds it, no shape guessing
    training = training_checkpoint(named, tmp_path / "step.pt")
    from_training = load_model_for_tool(PROFILE, None, str(training), log=None)
    assert from_training.model_name == "elfnet_lite"
    for key, value in named.state_dict().items():
        assert torch.equal(from_training.state_dict()[key], value), key
    nameless = training_checkpoint(model, tmp_path / "nameless.pt")  # built without the zoo: says to name it
    with pytest.raises(CheckpointError, match="records no model to rebuild"):
        load_model_for_tool(PROFILE, None, str(nameless), log=None)
    with pytest.raises(UsageError, match="carries its weights"):
        load_model_for_tool(PROFILE, str(model_file), str(training), log=None)
