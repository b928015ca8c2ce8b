"""Convolution units of the PSMNet family (PSMNet, PCWNet, the timm GwcNet), laid out for checkpoints.

Naming scheme (what makes the official PSMNet and ELFNet weights load without renaming):

* a "conv-BN" unit is ``Sequential(conv, bn)`` (:class:`ConvBN`), so its keys end in ``.0.weight`` and
  ``.1.*``;
* an activation after a unit takes the next index of the enclosing ``Sequential`` (it has no
  parameters, so the following unit sits at index 2, 4, ...);
* every convolution is bias-free and keeps the spatial size at stride 1 ("same" padding, dilation
  aware).

BatchNorm keeps PyTorch's defaults (eps 1e-5, momentum 0.1); in eval mode it uses its running
statistics, so every sample of a batch gets its batch-of-one result.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import native

ActivationFactory = Callable[[], nn.Module]

# Above it x·tanh(softplus(x)) equals x in float32; below the floor exp(x) would be subnormal, and
# subnormals run the CPU's slow microcode path in every later operation.
_MISH_LINEAR_ABOVE = 20.0
_MISH_EXP_FLOOR = -80.0


# In place, the inference Mish works through the tensor in blocks of this many elements (1 MiB of
# float32), so that its passes run in cache and it needs no tensor-sized buffer.
_MISH_BLOCK = 1 << 18


def _mish_ratio_(x: Tensor, out: Tensor) -> Tensor:
    """``out`` ← 1 + 2/n with n = eˣ(eˣ+2), the divisor that turns x into mish(x)."""
    torch.clamp(x, _MISH_EXP_FLOOR, _MISH_LINEAR_ABOVE, out=out).exp_()
    return out.addcmul_(out, out, value=0.5).reciprocal_().add_(1.0)  # n/2 = eˣ + e²ˣ/2, then 1 + 2/n


def _inference_form(x: Tensor) -> bool:
    return x.dtype in (torch.float32, torch.float64) and not (x.requires_grad and torch.is_grad_enabled())


def mish(x: Tensor) -> Tensor:
    """Mish, x·tanh(softplus(x)) (Misra 2019), elementwise; same shape and dtype as ``x``.

    When no gradient is needed and ``x`` is float32 or float64, it is computed as x / (1 + 2/n) with
    n = eˣ(eˣ+2) (the same function: tanh(log(1+eˣ)) = ((1+eˣ)² − 1)/((1+eˣ)² + 1) = n/(n+2)): one
    exponential instead of ``torch.nn.functional.mish``'s exp, log1p and tanh, in place in the one
    output buffer. It is as close to the float64 Mish as torch's (relative error about 2e-7) and never
    produces a subnormal (|mish(x)| for x < −80 is at most 1.5e-33 either way). For float32 CPU tensors
    the same formula runs as one fused pass (:mod:`evidential_fusion_backbones.common.native`) when that is available.
    Under autograd, or in half precision, it is ``torch.nn.functional.mish`` itself.

    Example:
        >>> x = torch.linspace(-100, 100, 2001)
        >>> bool(torch.allclose(mish(x), torch.nn.functional.mish(x), rtol=1e-6, atol=1e-30))
        True
    """
    if not _inference_form(x):
        return F.mish(x)
    if x.dtype == torch.float32 and native.available():
        out = x.clone()
        if native.mish_(out):
            return out
    out = _mish_ratio_(x, torch.empty_like(x))
    return torch.div(x, out, out=out)


def mish_(x: Tensor) -> Tensor:
    """:func:`mish` in place on ``x`` (returns ``x``). In its inference form it is the fused kernel for
    float32 CPU tensors, and otherwise runs block by block through ``x``'s memory (one small buffer,
    cache-resident passes); in half precision it is ``torch.nn.functional.mish`` written back into ``x``.
    Under autograd it leaves ``x`` alone and returns ``torch.nn.functional.mish(x)``: the gradient needs
    the input.

    Example:
        >>> x = torch.linspace(-100, 100, 2001)
        >>> expected = torch.nn.functional.mish(x)
        >>> bool(torch.allclose(mish_(x), expected, rtol=1e-6, atol=1e-30))
        True
    """
    if x.requires_grad and torch.is_grad_enabled():
        return F.mish(x)
    if native.mish_(x):  # float32 on the CPU: the same formula in one fused pass
        return x
    flat = native.dense_flat(x) if _inference_form(x) else None
    if flat is None:
        return x.copy_(F.mish(x))
    buffer = torch.empty(min(_MISH_BLOCK, flat.numel()), dtype=x.dtype, device=x.device)
    for start in range(0, flat.numel(), _MISH_BLOCK):
        part = flat[start:start + _MISH_BLOCK]
        part.div_(_mish_ratio_(part, buffer[: part.numel()]))
    return x


class Mish(nn.Module):
    """:func:`mish` as a module (no parameters; a drop-in for ``nn.Mish`` in checkpoint layouts).

    Args:
        inplace: overwrite the input with the result (:func:`mish_`; not under autograd, where the
            gradient needs the input); the activations after convolution units here do, since nothing
            else reads their input.

    Shape: any; the output has the shape of the input.
    """

    def __init__(self, inplace: bool = False) -> None:
        super().__init__()
        self.inplace = inplace

    def forward(self, x: Tensor) -> Tensor:
        return mish_(x) if self.inplace else mish(x)

    def extra_repr(self) -> str:
        return "inplace=True" if self.inplace else ""


def in_place_mish() -> Mish:
    """The activation constructor of PCWNet's convolution units: ``Mish(inplace=True)``."""
    return Mish(inplace=True)


ACTIVATIONS: dict[str, ActivationFactory] = {"mish": in_place_mish, "relu": nn.ReLU}


def activation_factory(name: str) -> ActivationFactory:
    """``"mish"`` (PCWNet's own) or ``"relu"`` (the PSMNet/GwcNet trunk) → a module constructor."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(ACTIVATIONS)}") from None


def same_padding(kernel_size: int, dilation: int = 1) -> int:
    """Padding that keeps the size of an odd ``kernel_size`` convolution at stride 1."""
    return dilation * (kernel_size // 2)


def with_activation(
    *blocks: nn.Module, activate_last: bool = True, activation: ActivationFactory = in_place_mish
) -> nn.Sequential:
    """``Sequential(block, act, block, act, ...)``: an activation (Mish unless ``activation`` says
    otherwise) after every block (but the last when ``activate_last=False``). Blocks then sit at the
    even indices 0, 2, 4, ..."""
    modules: list[nn.Module] = []
    for index, block in enumerate(blocks):
        modules.append(block)
        if activate_last or index < len(blocks) - 1:
            modules.append(activation())
    return nn.Sequential(*modules)


class ConvBN(nn.Sequential):
    """``Sequential(conv, BatchNorm)`` (keys ``.0.*`` and ``.1.*``) that can fold the BatchNorm into the
    convolution in eval mode.

    With running statistics the BatchNorm is the per-channel affine map y·s + t (s = γ/√(var+ε),
    t = β − mean·s), so conv-then-BN equals one convolution with weights W·s and bias t: one pass over
    the output instead of two. The folded weights are recomputed on every eval call (O(parameters),
    negligible next to the convolution), so they can never be stale. Training mode runs the two layers
    as they are (batch statistics, running-statistic updates), and so does eval mode with ``fold``
    False (PSMNet's published arithmetic, or a frozen part of a model in training).

    Shapes: those of ``conv``: (B, C_in, *S) → (B, C_out, *S') for 2-D and 3-D (transposed) convs.
    """

    def __init__(self, conv: nn.Module, norm: nn.Module, fold: bool = True) -> None:
        super().__init__(conv, norm)
        self.fold = bool(fold)

    def forward(self, x: Tensor) -> Tensor:
        conv, norm = self[0], self[1]
        if self.training or not self.fold or not norm.track_running_stats or norm.running_var is None:
            return norm(conv(x))
        scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
        bias = norm.bias - norm.running_mean * scale
        if conv.bias is not None:
            bias = bias + conv.bias * scale
        if isinstance(conv, nn.ConvTranspose3d):  # weight (C_in, C_out, k, k, k)
            weight = conv.weight * scale.view(1, -1, 1, 1, 1)
            out = conv_transpose3d_inference(
                x, weight, bias, conv.stride, conv.padding, conv.output_padding, conv.groups, conv.dilation
            )
            # PyTorch's own transposed conv (small volumes) returns the default layout: restore the
            # input's, which the following oneDNN convolutions would otherwise reorder to every time
            return out.contiguous(memory_format=torch.channels_last_3d) if _channels_last_3d(x) else out
        weight = conv.weight * scale.view(-1, *([1] * (conv.weight.dim() - 1)))
        if isinstance(conv, nn.Conv2d):
            return F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)
        return conv3d_inference(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)


def _channels_last_3d(x: Tensor) -> bool:
    return x.dim() == 5 and x.is_contiguous(memory_format=torch.channels_last_3d) and not x.is_contiguous()


def conv3d_inference(x: Tensor, weight: Tensor, bias: Tensor | None, stride: tuple[int, ...],
                     padding: tuple[int, ...], dilation: tuple[int, ...], groups: int) -> Tensor:
    """``F.conv3d`` that keeps a channels-last-3d float32 CPU inference in oneDNN.

    For small volumes (batch 1, fewer than 20480 elements in N·C·D·H) PyTorch picks its unfold-and-matmul
    convolution, which is about twice as slow there and returns the default layout, so every later
    convolution would reorder its input. Shapes: (B, C_in, D, H, W) → (B, C_out, D', H', W').
    """
    if _channels_last_3d(x) and x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_grad_enabled():
        return torch.mkldnn_convolution(x, weight, bias, padding, stride, dilation, groups)
    return F.conv3d(x, weight, bias, stride, padding, dilation, groups)


def cat_channels(parts: Sequence[Tensor], layout: torch.memory_format) -> Tensor:
    """``torch.cat(parts, dim=1)`` written in ``layout``: without autograd straight into a tensor of that
    layout (no default-layout concatenation and copy beside it; cat alone would also pick the default
    layout when a one-channel part makes the inputs' layouts ambiguous), with autograd as cat then a
    layout copy (``cat(out=...)`` records no gradient). (B, C_k, *S) parts → (B, ΣC_k, *S).

    Example:
        >>> parts = [torch.randn(1, 1, 4, 5), torch.randn(1, 3, 4, 5)]
        >>> joined = cat_channels(parts, torch.channels_last)
        >>> joined.is_contiguous(memory_format=torch.channels_last), torch.equal(joined, torch.cat(parts, 1))
        (True, True)
    """
    if layout == torch.contiguous_format:
        return torch.cat(parts, dim=1)
    if torch.is_grad_enabled() or torch.compiler.is_compiling():  # dynamo takes no strided ``out=``; inductor
        return torch.cat(parts, dim=1).contiguous(memory_format=layout)  # plans the buffers itself
    first = parts[0]
    shape = (first.shape[0], sum(part.shape[1] for part in parts), *first.shape[2:])
    out = torch.empty(shape, dtype=first.dtype, device=first.device, memory_format=layout)
    return torch.cat(parts, dim=1, out=out)


# PyTorch 2.13 runs a batch-1 3-D (transposed) convolution whose N·C·D·H is at most this in its own
# unfold-based kernel rather than in oneDNN (see conv3d_inference)
SMALL_VOLUME_ELEMENTS = 20480


def conv_transpose3d_inference(x: Tensor, weight: Tensor, bias: Tensor | None, stride: tuple[int, ...],
                               padding: tuple[int, ...], output_padding: tuple[int, ...], groups: int,
                               dilation: tuple[int, ...]) -> Tensor:
    """``F.conv_transpose3d`` that sends a small float32 CPU inference volume to oneDNN.

    PyTorch's unfold-based kernel, which it picks for small batch-1 volumes, is slower there than
    oneDNN; an input in oneDNN's own layout makes PyTorch take oneDNN (the result comes back in the
    default layout). Larger volumes already go to oneDNN in their own layout, where that detour would
    cost more than it saves. Shapes: (B, C_in, D, H, W) → (B, C_out, D', H', W').
    """
    small = x.shape[0] == 1 and x.shape[1] * x.shape[2] * x.shape[3] <= SMALL_VOLUME_ELEMENTS
    if small and x.device.type == "cpu" and x.dtype == weight.dtype == torch.float32 and not torch.is_grad_enabled():
        return F.conv_transpose3d(x.to_mkldnn(), weight, bias, stride, padding, output_padding, groups,
                                  dilation).to_dense()
    return F.conv_transpose3d(x, weight, bias, stride, padding, output_padding, groups, dilation)


def conv_bn_2d(
    in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, dilation: int = 1, fold: bool = True
) -> ConvBN:
    """``ConvBN(Conv2d (no bias), BatchNorm2d)``: (B, C_in, H, W) → (B, C_out, H/stride, W/stride)."""
    conv = nn.Conv2d(
        in_channels,
        out_channels,
        kernel_size,
        stride=stride,
        padding=same_padding(kernel_size, dilation),
        dilation=dilation,
        bias=False,
    )
    return ConvBN(conv, nn.BatchNorm2d(out_channels), fold)


def conv_bn_3d(
    in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, fold: bool = True
) -> ConvBN:
    """``ConvBN(Conv3d (no bias), BatchNorm3d)``: (B, C_in, D, H, W) → (B, C_out, D/s, H/s, W/s)."""
    conv = nn.Conv3d(in_channels, out_channels, kernel_size, stride=stride, padding=same_padding(kernel_size),
                     bias=False)
    return ConvBN(conv, nn.BatchNorm3d(out_channels), fold)


def upconv_bn_3d(in_channels: int, out_channels: int, fold: bool = True) -> ConvBN:
    """``ConvBN(ConvTranspose3d 3×3×3 stride 2, BatchNorm3d)``: doubles D, H and W exactly.

    (B, C_in, D, H, W) → (B, C_out, 2D, 2H, 2W).
    """
    deconv = nn.ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=False)
    return ConvBN(deconv, nn.BatchNorm3d(out_channels), fold)


def sum_into(fresh: Tensor, other: Tensor) -> Tensor:
    """``fresh + other``, written into ``fresh`` without autograd when nothing changes by it (same
    shape and result dtype): ``fresh`` must be a layer's new output that nothing else reads. In
    inference this saves a buffer and the page faults of a new one (a + b = b + a exactly). For tensors of
    one shape the result dtype is ``promote_types`` of theirs (``result_type``, which differs only for
    0-dim against dimensioned operands, returns a dtype that ``torch.compile`` breaks its graph at)."""
    in_place = not (torch.is_grad_enabled() and (fresh.requires_grad or other.requires_grad))
    if in_place and fresh.shape == other.shape and torch.promote_types(fresh.dtype, other.dtype) == fresh.dtype:
        return fresh.add_(other)
    return fresh + other


def residual_unit(x: Tensor, body: Callable[[Tensor], Tensor], shortcut: nn.Module | None,
                  after: Callable[[Tensor], Tensor] | None = None) -> Tensor:
    """``after(body(x) + shortcut(x))``: the residual unit of every ResNet-style basic block here, whatever
    its layers are called (the identity shortcut when ``shortcut`` is None, nothing after the sum when
    ``after`` is None). Shapes: those of ``body``'s output."""
    out = sum_into(body(x), x if shortcut is None else shortcut(x))
    return out if after is None else after(out)


class BasicBlock(nn.Module):
    """Residual block of PSMNet and PCWNet: ``conv2(conv1(x)) + shortcut(x)``, no activation after the sum.

    ``conv1`` is a 3×3 conv-BN (stride ``stride``) followed by ``activation`` (keys ``conv1.0.{0,1}``),
    ``conv2`` a 3×3 conv-BN (``conv2.{0,1}``). The shortcut is the identity, or a 1×1 conv-BN
    (``downsample.{0,1}``) when the stride or width changes.

    Shapes: (B, C_in, H, W) → (B, C_out, H/stride, W/stride).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        dilation: int = 1,
        activation: ActivationFactory = in_place_mish,
        fold: bool = True,
    ) -> None:
        super().__init__()
        self.conv1 = with_activation(
            conv_bn_2d(in_channels, out_channels, 3, stride, dilation, fold), activation=activation
        )
        self.conv2 = conv_bn_2d(out_channels, out_channels, 3, 1, dilation, fold)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = conv_bn_2d(in_channels, out_channels, 1, stride, fold=fold)

    def forward(self, x: Tensor) -> Tensor:
        return residual_unit(x, lambda inp: self.conv2(self.conv1(inp)), self.downsample)


def residual_stage(
    in_channels: int,
    out_channels: int,
    num_blocks: int,
    stride: int = 1,
    dilation: int = 1,
    activation: ActivationFactory = in_place_mish,
    fold: bool = True,
) -> nn.Sequential:
    """``num_blocks`` :class:`BasicBlock` in a row; only the first one strides and changes the width.

    Shapes: (B, C_in, H, W) → (B, C_out, H/stride, W/stride).
    """
    blocks = [BasicBlock(in_channels, out_channels, stride, dilation, activation, fold)]
    blocks += [BasicBlock(out_channels, out_channels, 1, dilation, activation, fold) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)
