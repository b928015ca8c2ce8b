"""Scene Flow datasets (FlyingThings3D, Monkaa, Driving): file discovery and reading one frame.

Two on-disk layouts are recognised (``root`` is the folder that holds the top-level folders below):

*full* — the original release::

    root/frames_{clean,final}pass/<split>/<...>/{left,right}/<frame>.png     e.g. TRAIN/A/0000/left/0006.png
    root/disparity/<split>/<...>/{left,right}/<frame>.pfm

  with ``<split>`` = ``TRAIN``/``TEST`` for FlyingThings3D (Monkaa/Driving have no split level: pass
  ``split=None``). This layout ships no occlusion maps; they are then estimated by a left/right
  consistency check (``derive_occlusion=True``, see :func:`~.geometry.occlusion_from_consistency`).

*subset* — the "FlyingThings3D_subset" release, which has occlusion maps::

    root/{train,val}/image_{clean,final}/{left,right}/<frame>.png
    root/{train,val}/disparity/{left,right}/<frame>.pfm
    root/{train,val}/disparity_occlusions/{left,right}/<frame>.png          non-zero = occluded

Left disparities are positive (``x_right = x_left − d``); Scene Flow ground truth is dense, so
``valid`` is True wherever the PFM value is finite.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evidential_fusion.data.geometry import left_out_of_view, occlusion_from_consistency, right_out_of_view
from evidential_fusion.data.image_io import read_gray_u8, read_rgb
from evidential_fusion.data.middlebury import read_pfm_disparity
from evidential_fusion.data.sample import StereoSample

PASSES = ("clean", "final")
_FULL_SPLITS = {"train": "TRAIN", "test": "TEST"}
_SUBSET_SPLITS = {"train": "train", "test": "val", "val": "val"}


@dataclass(frozen=True)
class SceneFlowRecord:
    """Paths of one Scene Flow frame; occlusion paths are None where the layout has none."""

    name: str
    left: Path
    right: Path
    disparity: Path
    disparity_right: Path
    occlusion: Path | None = None
    occlusion_right: Path | None = None


def detect_sceneflow_layout(root: str | Path) -> str:
    """``"full"`` or ``"subset"`` according to the folders found under ``root``."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"Scene Flow root not found: {root}")
    if any((root / f"frames_{p}pass").is_dir() for p in PASSES):
        return "full"
    if any((root / s / f"image_{p}").is_dir() for s in ("train", "val") for p in PASSES):
        return "subset"
    raise FileNotFoundError(
        f"{root} is not a Scene Flow root: expected frames_cleanpass/ or frames_finalpass/ (full release) "
        "or train/image_clean/ (FlyingThings3D_subset)")


def _full_records(root: Path, pass_name: str, split: str | None) -> list[SceneFlowRecord]:
    frames = root / f"frames_{pass_name}pass"
    if split is not None:
        if split not in _FULL_SPLITS:
            raise ValueError(f"split must be one of {sorted(_FULL_SPLITS)} or None, got {split!r}")
        frames = frames / _FULL_SPLITS[split]
    if not frames.is_dir():
        raise FileNotFoundError(f"Scene Flow image folder not found: {frames}")
    records = []
    for left in sorted(frames.rglob("left/*.png")):
        relative = left.relative_to(root / f"frames_{pass_name}pass")
        right = left.parent.parent / "right" / left.name
        disparity = (root / "disparity" / relative).with_suffix(".pfm")
        disparity_right = disparity.parent.parent / "right" / disparity.name
        name = str(relative.with_suffix(""))
        records.append(SceneFlowRecord(name, left, right, disparity, disparity_right))
    return records


def _subset_records(root: Path, pass_name: str, split: str) -> list[SceneFlowRecord]:
    if split not in _SUBSET_SPLITS:
        raise ValueError(f"split must be one of {sorted(_SUBSET_SPLITS)}, got {split!r}")
    base = root / _SUBSET_SPLITS[split]
    images = base / f"image_{pass_name}" / "left"
    if not images.is_dir():
        raise FileNotFoundError(f"Scene Flow image folder not found: {images}")
    records = []
    for left in sorted(images.glob("*.png")):
        stem = left.stem
        occ_left = base / "disparity_occlusions" / "left" / f"{stem}.png"
        occ_right = base / "disparity_occlusions" / "right" / f"{stem}.png"
        records.append(SceneFlowRecord(
            name=f"{base.name}/{stem}",
            left=left,
            right=base / f"image_{pass_name}" / "right" / left.name,
            disparity=base / "disparity" / "left" / f"{stem}.pfm",
            disparity_right=base / "disparity" / "right" / f"{stem}.pfm",
            occlusion=occ_left if occ_left.is_file() else None,
            occlusion_right=occ_right if occ_right.is_file() else None,
        ))
    return records


def discover_sceneflow(
    root: str | Path, pass_name: str = "clean", split: str | None = "train", layout: str = "auto"
) -> list[SceneFlowRecord]:
    """All frames of one pass and split, sorted by path.

    Args:
        root: dataset root (see the module docstring).
        pass_name: ``"clean"`` or ``"final"``.
        split: ``"train"``/``"test"`` (subset: ``"test"`` means its ``val`` folder); None = every
            frame of a full-layout root (Monkaa, Driving).
        layout: ``"auto"``, ``"full"`` or ``"subset"``.
    """
    root = Path(root)
    if pass_name not in PASSES:
        raise ValueError(f"pass_name must be one of {PASSES}, got {pass_name!r}")
    if layout == "auto":
        layout = detect_sceneflow_layout(root)
    if layout == "full":
        records = _full_records(root, pass_name, split)
    elif layout == "subset":
        if split is None:
            raise ValueError("the FlyingThings3D_subset layout needs split='train' or 'test'")
        records = _subset_records(root, pass_name, split)
    else:
        raise ValueError(f"layout must be 'auto', 'full' or 'subset', got {layout!r}")
    if not records:
        raise FileNotFoundError(f"no Scene Flow frames found under {root} (pass={pass_name}, split={split})")
    return records


def _read_occlusion_png(path: Path) -> np.ndarray:
    return read_gray_u8(path) > 0


def load_sceneflow_record(record: SceneFlowRecord, derive_occlusion: bool = True) -> StereoSample:
    """Read one frame into a :class:`StereoSample` with both views' ground truth.

    Occlusion comes from the layout's maps when present (pixels out of the other view are added);
    otherwise from a consistency check if ``derive_occlusion``, else it is None.
    """
    left, right = read_rgb(record.left), read_rgb(record.right)
    disparity, valid = read_pfm_disparity(record.disparity)
    disparity_right, valid_right = read_pfm_disparity(record.disparity_right)
    for name, array in (("right image", right), ("left disparity", disparity), ("right disparity", disparity_right)):
        if array.shape[:2] != left.shape[:2]:
            raise ValueError(f"{record.name}: {name} has shape {array.shape[:2]}, left image {left.shape[:2]}")
    if record.occlusion is not None and record.occlusion_right is not None:
        occlusion = _read_occlusion_png(record.occlusion) | (left_out_of_view(disparity) & valid)
        occlusion_right = _read_occlusion_png(record.occlusion_right) | (right_out_of_view(disparity_right)
                                                                         & valid_right)
    elif derive_occlusion:
        occlusion = occlusion_from_consistency(disparity, disparity_right, valid, valid_right)
        occlusion_right = occlusion_from_consistency(
            disparity_right[:, ::-1], disparity[:, ::-1], valid_right[:, ::-1], valid[:, ::-1])[:, ::-1].copy()
    else:
        occlusion = occlusion_right = None
    return StereoSample(
        left=left, right=right, disparity=disparity, valid=valid, occlusion=occlusion,
        disparity_right=disparity_right, valid_right=valid_right, occlusion_right=occlusion_right,
        meta={"dataset": "sceneflow", "name": record.name, "left_path": str(record.left)},
    )
