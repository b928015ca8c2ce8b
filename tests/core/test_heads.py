"""NIG heads: activation domain and safety, the chunked cost-volume regression against the dense one."""

import pytest
import torch

from evidential_fusion import CostVolumeNIGHead, NIGActivation, NIGHead
from evidential_fusion.heads import dense_cost_volume_regression


def test_activation_domain_and_floor_at_extreme_logits():
    act = NIGActivation(min_evidence=1e-6)
    logits = torch.tensor([-1e4, -200.0, -50.0, 0.0, 50.0, 1e4])
    for dtype in (torch.float32, torch.bfloat16):
        gamma, alpha, beta = act(logits.to(dtype), logits.to(dtype), logits.to(dtype))
        assert gamma.dtype == torch.float32
        assert (gamma > 0).all() and (alpha > 1).all() and (beta > 0).all()
        assert torch.isfinite(gamma).all() and torch.isfinite(alpha).all() and torch.isfinite(beta).all()
    gamma, alpha, beta = act(logits, logits, logits)
    assert gamma[0].item() == pytest.approx(1e-6) and alpha[0].item() > 1


def test_activation_gradcheck():
    act = NIGActivation()
    x = torch.randn(3, 4, dtype=torch.float64, requires_grad=True) * 5
    assert torch.autograd.gradcheck(lambda t: act(t, t * 0.5, t - 1), (x,))


def test_nig_head_shapes_and_delta_modes():
    features = torch.randn(2, 8, 6, 7)
    head = NIGHead(8, hidden_channels=16, num_layers=2)
    nig = head(features)
    assert nig.shape == (2, 6, 7)
    nig.validate()
    external = NIGHead(8, num_layers=0, predict_delta=False)
    delta = torch.randn(2, 6, 7)
    out = external(features, delta)
    assert torch.equal(out.delta, delta)
    with pytest.raises(ValueError, match="needs the disparity"):
        external(features)
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        head(torch.randn(8, 6, 7))


@pytest.mark.parametrize(
    ("depth", "size", "out", "max_disp", "chunk"),
    [(12, (8, 10), (32, 40), 48, 1 << 23), (12, (8, 10), (32, 40), 48, 48 * 40 * 3), (48, (7, 9), (7, 9), 48, 500)],
)
@pytest.mark.parametrize("recording", [False, True], ids=["inference", "autograd"])
def test_cost_volume_head_equals_dense_reference(depth, size, out, max_disp, chunk, recording):
    """Both evaluations (GEMM form without autograd, einsum form while recording) equal the dense one."""
    torch.manual_seed(0)
    volume = torch.randn(2, 4, depth, *size, dtype=torch.float64) * 3
    head = CostVolumeNIGHead(max_disp=max_disp, chunk_elements=chunk)
    ours = head(volume.clone().requires_grad_(recording), output_size=out if out != size else None)
    assert ours.delta.requires_grad is recording
    reference = dense_cost_volume_regression(volume, max_disp, out)
    for a, b in zip(ours.as_tuple(), reference.as_tuple()):
        torch.testing.assert_close(a.detach(), b, rtol=1e-10, atol=1e-10)


def test_cost_volume_head_float32_and_gradcheck():
    torch.manual_seed(0)
    volume = torch.randn(1, 4, 3, 2, 3, dtype=torch.float64, requires_grad=True)
    head = CostVolumeNIGHead(max_disp=6, chunk_elements=6 * 5 * 2)  # 2 rows per chunk
    assert torch.autograd.gradcheck(lambda v: head(v, (4, 5)).as_tuple(), (volume,), fast_mode=True)
    out32 = head(volume.detach().float() * 100, (4, 5))
    assert all(torch.isfinite(f).all() for f in out32.as_tuple())


def test_cost_volume_head_rejects_bad_volume():
    with pytest.raises(ValueError, match="4-channel"):
        CostVolumeNIGHead(max_disp=8)(torch.zeros(1, 3, 4, 4, 4))


def test_cost_volume_head_takes_its_range_from_the_network():
    with pytest.raises(TypeError, match="max_disp"):
        CostVolumeNIGHead()  # the core assumes no network's range
