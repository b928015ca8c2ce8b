"""Fit the post-hoc calibration of an ELFNet model file on held-out synthetic scenes and store it in
the file (the weights are copied unchanged): one command.

    python -m backbones.elfnet.calibrate --checkpoint default --output calibrated.pt
    python -m backbones.elfnet.calibrate --checkpoint default --output backbones/elfnet/default/elfnet_lite_synthetic.pt

The scenes (:data:`SEED`, :data:`NUM_SCENES` scenes of :data:`SCENE_SIZE` with disparities in
:data:`SCENE_DISPARITY`) are synthetic, from a seed the default model was never trained on (it was
trained on seed 0), at the size the demo runs Motorcycle (250×370, scale 0.5) and in the default's
training disparity range. :func:`~evidential_fusion.engine.calibrate.fit_calibration` fits one
quantile recalibration per output (pcwnet, sttr, fused); the result is ``model.calibration`` in the
written file, applied by every command that loads it (switch it off with ``--raw-uncertainty`` where
the command has it, or ``evidential_fusion.calibration.set_calibration_enabled(model, False)``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from evidential_fusion.calibration import CALIBRATION_PREFIX
from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset
from evidential_fusion.engine.calibrate import DEFAULT_PIXELS_PER_IMAGE, fit_calibration

from .preprocess import normalize_images
from .pretrained import DEFAULT_MODEL, _model_from_payload, export_model, read_model_file

SEED = 2104
NUM_SCENES = 64
SCENE_SIZE = (250, 370)
SCENE_DISPARITY = (1.0, 44.0)


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).parent).stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


def calibrate_model_file(
    source: str | os.PathLike,
    output: str | os.PathLike,
    *,
    num_scenes: int = NUM_SCENES,
    seed: int = SEED,
    size: tuple[int, int] = SCENE_SIZE,
    disparity: tuple[float, float] = SCENE_DISPARITY,
    pixels_per_image: int = DEFAULT_PIXELS_PER_IMAGE,
    device: str = "cpu",
    command: str | None = None,
    log: Callable[[str], None] | None = print,
) -> dict[str, Any]:
    """Fit the calibration of the model file ``source`` on synthetic scenes and write ``output``: the
    same configuration, the same stored weights (checked tensor by tensor), the metadata plus a
    ``"calibration"`` record, and the ``calibration.*`` tensors. Returns that record.

    Raises:
        CheckpointError: ``source`` is not a model file of this project.
    """
    payload = read_model_file(source)
    model, metadata = _model_from_payload(payload, source)
    config = SyntheticSceneConfig(height=size[0], width=size[1], disparity_range=tuple(disparity))
    data = SyntheticStereoDataset(num_scenes, config, seed=seed)
    describe = {"dataset": "SyntheticStereoDataset", "num_scenes": num_scenes, "seed": seed,
                "size": list(size), "disparity_range": list(disparity)}
    started = time.perf_counter()
    calibration = fit_calibration(model, data, preprocess=normalize_images, device=device,
                                  pixels_per_image=pixels_per_image, log=log, describe=describe)
    seconds = time.perf_counter() - started
    record = {**calibration.report, "seconds": round(seconds, 1), "command": command,
              "commit": _commit(), "torch": torch.__version__, "threads": torch.get_num_threads()}
    model.calibration = calibration.to("cpu")
    stored_dtype = next(v.dtype for k, v in payload["state_dict"].items() if v.is_floating_point())
    export_model(model, payload["config"], output, {**metadata, "calibration": record}, dtype=stored_dtype)
    written = read_model_file(output)["state_dict"]
    for key, value in payload["state_dict"].items():
        if key.startswith(CALIBRATION_PREFIX):
            continue
        if key not in written or written[key].dtype != value.dtype or not torch.equal(written[key], value):
            raise CheckpointError(f"re-export changed the stored tensor {key!r}; {output} is not trustworthy")
    if log is not None:
        log(f"calibration fitted in {seconds:.0f} s on {calibration.report['num_pixels']} pixels of {num_scenes} "
            f"scenes; written to {output}")
    return record


def _size(text: str) -> tuple[int, int]:
    height, _, width = text.lower().partition("x")
    return int(height), int(width)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of the calibrate command (for ``python -m backbones.elfnet.calibrate`` and a CLI
    subcommand ``elfnet calibrate`` alike)."""
    parser.add_argument("--checkpoint", default="default", help="model file to calibrate ('default': the shipped one)")
    parser.add_argument("--output", required=True, help="model file to write (may be the input)")
    parser.add_argument("--num-scenes", type=int, default=NUM_SCENES)
    parser.add_argument("--seed", type=int, default=SEED, help="synthetic scene seed (never one used in training)")
    parser.add_argument("--size", type=_size, default=SCENE_SIZE, metavar="HxW")
    parser.add_argument("--disparity", type=float, nargs=2, default=SCENE_DISPARITY, metavar=("LOW", "HIGH"))
    parser.add_argument("--pixels-per-image", type=int, default=DEFAULT_PIXELS_PER_IMAGE)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    return parser


def run(args: argparse.Namespace, command: str | None = None) -> int:
    """Run the calibrate command for parsed ``args`` (see :func:`add_arguments`)."""
    torch.set_num_threads(args.threads)
    source = DEFAULT_MODEL if args.checkpoint == "default" else Path(args.checkpoint)
    calibrate_model_file(source, args.output, num_scenes=args.num_scenes, seed=args.seed, size=tuple(args.size),
                         disparity=tuple(args.disparity), pixels_per_image=args.pixels_per_image, device=args.device,
                         command=command)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m backbones.elfnet.calibrate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    args = add_arguments(parser).parse_args(argv)
    command = "python -m backbones.elfnet.calibrate " + " ".join(argv if argv is not None else sys.argv[1:])
    return run(args, command)


if __name__ == "__main__":
    raise SystemExit(main())
