"""ETH3D low-res two-view stereo: the Middlebury file conventions split over two folders.

Layout (``root`` holds both downloads)::

    root/two_view_training/<scene>/im0.png, im1.png, calib.txt
    root/two_view_training_gt/<scene>/disp0GT.pfm (inf = unknown), mask0nocc.png (255/128/0)
    root/two_view_test/<scene>/im0.png, im1.png, calib.txt
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from evidential_fusion.data.image_io import read_rgb
from evidential_fusion.data.middlebury import read_middlebury_calib, read_nocc_mask, read_pfm_disparity
from evidential_fusion.data.sample import StereoSample

_SPLITS = {"train": "two_view_training", "test": "two_view_test"}


@dataclass(frozen=True)
class Eth3dRecord:
    """Folders of one ETH3D scene; ``ground_truth`` is None on the test split."""

    name: str
    images: Path
    ground_truth: Path | None


def discover_eth3d(root: str | Path, split: str = "train") -> list[Eth3dRecord]:
    """Scenes of the ETH3D two-view ``split`` (``"train"`` or ``"test"``), sorted by name."""
    if split not in _SPLITS:
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    root = Path(root)
    images_root = root / _SPLITS[split]
    if not images_root.is_dir():
        raise FileNotFoundError(f"ETH3D folder not found: {images_root}")
    gt_root = root / "two_view_training_gt" if split == "train" else None
    if gt_root is not None and not gt_root.is_dir():
        raise FileNotFoundError(f"ETH3D ground-truth folder not found: {gt_root}")
    records = [Eth3dRecord(p.name, p, None if gt_root is None else gt_root / p.name)
               for p in sorted(images_root.iterdir()) if (p / "im0.png").is_file()]
    if not records:
        raise FileNotFoundError(f"no ETH3D scenes (…/<scene>/im0.png) under {images_root}")
    return records


def load_eth3d_record(record: Eth3dRecord) -> StereoSample:
    """Read one ETH3D scene into a :class:`StereoSample` (``meta['calib']`` from ``calib.txt``)."""
    left, right = read_rgb(record.images / "im0.png"), read_rgb(record.images / "im1.png")
    disparity = valid = occlusion = None
    if record.ground_truth is not None:
        disparity, valid = read_pfm_disparity(record.ground_truth / "disp0GT.pfm")
        mask = record.ground_truth / "mask0nocc.png"
        if mask.is_file():
            occluded, known = read_nocc_mask(mask)
            occlusion = occluded & known
    calib_path = record.images / "calib.txt"
    calib = read_middlebury_calib(calib_path) if calib_path.is_file() else None
    return StereoSample(
        left=left, right=right, disparity=disparity, valid=valid, occlusion=occlusion,
        meta={"dataset": "eth3d", "name": record.name, "calib": calib},
    )
