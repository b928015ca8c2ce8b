"""Helpers that write miniature dataset files in the real on-disk formats (used by tests/data)."""

from pathlib import Path

import cv2
import numpy as np

from evidential_fusion.data import SyntheticSceneConfig, generate_scene

CALIB_TEXT = """cam0=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]
cam1=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]
doffs=0
baseline=97.99
width={width}
height={height}
ndisp=290
isint=0
vmin=8
vmax=264
dyavg=0.04
dymax=0.11
"""


def write_png_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_png_grey(path: Path, grey: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), grey)


def small_scene(seed: int, height: int = 48, width: int = 80):
    config = SyntheticSceneConfig(height=height, width=width, num_objects=(2, 4), disparity_range=(1.0, 12.0),
                                  texture_kinds=("value_noise", "gradient"))
    return generate_scene(config, seed=seed)
