"""The inference paths that save memory compute what the plain ones do: banded convolutions, inputs
handed over in lists, in-place residual sums."""

import doctest
import weakref

import pytest
import torch
from torch import nn

from evidential_fusion_backbones.common import banded, memory
from evidential_fusion_backbones.common.banded import conv3x3_in_bands
from evidential_fusion_backbones.common.layers import residual_unit, sum_into
from evidential_fusion_backbones.common.memory import release_freed_heap
from evidential_fusion_backbones.pcwnet.aggregation import Hourglass
from evidential_fusion_backbones.pcwnet.refinement import RefinementNet
from evidential_fusion_backbones.sttr.layers import SubpixelConvTranspose2d, subpixel_rows
from evidential_fusion_backbones.sttr.tokenizer import DoubleConv, TransitionUp


def test_the_example_runs() -> None:
    result = doctest.testmod(banded)
    assert result.attempted >= 5 and result.failed == 0


@pytest.mark.parametrize("height", [1, 2, 33])
@pytest.mark.parametrize("rows", [1, 7, 32, 100, None])
def test_banded_convolution_of_concatenated_parts_is_the_full_one(height: int, rows: int) -> None:
    conv = nn.Conv2d(7, 5, 3, padding=1)
    parts = [torch.randn(2, 4, height, 11), torch.randn(2, 3, height, 11)]
    with torch.no_grad():
        expected = conv(torch.cat(parts, dim=1))
        banded = conv3x3_in_bands(parts, conv, rows=rows)
    torch.testing.assert_close(banded, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("rows", [1, 3, 16])
def test_banded_convolution_in_place_reads_each_row_before_overwriting_it(rows: int) -> None:
    conv = nn.Conv2d(6, 6, 3, padding=1, bias=False)
    x = torch.randn(1, 6, 20, 9)
    with torch.no_grad():
        expected = conv(x)
        out = conv3x3_in_bands([x], conv, out=x, rows=rows)
    assert out is x
    torch.testing.assert_close(x, expected, rtol=1e-6, atol=1e-6)


def test_banded_convolution_refuses_other_convolutions() -> None:
    with pytest.raises(ValueError, match="3×3 stride-1 padding-1"):
        conv3x3_in_bands([torch.randn(1, 2, 8, 8)], nn.Conv2d(2, 2, 3, padding=2, dilation=2))


def test_double_conv_given_its_parts_matches_the_concatenated_input_and_empties_the_list() -> None:
    block = DoubleConv(5, 8)
    images, upsampled = torch.randn(2, 3, 40, 24), torch.randn(2, 2, 40, 24)
    reference = block(torch.cat([upsampled, images], dim=1).requires_grad_())  # the autograd path
    parts = [upsampled, images]
    with torch.no_grad():
        out = block(parts)
    assert parts == []
    torch.testing.assert_close(out, reference.detach(), rtol=1e-5, atol=1e-5)


def test_refinement_net_frees_a_handed_over_input_and_computes_the_same() -> None:
    net = RefinementNet(in_channels=6, widths=(8, 8, 8, 4)).eval()
    x = torch.randn(1, 6, 24, 40)
    with torch.no_grad():
        expected = net(x.clone())
        handed = [x]
        out = net(handed)
    assert handed == []
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


def test_the_in_place_residual_sum_equals_the_plain_one_and_autograd_keeps_its_graph() -> None:
    conv, shortcut = nn.Conv2d(4, 6, 3, padding=1), nn.Conv2d(4, 6, 1)
    x = torch.randn(2, 4, 9, 9)
    with torch.no_grad():
        fast = residual_unit(x, conv, shortcut)
        assert torch.equal(fast, conv(x) + shortcut(x))
        assert torch.equal(residual_unit(fast, lambda t: t * 3.0, None), fast * 3.0 + fast)
    plain = residual_unit(x.requires_grad_(), conv, shortcut)
    assert torch.equal(plain.detach(), fast)
    (grad,) = torch.autograd.grad(plain.sum(), x)
    (expected,) = torch.autograd.grad((conv(x) + shortcut(x)).sum(), x)
    assert torch.equal(grad, expected)


def test_sum_into_writes_into_the_fresh_output_only_where_that_changes_nothing() -> None:
    fresh, other = torch.randn(2, 3, 4, 5, 6), torch.randn(2, 3, 4, 5, 6)
    expected = fresh + other
    with torch.no_grad():
        kept = fresh.clone()
        out = sum_into(kept, other)
        assert out.data_ptr() == kept.data_ptr() and torch.equal(out, expected)
        # a wider result dtype or a broadcast shape gets a new tensor and leaves the output alone
        narrow = fresh.to(torch.bfloat16)
        copy = narrow.clone()
        widened = sum_into(narrow, other)
        assert widened.dtype == torch.float32 and torch.equal(narrow, copy)
        torch.testing.assert_close(widened, narrow.float() + other, rtol=0, atol=0)
        broadcast = sum_into(fresh.clone(), other[:, :1])
        assert broadcast.shape == fresh.shape and torch.equal(broadcast, fresh + other[:, :1])
    # with autograd recording, a tensor that needs a gradient is never overwritten
    weight = torch.randn(6, requires_grad=True)
    summed = sum_into(fresh * weight, other)
    (grad,) = torch.autograd.grad(summed.sum(), weight)
    torch.testing.assert_close(grad, fresh.sum(dim=(0, 1, 2, 3)))


@pytest.mark.parametrize(("start", "stop"), [(0, 1), (0, 7), (3, 4), (4, 10), (5, 23), (20, 23), (0, 23)])
def test_subpixel_rows_are_those_of_the_whole_transposed_convolution(start: int, stop: int) -> None:
    up = SubpixelConvTranspose2d(3, 4)
    x = torch.randn(2, 3, 11, 6)
    with torch.no_grad():
        whole = up(x)
        torch.testing.assert_close(subpixel_rows(up, x, start, stop), whole[..., start:stop, :], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("scale", [2, 4])
def test_transition_up_row_source_gives_the_cropped_upsampled_rows(scale: int) -> None:
    up = TransitionUp(4, 5, scale=scale)
    x, skip = torch.randn(2, 4, 7, 9), torch.randn(2, 3, 7 * scale, 9 * scale)
    with torch.no_grad():
        expected = up(x, skip)[:, :5]
        rows = up.row_source(x, skip)
        for low, high in [(0, 3), (2, 9), (7 * scale - 4, 7 * scale)]:
            torch.testing.assert_close(rows(low, high), expected[:, :, low:high], rtol=1e-6, atol=1e-6)


def test_hourglass_frees_a_handed_over_volume_before_its_decoder_and_computes_the_same() -> None:
    block = Hourglass(4).eval()
    volume = torch.randn(1, 4, 8, 8, 8)
    with torch.no_grad():
        expected = block(volume.clone())
        alive = weakref.ref(volume)
        seen: list[bool] = []
        hook = block.conv6.register_forward_pre_hook(lambda module, args: seen.append(alive() is not None))
        handed_over = [volume]
        del volume
        out = block(handed_over)
        hook.remove()
    assert handed_over == [] and seen == [False] and alive() is None
    assert torch.equal(out, expected)


def test_heap_release_leaves_tensors_intact_and_skips_training() -> None:
    kept = torch.randn(1000)
    copy = kept.clone()
    with torch.no_grad():
        release_freed_heap(kept)
    release_freed_heap(kept.requires_grad_())  # with autograd recording: nothing to do
    assert torch.equal(kept.detach(), copy)


def test_heap_release_runs_only_for_cpu_inference_on_images_of_the_size_asked(monkeypatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(memory, "_malloc_trim", lambda: calls.append)
    image = torch.zeros(1, 3, 16, 32)
    with torch.no_grad():
        release_freed_heap(image, min_pixels=16 * 32)
        release_freed_heap(image, min_pixels=16 * 32 + 1)  # too small an image: no trim
    release_freed_heap(image)  # autograd recording: no trim
    assert calls == [0]


def test_double_conv_with_autograd_on_keeps_a_graph_even_for_inputs_without_gradients() -> None:
    block = DoubleConv(5, 8)
    x = torch.randn(2, 5, 12, 10)  # no gradient wanted for x, but the weights want one
    out = block(x)
    (grad,) = torch.autograd.grad(out.sum(), block.double_conv[0].weight)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
