"""Fit the post-hoc calibration of an ELFNet model file on held-out synthetic scenes and store it in
the file (the weights are copied unchanged): one command.

    python -m evidential_fusion_backbones.elfnet.calibrate --checkpoint default --output calibrated.pt
    python -m evidential_fusion_backbones.elfnet.calibrate --checkpoint default \
        --output backbones/elfnet/default/elfnet_lite_synthetic.pt

The scenes (:data:`SCENES`: 64 scenes of 250×370 with disparities in 1-44 px, seed 2104) are
synthetic, from a seed the default model was never trained on (it was trained on seed 0), at the size
the demo runs Motorcycle (250×370, scale 0.5) and in the default's training disparity range.
:func:`~evidential_fusion.engine.calibrate.fit_on_synthetic_scenes` fits one quantile recalibration
per output (pcwnet, sttr, fused; ``--family symmetric`` for the symmetric map); the result is
``model.calibration`` in the written file, applied by every command that loads it (switch it off with
``--raw-uncertainty`` where the command has it, or
``evidential_fusion.calibration.set_calibration_enabled(model, False)``).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from evidential_fusion.calibration import CALIBRATION_PREFIX
from evidential_fusion.checkpoint import CheckpointError
from evidential_fusion.engine.calibrate import (
    DEFAULT_PIXELS_PER_IMAGE,
    SyntheticScenes,
    add_synthetic_calibration_arguments,
    fit_on_synthetic_scenes,
    scenes_from_arguments,
)

from .preprocess import normalize_images
from .pretrained import DEFAULT_MODEL, _model_from_payload, export_model, read_model_file

SCENES = SyntheticScenes(num_scenes=64, seed=2104, size=(250, 370), disparity=(1.0, 44.0))
FAMILY = "quantile"


def calibrate_model_file(
    source: str | os.PathLike,
    output: str | os.PathLike,
    *,
    scenes: SyntheticScenes = SCENES,
    family: str = FAMILY,
    pixels_per_image: int = DEFAULT_PIXELS_PER_IMAGE,
    device: str = "cpu",
    command: str | None = None,
    log: Callable[[str], None] | None = print,
) -> dict[str, Any]:
    """Fit the calibration (``family``) of the model file ``source`` on ``scenes`` and write
    ``output``: the same configuration, the same stored weights (checked tensor by tensor), the
    metadata plus a ``"calibration"`` record, and the ``calibration.*`` tensors. Returns that record.

    Raises:
        CheckpointError: ``source`` is not a model file of this project, or the re-export changed a
            stored weight.
    """
    payload = read_model_file(source)
    model, metadata = _model_from_payload(payload, source)
    calibration, record = fit_on_synthetic_scenes(model, scenes, family=family, pixels_per_image=pixels_per_image,
                                                  preprocess=normalize_images, device=device, command=command,
                                                  log=log)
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
        log(f"written to {output}")
    return record


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of the calibrate command (for ``python -m evidential_fusion_backbones.elfnet.calibrate`` and a CLI
    subcommand ``elfnet calibrate`` alike)."""
    parser.add_argument("--checkpoint", default="default",
                        help="model file to calibrate ('default': the shipped ELFNet-lite, backbones/elfnet/default/)")
    parser.add_argument("--output", required=True, help="model file to write (may be the input)")
    return add_synthetic_calibration_arguments(parser, SCENES, FAMILY)


def run(args: argparse.Namespace, command: str | None = None) -> int:
    """Run the calibrate command for parsed ``args`` (see :func:`add_arguments`)."""
    torch.set_num_threads(args.threads)
    source = DEFAULT_MODEL if args.checkpoint == "default" else Path(args.checkpoint)
    calibrate_model_file(source, args.output, scenes=scenes_from_arguments(args), family=args.family,
                         pixels_per_image=args.pixels_per_image, device=args.device, command=command)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evidential_fusion_backbones.elfnet.calibrate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    args = add_arguments(parser).parse_args(argv)
    command = ("python -m evidential_fusion_backbones.elfnet.calibrate "
               + " ".join(argv if argv is not None else sys.argv[1:]))
    return run(args, command)


if __name__ == "__main__":
    raise SystemExit(main())
