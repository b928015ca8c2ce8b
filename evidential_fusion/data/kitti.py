"""KITTI 2012 and 2015 stereo benchmarks: file discovery and reading one frame.

Layouts (``root`` = the folder that holds ``training/`` and ``testing/``)::

    KITTI 2015: training/image_2/000000_10.png   left colour     testing/ has the images only
                training/image_3/000000_10.png   right colour
                training/disp_occ_0/000000_10.png  all pixels with ground truth (16-bit, /256, 0 = none)
                training/disp_noc_0/000000_10.png  non-occluded pixels only
    KITTI 2012: training/colored_0/, colored_1/, disp_occ/, disp_noc/   (same naming)

Only the reference frames ``*_10.png`` have ground truth. The sample's disparity and ``valid`` come
from ``disp_occ``; ``occlusion`` is the set of pixels that ``disp_occ`` has and ``disp_noc`` lacks
(the benchmark's "occluded" region), so ``valid & ~occlusion`` is exactly the ``noc`` evaluation mask.
Pixels without ground truth are never marked occluded. KITTI has no right-view ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from evidential_fusion.data.image_io import read_rgb
from evidential_fusion.data.kitti_png import read_kitti_disparity
from evidential_fusion.data.sample import StereoSample

_FOLDERS = {
    2015: {"left": "image_2", "right": "image_3", "occ": "disp_occ_0", "noc": "disp_noc_0"},
    2012: {"left": "colored_0", "right": "colored_1", "occ": "disp_occ", "noc": "disp_noc"},
}
_SPLITS = {"train": "training", "training": "training", "test": "testing", "testing": "testing"}


@dataclass(frozen=True)
class KittiRecord:
    """Paths of one KITTI frame; ground-truth paths are None on the test split."""

    name: str
    left: Path
    right: Path
    disparity_occ: Path | None
    disparity_noc: Path | None


def discover_kitti(root: str | Path, year: int = 2015, split: str = "train") -> list[KittiRecord]:
    """Reference frames (``*_10.png``) of KITTI ``year`` (2012 or 2015), sorted by name."""
    if year not in _FOLDERS:
        raise ValueError(f"year must be 2012 or 2015, got {year!r}")
    if split not in _SPLITS:
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    root = Path(root)
    folders = _FOLDERS[year]
    base = root / _SPLITS[split]
    left_folder = base / folders["left"]
    if not left_folder.is_dir():
        raise FileNotFoundError(
            f"KITTI {year} folder not found: {left_folder} (expected {root}/{_SPLITS[split]}/{folders['left']}/"
            "000000_10.png)")
    has_gt = _SPLITS[split] == "training"
    records = []
    for left in sorted(left_folder.glob("*_10.png")):
        records.append(KittiRecord(
            name=left.stem,
            left=left,
            right=base / folders["right"] / left.name,
            disparity_occ=base / folders["occ"] / left.name if has_gt else None,
            disparity_noc=base / folders["noc"] / left.name if has_gt else None,
        ))
    if not records:
        raise FileNotFoundError(f"no *_10.png frames in {left_folder}")
    return records


def load_kitti_record(record: KittiRecord, year: int | None = None) -> StereoSample:
    """Read one frame; ``disp_noc`` is optional (without it ``occlusion`` is None)."""
    left, right = read_rgb(record.left), read_rgb(record.right)
    if left.shape != right.shape:
        raise ValueError(f"KITTI {record.name}: left {left.shape} and right {right.shape} differ in size")
    disparity = valid = occlusion = None
    if record.disparity_occ is not None:
        disparity, valid = read_kitti_disparity(record.disparity_occ)
        if disparity.shape != left.shape[:2]:
            raise ValueError(f"{record.disparity_occ}: shape {disparity.shape} differs from image {left.shape[:2]}")
        if record.disparity_noc is not None and record.disparity_noc.is_file():
            _, valid_noc = read_kitti_disparity(record.disparity_noc)
            if valid_noc.shape != valid.shape:
                raise ValueError(f"{record.disparity_noc}: shape {valid_noc.shape} differs from {valid.shape}")
            occlusion = valid & ~valid_noc
    return StereoSample(
        left=left, right=right, disparity=disparity, valid=valid, occlusion=occlusion,
        meta={"dataset": f"kitti{year}" if year else "kitti", "name": record.name, "left_path": str(record.left)},
    )
