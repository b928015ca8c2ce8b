"""STTR evidential branch: official parity on the fixtures, batch invariance, layer-level references."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from parity import assert_matches, load_fixture, reference_outputs
from torch import nn

import evidential_fusion_backbones.sttr.attention as sttr_attention
import evidential_fusion_backbones.sttr.model as sttr_model
import evidential_fusion_backbones.sttr.transformer as sttr_transformer
from evidential_fusion import BranchOutput, StereoInputError, create_backbone
from evidential_fusion_backbones.elfnet.reference_weights import load_manifest, reference_tensor
from evidential_fusion_backbones.sttr import STTRBranch, build_sttr
from evidential_fusion_backbones.sttr.attention import RelativeMultiheadAttention, relative_position_bias, skew_to_pairs
from evidential_fusion_backbones.sttr.backbone import MIN_INPUT_SIZE
from evidential_fusion_backbones.sttr.layers import PairBatchNorm2d, SubpixelConvTranspose2d, WeightNormConv2d
from evidential_fusion_backbones.sttr.optimal_transport import optimal_transport
from evidential_fusion_backbones.sttr.position_encoding import relative_sine_table
from evidential_fusion_backbones.sttr.regression import low_res_disparity

STTR_KEYS = ("disp_pred", "occ_pred", "disp_pred_low_res", "occ_pred_low_res", "la", "alpha", "beta")
GT_KEYS = ("gt_response", "gt_response_occ_left", "gt_response_occ_right")
SMALL = {  # a cheap configuration for wiring tests
    "hidden_dim": 16,
    "num_heads": 2,
    "num_attn_layers": 2,
    "cal_num_blocks": 1,
    "cal_feat_dim": 4,
    "cal_expansion_ratio": 2,
    "uncertainty_dim": 8,
}


def sttr_reference_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """The ``sttr.*`` part of the reference weights, prefix removed."""
    return {
        key.removeprefix("sttr."): reference_tensor(seed, key, shape, dtype)
        for key, shape, dtype in load_manifest()
        if key.startswith("sttr.")
    }


@pytest.fixture(scope="module")
def sttr() -> STTRBranch:
    model = STTRBranch().eval()
    model.load_state_dict(sttr_reference_state_dict(0), strict=True)
    return model


def official_view(output: BranchOutput) -> dict[str, torch.Tensor]:
    """The branch output under the official key names."""
    nig = output.nig
    return {**output.extras, "disp_pred": nig.delta, "la": nig.gamma, "alpha": nig.alpha, "beta": nig.beta}


def targets(inputs: dict) -> dict[str, torch.Tensor]:
    return {k: inputs[k] for k in ("disp", "occ_mask", "occ_mask_right")}


def _official_attention(intermediates: dict) -> dict[str, torch.Tensor]:
    return {
        "attn_raw": intermediates["sttr"]["transformer_attn_raw"],
        "attn_ot": intermediates["sttr"]["regression_head_attn_ot"],
    }


def test_state_dict_is_the_official_sttr_layout():
    manifest = [(k.removeprefix("sttr."), s, d) for k, s, d in load_manifest() if k.startswith("sttr.")]
    ours = [(k, tuple(v.shape), str(v.dtype)) for k, v in STTRBranch().state_dict().items()]
    assert ours == [(k, s, d if d.startswith("torch.") else f"torch.{d}") for k, s, d in manifest]


@pytest.mark.parametrize("case", ["A", "B"])
@pytest.mark.usefixtures("kernel_mode")  # on the fused C kernels and on their PyTorch forms
def test_official_parity_with_and_without_ground_truth(sttr, case):
    fixture, intermediates = load_fixture(case), load_fixture(case, intermediates=True)
    inputs = fixture["inputs"]
    with torch.no_grad():
        with_gt = official_view(sttr(inputs["left"], inputs["right"], **targets(inputs)))
        without_gt = official_view(sttr(inputs["left"], inputs["right"]))
    assert_matches(with_gt, reference_outputs(fixture, with_gt=True), STTR_KEYS + GT_KEYS)
    assert_matches(without_gt, reference_outputs(fixture, with_gt=False), STTR_KEYS)
    assert not any(key in without_gt for key in GT_KEYS)
    assert_matches(with_gt, _official_attention(intermediates), ("attn_raw", "attn_ot"))
    # the ground-truth occlusion mask changes the low-res regression, as in the official model
    assert not torch.equal(with_gt["disp_pred_low_res"], without_gt["disp_pred_low_res"])


@pytest.mark.slow  # 7 s: STTR on a batch and on each sample
def test_each_sample_of_a_batch_gets_its_batch_of_one_result(sttr):
    """Case A next to a different crop (rows 205:333, cols 103:359 of the scene, from case B's inputs)."""
    fixture_a = load_fixture("A")
    official_a = {**reference_outputs(fixture_a, with_gt=True), **_official_attention(load_fixture("A", True))}
    a, b = fixture_a["inputs"], load_fixture("B")["inputs"]
    height, width = a["left"].shape[-2:]
    names = ("left", "right", "disp", "occ_mask", "occ_mask_right")
    crop = {k: b[k][..., 5 : 5 + height, 3 : 3 + width] for k in names}
    batch = {k: torch.cat([a[k], crop[k]]) for k in crop}
    with torch.no_grad():
        together = official_view(sttr(batch["left"], batch["right"], **targets(batch)))
        crop_alone = official_view(sttr(crop["left"], crop["right"], **targets(crop)))
    keys = (*STTR_KEYS, "gt_response", "attn_raw", "attn_ot")
    for index, single in enumerate((official_a, crop_alone)):
        assert_matches({k: together[k][index] for k in keys}, {k: single[k][0] for k in keys}, keys)
    # masked responses are concatenated in sample order
    occ_keys = ("gt_response_occ_left", "gt_response_occ_right")
    assert_matches(together, {k: torch.cat([official_a[k], crop_alone[k]]) for k in occ_keys}, occ_keys)
    assert (together["disp_pred"][0] - together["disp_pred"][1]).abs().mean() > 1.0  # the samples do differ


def test_minimum_input_size_is_the_spp_pool():
    model = STTRBranch(**SMALL).eval()
    with torch.no_grad():
        smallest = torch.randn(2, 3, MIN_INPUT_SIZE, MIN_INPUT_SIZE)
        out = model(smallest[:1], smallest[1:])
    assert out.nig.delta.shape == (1, MIN_INPUT_SIZE, MIN_INPUT_SIZE)
    for size in ((MIN_INPUT_SIZE - 1, 160), (160, MIN_INPUT_SIZE - 1)):
        with pytest.raises(StereoInputError, match=rf"at least {MIN_INPUT_SIZE}x{MIN_INPUT_SIZE}.*[Pp]ad"):
            model(torch.randn(1, 3, *size), torch.randn(1, 3, *size))
    # below the minimum the architecture itself cannot run: the 16x16 pool no longer fits
    with pytest.raises(RuntimeError):
        model.backbone(torch.randn(2, 3, MIN_INPUT_SIZE - 1, MIN_INPUT_SIZE))


def test_invalid_inputs_are_rejected():
    model = STTRBranch(**SMALL)
    image = torch.randn(1, 3, 128, 128)
    with pytest.raises(StereoInputError, match="differ in shape"):
        model(image, torch.randn(1, 3, 128, 136))
    with pytest.raises(StereoInputError, match="NaN"):
        model(image, image.clone().index_fill_(2, torch.tensor([3]), float("nan")))
    with pytest.raises(StereoInputError, match="disp must have shape"):
        model(image, image, disp=torch.zeros(1, 64, 128))


def test_registered_builder_and_unknown_kwargs():
    model = create_backbone("sttr", **SMALL).eval()
    assert isinstance(model, STTRBranch) and isinstance(build_sttr(**SMALL), STTRBranch)
    image = torch.randn(1, 3, 124, 130)
    with torch.no_grad():
        out = model(image, image.roll(2, -1), some_other_branch_input=torch.zeros(3))
    assert isinstance(out, BranchOutput)
    h, w = len(range(1, 124, 3)), len(range(1, 130, 3))  # every 3rd row/column from 1
    assert out.extras["attn_raw"].shape == (1, h, w, w) and out.extras["attn_ot"].shape == (1, h, w + 1, w + 1)
    assert set(out.extras) == {"occ_pred", "disp_pred_low_res", "occ_pred_low_res", "attn_raw", "attn_ot"}
    assert bool((out.nig.gamma > 0).all() and (out.nig.alpha > 1).all() and (out.nig.beta > 0).all())


def test_bf16_autocast_gives_finite_float32_outputs():
    torch.manual_seed(4)
    model = STTRBranch(**SMALL).eval()
    left = torch.randn(1, 3, 124, 128)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(left, left.roll(3, -1), disp=torch.full((1, 124, 128), 3.0))
    for name, value in {**dict(zip("δγαβ", out.nig.as_tuple())), **out.extras}.items():
        if name != "attn_raw":  # the raw logits keep the autocast dtype and hold −inf by design
            assert value.dtype == torch.float32, name
            assert torch.isfinite(value).all(), name
    assert not torch.isnan(out.extras["attn_raw"]).any()


def _train_step(model: STTRBranch, inputs: dict) -> dict[str, torch.Tensor]:
    model.zero_grad()
    out = model(**inputs)
    loss = (
        out.nig.delta.mean()
        + out.nig.gamma.mean()
        + out.nig.alpha.mean()
        + out.nig.beta.mean()
        + out.extras["occ_pred"].mean()
        + out.extras["gt_response"].mean()
        + out.extras["gt_response_occ_left"].sum()
    )
    loss.backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_training_backward_with_and_without_checkpointing(monkeypatch):
    torch.manual_seed(0)
    plain = STTRBranch(**SMALL, gradient_checkpointing=False).train()
    checkpointed = STTRBranch(**SMALL).train()  # on by default
    checkpointed.load_state_dict(plain.state_dict())
    left = torch.randn(1, 3, 122, 128)
    inputs = {
        "left": left,
        "right": left.roll(-4, -1),
        "disp": torch.full((1, 122, 128), 4.0),
        "occ_mask": torch.zeros(1, 122, 128, dtype=torch.bool).index_fill_(2, torch.arange(4), True),
        "occ_mask_right": torch.zeros(1, 122, 128, dtype=torch.bool),
    }
    grads = _train_step(plain, inputs)
    unused = {"transformer.norm.weight", "transformer.norm.bias"}  # kept for checkpoint compatibility only
    assert set(grads) == {n for n, _ in plain.named_parameters()} - unused
    assert all(torch.isfinite(g).all() for g in grads.values())
    calls = []
    original = torch.utils.checkpoint.checkpoint

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(sttr_model, "checkpoint", counting)
    monkeypatch.setattr(sttr_transformer, "checkpoint", counting)
    checkpointed_grads = _train_step(checkpointed, inputs)
    assert calls
    for name, grad in grads.items():
        torch.testing.assert_close(checkpointed_grads[name], grad, rtol=1e-4, atol=1e-6, msg=name)
    # never active in eval, even with autograd on
    calls.clear()
    checkpointed.eval()(left, left)
    assert not calls


# ----------------------------------------------------------------------------- layer-level references
def test_pair_batchnorm_uses_each_pairs_own_statistics():
    layer = PairBatchNorm2d(5)
    with torch.no_grad():
        layer.weight.uniform_(0.5, 2.0)
        layer.bias.normal_()
    left, right = torch.randn(3, 5, 4, 6) * 3 + 1, torch.randn(3, 5, 4, 6)
    out = layer(torch.cat([left, right]))
    for b in range(3):
        pair = torch.stack([left[b], right[b]])  # (2, C, H, W)
        mean = pair.mean(dim=(0, 2, 3), keepdim=True)
        var = pair.var(dim=(0, 2, 3), unbiased=False, keepdim=True)
        scale, shift = layer.weight.view(1, -1, 1, 1), layer.bias.view(1, -1, 1, 1)
        expected = (pair - mean) / torch.sqrt(var + 1e-5) * scale + shift
        torch.testing.assert_close(out[[b, 3 + b]], expected, rtol=1e-5, atol=1e-5)
    assert int(layer.num_batches_tracked) == 0
    double = PairBatchNorm2d(2).double()
    pairs = torch.randn(6, 2, 3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: double(x).square().sum(), (pairs,))


def test_weight_norm_conv_matches_torch_weight_norm():
    ours = WeightNormConv2d(4, 6)
    reference = torch.nn.utils.parametrizations.weight_norm(nn.Conv2d(4, 6, 3, padding=1), dim=0)
    with torch.no_grad():
        ours.weight_g.uniform_(0.5, 2.0)
        reference.parametrizations.weight.original0.copy_(ours.weight_g)
        reference.parametrizations.weight.original1.copy_(ours.weight_v)
        reference.bias.copy_(ours.bias.normal_())
    x = torch.randn(2, 4, 7, 9)
    torch.testing.assert_close(ours(x), reference(x))
    norms = ours.weight.flatten(1).norm(dim=1)
    torch.testing.assert_close(norms, ours.weight_g.flatten())


def test_subpixel_transposed_conv_matches_conv_transpose2d():
    torch.manual_seed(3)
    ours = SubpixelConvTranspose2d(5, 7)
    reference = nn.ConvTranspose2d(5, 7, kernel_size=3, stride=2)
    reference.load_state_dict(ours.state_dict())
    x = torch.randn(2, 5, 6, 9, requires_grad=True)
    out = ours(x)
    torch.testing.assert_close(out, reference(x))
    grads = torch.autograd.grad(out.square().sum(), (x, ours.weight, ours.bias))
    expected = torch.autograd.grad(reference(x).square().sum(), (x, reference.weight, reference.bias))
    for grad, want in zip(grads, expected):
        torch.testing.assert_close(grad, want, rtol=1e-4, atol=1e-5)


def test_skew_reads_the_relative_offset():
    width = 7
    by_offset = torch.randn(2, width, 2 * width - 1)
    i, j = torch.meshgrid(torch.arange(width), torch.arange(width), indexing="ij")
    expected = by_offset[:, i, width - 1 - i + j]
    assert torch.equal(skew_to_pairs(by_offset), expected)


def test_skew_of_a_band_reads_its_offsets():
    width, band = 9, 4  # rows r of the band use columns b−1−r+j of its W+b−1 offsets
    by_offset = torch.randn(3, band, width + band - 1)
    r, j = torch.meshgrid(torch.arange(band), torch.arange(width), indexing="ij")
    assert torch.equal(skew_to_pairs(by_offset, width), by_offset[:, r, band - 1 - r + j])


@pytest.mark.parametrize("width", [5, 37, 64])  # one band; four uneven bands (10, 10, 10, 7); four of 16
def test_relative_position_bias_matches_the_gathered_pairs(width):
    torch.manual_seed(3)
    heads, rows, dim = 2, 3, 4
    q, k = torch.randn(heads, rows, width, dim), torch.randn(heads, rows, width, dim)
    q_table, k_table = torch.randn(2 * width - 1, heads, dim), torch.randn(2 * width - 1, heads, dim)
    i, j = torch.meshgrid(torch.arange(width), torch.arange(width), indexing="ij")
    offset = width - 1 - i + j
    expected = (torch.einsum("hrid,ijhd->hrij", q, k_table[offset])
                + torch.einsum("hrjd,ijhd->hrij", k, q_table[offset]))
    torch.testing.assert_close(relative_position_bias(q, k, q_table, k_table), expected, rtol=1e-5, atol=1e-5)
    inputs = [t.clone().requires_grad_() for t in (q, k, q_table, k_table)]  # autograd: the whole products
    weights = torch.randn(heads, rows, width, width)
    grads = torch.autograd.grad((relative_position_bias(*inputs) * weights).sum(), inputs)
    dense = [t.clone().requires_grad_() for t in (q, k, q_table, k_table)]
    dense_bias = (torch.einsum("hrid,ijhd->hrij", dense[0], dense[3][offset])
                  + torch.einsum("hrjd,ijhd->hrij", dense[1], dense[2][offset]))
    for grad, want in zip(grads, torch.autograd.grad((dense_bias * weights).sum(), dense)):
        torch.testing.assert_close(grad, want, rtol=1e-4, atol=1e-4)


def _dense_relative_attention(attn: RelativeMultiheadAttention, query, key, table, causal):
    """Reference: the positional encoding gathered for every pair, projected, and summed per pair."""
    c, h, d = attn.embed_dim, attn.num_heads, attn.head_dim
    w = query.shape[1]
    i, j = torch.meshgrid(torch.arange(w), torch.arange(w), indexing="ij")
    pair_encoding = table[w - 1 - i + j]  # (W, W, C)
    weight, bias = attn.in_proj_weight, attn.in_proj_bias
    q = F.linear(query, weight[:c], bias[:c]) * d**-0.5
    k = F.linear(key, weight[c : 2 * c], bias[c : 2 * c])
    v = F.linear(key, weight[2 * c :], bias[2 * c :])
    q_rel = F.linear(pair_encoding, weight[:c], bias[:c]) * d**-0.5
    k_rel = F.linear(pair_encoding, weight[c : 2 * c], bias[c : 2 * c])
    split = lambda t: t.unflatten(-1, (h, d))  # noqa: E731
    q, k, v, q_rel, k_rel = map(split, (q, k, v, q_rel, k_rel))
    logits = (
        torch.einsum("rihc,rjhc->rhij", q, k)
        + torch.einsum("rihc,ijhc->rhij", q, k_rel)
        + torch.einsum("rjhc,ijhc->rhij", k, q_rel)
    )
    if causal:
        logits = logits + torch.full((w, w), float("-inf")).triu(1)
    out = torch.einsum("rhij,rjhc->rihc", logits.softmax(-1), v).flatten(2)
    return attn.out_proj(out), logits.sum(1)


@pytest.mark.parametrize(("cross", "causal"), [(False, False), (True, False), (True, True)])
@pytest.mark.parametrize("rows_per_chunk", [1, None])
def test_relative_attention_matches_dense_formula(cross, causal, rows_per_chunk, monkeypatch):
    if rows_per_chunk is not None:  # split the 3 rows into chunks of one row
        monkeypatch.setattr(sttr_attention, "CHUNK_ELEMENTS", 4 * 11 * 21 * rows_per_chunk)
    torch.manual_seed(1)
    attn = RelativeMultiheadAttention(32, 4)
    with torch.no_grad():
        attn.in_proj_bias.normal_()
    query, other = torch.randn(3, 11, 32), torch.randn(3, 11, 32)
    key = other if cross else query
    table = relative_sine_table(11, 2.5, 32)
    expected_out, expected_raw = _dense_relative_attention(attn, query, key, table, causal)
    out, raw = attn(query, other if cross else None, pos_table=table, causal=causal, need_raw=True)
    fast, no_raw = attn(query, other if cross else None, pos_table=table, causal=causal)
    torch.testing.assert_close(raw, expected_raw, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out, expected_out, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fast, expected_out, rtol=1e-5, atol=1e-5)
    assert no_raw is None
    # gradients flow through the positional bias too (fused path: into the attention mask)
    weights = torch.randn_like(expected_out)
    params = (attn.in_proj_weight, attn.in_proj_bias, query)
    query.requires_grad_(True)
    ours = torch.autograd.grad((attn(query, other if cross else None, table, causal)[0] * weights).sum(), params)
    dense_out, _ = _dense_relative_attention(attn, query, other if cross else query, table, causal)
    expected = torch.autograd.grad((dense_out * weights).sum(), params)
    for grad, want in zip(ours, expected):
        torch.testing.assert_close(grad, want, rtol=1e-4, atol=1e-5)


def test_position_table_rows_are_offsets():
    table = relative_sine_table(5, 3.0, 8)
    offsets = torch.arange(4, -5, -1, dtype=torch.float64) * 3.0
    periods = 10000.0 ** (2 * (torch.arange(8) // 2) / 8).double()
    angles = offsets[:, None] / periods
    expected = torch.where(torch.arange(8) % 2 == 0, angles.sin(), angles.cos())
    torch.testing.assert_close(table.double(), expected, rtol=0, atol=1e-6)


def test_optimal_transport_meets_its_marginals():
    torch.manual_seed(2)
    width = 6
    scores = torch.randn(2, 3, width, width).masked_fill(torch.ones(width, width, dtype=torch.bool).triu(1), -math.inf)
    plan = optimal_transport(scores, torch.tensor(0.3), iterations=200)
    assert plan.shape == (2, 3, width + 1, width + 1)
    torch.testing.assert_close(plan[..., :-1, :].sum(-1), torch.ones(2, 3, width))  # each left pixel: mass 1
    torch.testing.assert_close(plan[..., -1, :].sum(-1), torch.full((2, 3), float(width)))
    torch.testing.assert_close(plan[..., :-1].sum(-2), torch.ones(2, 3, width), rtol=1e-4, atol=1e-4)
    assert torch.equal(plan[..., :-1, :-1].triu(1), torch.zeros(2, 3, width, width))


def test_low_res_disparity_window_and_occlusion():
    width = 6
    plan = torch.zeros(1, 1, width, width)
    plan[0, 0, 4, 1:4] = torch.tensor([0.2, 0.5, 0.3])  # left pixel 4 matches around right pixel 2
    plan[0, 0, 0, 0] = 0.05  # weak match: degenerate unless the occlusion mask says otherwise
    disparity, mass = low_res_disparity(plan, None)
    assert disparity[0, 0, 4] == pytest.approx(0.2 * 3 + 0.5 * 2 + 0.3 * 1)
    assert mass[0, 0, 4, 0] == pytest.approx(1.0) and mass[0, 0, 0, 0] == 1.0
    occluded = torch.zeros(1, 1, width, dtype=torch.bool)
    occluded[0, 0, 4] = True
    disparity, mass = low_res_disparity(plan, occluded)
    assert mass[0, 0, 0, 0] == pytest.approx(0.05) and mass[0, 0, 4, 0] == 1.0


@pytest.mark.parametrize("pairs", [1, 3])
def test_in_place_pair_batch_norm_is_the_batch_norm_bit_for_bit(pairs):
    """Bit for bit, not merely close: an ulp of difference flips STTR's disparity mode at a few pixels
    of the official fixtures (a recomposed x·s + t differed so, once oneDNN ran its AVX2 kernels)."""
    torch.manual_seed(4)
    reference, in_place = PairBatchNorm2d(6), PairBatchNorm2d(6, inplace=True)
    with torch.no_grad():
        reference.weight.normal_()
        reference.bias.normal_()
    in_place.load_state_dict(reference.state_dict())
    x = torch.randn(2 * pairs, 6, 19, 37) * 4 + 20  # an offset mean, where rounding differs most
    with torch.no_grad():
        expected = reference(x)
        overwritten = x.clone()
        assert in_place(overwritten) is overwritten
        cropped = x.clone()[..., 1:, 2:]  # not contiguous: normalised out of place, input untouched
        before = cropped.clone()
        assert torch.equal(in_place(cropped), reference(cropped))
        assert torch.equal(cropped, before)
    assert torch.equal(overwritten, expected)
    x.requires_grad_(True)  # under autograd the input is left alone (the gradient needs it)
    assert torch.equal(in_place(x), expected)
