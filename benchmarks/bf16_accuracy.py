"""How far bf16 autocast moves ELFNet's disparities from fp32, on the official fixtures (cases A and B).

    python benchmarks/bf16_accuracy.py

For each fixture and each disparity (fused δ, PCWNet δ, STTR δ) prints one JSON line with the EPE
(mean |bf16 − fp32| in px) and the maximum difference; seed-0 reference weights, eval, no grad.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from evidential_fusion_backbones.elfnet import build_elfnet  # noqa: E402

FIXTURES = ROOT / "tests" / "fixtures"


def disparities(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor, bf16: bool) -> dict[str, torch.Tensor]:
    with torch.no_grad(), torch.autocast(left.device.type, dtype=torch.bfloat16, enabled=bf16):
        out = model(left, right)
    return {
        "fused": out.disparity.float(),
        "pcwnet": out.branches["pcwnet"].nig.delta.float(),
        "sttr": out.branches["sttr"].nig.delta.float(),
    }


def main() -> list[dict]:
    torch.set_num_threads(2)
    model = build_elfnet(reference_seed=0).eval()
    rows = []
    for case in ("A", "B"):
        inputs = torch.load(FIXTURES / f"case_{case}.pt", weights_only=True)["inputs"]
        fp32 = disparities(model, inputs["left"], inputs["right"], bf16=False)
        bf16 = disparities(model, inputs["left"], inputs["right"], bf16=True)
        for name in fp32:
            diff = (bf16[name] - fp32[name]).abs()
            row = {"case": case, "disparity": name, "size": list(fp32[name].shape[-2:]),
                   "epe_px": round(float(diff.mean()), 5), "max_px": round(float(diff.max()), 4)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


if __name__ == "__main__":
    main()
