"""EvidentialFusion: any registered branches fuse with ⊕; outputs, errors and state-dict layout."""

import pytest
import torch
from torch import nn

from evidential_fusion import (
    NIG,
    BranchOutput,
    EvidentialFusion,
    NIGHead,
    StereoInputError,
    moe_nig,
    register_backbone,
    unregister_backbone,
)


class ToyBranch(nn.Module):
    """Predicts a NIG from the concatenated pair with a 1×1 head (for wiring tests only)."""

    def __init__(self, scale: float = 1.0) -> None:
        super().__init__()
        self.head = NIGHead(6, num_layers=0)
        self.scale = scale
        self.seen_kwargs: dict = {}

    def forward(self, left, right, **kwargs):
        self.seen_kwargs = kwargs
        nig = self.head(torch.cat([left, right], 1) * self.scale)
        return BranchOutput(nig, {"features_mean": left.mean()})


@pytest.fixture
def toy_registered():
    register_backbone("toy_branch", lambda scale=1.0: ToyBranch(scale))
    yield
    unregister_backbone("toy_branch")


def test_fuses_branches_in_order_and_exposes_everything(toy_registered):
    torch.manual_seed(0)
    model = EvidentialFusion({"a": "toy_branch", "b": {"backbone": "toy_branch", "scale": 2.0}, "c": ToyBranch()})
    left, right = torch.randn(2, 3, 8, 9), torch.randn(2, 3, 8, 9)
    out = model(left, right, disp=torch.zeros(2, 8, 9))
    expected = moe_nig([out["a"].nig, out["b"].nig, out["c"].nig])
    for x, y in zip(out.fused.as_tuple(), expected.as_tuple()):
        assert torch.equal(x, y)
    assert torch.equal(out.aleatoric, out.fused.beta / (out.fused.alpha - 1))
    assert out.disparity.shape == (2, 8, 9)
    assert "disp" in model.branch("c").seen_kwargs
    assert set(k.split(".")[0] for k in model.state_dict()) == {"a", "b", "c"}


def test_rejects_bad_pairs_and_names():
    model = EvidentialFusion({"only": ToyBranch()})
    with pytest.raises(StereoInputError, match="differ in shape"):
        model(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 9))
    with pytest.raises(StereoInputError, match="NaN/Inf"):
        model(torch.full((1, 3, 8, 8), float("nan")), torch.zeros(1, 3, 8, 8))
    with pytest.raises(StereoInputError, match=r"\(B, 3, H, W\)"):
        model(torch.zeros(3, 8, 8), torch.zeros(3, 8, 8))
    with pytest.raises(StereoInputError, match="floating point"):
        model(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), torch.zeros(1, 3, 8, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match="identifier"):
        EvidentialFusion({"fusion": ToyBranch()})


def test_inputs_below_the_minimum_are_padded_and_cropped_back():
    class SizeChecked(ToyBranch):
        min_input_size = (16, 32)

        def forward(self, left, right, **kwargs):
            assert left.shape[-2:] == (16, 32), "the branch must only see padded inputs"
            out = super().forward(left, right, **kwargs)
            out.extras["full"] = left[:, 0]
            return out

    torch.manual_seed(0)
    model = EvidentialFusion({"x": SizeChecked()})
    left, right = torch.randn(2, 3, 10, 20), torch.randn(2, 3, 10, 20)
    out = model(left, right, disp=torch.ones(2, 10, 20))
    assert out.fused.shape == (2, 10, 20) and out["x"].nig.shape == (2, 10, 20)
    assert out["x"].extras["full"].shape == (2, 10, 20)
    # Edge replication right/bottom; ground truth of the image size padded with zeros (invalid).
    seen = model.branch("x").seen_kwargs["disp"]
    assert seen.shape == (2, 16, 32) and seen[:, 10:].abs().sum() == 0 and seen[:, :10, :20].eq(1).all()
    expected = model.branch("x").head(torch.cat([torch.nn.functional.pad(t, (0, 12, 0, 6), mode="replicate")
                                                 for t in (left, right)], 1))
    torch.testing.assert_close(out.fused.delta, expected.delta[:, :10, :20])


def test_non_finite_branch_output_names_the_branch():
    from evidential_fusion.compose import NonFiniteOutputError

    broken = ToyBranch()
    with torch.no_grad():
        broken.head.out.weight[1] = float("nan")
    model = EvidentialFusion({"fine": ToyBranch(), "broken": broken})
    with pytest.raises(NonFiniteOutputError, match="branch 'broken' produced non-finite values"):
        model(torch.randn(1, 3, 8, 8), torch.randn(1, 3, 8, 8))


def test_branch_must_return_branch_output():
    class Bad(nn.Module):
        def forward(self, left, right, **kwargs):
            return NIG(left, left, left, left, validate_values=False)

    with pytest.raises(TypeError, match="must return BranchOutput"):
        EvidentialFusion({"bad": Bad()})(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4))


def test_pixel_values_are_checked_once_per_forward(monkeypatch):
    from evidential_fusion import validation

    nan_pair = torch.full((1, 3, 8, 8), float("nan")), torch.zeros(1, 3, 8, 8)
    with validation.pair_values_checked():
        validation.validate_stereo_pair(*nan_pair)  # the caller has checked: only shapes here
    with pytest.raises(StereoInputError, match="NaN/Inf"):
        validation.validate_stereo_pair(*nan_pair)

    class Checking(ToyBranch):
        def forward(self, left, right, **kwargs):
            validation.validate_stereo_pair(left, right)  # as PCWNet and STTR do
            return super().forward(left, right, **kwargs)

    passes = []
    real = torch.isfinite
    monkeypatch.setattr(validation.torch, "isfinite", lambda t: passes.append(t.shape) or real(t))
    EvidentialFusion({"a": Checking(), "b": Checking()})(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8))
    images = [shape for shape in passes if len(shape) == 4]  # the rest are the output checks (B, H, W)
    assert images == [(1, 3, 8, 8), (1, 3, 8, 8)]  # left and right, once, by the composition
