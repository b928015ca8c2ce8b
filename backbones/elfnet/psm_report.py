"""Score a composition on held-out synthetic scenes: each output's EPE and how its uncertainty follows
the error (Pearson r and AURG of the aleatoric and epistemic maps), pooled over every scored pixel.

    python -m evidential_fusion_backbones.elfnet.psm_report --model runs/psm/export/elfnet_psm_synthetic.pt

The scenes default to :data:`HELD_OUT`: 16 scenes of seed 3002, which no shipped model was trained,
calibrated or selected on, at the demo's size (250×370) and the training disparity range.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from typing import Any

import torch

from evidential_fusion.compose import EvidentialFusion
from evidential_fusion.contract import contract_of, partial_fusions
from evidential_fusion.metrics import pearson_correlation
from evidential_fusion.metrics.uncertainty import sparsification
from evidential_fusion.scenes import PhotoScenes, SyntheticScenes

HELD_OUT = SyntheticScenes(num_scenes=16, seed=3002, size=(250, 370), disparity=(1.0, 44.0))
#: Scenes for choices made while developing (a seed of its own, never the report's).
SELECTION = SyntheticScenes(num_scenes=16, seed=3001, size=(250, 370), disparity=(1.0, 44.0))
#: The same three roles for photo-based scenes: held-out photographs for scoring and choosing, training
#: photographs (another seed) for the post-hoc calibration.
PHOTO_HELD_OUT = PhotoScenes(num_scenes=16, seed=3002, size=(250, 370), max_disparity=48.0, split="held_out")
PHOTO_SELECTION = PhotoScenes(num_scenes=16, seed=3001, size=(250, 370), max_disparity=48.0, split="held_out")
PHOTO_CALIBRATION = PhotoScenes(num_scenes=64, seed=2104, size=(250, 370), max_disparity=48.0, split="train")
#: The photo recipe's fusion stage: fresh scenes of the training photographs at the demo's size, which the
#: attention branch never trained on (on its own training scenes it is far better than on new ones).
PHOTO_FUSION_STAGE = PhotoScenes(num_scenes=48, seed=2205, size=(250, 370), max_disparity=48.0, split="train")


@torch.no_grad()
def held_out_report(model: EvidentialFusion, scenes: SyntheticScenes = HELD_OUT) -> dict[str, dict[str, float]]:
    """``{output: {"epe", "aleatoric/pearson", "epistemic/pearson", "aleatoric/aurg", "epistemic/aurg",
    "alpha/median", "alpha/at_floor"}}`` for every branch and ``fused``, pooled over the pixels with ground
    truth in (0, max of the range); ``alpha/at_floor`` is the share of those pixels with α − 1 < 0.01
    (evidence heads that learnt nothing sit there)."""
    model = model.eval()
    preprocess = contract_of(model).preprocess
    pooled: dict[str, dict[str, list[torch.Tensor]]] = {}
    for sample in scenes.dataset():
        left, right = preprocess(sample.left[None]), preprocess(sample.right[None])
        output = model(left, right)
        target = torch.from_numpy(sample.disparity)
        scored = torch.from_numpy(sample.valid) & (target > 0) & (target < scenes.disparity[1])
        nigs = {name: output.branches[name].nig for name in output.branches} | {"fused": output.fused}
        for name, (parts, _) in partial_fusions(model).items():  # e.g. the learnt branches alone
            nigs[name] = model.fusion([output.branches[part].nig for part in parts])
        for name, nig in nigs.items():
            record = pooled.setdefault(name, {"error": [], "aleatoric": [], "epistemic": [], "alpha": []})
            record["alpha"].append(nig.alpha[0][scored])
            record["error"].append((nig.delta[0] - target).abs()[scored])
            record["aleatoric"].append(nig.aleatoric[0][scored])
            record["epistemic"].append(nig.epistemic[0][scored])
    report = {}
    for name, record in pooled.items():
        error = torch.cat(record["error"])
        alpha = torch.cat(record["alpha"])
        row = {"epe": float(error.mean()), "alpha/median": float(alpha.median()),
               "alpha/at_floor": float((alpha - 1 < 0.01).float().mean())}
        for kind in ("aleatoric", "epistemic"):
            uncertainty = torch.cat(record[kind])
            row[f"{kind}/pearson"] = pearson_correlation(uncertainty, error)
            row[f"{kind}/aurg"] = sparsification(error, uncertainty).aurg
        report[name] = row
    return report


def report_table(report: dict[str, dict[str, float]]) -> str:
    """The report as a Markdown table."""
    lines = ["| output | EPE (px) | aleatoric r | epistemic r | aleatoric AURG | epistemic AURG | median α | "
             "α at floor |", "|---|---|---|---|---|---|---|---|"]
    for name, row in report.items():
        lines.append(f"| {name} | {row['epe']:.3f} | {row['aleatoric/pearson']:.3f} | {row['epistemic/pearson']:.3f} | "
                     f"{row['aleatoric/aurg']:.3f} | {row['epistemic/aurg']:.3f} | {row['alpha/median']:.2f} | "
                     f"{100 * row['alpha/at_floor']:.1f} % |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    from evidential_fusion.model_file import resolve_model

    parser = argparse.ArgumentParser(prog="python -m evidential_fusion_backbones.elfnet.psm_report",
                                     description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="a zoo name or a model file")
    parser.add_argument("--scenes", choices=("flat", "photo"), default="flat",
                        help="flat synthetic layers, or photo-based scenes of the held-out photographs (default flat)")
    parser.add_argument("--seed", type=int, default=HELD_OUT.seed, help=f"scene seed (default {HELD_OUT.seed})")
    parser.add_argument("--num-scenes", type=int, default=HELD_OUT.num_scenes,
                        help=f"scenes to score (default {HELD_OUT.num_scenes})")
    args = parser.parse_args(argv)
    if args.scenes == "photo":
        scenes: Any = dataclasses.replace(PHOTO_HELD_OUT, num_scenes=args.num_scenes, seed=args.seed)
    else:
        scenes = SyntheticScenes(args.num_scenes, args.seed, HELD_OUT.size, HELD_OUT.disparity)
    report: dict[str, Any] = held_out_report(resolve_model(args.model), scenes)
    print(json.dumps({"scenes": scenes.describe(), "report": report}))
    print(report_table(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
