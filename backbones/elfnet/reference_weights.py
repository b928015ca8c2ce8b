"""Deterministic reference weights for the official ELFNet state dict (see the project's fixture notes).

Every key of the official layout gets values from its own float64 generator seeded by
``(seed·1_000_003 + crc32(key)) mod 2⁶³``, by the first matching rule on its name and shape, times a
per-key scale override; values are rounded to float32 once, at the end. With seed 0 the chained crc32
of all tensors, in manifest order, is 2358482500. These weights exist to prove numerical parity with
the official code without its checkpoints.
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Iterable
from pathlib import Path

import torch

MANIFEST_PATH = Path(__file__).with_name("official_manifest.json")
SEED0_CHAINED_CRC32 = 2358482500

# Multiplicative corrections applied after the base rule (each matches disjoint keys).
_CLASSIFIER_KEYS = {f"pcwnet.classif{i}.2.weight" for i in range(3)}


def load_manifest(path: str | Path = MANIFEST_PATH) -> list[tuple[str, tuple[int, ...], str]]:
    """(key, shape, dtype name) for every official state-dict key, in the official order."""
    entries = json.loads(Path(path).read_text())
    if isinstance(entries, dict):
        entries = entries.get("entries") or [
            {"key": k, **v} for k, v in entries["state_dict"].items()
        ]
    return [(e["key"], tuple(int(n) for n in e["shape"]), e["dtype"]) for e in entries]


def _key_generator(seed: int, key: str) -> torch.Generator:
    generator = torch.Generator(device="cpu")
    generator.manual_seed((seed * 1_000_003 + zlib.crc32(key.encode())) % 2**63)
    return generator


def _scale_override(key: str) -> float:
    if key.startswith("pcwnet.") and key.endswith(".conv2.1.weight"):
        return 0.2  # closing BatchNorm γ of each PCWNet residual block
    if key in _CLASSIFIER_KEYS:
        return 10.0  # last Conv3d of each stage's cost/NIG head
    if key == "pcwnet.refinenet3.conv8.weight":
        return 0.1  # refinement residual output
    if key == "sttr.regression_head.cal.out_conv.weight":
        return 0.02  # context-adjustment residual output
    return 1.0


def reference_tensor(seed: int, key: str, shape: tuple[int, ...], dtype: str = "torch.float32") -> torch.Tensor:
    """The reference value of one state-dict entry."""
    if key.endswith("num_batches_tracked"):
        return torch.zeros(shape, dtype=torch.int64)
    if key.endswith("weight_g"):
        value = torch.ones(shape, dtype=torch.float64)
    else:
        generator = _key_generator(seed, key)

        def normal() -> torch.Tensor:
            return torch.randn(shape, generator=generator, dtype=torch.float64)

        if key.endswith("running_mean"):
            value = normal() * 0.1
        elif key.endswith("running_var"):
            value = torch.rand(shape, generator=generator, dtype=torch.float64) + 0.5
        elif len(shape) >= 2:
            value = normal() * (1.0 / math.sqrt(math.prod(shape[1:])))
        elif len(shape) == 1 and key.endswith("weight"):
            value = normal() * 0.1 + 1.0
        elif key.endswith("bias"):
            value = normal() * 0.05
        else:
            value = normal() * 0.1
    value = value * _scale_override(key)
    return value.to(getattr(torch, dtype.removeprefix("torch.")))


def make_reference_state_dict(seed: int = 0, manifest: str | Path = MANIFEST_PATH) -> dict[str, torch.Tensor]:
    """The full official-layout ELFNet state dict of reference weights (bare keys, manifest order)."""
    return {key: reference_tensor(seed, key, shape, dtype) for key, shape, dtype in load_manifest(manifest)}


def chained_crc32(tensors: Iterable[torch.Tensor]) -> int:
    """crc32 of the C-order little-endian bytes of the tensors, chained in order."""
    running = 0
    for tensor in tensors:
        array = tensor.detach().cpu().contiguous().numpy()
        running = zlib.crc32(array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes(), running)
    return running
