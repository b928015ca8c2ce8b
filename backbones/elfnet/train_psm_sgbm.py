"""ELFNet-PSM with OpenCV SGBM as a third, classical branch, on photo-based scenes: a candidate for the
default that is not shipped (benchmarks/HISTORY.md, "A classical third branch", has its held-out scores).

    python -m evidential_fusion_backbones.elfnet.train_psm_sgbm --output-dir RUN --export DEST   # make psm-sgbm-model

The learnt branches start from the shipped ELFNet-PSM (``elfnet_psm.photo``: PSMNet frozen with its
public KITTI 2015 weights, STTR-lite trained on photo-based scenes by :mod:`.train_psm`). PSMNet's
evidence head goes back to its post-hoc file, the attention heads' last layers are re-initialised, and
the second stage (:mod:`.psm_fusion_stage`) trains every evidence head, SGBM's included, on fresh scenes
of the training photographs under

    L = L_U(psmnet) + L_U(sttr) + L_U(classical) + 2·L_U(psmnet ⊕ sttr ⊕ classical) + 1·L_U(psmnet ⊕ sttr),

every disparity frozen. The choice of a third branch and of this loss was made on the photo selection
scenes (seed 3001) only. The stage's result is kept in RUN/fusion_stage.pt (atomic) and reused;
``--export`` then fits the post-hoc calibration on photo scenes of the training photographs, scores the
held-out photo scenes and writes the model file and its card.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from evidential_fusion.checkpoint import save_atomic
from evidential_fusion_backbones.psmnet.checkpoint import load_evidence_head

from .psm import CLASSICAL, LOCAL, PSM_SGBM_CONFIG, ELFNetPSMSGBM, build_elfnet_psm_sgbm
from .psm_fusion_stage import ClassicalStageRecipe, cache_fusion_scenes, fusion_stage_record, train_fusion_stage
from .train_psm import read_fusion_stage, save_atomic_text

MODEL_NAME = "elfnet_psm_sgbm"
FILE_NAME = "elfnet_psm_sgbm_photo.pt"
#: Where the learnt branches come from: the zoo's weight set of the two-branch model.
START = "elfnet_psm.photo"
#: PSMNet's post-hoc evidence head on photo scenes, the local head's starting point (as in ELFNet-PSM's stage).
PHOTO_HEAD = Path(__file__).resolve().parents[1] / "psmnet" / "evidence_head_kitti2015_photo.pt"
STAGE = ClassicalStageRecipe(scenes=48, pixels_per_scene=8192, epochs=4, tau=0.05, reset_attention_heads=True,
                             local_global_weight=1.0)
STAGE_FILE = "fusion_stage.pt"
COMMAND = "python -m evidential_fusion_backbones.elfnet.train_psm_sgbm --output-dir RUN --export DEST"


def starting_model(seed: int = STAGE.seed) -> ELFNetPSMSGBM:
    """The three-branch model with the learnt branches of :data:`START` and PSMNet's head of :data:`PHOTO_HEAD`;
    the SGBM head's hidden layers from ``seed``, its last layer at the neutral start."""
    import torch

    from evidential_fusion import create_model

    two = create_model(START)
    torch.manual_seed(seed)
    model = build_elfnet_psm_sgbm(PSM_SGBM_CONFIG)
    state = {key: value for key, value in two.state_dict().items() if not key.startswith("calibration.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not key.startswith(f"{CLASSICAL}.") for key in missing):
        raise ValueError(f"{START} does not fit the three-branch model: missing {missing[:3]}, unexpected "
                         f"{unexpected[:3]}")
    load_evidence_head(model.branch(LOCAL).evidence_head, PHOTO_HEAD)
    return model.eval()


def train(output_dir: str | Path, stage: ClassicalStageRecipe = STAGE,
          log: Callable[[str], None] = print) -> tuple[ELFNetPSMSGBM, dict[str, Any]]:
    """The stage on :func:`starting_model`; its heads and record are kept in ``output_dir`` and reused."""
    from .psm_report import PHOTO_FUSION_STAGE
    from .train_psm import evidence_head_state, load_evidence_heads

    output_dir = Path(output_dir)
    model = starting_model(stage.seed)
    path = output_dir / STAGE_FILE
    if path.is_file():
        state = read_fusion_stage(path)
        load_evidence_heads(model, state["heads"])
        log(f"reusing the stage in {path}")
        return model, state["record"]
    output_dir.mkdir(parents=True, exist_ok=True)
    started = time.time()
    scenes_config = dataclasses.replace(PHOTO_FUSION_STAGE, num_scenes=stage.scenes)
    dataset = scenes_config.dataset()
    scenes = cache_fusion_scenes(model, lambda index, _: dataset[index], stage, None, log)
    cache_seconds = time.time() - started
    record = fusion_stage_record(stage, train_fusion_stage(model, scenes, stage, log), cache_seconds)
    record["scenes"] = scenes_config.describe()
    save_atomic({"heads": evidence_head_state(model), "record": record}, path)
    return model, record


def export(output_dir: str | Path, destination: str | Path, log: Callable[[str], None] = print) -> Path:
    """The model file (float16 weights, the calibration fitted on photo scenes of the training photographs,
    the held-out report) and MODEL_CARD.md in ``destination``."""
    from evidential_fusion.engine.calibrate import fit_on_synthetic_scenes
    from evidential_fusion.engine.provenance import git_commit, machine_description
    from evidential_fusion.model_file import load_model_file, write_model_file

    from .psm_report import PHOTO_CALIBRATION, PHOTO_HELD_OUT, held_out_report

    model, record = train(output_dir, log=log)
    metadata: dict[str, Any] = {
        "name": "ELFNet-PSM + SGBM (photo scenes)", "file": FILE_NAME, "scene_kind": "photo", "start": START,
        "psmnet_head": "backbones/psmnet/" + PHOTO_HEAD.name, "command": COMMAND, "make_target": "make psm-sgbm-model",
        "fusion_stage": record, "machine": machine_description(), "commit": git_commit(),
        "exported": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    raw_file = write_model_file(Path(output_dir) / "raw.pt", MODEL_NAME, PSM_SGBM_CONFIG, model.state_dict(), metadata)
    model, _ = load_model_file(raw_file)  # the float16-rounded weights, as shipped
    log("fitting the post-hoc calibration")
    model.calibration, metadata["calibration"] = fit_on_synthetic_scenes(
        model, PHOTO_CALIBRATION, command="part of " + COMMAND, log=log)
    log("scoring the held-out scenes")
    metadata["held_out"] = {"scenes": PHOTO_HELD_OUT.describe(), "report": held_out_report(model, PHOTO_HELD_OUT)}
    destination = Path(destination)
    destination.mkdir(parents=True, exist_ok=True)
    written = write_model_file(destination / FILE_NAME, MODEL_NAME, PSM_SGBM_CONFIG, model.state_dict(), metadata)
    save_atomic_text(destination / "MODEL_CARD.md", model_card(metadata))
    return written


def _stage_row(record: dict[str, Any]) -> str:
    stage, scenes = record["recipe"], record["scenes"]
    return (f"every evidence head (PSMNet's, the attention branch's, SGBM's) under L_U(psmnet) + L_U(sttr) + "
            f"L_U(classical) + {stage['fused_weight']:g}·L_U(psmnet ⊕ sttr ⊕ classical) + "
            f"{stage['local_global_weight']:g}·L_U(psmnet ⊕ sttr), τ = {stage['tau']:g}, every disparity frozen, "
            f"on {stage['pixels_per_scene']} pixels of each of {scenes['num_scenes']} fresh photo-based scenes of "
            f"the training photographs (seed {scenes['seed']}, {scenes['size'][0]}x{scenes['size'][1]}), "
            f"{stage['epochs']} epochs, the attention heads' last layers re-initialised first "
            "(`backbones/elfnet/psm_fusion_stage.py`)")


def model_card(metadata: dict[str, Any]) -> str:
    """MODEL_CARD.md: what the model is, how it was made and its held-out scores."""
    from .psm_report import report_table

    machine = metadata["machine"]
    where = (f"{machine['cpu']}, {machine['cores']} cores, {machine['torch_threads']} torch threads, "
             f"torch {machine['torch']}, Python {machine['python']}")
    held, calibration = metadata["held_out"], metadata["calibration"]["data"]
    scene = held["scenes"]
    epochs = ", ".join(f"{e['loss']:.3f}" for e in metadata["fusion_stage"]["epochs"])
    rows = [
        ("file", f"`{metadata['file']}` (float16 weights, calibration maps float64, "
                 "`torch.load(..., weights_only=True)`)"),
        ("configuration", f"`{json.dumps(PSM_SGBM_CONFIG)}`"),
        ("initialisation", f"the learnt branches of `{metadata['start']}` (backbones/elfnet/psm_photo/MODEL_CARD.md), "
                           f"PSMNet's evidence head from `{metadata['psmnet_head']}`; SGBM's head at its neutral "
                           "initialisation"),
        ("training", _stage_row(metadata["fusion_stage"])),
        ("stage loss per epoch", epochs),
        ("command", f"`{metadata['make_target']}` (= `{metadata['command']}`)"),
        ("machine", where),
        ("exported at commit", f"`{metadata['commit']}`"),
    ]
    table = "\n".join(f"| {name} | {value} |" for name, value in rows)
    return f"""# {metadata['name']}

**Not the paper's model.** ELFNet's local-global evidential fusion with a third, classical opinion, each
branch predicting a Normal-Inverse-Gamma, all fused by MoNIG (`backbones/elfnet/psm.py`):

* local branch `psmnet`: PSMNet with its public KITTI 2015 weights, **frozen**, and an evidence head;
* global branch `sttr`: STTR-lite on PSMNet's 1/4-resolution features (as in `elfnet_psm.photo`);
* classical branch `classical`: OpenCV's semi-global matcher (`backbones/sgbm/`), its disparity SGBM's own,
  its evidence from SGBM's rejected matches, the image's texture and the disparity's local spread.

Trained on stereo pairs made from single real photographs (docs/photo_scenes.md), never on a real stereo
pair, nor on the Motorcycle evaluation pair. The two-branch fusion psmnet ⊕ sttr of the same heads is
reported beside the three-branch one.

| | |
|---|---|
{table}

## Held-out photo-based scenes

{scene['num_scenes']} photo-based scenes of seed {scene['seed']} (never used in training, calibration or any
choice), {scene['size'][0]}x{scene['size'][1]}, disparities below {scene['max_disparity']:g} px,
{scene['split']} photographs, pooled over the pixels with ground truth
(`python -m evidential_fusion_backbones.elfnet.psm_report --model {metadata['file']} --scenes photo`):

{report_table(held['report'])}

## Post-hoc calibration

Quantile recalibration of each output's Student-t PIT (`evidential_fusion.engine.calibrate`), fitted on
{calibration['num_scenes']} photo-based scenes of seed {calibration['seed']} of the training photographs
({calibration['size'][0]}x{calibration['size'][1]}); it changes interval bounds, coverage and NLL only, never
δ or the uncertainty maps. Switch it off with `--raw-uncertainty`.
"""


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evidential_fusion_backbones.elfnet.train_psm_sgbm",
                                     description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output-dir", required=True, help="the run folder (the stage is kept there and reused)")
    parser.add_argument("--export", metavar="DEST", default=None,
                        help="then write the model file and its card to DEST (default: train only)")
    args = parser.parse_args(argv)
    if args.export is None:
        train(args.output_dir)
    else:
        print(f"wrote {export(args.output_dir, args.export)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
