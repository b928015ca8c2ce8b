"""ELFNet's entries in the model zoo: ``elfnet`` (the official configuration), ``elfnet_lite``,
``elfnet_psm`` (PSMNet ⊕ STTR-lite on PSMNet's features; weight set ``photo``, trained on photo-based
scenes by ``backbones/elfnet/train_psm.py``) and ``elfnet_psm_sgbm`` (the same with OpenCV SGBM as a
third branch, trained by ``backbones/elfnet/train_psm_sgbm.py``).

    from evidential_fusion import create_model
    model = create_model("elfnet_psm.photo")                               # the shipped default
    model = create_model("elfnet_lite.synthetic")                          # the earlier default
    model = create_model("elfnet.reference_seed0")                         # untrained parity weights
    model = create_model("elfnet", checkpoint_path="elfnet_pretrain.tar")  # an official checkpoint

Importing this module registers them (the entry points of the group ``evidential_fusion.models`` do
it on first use). Each composition declares its input contract itself (:class:`~.model.ELFNet`,
:class:`~.psm.ELFNetPSM`: ImageNet normalisation, the branch's range, STTR's ground truth, the Scene
Flow augmentation); the weight sets add what is theirs: the range they were trained for and the scenes
their calibration was fitted on.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from evidential_fusion.compose import EvidentialFusion
from evidential_fusion.contract import InputContract
from evidential_fusion.weights_file import load_weights_file
from evidential_fusion.zoo import WeightSet, register_model, register_weights, set_default_model

from .calibrate import SCENES as LITE_CALIBRATION_SCENES
from .lite import LITE_CONFIG
from .model import build_elfnet
from .pretrained import DEFAULT_MODEL
from .psm_report import PHOTO_CALIBRATION
from .reference_weights import make_reference_state_dict

#: ELFNet-PSM trained on photo-based scenes (``make default-model``), shipped with its card and log.
PSM_PHOTO_MODEL = Path(__file__).with_name("psm_photo") / "elfnet_psm_photo.pt"

PROJECT_LICENCE = "MIT (this project)"

#: ELFNet-lite's shipped weights: trained with PCWNet's 48-px cost volume on scenes of 1-44 px
#: (``make lite-model``), calibrated on :data:`~.calibrate.SCENES`.
LITE_SYNTHETIC_CARD = InputContract(max_disparity=LITE_CONFIG["pcwnet"]["max_disp"],
                                    calibration_scenes=LITE_CALIBRATION_SCENES)
#: ELFNet-PSM's shipped weights: its attention branch trained on photo scenes with disparities below
#: 33 px (``make default-model``: ``train_psm --max-disparity 33``), so the demo runs at half size; its
#: calibration was fitted at export on photo scenes of the training photographs (``PHOTO_CALIBRATION``).
PSM_PHOTO_CARD = InputContract(max_disparity=33.0, calibration_scenes=PHOTO_CALIBRATION)


def build_elfnet_model(pcwnet: Mapping[str, Any] | None = None,
                       sttr: Mapping[str, Any] | None = None) -> EvidentialFusion:
    """ELFNet, PCWNet ⊕ STTR, with each branch's keyword configuration (official defaults)."""
    return build_elfnet(pcwnet=pcwnet, sttr=sttr)


def build_elfnet_lite_model(pcwnet: Mapping[str, Any] | None = None,
                            sttr: Mapping[str, Any] | None = None) -> EvidentialFusion:
    """ELFNet-lite (``backbones/elfnet/lite.py``): the reduced configuration, overridable per branch."""
    return build_elfnet(pcwnet={**LITE_CONFIG["pcwnet"], **dict(pcwnet or {})},
                        sttr={**LITE_CONFIG["sttr"], **dict(sttr or {})}, recipe="elfnet_lite")


def build_elfnet_psm_model(psmnet: Mapping[str, Any] | None = None,
                           sttr: Mapping[str, Any] | None = None) -> EvidentialFusion:
    """ELFNet-PSM (``backbones/elfnet/psm.py``) with random weights, each branch's configuration
    overriding :data:`~.psm.PSM_CONFIG`."""
    from .psm import PSM_CONFIG, build_elfnet_psm

    return build_elfnet_psm({"psmnet": {**PSM_CONFIG["psmnet"], **dict(psmnet or {})},
                             "sttr": {**PSM_CONFIG["sttr"], **dict(sttr or {})}})


def build_elfnet_psm_sgbm_model(psmnet: Mapping[str, Any] | None = None, sttr: Mapping[str, Any] | None = None,
                                classical: Mapping[str, Any] | None = None) -> EvidentialFusion:
    """ELFNet-PSM + SGBM (``backbones/elfnet/psm.py``) with random weights, each branch's configuration
    overriding :data:`~.psm.PSM_SGBM_CONFIG`."""
    from .psm import PSM_SGBM_CONFIG, build_elfnet_psm_sgbm

    overrides = {"psmnet": psmnet, "sttr": sttr, "classical": classical}
    return build_elfnet_psm_sgbm({name: {**PSM_SGBM_CONFIG[name], **dict(overrides[name] or {})}
                                  for name in PSM_SGBM_CONFIG})


def elfnet_checkpoint_filter(state: dict[str, Tensor], model: nn.Module) -> dict[str, Tensor]:
    """An official ELFNet ``.tar``/``.pth`` (or a plain state dict) mapped onto ``model``, the
    configuration the user named (:func:`~.checkpoint.checkpoint_filter_fn`): the filter of ``elfnet``
    and ``elfnet_lite`` on the ``create_model(name, checkpoint_path=...)`` path.

    Raises:
        CheckpointError: it is no ELFNet checkpoint, or is one of the other known configuration
            (the line names the ``--model`` that loads it).
    """
    from evidential_fusion.checkpoint import CheckpointError, compare_keys

    from .checkpoint import checkpoint_filter_fn, official_state_to_model

    try:
        mapped = checkpoint_filter_fn(state, model)
        problem = None if compare_keys(mapped, model.state_dict()).ok else "it does not fit"
    except CheckpointError as err:
        mapped, problem = {}, str(err)
    if problem is None:
        return mapped
    for name, build in (("elfnet", build_elfnet_model), ("elfnet_lite", build_elfnet_lite_model)):
        if compare_keys(official_state_to_model(state, model), build().state_dict()).ok:
            raise CheckpointError(f"it holds the weights of {name}, not of the configuration named: load it with "
                                  f"--model {name} --checkpoint FILE (create_model({name!r}, checkpoint_path=...))")
    if mapped:
        return mapped  # the strict load then names every key that does not fit
    raise CheckpointError(problem)


def _load_reference(model: EvidentialFusion) -> None:
    from .checkpoint import load_official_checkpoint

    load_official_checkpoint(model, make_reference_state_dict(0))


def _load_psmnet_trunk(model: EvidentialFusion) -> None:
    """PSMNet's KITTI 2015 trunk into the PCWNet branch (the rest keeps its fresh initialisation)."""
    from evidential_fusion_backbones.psmnet.weights import fetch_kitti2015_weights

    from .lite import load_psmnet_trunk

    load_psmnet_trunk(model, fetch_kitti2015_weights())


def _load_psm_photo(model: EvidentialFusion) -> None:
    """The shipped ELFNet-PSM trained on photo scenes, with its calibration, into the model the zoo built
    (the file's weights and calibration only: the model is not built a second time from the file)."""
    load_weights_file(model, PSM_PHOTO_MODEL)


def _load_default(model: EvidentialFusion) -> None:
    """The shipped ELFNet-lite file's weights and calibration into the model the zoo built."""
    load_weights_file(model, DEFAULT_MODEL)


register_model("elfnet", build_elfnet_model, checkpoint_filter=elfnet_checkpoint_filter,
               description="ELFNet (Lou et al., ICCV 2023): PCWNet ⊕ STTR, the official configuration")
register_model("elfnet_lite", build_elfnet_lite_model, checkpoint_filter=elfnet_checkpoint_filter,
               description="ELFNet-lite: a reduced ELFNet that trains on two CPU cores")
register_weights("elfnet", WeightSet(
    "reference_seed0", source="generated by backbones/elfnet/reference_weights.py from seed 0", kind="generated",
    licence=PROJECT_LICENCE, trained_on="nothing (untrained): deterministic weights that prove numerical parity "
    "with the official code", load=_load_reference))
register_weights("elfnet_lite", WeightSet(
    "synthetic", source=f"file shipped in the package: backbones/elfnet/default/{DEFAULT_MODEL.name}", kind="file",
    licence=f"{PROJECT_LICENCE}; its frozen PCWNet trunk is PSMNet's KITTI 2015 release (MIT)",
    trained_on="800 synthetic scenes (128x256, disparities 1-44 px, seed 0), trunk from PSMNet's KITTI 2015 "
    "weights; see backbones/elfnet/default/MODEL_CARD.md", load=_load_default, contract=LITE_SYNTHETIC_CARD))
register_weights("elfnet_lite", WeightSet(
    "psmnet_trunk", source="the PCWNet trunk from PSMNet's KITTI 2015 release (the pinned, checksum-verified fetch "
    "of `python -m evidential_fusion_backbones.psmnet`); every other weight freshly initialised", kind="download",
    licence="PSMNet's public release, MIT (JiaRenChang/PSMNet)",
    trained_on="trunk: Scene Flow, then KITTI 2015 (PSMNet's authors); the rest untrained: the starting point of "
    "`make default-model`", load=_load_psmnet_trunk))
register_model("elfnet_psm", build_elfnet_psm_model,
               description="ELFNet-PSM: PSMNet (public KITTI 2015 weights) ⊕ STTR-lite on PSMNet's features")
register_weights("elfnet_psm", WeightSet(
    "photo", source=f"file shipped in the package: backbones/elfnet/psm_photo/{PSM_PHOTO_MODEL.name}", kind="file",
    licence=f"{PROJECT_LICENCE}; its frozen local branch is PSMNet's KITTI 2015 release (MIT)",
    trained_on="800 photo-based scenes of the training photographs (docs/photo_scenes.md), PSMNet frozen with "
    "its public KITTI 2015 weights; see backbones/elfnet/psm_photo/MODEL_CARD.md", load=_load_psm_photo,
    contract=PSM_PHOTO_CARD))
register_model("elfnet_psm_sgbm", build_elfnet_psm_sgbm_model,
               description="ELFNet-PSM + SGBM: PSMNet ⊕ STTR-lite ⊕ OpenCV SGBM, each with an evidence head")
set_default_model("elfnet_psm.photo")
