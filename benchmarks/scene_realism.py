"""Do generated training scenes look real to a network trained on real images?

Runs the frozen, real-trained PSMNet (KITTI 2015 weights, ``psmnet.kitti2015``) on held-out scenes of
the flat-layer generator (:mod:`evidential_fusion.data.synthetic`), of the photo-based generator
(:mod:`evidential_fusion.data.photo_scenes`, photographs of its held-out split) and on the bundled
Middlebury Motorcycle pair, all at one size, and compares its errors. A generator whose scenes give PSMNet
errors like a real pair's gives branch reliabilities (and so evidence) that transfer to real pairs.

Usage::

    python benchmarks/scene_realism.py [--scenes 16] [--seed 4002] [--scale 0.5] [--max-disparity 48]

Prints one JSON line and a Markdown table: per set, EPE, D1 (> 3 px), the signed and absolute error
distribution, the shares of over- and under-estimated pixels and the ratio of EPE to Motorcycle's.
Scored pixels: ground truth valid and > 0 (all generated pixels; Motorcycle's finite ones).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from evidential_fusion import create_model
from evidential_fusion.contract import contract_of
from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset, load_sample
from evidential_fusion.data.photo_scenes import PhotoSceneConfig, PhotoStereoDataset
from evidential_fusion.data.resize import rescale_sample
from evidential_fusion.data.sample import StereoSample
from evidential_fusion.engine.provenance import git_commit, machine_description

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: the repository's benchmarks package
    sys.path.insert(0, str(ROOT))
from benchmarks.results import results_path, write_records  # noqa: E402


@torch.no_grad()
def signed_errors(model: torch.nn.Module, samples: Iterable[StereoSample]) -> tuple[np.ndarray, list[float]]:
    """Pooled signed errors (prediction − truth, px) over the scored pixels, and each pair's EPE."""
    pooled, per_pair = [], []
    preprocess = contract_of(model).preprocess  # the model's own normalisation
    for sample in samples:
        left, right = preprocess(sample.left[None]), preprocess(sample.right[None])
        prediction = model(left, right).fused.delta[0].double().numpy()
        scored = sample.valid & (sample.disparity > 0)
        error = prediction[scored] - sample.disparity[scored]
        pooled.append(error)
        per_pair.append(float(np.abs(error).mean()))
    return np.concatenate(pooled), per_pair


def error_summary(error: np.ndarray, per_pair: list[float]) -> dict[str, float]:
    """EPE, D1, bad-1, the signed/absolute error quantiles and the over/under shares of pooled errors."""
    absolute = np.abs(error)
    row = {"pairs": len(per_pair), "pixels": int(error.size), "epe": float(absolute.mean()),
           "d1_3px": float((absolute > 3).mean()), "bad_1px": float((absolute > 1).mean()),
           "over": float((error > 0).mean()), "under": float((error < 0).mean()),
           "over_1px": float((error > 1).mean()), "under_1px": float((error < -1).mean()),
           "pair_epe_min": min(per_pair), "pair_epe_max": max(per_pair)}
    for q in (5, 25, 50, 75, 95):
        row[f"signed_p{q}"] = float(np.percentile(error, q))
    for q in (50, 90, 99):
        row[f"abs_p{q}"] = float(np.percentile(absolute, q))
    return row


def realism_sets(scenes: int, seed: int, height: int, width: int,
                 max_disparity: float) -> dict[str, Iterable[StereoSample]]:
    """The three sets of the report, at one size: flat layers, photo scenes (held-out photographs), Motorcycle."""
    layers = SyntheticSceneConfig(height=height, width=width, disparity_range=(1.0, 0.92 * max_disparity))
    photo = PhotoSceneConfig(height=height, width=width, max_disparity=max_disparity, split="held_out")
    return {"flat layers (synthetic)": SyntheticStereoDataset(scenes, layers, seed=seed),
            "photo scenes (held-out photos)": PhotoStereoDataset(scenes, photo, seed=seed)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=16, help="held-out scenes per generator (default 16)")
    parser.add_argument("--seed", type=int, default=4002, help="scene seed (default 4002; no model trains on it)")
    parser.add_argument("--scale", type=float, default=0.5, help="Motorcycle's scale; the scenes take its size "
                        "(default 0.5: 250x370, the demo's)")
    parser.add_argument("--max-disparity", type=float, default=48.0, help="the generators' disparity range "
                        "(default 48 px: the demo scale's model range)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--record", metavar="NAME", help="also write the JSON record to benchmarks/results/NAME.jsonl")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = create_model("psmnet.kitti2015").eval()
    motorcycle = rescale_sample(load_sample("motorcycle"), args.scale)
    sets = realism_sets(args.scenes, args.seed, motorcycle.height, motorcycle.width, args.max_disparity)
    sets["Motorcycle (Middlebury 2014)"] = [motorcycle]
    start = time.perf_counter()
    report = {name: error_summary(*signed_errors(model, samples)) for name, samples in sets.items()}
    reference = report["Motorcycle (Middlebury 2014)"]["epe"]
    for row in report.values():
        row["epe_over_motorcycle"] = row["epe"] / reference
    record = {"benchmark": "scene_realism", "model": "psmnet.kitti2015", "size": [motorcycle.height, motorcycle.width],
              "seed": args.seed, "scenes": args.scenes, "max_disparity": args.max_disparity,
              "seconds": time.perf_counter() - start, "machine": machine_description(), "commit": git_commit(),
              "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "results": report}
    print(json.dumps(record))
    print()
    print(markdown(record))
    if args.record:
        print(f"\nrecorded in {write_records(results_path(args.record), [record])}")


def markdown(record: dict) -> str:
    """The report's table from its JSON record."""
    height, width = record["size"]
    lines = [f"PSMNet (KITTI 2015, frozen) at {height}x{width}", "",
             "| set | pairs | EPE (px) | × Motorcycle | D1 > 3 px | > 1 px | over / under | over / under by > 1 px | "
             "signed error p5 / p50 / p95 | \\|error\\| p50 / p90 / p99 | pair EPE range |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in record["results"].items():
        lines.append(f"| {name} | {r['pairs']} | {r['epe']:.2f} | {r['epe_over_motorcycle']:.2f} | "
                     f"{100 * r['d1_3px']:.1f} % | "
                     f"{100 * r['bad_1px']:.1f} % | {100 * r['over']:.1f} / {100 * r['under']:.1f} % | "
                     f"{100 * r['over_1px']:.1f} / {100 * r['under_1px']:.1f} % | "
                     f"{r['signed_p5']:.2f} / {r['signed_p50']:.2f} / {r['signed_p95']:.2f} | "
                     f"{r['abs_p50']:.2f} / {r['abs_p90']:.2f} / {r['abs_p99']:.2f} | "
                     f"{r['pair_epe_min']:.2f}–{r['pair_epe_max']:.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
