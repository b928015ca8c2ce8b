"""The datasets the tool opens by name, and the per-sample ``--scale``/``--crop``/``--limit`` view."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from ..contract import DEFAULT_AUGMENTATION, InputContract
from ..data.resize import centre_crop, rescale_sample
from ..data.sample import StereoSample
from .arguments import UsageError


class PreparedDataset:
    """A dataset view with the tool's ``--scale``/``--crop``/``--limit`` applied to each item."""

    def __init__(self, dataset: Any, scale: float = 1.0, crop: tuple[int, int] | None = None,
                 limit: int | None = None) -> None:
        self.dataset, self.scale, self.crop = dataset, scale, crop
        self.length = len(dataset) if limit is None else min(limit, len(dataset))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> StereoSample:
        if not 0 <= index < self.length:
            raise IndexError(index)
        sample = rescale_sample(self.dataset[index], self.scale)
        return sample if self.crop is None else centre_crop(sample, self.crop)


def open_dataset(args: argparse.Namespace) -> Any:
    """The dataset ``--dataset`` names (with ``--root``, ``--split``...), before ``--scale``/``--crop``."""
    try:
        return _open_dataset(args)
    except ValueError as err:  # a bad split, resolution or size
        raise UsageError(str(err)) from None


def _open_dataset(args: argparse.Namespace) -> Any:
    name = args.dataset
    if name == "motorcycle":
        from ..data import load_sample

        return [load_sample("motorcycle")]
    if name == "synthetic":
        from ..data import SyntheticSceneConfig, SyntheticStereoDataset

        height, width = args.synthetic_size
        config = SyntheticSceneConfig(height=height, width=width, disparity_range=tuple(args.synthetic_disparity))
        return SyntheticStereoDataset(args.num_samples, config, seed=args.seed)
    if args.root is None:
        raise UsageError(f"--dataset {name} needs --root, the folder the dataset was unpacked into")
    from .. import data

    if name == "sceneflow":
        return data.SceneFlowDataset(args.root, pass_name=args.sceneflow_pass, split=args.split or "test")
    if name in ("kitti2012", "kitti2015"):
        return data.KittiDataset(args.root, year=int(name[-4:]), split=args.split or "train")
    if name == "middlebury":
        return data.Middlebury2014Dataset(args.root, split=args.split or "training", resolution=args.resolution)
    return data.Eth3dDataset(args.root, split=args.split or "train")


def dataset_name(args: argparse.Namespace) -> str:
    """``--dataset`` with the resizing applied to it, for tables and logs."""
    parts = [args.dataset]
    if getattr(args, "scale", 1.0) != 1.0:
        parts.append(f"scale {args.scale:g}")
    if getattr(args, "crop", None):
        parts.append(f"centre crop {args.crop[0]}x{args.crop[1]}")
    return parts[0] if len(parts) == 1 else f"{parts[0]} ({', '.join(parts[1:])})"


def training_dataset(args: argparse.Namespace) -> Any:
    """The dataset ``train`` reads (its default split the dataset's training split)."""
    if args.dataset == "motorcycle":
        raise UsageError("--dataset motorcycle is a single evaluation pair; train on synthetic, sceneflow, kitti...")
    if args.dataset == "synthetic":
        args.split = None
    elif args.split is None:
        args.split = {"sceneflow": "train", "middlebury": "training"}.get(args.dataset, "train")
    return open_dataset(args)


def training_augmentation_for(args: argparse.Namespace, contract: InputContract) -> Callable:
    """The augmentation ``train`` applies: the model contract's recipe and crop (``--train-crop``
    replaces the crop; generated synthetic scenes keep their full frame unless it is given). KITTI,
    which has no right-view ground truth to flip with, takes the crop-and-colour recipe with its
    usual 256×512 crop instead.

    Example:
        >>> from evidential_fusion.contract import InputContract, TrainingAugmentation
        >>> contract = InputContract(augmentation=TrainingAugmentation("flip_shift_colour", (64, 96)))
        >>> args = argparse.Namespace(dataset="eth3d", train_crop=None)
        >>> training_augmentation_for(args, contract).transforms[1]
        RandomCrop(height=64, width=96, pad_if_smaller=True)
    """
    from ..data.transforms import kitti_training_augmentation

    crop = tuple(args.train_crop) if args.train_crop else None
    if args.dataset.startswith("kitti"):
        return kitti_training_augmentation(crop or (256, 512))
    declared = contract.augmentation or DEFAULT_AUGMENTATION
    if crop is None and args.dataset != "synthetic":
        crop = declared.crop
    return replace(declared, crop=crop).build()
