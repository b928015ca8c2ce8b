"""``torch.utils.data.Dataset`` classes over the real datasets, all returning :class:`StereoSample`.

Construction finds the files and checks that every required one exists, so a wrong root or an
incomplete download fails at once with a :class:`FileNotFoundError` naming the first missing paths;
a damaged file raises :class:`~.errors.DataFormatError` when its item is read. Use
:func:`~.sample.collate_stereo` as the ``DataLoader``'s ``collate_fn``.

Augmentation is seeded per item: with ``seed`` set, item ``i`` in epoch ``e`` (see :meth:`set_epoch`)
is augmented by a generator seeded with ``(seed, e, i)`` — reproducible whatever the worker count;
with ``seed=None`` it is fresh randomness every time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from evidential_fusion.data.eth3d import discover_eth3d, load_eth3d_record
from evidential_fusion.data.kitti import discover_kitti, load_kitti_record
from evidential_fusion.data.middlebury import discover_middlebury_scenes, load_middlebury_scene
from evidential_fusion.data.sample import StereoSample
from evidential_fusion.data.sceneflow import discover_sceneflow, load_sceneflow_record

Transform = Callable[[StereoSample, np.random.Generator], StereoSample]
_REPORTED_MISSING = 5


def _require_files(paths: Sequence[Path], what: str) -> None:
    missing = [p for p in paths if not Path(p).is_file()]
    if missing:
        shown = "\n  ".join(str(p) for p in missing[:_REPORTED_MISSING])
        more = f"\n  … and {len(missing) - _REPORTED_MISSING} more" if len(missing) > _REPORTED_MISSING else ""
        raise FileNotFoundError(f"{what}: {len(missing)} required file(s) missing:\n  {shown}{more}")


class StereoFileDataset(Dataset):
    """Items ``loader(records[i])``, optionally augmented by ``transform(sample, rng)``."""

    def __init__(self, records: Sequence[Any], loader: Callable[[Any], StereoSample],
                 transform: Transform | None = None, seed: int | None = None) -> None:
        self.records = list(records)
        self.loader = loader
        self.transform = transform
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation stream (call once per epoch, like ``DistributedSampler``)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> StereoSample:
        sample = self.loader(self.records[index])
        if self.transform is not None:
            rng = np.random.default_rng(None if self.seed is None else [self.seed, self.epoch, index % len(self)])
            sample = self.transform(sample, rng)
        return sample


class Middlebury2014Dataset(StereoFileDataset):
    """Middlebury 2014 / MiddEval3 scenes (see :mod:`~.middlebury` for the layout)."""

    def __init__(self, root: str | Path, split: str = "training", resolution: str = "Q",
                 transform: Transform | None = None, seed: int | None = None) -> None:
        scenes = discover_middlebury_scenes(root, split=split, resolution=resolution)
        required = [s / name for s in scenes for name in ("im0.png", "im1.png")]
        _require_files(required, f"Middlebury 2014 ({root}, {split}{resolution})")
        if split == "training":
            no_truth = [s for s in scenes if not ((s / "disp0GT.pfm").is_file() or (s / "disp0.pfm").is_file())]
            if no_truth:
                raise FileNotFoundError(
                    f"Middlebury 2014 ({root}, {split}{resolution}): {len(no_truth)} scene(s) have no ground truth, "
                    f"e.g. {no_truth[0]}: expected disp0GT.pfm (MiddEval3) or disp0.pfm (full-size 2014 release)")
        super().__init__(scenes, partial(load_middlebury_scene, with_ground_truth=split == "training"),
                         transform, seed)


class SceneFlowDataset(StereoFileDataset):
    """Scene Flow frames (FlyingThings3D full or subset layout, Monkaa, Driving; see :mod:`~.sceneflow`)."""

    def __init__(self, root: str | Path, pass_name: str = "final", split: str | None = "train",
                 layout: str = "auto", derive_occlusion: bool = True,
                 transform: Transform | None = None, seed: int | None = None) -> None:
        records = discover_sceneflow(root, pass_name=pass_name, split=split, layout=layout)
        required = [p for r in records for p in (r.right, r.disparity, r.disparity_right)]
        _require_files(required, f"Scene Flow ({root}, {pass_name} pass, split {split})")
        super().__init__(records, partial(load_sceneflow_record, derive_occlusion=derive_occlusion),
                         transform, seed)


class KittiDataset(StereoFileDataset):
    """KITTI 2012 or 2015 reference frames (see :mod:`~.kitti`)."""

    def __init__(self, root: str | Path, year: int = 2015, split: str = "train",
                 transform: Transform | None = None, seed: int | None = None) -> None:
        records = discover_kitti(root, year=year, split=split)
        required = [r.right for r in records] + [r.disparity_occ for r in records if r.disparity_occ is not None]
        _require_files(required, f"KITTI {year} ({root}, {split})")
        super().__init__(records, partial(load_kitti_record, year=year), transform, seed)


class Eth3dDataset(StereoFileDataset):
    """ETH3D two-view scenes (see :mod:`~.eth3d`)."""

    def __init__(self, root: str | Path, split: str = "train",
                 transform: Transform | None = None, seed: int | None = None) -> None:
        records = discover_eth3d(root, split=split)
        required = [r.images / "im1.png" for r in records]
        required += [r.ground_truth / "disp0GT.pfm" for r in records if r.ground_truth is not None]
        _require_files(required, f"ETH3D ({root}, {split})")
        super().__init__(records, load_eth3d_record, transform, seed)
