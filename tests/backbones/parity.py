"""The official fixtures' tolerance (per-tensor max error relative to the reference's max magnitude, and
an element-wise bound), shared by the parity tests."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import torch
from torch import Tensor

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
ATOL_REL_TO_MAX = 2e-5
RTOL = 1e-4


def load_fixture(case: str, intermediates: bool = False) -> dict:
    name = f"case_{case}_intermediates.pt" if intermediates else f"case_{case}.pt"
    return torch.load(FIXTURES / name, weights_only=True)


def mismatch(actual: Tensor, reference: Tensor) -> str | None:
    """None when ``actual`` passes the fixture tolerance against ``reference``, else a description."""
    a = actual.detach().to("cpu", torch.float64)
    r = reference.detach().to("cpu", torch.float64)
    if a.shape != r.shape:
        return f"shape {tuple(a.shape)} != {tuple(r.shape)}"
    if r.numel() == 0:
        return None
    finite = torch.isfinite(r)
    if not torch.equal(torch.isfinite(a), finite) or not torch.equal(a[~finite], r[~finite]):
        return "non-finite values differ"
    diff = (a - r).abs()[finite]
    scale = float(r[finite].abs().max()) if finite.any() else 0.0
    atol = ATOL_REL_TO_MAX * scale
    worst = float(diff.max()) if diff.numel() else 0.0
    failing = int((diff > RTOL * r[finite].abs() + atol).sum())
    if worst > atol or failing:
        return f"max|Δ|={worst:.3g} (allowed {atol:.3g}), {failing} elements over the element-wise bound"
    return None


def assert_matches(actual: Mapping[str, Tensor], reference: Mapping[str, Tensor], keys: Iterable[str]) -> None:
    problems = {}
    for key in keys:
        if key not in actual or actual[key] is None:
            problems[key] = "missing"
            continue
        problem = mismatch(actual[key], reference[key])
        if problem:
            problems[key] = problem
    assert not problems, problems


def reference_outputs(fixture: dict, with_gt: bool) -> dict[str, Tensor]:
    """The official output dict of a fixture, for the forward with or without ground truth."""
    outputs = dict(fixture["outputs_eval"])
    if not with_gt:
        for key in fixture["meta"]["outputs_nogt_none_keys"].split(","):
            outputs.pop(key, None)
        outputs.update(fixture["outputs_nogt"])
    return outputs
