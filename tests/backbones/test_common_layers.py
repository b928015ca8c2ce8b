"""The shared Mish: the inference formula against torch's Mish, and the autograd path unchanged."""

import doctest

import pytest
import torch
import torch.nn.functional as F

from evidential_fusion_backbones.common import layers
from evidential_fusion_backbones.common.layers import Mish, mish, mish_

SMALLEST_NORMAL = torch.finfo(torch.float32).tiny


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_inference_mish_matches_torch_across_the_range(dtype: torch.dtype) -> None:
    # Every regime: deep negative (exp underflows), the curved middle, the linear tail (x > 20).
    x = torch.cat([torch.linspace(-150, 150, 30001, dtype=dtype), torch.randn(10000, dtype=dtype) * 3])
    with torch.no_grad():
        ours, reference = mish(x), F.mish(x)
    tiny = 1e-30 if dtype == torch.float32 else 1e-300
    relative = ((ours - reference).abs() / reference.abs().clamp(min=tiny))[reference.abs() > 1e-30]
    assert relative.max() < 2e-6
    assert (ours - reference).abs().max() < 1e-5  # x ≈ 150: 2e-6 relative of 150 at most
    assert torch.equal(ours[x > 20], x[x > 20])


def test_inference_mish_never_returns_subnormals() -> None:
    x = torch.linspace(-110, -60, 5001)
    with torch.no_grad():
        out = mish(x)
    subnormal = (out != 0) & (out.abs() < SMALLEST_NORMAL)
    assert not subnormal.any()
    reference = F.mish(x)
    below = x < -80  # where torch's exp(x) is subnormal or zero: the two differ by a subnormal at most
    assert (out - reference)[below].abs().max() < 2e-33
    assert ((out - reference).abs() / reference.abs())[~below].max() < 2e-6


def test_inference_mish_leaves_its_input_and_follows_its_memory_format() -> None:
    x = torch.randn(2, 8, 5, 7).contiguous(memory_format=torch.channels_last) * 30
    before = x.clone()
    with torch.no_grad():
        out = Mish()(x)
    assert torch.equal(x, before)
    assert out.shape == x.shape and out.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(out, F.mish(x), rtol=2e-6, atol=1e-30)


def test_training_mish_is_torch_mish_with_its_gradient() -> None:
    x = (torch.randn(64, dtype=torch.float64) * 10).requires_grad_()
    out = mish(x)
    assert torch.equal(out, F.mish(x))
    (grad,) = torch.autograd.grad(out.sum(), x)
    (reference,) = torch.autograd.grad(F.mish(x).sum(), x)
    assert torch.equal(grad, reference)
    assert torch.autograd.gradcheck(mish, (x[:8].detach().requires_grad_(),))


def test_half_precision_mish_is_torch_mish() -> None:
    x = (torch.randn(256) * 20).to(torch.bfloat16)
    with torch.no_grad():
        assert torch.equal(mish(x), F.mish(x))


@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last_3d])
def test_in_place_mish_in_blocks_matches_torch(memory_format: torch.memory_format, monkeypatch) -> None:
    monkeypatch.setattr(layers, "_MISH_BLOCK", 1000)  # several blocks and a short last one
    x = (torch.randn(2, 3, 4, 5, 21) * 40).contiguous(memory_format=memory_format)
    expected = F.mish(x)
    with torch.no_grad():
        out = Mish(inplace=True)(x)
    assert out is x and x.is_contiguous(memory_format=memory_format)
    torch.testing.assert_close(x, expected, rtol=2e-6, atol=1e-30)


def test_in_place_mish_of_a_strided_view_and_under_autograd() -> None:
    base = torch.randn(6, 8) * 30
    view = base[:, ::2]  # not dense: written back through torch's Mish
    expected = F.mish(view)
    with torch.no_grad():
        assert mish_(view) is view
    assert torch.equal(view, expected)
    x = (torch.randn(16, dtype=torch.float64) * 5).requires_grad_()
    out = Mish(inplace=True)(x * 1.0)  # under autograd the input is kept for the gradient
    (grad,) = torch.autograd.grad(out.sum(), x)
    (reference,) = torch.autograd.grad(F.mish(x).sum(), x)
    assert torch.equal(grad, reference)


@pytest.mark.parametrize(("channels", "kernel", "stride"), [(192, 3, 1), (32, 3, 2), (128, 1, 1)])
def test_channels_last_3d_inference_conv_is_the_float64_conv_and_keeps_the_layout(channels, kernel, stride) -> None:
    x = torch.randn(1, channels, 12, 8, 16).contiguous(memory_format=torch.channels_last_3d)
    weight, bias = torch.randn(16, channels, kernel, kernel, kernel), torch.randn(16)
    args = ((stride,) * 3, (kernel // 2,) * 3, (1, 1, 1), 1)
    with torch.no_grad():
        out = layers.conv3d_inference(x, weight, bias, *args)
        default = layers.conv3d_inference(x.contiguous(), weight, bias, *args)  # PyTorch's own choice
    expected = F.conv3d(x.double(), weight.double(), bias.double(), *args)
    assert out.is_contiguous(memory_format=torch.channels_last_3d) and default.is_contiguous()
    torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-5 * expected.abs().max().item())
    torch.testing.assert_close(default.double(), expected, rtol=1e-5, atol=1e-5 * expected.abs().max().item())


def test_the_examples_run() -> None:
    result = doctest.testmod(layers)
    assert result.attempted >= 8 and result.failed == 0


@pytest.mark.parametrize(("batch", "channels", "size"), [(1, 16, (6, 4, 8)), (2, 16, (6, 4, 8)), (1, 8, (40, 70, 9))])
@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last_3d])
def test_transposed_3d_inference_conv_is_the_float64_conv(batch, channels, size, memory_format) -> None:
    """Small batch-1 volumes (through oneDNN's layout), batch 2 and a volume above the small-volume
    threshold (PyTorch's own choice), against the float64 transposed convolution."""
    torch.manual_seed(5)
    x = torch.randn(batch, channels, *size).contiguous(memory_format=memory_format)
    weight, bias = torch.randn(channels, 4, 3, 3, 3) * 0.1, torch.randn(4)
    with torch.no_grad():
        out = layers.conv_transpose3d_inference(x, weight, bias, (2, 2, 2), (1, 1, 1), (1, 1, 1), 1, (1, 1, 1))
    expected = F.conv_transpose3d(x.double(), weight.double(), bias.double(), 2, 1, 1)
    assert out.shape == expected.shape
    torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-5)


def test_folded_transposed_conv_bn_returns_the_layout_it_was_given() -> None:
    block = layers.upconv_bn_3d(8, 4).eval()
    torch.nn.init.uniform_(block[1].running_var, 0.5, 2.0)
    x = torch.randn(1, 8, 3, 4, 5)
    with torch.no_grad():
        plain = block(x)
        last = block(x.contiguous(memory_format=torch.channels_last_3d))
        reference = block[1](block[0](x))
    assert plain.is_contiguous() and last.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(last, plain, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(plain, reference, rtol=1e-5, atol=1e-5)
