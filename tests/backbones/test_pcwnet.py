"""PCWNet evidential branch: official parity on the fixtures, checkpoint layout, batch invariance,
γ underflow, training and gradient checkpointing, and layer-level references."""

from __future__ import annotations

import copy
import itertools
import math

import pytest
import torch
from parity import load_fixture, mismatch
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialLoss, StereoInputError, create_backbone
from evidential_fusion_backbones.elfnet.reference_weights import load_manifest, make_reference_state_dict
from evidential_fusion_backbones.pcwnet import PCWNetBranch, build_pcwnet, checkpointing
from evidential_fusion_backbones.pcwnet.cost_volume import matching_volume, refinement_correlation
from evidential_fusion_backbones.pcwnet.model import fuse_stages
from evidential_fusion_backbones.pcwnet.refinement import refinement_input, warp_to_left

NIG_NAMES = ("delta", "gamma", "alpha", "beta")
OFFICIAL_FINAL = ("disp_pcw", "la_pcw", "alpha_pcw", "beta_pcw")


def pcwnet_reference_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """The ``pcwnet.*`` part of the project's reference weights, prefix removed."""
    full = make_reference_state_dict(seed)
    return {key.removeprefix("pcwnet."): value for key, value in full.items() if key.startswith("pcwnet.")}


@pytest.fixture(scope="module")
def reference_weights() -> dict[str, torch.Tensor]:
    return pcwnet_reference_state_dict(0)


@pytest.fixture(scope="module")
def pcwnet(reference_weights) -> PCWNetBranch:
    model = PCWNetBranch().eval()
    model.load_state_dict(reference_weights, strict=True)
    return model


def nig_problems(prefix: str, actual: NIG, reference: dict[str, torch.Tensor], names) -> dict[str, str]:
    """Fixture-tolerance mismatches of the four NIG fields against ``reference[name]``."""
    problems = {}
    for field, name in zip(actual.as_tuple(), names):
        problem = mismatch(field, reference[name])
        if problem:
            problems[f"{prefix}{name}"] = problem
    return problems


# ----------------------------------------------------------------------------------- layout
def test_state_dict_is_the_official_pcwnet_layout():
    manifest = [(k.removeprefix("pcwnet."), s, d) for k, s, d in load_manifest() if k.startswith("pcwnet.")]
    ours = [(k, tuple(v.shape), str(v.dtype)) for k, v in PCWNetBranch().state_dict().items()]
    assert len(ours) == 750
    assert ours == [(k, s, d if d.startswith("torch.") else f"torch.{d}") for k, s, d in manifest]


def test_registered_and_configurable():
    model = create_backbone("pcwnet", max_disp=48)
    assert isinstance(model, PCWNetBranch) and model.max_disp == 48
    assert isinstance(build_pcwnet(), PCWNetBranch)
    with pytest.raises(ValueError, match="multiple of 16"):
        build_pcwnet(max_disp=50)


# ----------------------------------------------------------------------------------- parity
@pytest.mark.parametrize("case", ["A", "B"])
@pytest.mark.usefixtures("kernel_mode")  # on the fused C kernels and on their PyTorch forms
def test_matches_official_outputs_and_stage_intermediates(pcwnet, case):
    fixture = load_fixture(case)
    intermediates = load_fixture(case, intermediates=True)
    inputs = fixture["inputs"]
    with torch.no_grad():
        out = pcwnet(inputs["left"], inputs["right"], disp=inputs["disp"], occ_mask=inputs["occ_mask"])
    assert isinstance(out, BranchOutput)
    padded = (fixture["meta"]["pcwnet_padded_height"], fixture["meta"]["pcwnet_padded_width"])

    problems = nig_problems("", out.nig, fixture["outputs_eval"], OFFICIAL_FINAL)
    stages = intermediates["pcwnet_stage"]
    for index, stage in enumerate(out.extras["stage_nigs"]):
        assert stage.shape == (1, *padded)
        names = [f"stage{index}_{n}" for n in ("pred", "la", "alpha", "beta")]
        problems |= nig_problems("", stage, stages, names)
    fused = out.extras["fused_before_refine"]
    assert fused.shape == (1, *padded)
    problems |= nig_problems("combined_", fused, intermediates["pcwnet_combined_before_refine"],
                             ("u", "la", "alpha", "beta"))
    assert not problems, problems

    # the refinement moves δ only: γ, α, β are those of the unrefined fusion
    height, width = inputs["left"].shape[-2:]
    for name in NIG_NAMES[1:]:
        assert torch.equal(getattr(out.nig, name), getattr(fused, name)[:, :height, :width])
    residual = out.nig.delta - fused.delta[:, :height, :width]
    assert 0.05 < float(residual.abs().mean()) < 10.0  # a real residual, small against 0..192


@pytest.mark.parametrize("case", ["A", "B"])
def test_intra_fusion_of_the_official_stages_gives_the_official_fusion(case):
    """Fed the official stage NIGs, the fold reproduces the official fused NIG to float rounding."""
    intermediates = load_fixture(case, intermediates=True)
    stages = intermediates["pcwnet_stage"]
    names = ("pred", "la", "alpha", "beta")
    fused = fuse_stages([NIG(*(stages[f"stage{i}_{n}"] for n in names)) for i in range(3)])
    reference = intermediates["pcwnet_combined_before_refine"]
    for field, name in zip(fused.as_tuple(), ("u", "la", "alpha", "beta")):
        torch.testing.assert_close(field, reference[name], rtol=1e-6, atol=0, msg=name)


# ----------------------------------------------------------------------------- batch invariance
def test_each_sample_of_a_batch_gets_its_batch_of_one_result(pcwnet):
    """Two different crops (60×90, padded to 64×96) in one batch versus one at a time."""
    inputs = load_fixture("A")["inputs"]
    crops = [(slice(0, 60), slice(0, 90)), (slice(50, 110), slice(140, 230))]
    lefts = torch.cat([inputs["left"][..., r, c] for r, c in crops])
    rights = torch.cat([inputs["right"][..., r, c] for r, c in crops])
    assert not torch.equal(lefts[0], lefts[1])
    with torch.no_grad():
        batched = pcwnet(lefts, rights)
        singles = [pcwnet(lefts[i : i + 1], rights[i : i + 1]) for i in range(2)]
    problems = {}
    for i, single in enumerate(singles):
        pairs = [("nig", batched.nig, single.nig), ("fused", batched.extras["fused_before_refine"],
                                                    single.extras["fused_before_refine"])]
        pairs += [(f"stage{s}", b, o) for s, (b, o) in
                  enumerate(zip(batched.extras["stage_nigs"], single.extras["stage_nigs"]))]
        for label, batch_nig, one_nig in pairs:
            for name, batch_field, one_field in zip(NIG_NAMES, batch_nig.as_tuple(), one_nig.as_tuple()):
                problem = mismatch(batch_field[i : i + 1], one_field)
                if problem:
                    problems[f"sample{i} {label}.{name}"] = problem
    assert not problems, problems
    assert not torch.allclose(singles[0].nig.delta, singles[1].nig.delta)


# ----------------------------------------------------------------------- robustness and shapes
def _force_gamma_underflow(model: PCWNetBranch) -> None:
    """Make every stage's γ logit −10⁴, where float32 softplus is exactly 0."""

    def hook(_module, _inputs, output):
        output = output.clone()
        output[:, 1] = -1e4
        return output

    for classifier in (model.classif0, model.classif1, model.classif2):
        classifier.register_forward_hook(hook)


@pytest.mark.parametrize("min_evidence", [1e-6, 0.0])
def test_no_nan_when_gamma_underflows_and_any_size_is_cropped_back(reference_weights, min_evidence):
    model = PCWNetBranch(max_disp=48, min_evidence=min_evidence).eval()
    model.load_state_dict(reference_weights)
    _force_gamma_underflow(model)
    generator = torch.Generator().manual_seed(0)
    left, right = (torch.randn(1, 3, 20, 30, generator=generator) for _ in range(2))
    with torch.no_grad():
        out = model(left, right)
    assert out.nig.shape == (1, 20, 30)
    nigs = [out.nig, out.extras["fused_before_refine"], *out.extras["stage_nigs"]]
    assert all(nig.shape[-2:] == (32, 32) for nig in nigs[1:])
    for nig in nigs:
        assert all(torch.isfinite(field).all() for field in nig.as_tuple())
    assert torch.allclose(out.nig.gamma, torch.full_like(out.nig.gamma, 3 * min_evidence))


def test_bf16_autocast_gives_finite_float32_nigs_close_to_float32(reference_weights):
    model = PCWNetBranch(max_disp=16).eval()
    model.load_state_dict(reference_weights)
    inputs = load_fixture("A")["inputs"]
    left, right = inputs["left"][..., :16, :20], inputs["right"][..., :16, :20]
    with torch.no_grad():
        full = model(left, right)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            half = model(left, right)
    for name, low, high in zip(NIG_NAMES, half.nig.as_tuple(), full.nig.as_tuple()):
        assert low.dtype == torch.float32 and torch.isfinite(low).all(), name
        assert float((low - high).abs().max()) <= 0.05 * float(high.abs().max()), name


def test_rejects_mismatched_pairs():
    model = PCWNetBranch(max_disp=16)
    with pytest.raises(StereoInputError, match="differ in shape"):
        model(torch.zeros(1, 3, 16, 16), torch.zeros(1, 3, 16, 20))


# ------------------------------------------------------------------------------------ training
def _small_training_batch(batch: int = 2, height: int = 32, width: int = 32):
    generator = torch.Generator().manual_seed(1)
    left, right = (torch.randn(batch, 3, height, width, generator=generator) for _ in range(2))
    target = torch.rand(batch, height, width, generator=generator) * 15
    return left, right, target


def _objective(out: BranchOutput, target: torch.Tensor) -> torch.Tensor:
    """Evidential loss on the final NIG and on every stage (cropped to the input size)."""
    loss_fn = EvidentialLoss(tau=0.05)
    height, width = target.shape[-2:]
    stages = [stage[:, :height, :width] for stage in out.extras["stage_nigs"]]
    return loss_fn(out.nig, target) + sum(loss_fn(stage, target) for stage in stages)


def _batchnorm_buffers(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items() if "running" in k or "num_batches" in k}


def test_training_step_reaches_every_parameter():
    torch.manual_seed(0)
    model = PCWNetBranch(max_disp=16).train()
    before = _batchnorm_buffers(model)
    left, right, target = _small_training_batch()
    loss = _objective(model(left, right), target)
    loss.backward()
    assert torch.isfinite(loss)
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
    assert sum(float(p.grad.abs().sum()) for p in model.parameters()) > 0
    after = _batchnorm_buffers(model)
    for key in (k for k in after if k.endswith("num_batches_tracked")):
        # the feature extractor runs once per image, as in the official code (own statistics each)
        assert int(after[key]) == (2 if key.startswith("feature_extraction.") else 1), key
    assert not torch.equal(before["dres0.0.1.running_mean"], after["dres0.0.1.running_mean"])


def test_gradient_checkpointing_changes_nothing_and_is_off_in_eval(monkeypatch):
    calls = []
    real_checkpoint = checkpointing.checkpoint

    def counting_checkpoint(*args, **kwargs):
        calls.append(1)
        return real_checkpoint(*args, **kwargs)

    monkeypatch.setattr(checkpointing, "checkpoint", counting_checkpoint)
    torch.manual_seed(0)
    plain = PCWNetBranch(max_disp=16).train()
    checkpointed = copy.deepcopy(plain)
    checkpointed.gradient_checkpointing = True
    left, right, target = _small_training_batch(batch=1)

    losses = []
    for model in (plain, checkpointed):
        out = model(left, right)
        loss = _objective(out, target)
        loss.backward()
        losses.append(loss.detach())
    assert len(calls) == 5  # left and right features, 3-D aggregation, stage heads, refinement
    torch.testing.assert_close(losses[0], losses[1], rtol=1e-6, atol=0)
    for (name, a), b in zip(plain.named_parameters(), checkpointed.parameters()):
        # float32 sums in another order (oneDNN's blocking can follow buffer alignment) move a gradient by
        # a few ulps of its largest entry: the absolute tolerance scales with it
        scale = max(1.0, float(a.grad.abs().max()))
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-6 * scale, msg=name)
    plain_buffers, checkpointed_buffers = _batchnorm_buffers(plain), _batchnorm_buffers(checkpointed)
    for name, value in plain_buffers.items():
        torch.testing.assert_close(checkpointed_buffers[name], value, rtol=0, atol=0, msg=name)

    checkpointed.eval()
    checkpointed(left, right)  # autograd on, but eval mode: no checkpointing
    assert len(calls) == 5


# ------------------------------------------------------------------------ layer-level references
def test_matching_volume_matches_a_direct_loop():
    generator = torch.Generator().manual_seed(2)
    left_c, right_c = (torch.randn(2, 8, 3, 5, generator=generator) for _ in range(2))
    left_k, right_k = (torch.randn(2, 3, 3, 5, generator=generator) for _ in range(2))
    groups, disparities = 2, 7  # more disparities than columns: the extra ones stay 0
    volume = matching_volume(left_c, right_c, left_k, right_k, disparities, groups)
    assert volume.shape == (2, groups + 6, disparities, 3, 5)
    expected = torch.zeros_like(volume)
    for d, x in itertools.product(range(disparities), range(5)):
        if x - d < 0:
            continue
        for g in range(groups):
            channels = slice(4 * g, 4 * g + 4)
            expected[:, g, d, :, x] = (left_c[:, channels, :, x] * right_c[:, channels, :, x - d]).mean(1)
        expected[:, groups : groups + 3, d, :, x] = left_k[:, :, :, x]
        expected[:, groups + 3 :, d, :, x] = right_k[:, :, :, x - d]
    torch.testing.assert_close(volume, expected, rtol=1e-6, atol=1e-6)
    # built straight into a channels-last buffer: the same values, bit for bit
    last = matching_volume(left_c, right_c, left_k, right_k, disparities, groups, torch.channels_last_3d)
    assert last.is_contiguous(memory_format=torch.channels_last_3d) and not last.is_contiguous()
    assert torch.equal(last, volume)


@pytest.mark.parametrize("width", [9, 3])
def test_refinement_correlation_layout(width):
    """Non-negative offsets: the usual shifted correlation. Negative offset −k: the first
    n = min(k, W) columns hold left[x]·right[W−n+x] (the official layout)."""
    generator = torch.Generator().manual_seed(3)
    left, right = (torch.randn(1, 4, 2, width, generator=generator) for _ in range(2))
    radius = 4
    volume = refinement_correlation(left, right, radius)
    expected = torch.zeros(1, 2 * radius + 1, 2, width)
    for k, x in itertools.product(range(-radius, radius + 1), range(width)):
        if k >= 0 and x >= k:
            expected[:, radius + k, :, x] = (left[..., x] * right[..., x - k]).mean(1)
        elif k < 0 and x < min(-k, width):
            n = min(-k, width)
            expected[:, radius + k, :, x] = (left[..., x] * right[..., width - n + x]).mean(1)
    torch.testing.assert_close(volume, expected, rtol=1e-6, atol=1e-6)


def test_warp_matches_a_direct_bilinear_sampler():
    """Sampling position ((x−δ)·W/(W−1) − ½, y·H/(H−1) − ½), zero padding, and pixels whose in-image
    bilinear weight is below 0.999 set to 0."""
    generator = torch.Generator().manual_seed(4)
    batch, channels, height, width = 2, 3, 4, 7
    image = torch.randn(batch, channels, height, width, generator=generator, dtype=torch.float64)
    disparity = torch.rand(batch, 1, height, width, generator=generator, dtype=torch.float64) * 3
    warped = warp_to_left(image.float(), disparity.float())

    expected = torch.zeros_like(image)
    for b, y, x in itertools.product(range(batch), range(height), range(width)):
        sx = (x - float(disparity[b, 0, y, x])) * width / (width - 1) - 0.5
        sy = y * height / (height - 1) - 0.5
        x0, y0 = math.floor(sx), math.floor(sy)
        value, coverage = torch.zeros(channels, dtype=torch.float64), 0.0
        for xi, yi in itertools.product((x0, x0 + 1), (y0, y0 + 1)):
            weight = (1 - abs(sx - xi)) * (1 - abs(sy - yi))
            if 0 <= xi < width and 0 <= yi < height:
                value += weight * image[b, :, yi, xi]
                coverage += weight
        if coverage >= 0.999:
            expected[b, :, y, x] = value
    torch.testing.assert_close(warped, expected.float(), rtol=1e-5, atol=1e-5)
    assert (warped[:, :, 0] == 0).all()  # the top row's footprint is half outside the image


def test_refinement_input_written_channels_last_is_the_concatenation():
    """Without autograd the parts go straight into a channels-last map: bit-equal to the default-layout
    concatenation; with autograd the same values, and gradients still flow."""
    torch.manual_seed(6)
    left, right, embedding = torch.randn(2, 32, 9, 60), torch.randn(2, 32, 9, 60), torch.randn(2, 32, 9, 60)
    delta = torch.rand(2, 1, 9, 60) * 20
    plain = refinement_input(left, right, delta, embedding)
    with torch.no_grad():
        direct = refinement_input(left, right, delta, embedding, torch.channels_last)
    assert direct.is_contiguous(memory_format=torch.channels_last) and not direct.is_contiguous()
    assert torch.equal(direct, plain)
    embedding.requires_grad_(True)
    recorded = refinement_input(left, right, delta, embedding, torch.channels_last)
    assert recorded.is_contiguous(memory_format=torch.channels_last) and torch.equal(recorded, plain)
    recorded.sum().backward()
    assert torch.equal(embedding.grad, torch.ones_like(embedding))
