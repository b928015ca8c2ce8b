"""Stereo data: readers for the real formats, dataset classes, a bundled real pair, synthetic scenes (flat
textured layers, and pairs made from real photographs by forward warping) and seeded augmentations, all
producing one :class:`StereoSample` (see :mod:`.sample`)."""

from evidential_fusion.data.bundled import available_samples, load_sample
from evidential_fusion.data.datasets import (
    Eth3dDataset,
    KittiDataset,
    Middlebury2014Dataset,
    SceneFlowDataset,
    StereoFileDataset,
)
from evidential_fusion.data.errors import DataFormatError
from evidential_fusion.data.forward_warp import fill_disocclusions, left_occlusion, render_right_view
from evidential_fusion.data.geometry import (
    left_out_of_view,
    occlusion_from_consistency,
    right_out_of_view,
    warp_right_to_left,
)
from evidential_fusion.data.image_io import read_gray_u8, read_rgb, write_rgb
from evidential_fusion.data.kitti_png import read_kitti_disparity, write_kitti_disparity
from evidential_fusion.data.middlebury import (
    MiddleburyCalib,
    load_middlebury_scene,
    parse_middlebury_calib,
    read_middlebury_calib,
    read_nocc_mask,
    read_pfm_disparity,
)
from evidential_fusion.data.normalize import normalize_images
from evidential_fusion.data.optional import MissingOptionalDependencyError
from evidential_fusion.data.pfm import encode_pfm, parse_pfm, read_pfm, write_pfm
from evidential_fusion.data.photo_scenes import (
    PhotoSceneConfig,
    PhotoStereoDataset,
    generate_photo_scene,
    photo_scene_item,
)
from evidential_fusion.data.photos import PHOTO_SOURCES, Photo, PhotoSource, fetch_photos, load_photo_bank
from evidential_fusion.data.sample import StereoSample, collate_stereo
from evidential_fusion.data.synthetic import (
    InfiniteSyntheticStereoDataset,
    SyntheticScene,
    SyntheticSceneConfig,
    SyntheticStereoDataset,
    generate_scene,
)
from evidential_fusion.data.transforms import (
    BrightnessContrast,
    ColourShift,
    Compose,
    GaussianNoise,
    HorizontalFlipSwap,
    OneOf,
    RandomCrop,
    RightShiftRotate,
    crop_colour_augmentation,
    flip_shift_colour_augmentation,
    kitti_training_augmentation,
    training_augmentation,
)

__all__ = [
    "PHOTO_SOURCES",
    "BrightnessContrast",
    "ColourShift",
    "Compose",
    "DataFormatError",
    "Eth3dDataset",
    "GaussianNoise",
    "HorizontalFlipSwap",
    "InfiniteSyntheticStereoDataset",
    "KittiDataset",
    "Middlebury2014Dataset",
    "MiddleburyCalib",
    "MissingOptionalDependencyError",
    "OneOf",
    "Photo",
    "PhotoSceneConfig",
    "PhotoSource",
    "PhotoStereoDataset",
    "RandomCrop",
    "RightShiftRotate",
    "SceneFlowDataset",
    "StereoFileDataset",
    "StereoSample",
    "SyntheticScene",
    "SyntheticSceneConfig",
    "SyntheticStereoDataset",
    "available_samples",
    "collate_stereo",
    "crop_colour_augmentation",
    "encode_pfm",
    "fetch_photos",
    "fill_disocclusions",
    "flip_shift_colour_augmentation",
    "generate_photo_scene",
    "generate_scene",
    "kitti_training_augmentation",
    "left_occlusion",
    "left_out_of_view",
    "load_middlebury_scene",
    "load_photo_bank",
    "load_sample",
    "normalize_images",
    "occlusion_from_consistency",
    "parse_middlebury_calib",
    "parse_pfm",
    "photo_scene_item",
    "read_gray_u8",
    "read_kitti_disparity",
    "read_middlebury_calib",
    "read_nocc_mask",
    "read_pfm",
    "read_pfm_disparity",
    "read_rgb",
    "render_right_view",
    "right_out_of_view",
    "training_augmentation",
    "warp_right_to_left",
    "write_kitti_disparity",
    "write_pfm",
    "write_rgb",
]
