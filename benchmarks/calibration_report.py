"""Calibration of the shipped models, before and after their post-hoc calibration (issues #16, #24).

    python benchmarks/calibration_report.py --output-dir out/calibration

Scores, with :func:`evidential_fusion.engine.evaluate.evaluate` (raw numbers under ``raw/``), every
output of the models named by ``--models``:

* ``default`` (the default): the shipped default, ELFNet-PSM on photo scenes (``elfnet_psm.photo``), on
  Middlebury Motorcycle at the demo's scale (0.5, 250×370) and on 16 held-out photo-based scenes (seed
  3002, 250×370, below 48 px, photographs of the held-out split). Its calibration was fitted on 64
  photo-based scenes of the training photographs (seed 2104); the held-out photographs and seed 3002
  were used by no fit and no choice (``backbones/elfnet/psm_report.py``).
* ``lite``: the earlier default ELFNet-lite on Motorcycle (250×370) and on 16 held-out synthetic scenes
  (seed 2103, 250×370, disparities 1-44 px).
* ``psmnet``: PSMNet with its flat-scene evidence head (``EvidentialFusion({"psmnet": branch})``) on
  Motorcycle at full size (500×741) and on 16 held-out synthetic scenes (seed 2103, 256×320, 1-64 px).

Seed 2103 is used by nothing else: those calibrations were fitted on seed 2104, the method chosen by
cross-validation on seeds 2101/2102 and 2105-2107 (``calibration_methods.py --shifted``), the models
trained on seeds 0 (ELFNet-lite) and 8 (PSMNet's head). Motorcycle is scored once, after every choice.
Writes ``report.json``, ``report.md`` and ``reliability_motorcycle.png``/``.json`` (each model's
outputs on Motorcycle, raw dashed, calibrated solid; ``docs/calibration_reliability.png`` is this
picture). The default alone takes a few minutes on two CPU cores; ``--synthetic-scenes 0`` scores
Motorcycle only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset, load_sample  # noqa: E402
from evidential_fusion.engine.evaluate import EvaluationConfig, evaluate  # noqa: E402
from evidential_fusion.engine.evaluate_plots import plot_reliability_diagram  # noqa: E402
from evidential_fusion.tool.demo import demo_sample  # noqa: E402
from evidential_fusion.zoo import create_model  # noqa: E402
from evidential_fusion_backbones.elfnet.pretrained import DEFAULT_MODEL, load_model  # noqa: E402
from evidential_fusion_backbones.elfnet.psm_report import PHOTO_HELD_OUT  # noqa: E402
from evidential_fusion_backbones.psmnet import psmnet_composition  # noqa: E402
from evidential_fusion_backbones.psmnet.checkpoint import BUNDLED_HEAD_PATH  # noqa: E402

SHIPPED_DEFAULT = "elfnet_psm.photo"

KEYS = ("coverage_error", "coverage_0.5", "coverage_0.9", "coverage_0.95", "nll", "width_0.9")
UNCHANGED = ("epe", "aleatoric/ause", "epistemic/ause")


def rows(result: Any, model_name: str, data_name: str, model: Any) -> list[dict[str, Any]]:
    out = []
    for output in result.outputs:
        pooled = result.summary[output]["pooled"]
        recalibration = model.calibration.map_for(output)
        out.append({"model": model_name, "data": data_name, "output": output,
                    "family": None if recalibration is None else recalibration.family_name,
                    **{f"raw/{k}": pooled.get(f"raw/{k}") for k in KEYS},
                    **{k: pooled.get(k) for k in KEYS}, **{k: pooled.get(k) for k in UNCHANGED},
                    "coverage_error_per_image": result.summary[output]["per_image_mean"].get("coverage_error"),
                    "raw/coverage_error_per_image": result.summary[output]["per_image_mean"].get("raw/coverage_error")})
    return out


def markdown(table: list[dict[str, Any]]) -> str:
    lines = ["| model | data | output | MACE raw → cal. (pts) | Cov. 50 raw → cal. (%) | Cov. 90 raw → cal. (%) | "
             "Cov. 95 raw → cal. (%) | NLL raw → cal. | Width 90 raw → cal. (px) | EPE | AUSE al. | AUSE ep. |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        def pair(key: str, factor: float = 100.0, fmt: str = "{:.1f}", r: dict[str, Any] = r) -> str:
            return f"{fmt.format(factor * r['raw/' + key])} → {fmt.format(factor * r[key])}"
        lines.append(f"| {r['model']} | {r['data']} | {r['output']} | {pair('coverage_error')} | "
                     f"{pair('coverage_0.5')} | {pair('coverage_0.9')} | {pair('coverage_0.95')} | "
                     f"{pair('nll', 1.0, '{:.3f}')} | {pair('width_0.9', 1.0, '{:.2f}')} | {r['epe']:.3f} | "
                     f"{r['aleatoric/ause']:.3f} | {r['epistemic/ause']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--models", nargs="+", default=["default"], choices=["default", "lite", "psmnet"],
                        help="which shipped models to score (default: default)")
    parser.add_argument("--elfnet", default=str(DEFAULT_MODEL), help="lite: ELFNet-lite model file (with calibration)")
    parser.add_argument("--psmnet-head", default=str(BUNDLED_HEAD_PATH), help="psmnet: head file (with calibration)")
    parser.add_argument("--synthetic-scenes", type=int, default=16,
                        help="generated scenes per model (0: Motorcycle only)")
    parser.add_argument("--seed", type=int, default=2103, help="lite, psmnet: seed of the synthetic scenes")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    config = EvaluationConfig(max_disparity=192.0)
    table: list[dict[str, Any]] = []
    reliability: dict[str, Any] = {}
    started = time.perf_counter()
    runs = []
    if "default" in args.models:
        model = create_model(SHIPPED_DEFAULT)
        if model.calibration is None:
            raise SystemExit(f"{SHIPPED_DEFAULT} carries no calibration")
        runs += [("ELFNet-PSM photo", model, "Motorcycle 250x370", [demo_sample(0.5, None)])]
        if args.synthetic_scenes:
            held_out = dataclasses.replace(PHOTO_HELD_OUT, num_scenes=args.synthetic_scenes)
            runs += [("ELFNet-PSM photo", model, f"{held_out.num_scenes} held-out photo scenes (seed {held_out.seed})",
                      held_out.dataset())]
    if "lite" in args.models:
        model, _ = load_model(args.elfnet)
        if model.calibration is None:
            raise SystemExit(f"{args.elfnet} carries no calibration")
        scenes = SyntheticSceneConfig(height=250, width=370, disparity_range=(1.0, 44.0))
        runs += [("ELFNet-lite", model, "Motorcycle 250x370", [demo_sample(0.5, None)])]
        if args.synthetic_scenes:
            runs += [("ELFNet-lite", model, f"{args.synthetic_scenes} synthetic (seed {args.seed})",
                      SyntheticStereoDataset(args.synthetic_scenes, scenes, seed=args.seed))]
    if "psmnet" in args.models:
        psmnet = psmnet_composition(pretrained=True, head=Path(args.psmnet_head))  # with the file's calibration
        if psmnet.calibration is None:
            raise SystemExit(f"{args.psmnet_head} carries no calibration")
        scenes = SyntheticSceneConfig(height=256, width=320, disparity_range=(1.0, 64.0))
        runs += [("PSMNet+head", psmnet, "Motorcycle 500x741", [load_sample("motorcycle")])]
        if args.synthetic_scenes:
            runs += [("PSMNet+head", psmnet, f"{args.synthetic_scenes} synthetic (seed {args.seed})",
                      SyntheticStereoDataset(args.synthetic_scenes, scenes, seed=args.seed))]
    for model_name, model, data_name, data in runs:
        result = evaluate(model, data, config, device="cpu", log=None, dataset_name=data_name)
        table += rows(result, model_name, data_name, model)
        if data_name.startswith("Motorcycle"):
            for output in result.outputs:
                if result.summary[output].get("reliability"):
                    reliability[f"{model_name} {output}"] = result.summary[output]["reliability"]
        print(f"{model_name} on {data_name}: done ({time.perf_counter() - started:.0f} s)", flush=True)
    (args.output_dir / "report.json").write_text(json.dumps(table, indent=2) + "\n")
    text = markdown(table)
    (args.output_dir / "report.md").write_text(text + "\n")
    print(text)
    if reliability:
        (args.output_dir / "reliability_motorcycle.json").write_text(json.dumps(reliability, indent=2) + "\n")
        plot_reliability_diagram(reliability, args.output_dir / "reliability_motorcycle.png",
                                 title="Motorcycle: central intervals before (dashed) and after (solid) calibration")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
