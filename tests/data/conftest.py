"""Fixtures: miniature on-disk dataset trees (real file formats, tiny sizes) for the reader tests."""

from pathlib import Path

import numpy as np
import pytest
from stereo_trees import CALIB_TEXT, small_scene, write_png_grey, write_png_rgb

from evidential_fusion.data import write_kitti_disparity, write_pfm


@pytest.fixture
def middlebury_tree(tmp_path):
    """MiddEval3-like root with trainingQ (2 scenes, GT + masks + calib), trainingH (1) and testQ (1)."""
    root = tmp_path / "MiddEval3"
    truth = {}
    for split_res, names in (("trainingQ", ("Adirondack", "Motorcycle")), ("trainingH", ("Adirondack",)),
                             ("testQ", ("Australia",))):
        for index, name in enumerate(names):
            scene = small_scene(seed=10 + index + 7 * len(split_res))
            sample = scene.sample
            folder = root / split_res / name
            write_png_rgb(folder / "im0.png", sample.left)
            write_png_rgb(folder / "im1.png", sample.right)
            (folder / "calib.txt").write_text(CALIB_TEXT.format(width=sample.width, height=sample.height))
            if split_res.startswith("training"):
                disparity = sample.disparity.copy()
                disparity[:3, :5] = np.inf  # unknown ground truth
                write_pfm(folder / "disp0GT.pfm", disparity, little_endian=index % 2 == 0)
                write_pfm(folder / "disp1GT.pfm", sample.disparity_right, little_endian=True)
                code = np.where(sample.occlusion, 128, 255).astype(np.uint8)
                code[:3, :5] = 0
                write_png_grey(folder / "mask0nocc.png", code)
                truth[(split_res, name)] = (sample, disparity, code)
    return root, truth


@pytest.fixture
def sceneflow_full_tree(tmp_path):
    """Full-release layout: frames_cleanpass/{TRAIN,TEST}/A/0000/{left,right}/*.png + disparity PFMs."""
    root = tmp_path / "FlyingThings3D"
    samples = {}
    for split, frames in (("TRAIN", (6, 7)), ("TEST", (6,))):
        for frame in frames:
            sample = small_scene(seed=frame + (0 if split == "TRAIN" else 50)).sample
            rel = Path(split) / "A" / "0000"
            write_png_rgb(root / "frames_cleanpass" / rel / "left" / f"{frame:04d}.png", sample.left)
            write_png_rgb(root / "frames_cleanpass" / rel / "right" / f"{frame:04d}.png", sample.right)
            (root / "disparity" / rel / "left").mkdir(parents=True, exist_ok=True)
            (root / "disparity" / rel / "right").mkdir(parents=True, exist_ok=True)
            write_pfm(root / "disparity" / rel / "left" / f"{frame:04d}.pfm", sample.disparity, little_endian=False)
            write_pfm(root / "disparity" / rel / "right" / f"{frame:04d}.pfm", sample.disparity_right)
            samples[(split, frame)] = sample
    return root, samples


@pytest.fixture
def sceneflow_subset_tree(tmp_path):
    """FlyingThings3D_subset layout with disparity_occlusions maps (0/255)."""
    root = tmp_path / "FlyingThings3D_subset"
    samples = {}
    for split, stems in (("train", ("0000000", "0000001")), ("val", ("0000000",))):
        for index, stem in enumerate(stems):
            sample = small_scene(seed=100 + index + (0 if split == "train" else 9)).sample
            base = root / split
            write_png_rgb(base / "image_clean" / "left" / f"{stem}.png", sample.left)
            write_png_rgb(base / "image_clean" / "right" / f"{stem}.png", sample.right)
            for view, disparity in (("left", sample.disparity), ("right", sample.disparity_right)):
                (base / "disparity" / view).mkdir(parents=True, exist_ok=True)
                write_pfm(base / "disparity" / view / f"{stem}.pfm", disparity)
            for view, occlusion in (("left", sample.occlusion), ("right", sample.occlusion_right)):
                write_png_grey(base / "disparity_occlusions" / view / f"{stem}.png", occlusion.astype(np.uint8) * 255)
            samples[(split, stem)] = sample
    return root, samples


@pytest.fixture
def kitti_tree(tmp_path):
    """KITTI 2015 and 2012 roots with two training frames (+ an ignored _11 frame) and one test frame."""
    roots, truth = {}, {}
    folders = {2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
               2012: ("colored_0", "colored_1", "disp_occ", "disp_noc")}
    rng = np.random.default_rng(7)
    for year, (left_dir, right_dir, occ_dir, noc_dir) in folders.items():
        root = tmp_path / f"kitti{year}"
        for index in range(2):
            sample = small_scene(seed=200 + index + year).sample
            name = f"{index:06d}_10.png"
            write_png_rgb(root / "training" / left_dir / name, sample.left)
            write_png_rgb(root / "training" / right_dir / name, sample.right)
            write_png_rgb(root / "training" / left_dir / f"{index:06d}_11.png", sample.left)
            valid_occ = rng.random(sample.disparity.shape) > 0.4  # sparse, like LiDAR ground truth
            valid_noc = valid_occ & ~sample.occlusion
            (root / "training" / occ_dir).mkdir(parents=True, exist_ok=True)
            (root / "training" / noc_dir).mkdir(parents=True, exist_ok=True)
            write_kitti_disparity(root / "training" / occ_dir / name, sample.disparity, valid_occ)
            write_kitti_disparity(root / "training" / noc_dir / name, sample.disparity, valid_noc)
            truth[(year, index)] = (sample, valid_occ, valid_noc)
        test_sample = small_scene(seed=300 + year).sample
        write_png_rgb(root / "testing" / left_dir / "000000_10.png", test_sample.left)
        write_png_rgb(root / "testing" / right_dir / "000000_10.png", test_sample.right)
        roots[year] = root
    return roots, truth
