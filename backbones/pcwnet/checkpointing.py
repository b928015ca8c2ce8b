"""Optional activation checkpointing that leaves BatchNorm running statistics untouched on recompute.

``torch.utils.checkpoint`` runs a segment's forward a second time during backward. In training mode a
BatchNorm layer would then update its running mean/var (and ``num_batches_tracked``) twice per step;
here the recomputation is wrapped so that those buffers are restored afterwards, making a checkpointed
step update them exactly like a plain one.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint


@contextlib.contextmanager
def batchnorm_buffers_preserved(modules: Sequence[nn.Module]) -> Iterator[None]:
    """Snapshot every BatchNorm buffer under ``modules`` and restore it on exit."""
    saved: list[tuple[torch.Tensor, torch.Tensor]] = []
    for module in modules:
        for layer in module.modules():
            if isinstance(layer, nn.modules.batchnorm._BatchNorm):
                for buffer in (layer.running_mean, layer.running_var, layer.num_batches_tracked):
                    if buffer is not None:
                        saved.append((buffer, buffer.detach().clone()))
    try:
        yield
    finally:
        with torch.no_grad():
            for buffer, value in saved:
                buffer.copy_(value)


def run_segment(
    function: Callable[..., Any], *inputs: Any, modules: Sequence[nn.Module], enabled: bool
) -> Any:
    """``function(*inputs)``, checkpointed when ``enabled`` and autograd is recording.

    ``modules`` are the modules ``function`` runs, whose BatchNorm statistics must not be updated again
    when the segment is recomputed during backward.
    """
    if not (enabled and torch.is_grad_enabled()):
        return function(*inputs)

    def contexts() -> tuple[contextlib.AbstractContextManager, contextlib.AbstractContextManager]:
        return contextlib.nullcontext(), batchnorm_buffers_preserved(modules)

    return checkpoint(function, *inputs, use_reentrant=False, context_fn=contexts)
