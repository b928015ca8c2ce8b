"""ELFNetLoss against the official Criterion's numbers stored in the reference fixtures, plus its
float32 / empty-mask / gradient guarantees and the documented metric semantics."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import pytest
import torch

from evidential_fusion.compose import BranchOutput, FusionOutput
from evidential_fusion.nig import NIG
from evidential_fusion_backbones.elfnet.objective import (
    OFFICIAL_WEIGHTS,
    PAPER_WEIGHTS,
    ELFNetLoss,
    ELFNetLossWeights,
    official_disparity_metrics,
    two_class_occlusion_iou,
)
from evidential_fusion_backbones.elfnet.stereo_losses import (
    low_res_smooth_l1,
    occlusion_binary_entropy,
    relative_response_loss,
    sample_grid,
    sampled_positions,
)

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
CASES = ("A", "B")
REG_VARIANTS = (("official", "losses"), ("official_pretrain", "losses_weight_reg_0.5"))
COUNT_KEYS = {"error_px", "total_px", "error_px_pcw", "total_px_pcw", "error_px_combine", "total_px_combine"}
STTR_EXTRA_KEYS = (
    "disp_pred_low_res",
    "occ_pred",
    "occ_pred_low_res",
    "gt_response",
    "gt_response_occ_left",
    "gt_response_occ_right",
)


@functools.cache
def load_case(case: str) -> dict:
    return torch.load(FIXTURES / f"case_{case}.pt", weights_only=True)


def composition_from_fixture(outputs: dict, transform=lambda t: t) -> FusionOutput:
    """A composition output (what ELFNet's forward returns), filled with the official forward's tensors."""

    def nig(suffix: str) -> NIG:
        names = (
            ("disp_pred", "la", "alpha", "beta")
            if suffix == ""
            else (f"disp{suffix}", f"la{suffix}", f"alpha{suffix}", f"beta{suffix}")
        )
        return NIG(*(transform(outputs[name]) for name in names))

    sttr = BranchOutput(nig=nig(""), extras={key: transform(outputs[key]) for key in STTR_EXTRA_KEYS})
    pcwnet = BranchOutput(nig=nig("_pcw"))
    return FusionOutput(fused=nig("_combine"), branches={"pcwnet": pcwnet, "sttr": sttr})


def run_loss(criterion: ELFNetLoss, case: str, transform=lambda t: t, **kwargs) -> dict:
    fx = load_case(case)
    inputs = fx["inputs"]
    output = composition_from_fixture(fx["outputs_eval"], transform)
    return criterion(output, inputs["disp"], inputs["occ_mask"], inputs["occ_mask_right"], **kwargs)


def relative_errors(result: dict, reference: dict) -> dict[str, float]:
    return {
        key: abs(float(result[key]) - ref) / max(abs(ref), 1e-12)
        for key, ref in reference.items()
        if key not in COUNT_KEYS
    }


# ----------------------------------------------------------------------------- parity with the fixtures


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize(("preset", "fixture_key"), REG_VARIANTS)
def test_every_official_term_matches_the_fixture(case: str, preset: str, fixture_key: str) -> None:
    fx = load_case(case)
    reference = fx[fixture_key]
    result = run_loss(
        ELFNetLoss.preset(preset),
        case,
        sampled_rows=fx["inputs"]["sampled_rows"],
        sampled_cols=fx["inputs"]["sampled_cols"],
    )
    assert set(reference) <= set(result), sorted(set(reference) - set(result))
    errors = relative_errors(result, reference)
    worst = max(errors, key=errors.get)
    assert errors[worst] <= 1e-5, (
        f"{worst}: {float(result[worst])} vs {reference[worst]} (rel {errors[worst]:.2e})"
    )
    for key in COUNT_KEYS:
        assert abs(float(result[key]) - reference[key]) <= 2, (key, float(result[key]), reference[key])


def test_default_sttr_grid_equals_the_official_sampled_positions() -> None:
    fx = load_case("B")
    explicit = run_loss(
        ELFNetLoss(),
        "B",
        sampled_rows=fx["inputs"]["sampled_rows"],
        sampled_cols=fx["inputs"]["sampled_cols"],
    )
    rebuilt = run_loss(ELFNetLoss(), "B")
    assert torch.equal(sampled_positions(264, 3, 1, torch.device("cpu")), fx["inputs"]["sampled_cols"])
    for key in ("rr", "l1_raw", "aggregated"):
        assert torch.equal(explicit[key], rebuilt[key])


def test_paper_preset_weights_the_terms_as_eq_11() -> None:
    reference = load_case("A")["losses_weight_reg_0.5"]
    result = run_loss(ELFNetLoss.preset("paper"), "A")
    expected = (
        reference["l1_pcw"] + 1.0 * reference["l1"] + 2.0 * reference["l1_combine"]
        + 1.0 * reference["rr"] + 1.0 * reference["occ_be"]
    )  # fmt: skip
    assert float(result["aggregated"]) == pytest.approx(expected, rel=1e-5)
    assert PAPER_WEIGHTS.l1_raw == 0.0


def test_official_weight_string_parses_to_the_defaults() -> None:
    spec = "rr:1.0, l1_raw:1.0, l1:1.0, occ_be:1.0, l1_pcw:1.0, l1_combine:2.0"
    assert ELFNetLossWeights.parse(spec) == OFFICIAL_WEIGHTS
    assert ELFNetLoss(weights={"l1_raw": 0.0}).weights == PAPER_WEIGHTS
    with pytest.raises(ValueError, match="unknown ELFNet loss term"):
        ELFNetLoss(weights={"l2": 1.0})
    with pytest.raises(ValueError, match="unknown ELFNet loss preset"):
        ELFNetLoss.preset("nope")


# ----------------------------------------------------------------------------- numerical guarantees


def test_gradients_are_finite_and_reach_every_supervised_input() -> None:
    leaves: dict[int, torch.Tensor] = {}

    def as_leaf(t: torch.Tensor) -> torch.Tensor:
        if not t.is_floating_point():
            return t
        leaf = t.detach().clone().requires_grad_(True)
        leaves[id(leaf)] = leaf
        return leaf

    fx = load_case("A")
    output = composition_from_fixture(fx["outputs_eval"], as_leaf)
    inputs = fx["inputs"]
    losses = ELFNetLoss()(output, inputs["disp"], inputs["occ_mask"], inputs["occ_mask_right"])
    losses["aggregated"].backward()
    supervised = [
        *output.fused.as_tuple(),
        *output.branches["sttr"].nig.as_tuple(),
        *output.branches["pcwnet"].nig.as_tuple(),
    ]
    supervised += [
        output.branches["sttr"].extras[k]
        for k in ("disp_pred_low_res", "occ_pred", "gt_response", "gt_response_occ_left")
    ]
    for tensor in supervised:
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all()
        assert tensor.grad.abs().sum() > 0


@pytest.mark.parametrize("fill", [0.0, 250.0])
def test_batch_without_valid_pixel_gives_zero_losses_and_zero_gradients(fill: float) -> None:
    fx = load_case("A")
    output = composition_from_fixture(
        fx["outputs_eval"], lambda t: t.detach().clone().requires_grad_(True) if t.is_floating_point() else t
    )
    disp = torch.full_like(fx["inputs"]["disp"], fill)
    losses = ELFNetLoss()(output, disp, fx["inputs"]["occ_mask"])
    for key in ("rr", "l1_raw", "l1", "l1_pcw", "l1_combine", "occ_be", "aggregated"):
        assert float(losses[key].detach()) == 0.0, key
    for key, value in losses.items():
        assert torch.isfinite(torch.as_tensor(value)).all(), key
    losses["aggregated"].backward()
    for tensor in [*output.fused.as_tuple(), output.branches["sttr"].extras["occ_pred"]]:
        assert tensor.grad is not None and torch.count_nonzero(tensor.grad) == 0


def test_bf16_inputs_give_float32_losses_close_to_the_float32_ones() -> None:
    reference = run_loss(ELFNetLoss(), "A")

    def to_bf16(t: torch.Tensor) -> torch.Tensor:
        return t.to(torch.bfloat16) if t.is_floating_point() else t

    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        result = run_loss(ELFNetLoss(), "A", to_bf16)
    for key in ("rr", "l1_raw", "l1", "l1_pcw", "l1_combine", "occ_be", "aggregated", "epe"):
        assert result[key].dtype == torch.float32, key
        # Only the inputs are rounded to bf16 (8 mantissa bits): the losses move by well under 2 %.
        assert float(result[key]) == pytest.approx(float(reference[key]), rel=2e-2), key


# ----------------------------------------------------------------------------- documented semantics


def test_batch_metrics_average_per_image_counts_but_sum_total_px() -> None:
    target = torch.tensor([[[10.0, 20.0, 30.0, 0.0]], [[40.0, 50.0, 60.0, 70.0]]])
    pred = torch.tensor([[[10.0, 25.0, 30.5, 99.0]], [[40.0, 30.0, 61.0, 80.0]]])
    valid = target > 0
    metrics = official_disparity_metrics(pred, target, valid, px_threshold=3, d1_threshold=3)
    # image 0: errors (0, 5, 0.5) -> 1 bad, epe 5.5/3, D1: 5 > 3 and 5/20 > 5 % -> 1/3
    # image 1: errors (0, 20, 1, 10) -> 2 bad, epe 31/4, D1 2/4
    assert float(metrics["error_px"]) == pytest.approx((1 + 2) / 2)
    assert int(metrics["total_px"]) == 7
    assert float(metrics["epe"]) == pytest.approx((5.5 / 3 + 31 / 4) / 2)
    assert float(metrics["D1"]) == pytest.approx((1 / 3 + 2 / 4) / 2)


def test_image_with_too_few_valid_pixels_is_left_out_of_the_batch_mean() -> None:
    target = torch.full((2, 4, 8), 50.0)
    target[0, :, :] = 250.0  # positive but beyond the valid range...
    target[0, 0, 0] = 50.0  # ...except one pixel: 1/32 valid < 10 % of the positive pixels
    pred = target + 4.0
    pred[1] = target[1]  # image 1 is perfect
    valid = (target > 0) & (target < 192)
    metrics = official_disparity_metrics(pred, target, valid)
    assert float(metrics["epe"]) == 0.0 and float(metrics["error_px"]) == 0.0
    assert int(metrics["total_px"]) == 33


def test_occlusion_iou_is_right_over_right_plus_twice_wrong() -> None:
    occ_mask = torch.tensor([[[True, True, False, False, False, False]]])
    valid = torch.tensor([[[False, False, True, True, True, False]]])
    # Per pixel: right, wrong, right, wrong, right, ignored (neither occluded nor valid).
    occ_pred = torch.tensor([[[0.9, 0.1, 0.2, 0.7, 0.3, 0.9]]])
    assert float(two_class_occlusion_iou(occ_pred, occ_mask, valid)) == pytest.approx(3 / (3 + 2 * 2))


def test_stereo_losses_match_closed_forms_and_ignore_masked_garbage() -> None:
    pred = torch.tensor([[[1.0, 3.5, math.inf]]], requires_grad=True)
    target = torch.tensor([[[1.5, 1.0, math.nan]]])
    valid = torch.tensor([[[True, True, False]]])
    loss = low_res_smooth_l1(pred, target, valid)
    assert float(loss.detach()) == pytest.approx((0.5 * 0.5**2 + (2.5 - 0.5)) / 2)
    loss.backward()
    assert torch.equal(pred.grad, torch.tensor([[[-0.25, 0.5, 0.0]]]))

    response = torch.tensor([[[0.5, 0.0, 0.25]]])
    occluded = [torch.tensor([0.1]), None, torch.empty(0)]
    rr = relative_response_loss(response, torch.tensor([[[True, False, True]]]), occluded)
    expected = -(math.log(0.5 + 1e-6) + math.log(0.25 + 1e-6) + math.log(0.1 + 1e-6)) / 3
    assert float(rr) == pytest.approx(expected, rel=1e-6)

    occ = torch.tensor([[[0.8, 0.3, 1.0]]])
    be = occlusion_binary_entropy(
        occ, torch.tensor([[[True, False, False]]]), torch.tensor([[[False, True, False]]])
    )
    assert float(be) == pytest.approx(-(math.log(0.8 + 1e-6) + math.log(0.7 + 1e-6)) / 2, rel=1e-6)
    nothing = torch.zeros(1, 1, 3, dtype=torch.bool)
    assert float(occlusion_binary_entropy(occ, nothing, nothing)) == 0.0
    assert float(relative_response_loss(response, nothing)) == 0.0


def test_sample_grid_picks_rows_and_columns_per_sample() -> None:
    full = torch.arange(2 * 5 * 7, dtype=torch.float32).reshape(2, 5, 7)
    rows = torch.tensor([[1, 4], [0, 3]])
    cols = torch.tensor([[1, 4], [2, 6]])
    picked = sample_grid(full, rows, cols)
    for b in range(2):
        assert torch.equal(picked[b], full[b][rows[b]][:, cols[b]])


def test_missing_sttr_training_outputs_are_reported_clearly() -> None:
    fx = load_case("A")
    output = composition_from_fixture(fx["outputs_eval"])
    output.branches["sttr"].extras["gt_response"] = None
    with pytest.raises(ValueError, match="gt_response"):
        ELFNetLoss()(output, fx["inputs"]["disp"], fx["inputs"]["occ_mask"])
    with pytest.raises(KeyError, match="transformer"):
        ELFNetLoss(local_branch="pcwnet", global_branch="transformer")(output, fx["inputs"]["disp"])
