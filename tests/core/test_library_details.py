"""Library details of issue 28 (defect 17): MoNIG called with one NIG or with sources of shapes that do
not broadcast, a NaN ``tau``, a head with no input channels, and NaN targets without a mask."""

from __future__ import annotations

import math

import pytest
import torch

from evidential_fusion import NIG, EvidentialLoss, MoNIG, NIGHead
from evidential_fusion.fusion import moe_nig


def nig(*shape: int, delta: float = 1.0) -> NIG:
    return NIG(torch.full(shape, delta), torch.ones(shape), torch.full(shape, 2.0), torch.ones(shape))


def test_monig_of_a_single_nig_says_to_pass_a_list():
    with pytest.raises(TypeError, match=r"a list \(or other sequence\) of NIGs.*MoNIG\(\)\(\[nig_a, nig_b\]\)"):
        MoNIG()(nig(2, 3))


def test_monig_of_shapes_that_do_not_broadcast_names_them():
    with pytest.raises(ValueError, match=r"source 0 \(2, 3\).*source 1 \(4, 5\)"):
        moe_nig([nig(2, 3), nig(4, 5)])
    with pytest.raises(ValueError, match=r"mask of source 1 \(7,\)"):
        moe_nig([nig(2, 3), nig(2, 3)], masks=[None, torch.ones(7, dtype=torch.bool)])
    assert moe_nig([nig(2, 3), nig(1, 3)]).shape == (2, 3)  # broadcasting itself stays allowed


@pytest.mark.parametrize("tau", [math.nan, math.inf, -1.0])
def test_evidential_loss_refuses_a_tau_that_is_not_a_finite_non_negative_number(tau):
    with pytest.raises(ValueError, match="tau must be a finite number >= 0"):
        EvidentialLoss(tau=tau)


@pytest.mark.parametrize("kwargs", [{"in_channels": 0}, {"in_channels": 4, "hidden_channels": 0},
                                    {"in_channels": 4, "num_layers": -1}])
def test_nig_head_refuses_empty_layers(kwargs):
    with pytest.raises(ValueError, match="must be"):
        NIGHead(**kwargs)


def test_a_nan_target_without_a_mask_is_left_out_not_a_nan_loss():
    prediction = nig(1, 2, 2)
    target = torch.tensor([[[0.5, float("nan")], [float("inf"), 2.0]]])
    loss = EvidentialLoss()(prediction, target)
    finite = torch.isfinite(target)
    assert torch.isfinite(loss)
    assert torch.isclose(loss, EvidentialLoss()(prediction, target, valid_mask=finite))
    delta = prediction.delta.clone().requires_grad_()
    EvidentialLoss()(NIG(delta, *prediction.as_tuple()[1:]), target).backward()
    assert torch.isfinite(delta.grad).all() and (delta.grad[~finite] == 0).all()
