"""Train the project's default model (ELFNet-lite on synthetic scenes) and export it: one command.

    python -m evidential_fusion_backbones.elfnet.train_default --output-dir runs/default  # the whole recipe
    python -m evidential_fusion_backbones.elfnet.train_default --output-dir /tmp/r --max-steps 100 # its first 100 steps

The recipe: :data:`~.lite.LITE_CONFIG`, its PCWNet trunk from PSMNet's public KITTI 2015 weights
(brought by ``python -m evidential_fusion_backbones.psmnet``), the training recipe ``elfnet_lite``
(``backbones/elfnet/recipes/elfnet_lite.json``), the loss preset ``official_pretrain``, and
:data:`SCENES` synthetic scenes of :data:`SCENE_SIZE` pixels with disparities in
:data:`SCENE_DISPARITY`, drawn from seed :data:`SEED` (textures include the photographs scikit-image
ships; the Motorcycle evaluation pair is not among them). A finished run is exported with
``--export`` as a model file with its configuration and a record of how it was made.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evidential_fusion.engine.provenance import git_commit, machine_description

from .lite import LITE_CONFIG
from .pretrained import DEFAULT_DIR, export_model, model_state_of_training_checkpoint

RECIPE = "elfnet_lite"
LOSS = "official_pretrain"
SCENES = 800
SCENE_SIZE = (128, 256)
SCENE_DISPARITY = (1.0, 44.0)
SEED = 0
LOG_NAME = "training_log.jsonl"


def train_arguments(output_dir: str | os.PathLike, max_steps: int | None = None) -> list[str]:
    """The ``elfnet train`` arguments of the recipe."""
    arguments = [
        "train", "--model", "lite", "--recipe", RECIPE, "--loss", LOSS, "--dataset", "synthetic",
        "--num-samples", str(SCENES), "--synthetic-size", f"{SCENE_SIZE[0]}x{SCENE_SIZE[1]}",
        "--synthetic-disparity", str(SCENE_DISPARITY[0]), str(SCENE_DISPARITY[1]), "--seed", str(SEED),
        "--output-dir", str(output_dir),
    ]
    return arguments + (["--max-steps", str(max_steps)] if max_steps is not None else [])


def read_log(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of a ``log.jsonl``."""
    with open(path, encoding="utf-8") as handle:
        return [json.loads(line) for line in handle if line.strip()]


def export_run(run_dir: str | os.PathLike, destination: str | os.PathLike = DEFAULT_DIR) -> Path:
    """Write ``destination``/elfnet_lite_synthetic.pt and its training log from a finished run."""
    from evidential_fusion.engine.trainer import latest_checkpoint
    from evidential_fusion_backbones.psmnet.weights import WEIGHTS_SHA256

    run_dir, destination = Path(run_dir), Path(destination)
    checkpoint = latest_checkpoint(run_dir)
    if checkpoint is None:
        raise FileNotFoundError(f"no training checkpoint in {run_dir / 'checkpoints'}")
    log = read_log(run_dir / "log.jsonl")
    metadata = {
        "name": "ELFNet-lite (synthetic)",
        "trained_on": f"{SCENES} synthetic scenes ({SCENE_SIZE[0]}x{SCENE_SIZE[1]}, disparities "
                      f"{SCENE_DISPARITY[0]:g}-{SCENE_DISPARITY[1]:g} px, seed {SEED})",
        "command": "python -m evidential_fusion_backbones.elfnet.train_default --output-dir RUN --export",
        "train_arguments": train_arguments("RUN"),
        "recipe": RECIPE, "loss": LOSS, "seed": SEED, "steps": log[-1]["step"] if log else 0,
        "training_seconds": round(sum(float(r.get("time_s", 0.0)) for r in log), 1),
        "trunk_init": f"PSMNet KITTI 2015 (pretrained_model_KITTI2015.tar, sha256 {WEIGHTS_SHA256})",
        "machine": machine_description(), "commit": git_commit(),
        "exported": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    destination.mkdir(parents=True, exist_ok=True)
    (destination / LOG_NAME).write_text("".join(json.dumps(r) + "\n" for r in log), encoding="utf-8")
    written = export_model(model_state_of_training_checkpoint(checkpoint), LITE_CONFIG,
                           destination / "elfnet_lite_synthetic.pt", metadata)
    (destination / "MODEL_CARD.md").write_text(model_card(metadata, log), encoding="utf-8")
    return written


def model_card(metadata: dict[str, Any], log: list[dict[str, Any]]) -> str:
    """MODEL_CARD.md: what the default model is, how it was made, and its training curve."""
    machine = metadata["machine"]
    init = f"PCWNet trunk: {metadata['trunk_init']}, frozen; the rest random (official init), seed {metadata['seed']}"
    where = (f"{machine['cpu']}, {machine['cores']} cores, {machine['torch_threads']} torch threads, "
             f"torch {machine['torch']}, Python {machine['python']}")
    marks = sorted({1, *range(100, len(log) + 1, 100), len(log)}) if log else []
    curve = "\n".join(
        f"| {log[i - 1]['step']} | {log[i - 1]['loss']:.2f} | {log[i - 1]['epe_pcw']:.2f} | {log[i - 1]['epe']:.2f} | "
        f"{log[i - 1]['epe_combine']:.2f} |"
        for i in marks
    )
    return f"""# {metadata['name']}: the default model of this project

**Not the paper's model.** A reduced ELFNet (`backbones/elfnet/lite.py`: PCWNet ⊕ STTR with fewer
channels and attention layers, 48 px disparity range) trained for {metadata['steps']} steps on a CPU, on
{metadata['trained_on']} only. It never saw real images or the Motorcycle evaluation pair. For the
paper's results load the official Scene Flow checkpoint: `elfnet demo --checkpoint elfnet_pretrain.tar`.

| | |
|---|---|
| file | `elfnet_lite_synthetic.pt` (fp16 weights + configuration, `torch.load(..., weights_only=True)`) |
| configuration | `{json.dumps(LITE_CONFIG)}` |
| initialisation | {init} |
| data | {metadata['trained_on']}; textures include scikit-image's photographs (not Motorcycle) |
| recipe | `backbones/elfnet/recipes/{metadata['recipe']}.json`, loss preset `{metadata['loss']}` |
| command | `make lite-model` (= `{metadata['command']}`) |
| training time | {metadata['training_seconds'] / 60:.0f} min of optimiser steps |
| machine | {where} |
| exported at commit | `{metadata['commit']}` |

Training curve (per-step values on the training scenes; the full log is `{LOG_NAME}`):

| step | loss | EPE local (px) | EPE global (px) | EPE fused (px) |
|---|---|---|---|---|
{curve}
"""


def main(argv: Sequence[str] | None = None) -> int:
    from .cli import main as elfnet

    parser = argparse.ArgumentParser(prog="python -m evidential_fusion_backbones.elfnet.train_default",
                                     description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output-dir", required=True, help="the run folder (log.jsonl, checkpoints/)")
    parser.add_argument("--max-steps", type=int, help="stop early (the first steps of the same run)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --output-dir")
    parser.add_argument("--export", nargs="?", const=str(DEFAULT_DIR), metavar="DIR",
                        help=f"afterwards, write the model file and its log to DIR (default {DEFAULT_DIR})")
    args = parser.parse_args(argv)
    status = elfnet(train_arguments(args.output_dir, args.max_steps) + (["--resume", "latest"] if args.resume else []))
    if status == 0 and args.export:
        print(f"exported {export_run(args.output_dir, args.export)}")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
