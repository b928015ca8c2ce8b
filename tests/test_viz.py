"""Pictures: OpenCV colour maps, panels, PNG output and the optional matplotlib plot."""

import sys

import cv2
import numpy as np
import pytest
import torch

from evidential_fusion.data import MissingOptionalDependencyError
from evidential_fusion.metrics import sparsification
from evidential_fusion.viz import (
    colorize,
    colorize_disparity,
    colorize_error,
    colorize_uncertainty,
    error_comparison_panel,
    make_panel,
    plot_sparsification,
    save_png,
    uncertainty_panel,
)


def _opencv_rgb(codes, colormap):
    return cv2.cvtColor(cv2.applyColorMap(np.asarray(codes, dtype=np.uint8), colormap), cv2.COLOR_BGR2RGB)


def test_colorize_maps_linearly_onto_the_opencv_colormap():
    values = np.array([[0.0, 2.5, 5.0, 10.0, -1.0]])
    picture = colorize(values, vmin=0.0, vmax=5.0, colormap="jet")
    expected = _opencv_rgb([[0, 128, 255, 255, 0]], cv2.COLORMAP_JET)  # 2.5 -> 127.5 -> 128; clipped ends
    np.testing.assert_array_equal(picture, expected)
    assert picture.dtype == np.uint8 and picture.shape == (1, 5, 3)


def test_invalid_and_non_finite_pixels_get_the_invalid_colour():
    values = torch.tensor([[[1.0, float("inf"), 3.0]]])  # (1, H, W) tensor
    valid = np.array([[True, True, False]])
    picture = colorize(values, valid=valid, colormap="magma", invalid_color=(1, 2, 3))
    np.testing.assert_array_equal(picture[0, 1], [1, 2, 3])
    np.testing.assert_array_equal(picture[0, 2], [1, 2, 3])
    np.testing.assert_array_equal(picture[0, 0], _opencv_rgb([[0]], cv2.COLORMAP_MAGMA)[0, 0])  # the only value


def test_disparity_error_and_uncertainty_helpers():
    disparity = np.array([[0.0, 10.0]])
    np.testing.assert_array_equal(colorize_disparity(disparity, max_disparity=20.0),
                                  _opencv_rgb([[0, 128]], cv2.COLORMAP_MAGMA))
    np.testing.assert_array_equal(colorize_error(np.array([[0.0, 6.0]]), max_error=3.0),
                                  _opencv_rgb([[0, 255]], cv2.COLORMAP_JET))
    uncertainty = np.concatenate([np.linspace(0, 1, 999), [1000.0]])[None, :]
    picture = colorize_uncertainty(uncertainty)  # up to the 99th percentile, so the outlier cannot flatten the rest
    np.testing.assert_array_equal(
        picture, colorize(uncertainty, vmin=0.0, vmax=np.percentile(uncertainty, 99), colormap="inferno"))
    assert len({tuple(p) for p in picture[0, :999]}) > 200
    with pytest.raises(ValueError, match="unknown colormap"):
        colorize(disparity, colormap="rainbow-ish")


def test_panel_layout_places_tiles_under_their_titles():
    a = np.full((10, 20, 3), 50, np.uint8)
    b = np.full((10, 20), 200, np.uint8)
    panel = make_panel([a, b, a], ["A", "B", "C"], columns=2, title_height=12, gap=2)
    assert panel.shape == (2 * (10 + 12) + 3 * 2, 2 * 20 + 3 * 2, 3)
    np.testing.assert_array_equal(panel[2 + 12:2 + 12 + 10, 2:22], a)
    np.testing.assert_array_equal(panel[2 + 12:2 + 12 + 10, 24:44], np.full((10, 20, 3), 200, np.uint8))
    assert (panel[2:2 + 12, 2:22] != 255).any()  # the title was drawn in the header
    assert (panel[2 * 22 + 4:, 24:44] == 255).all()  # the empty fourth cell stays background
    with pytest.raises(ValueError, match="titles"):
        make_panel([a], ["A", "B"])


def test_figure_panels_and_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    target = rng.uniform(0, 20, (24, 32))
    prediction = target + rng.normal(0, 1, target.shape)
    panel = uncertainty_panel(left, prediction, target, np.ones_like(target, bool),
                              aleatoric=rng.random((24, 32)), epistemic=rng.random((24, 32)), columns=3)
    assert panel.shape[:2] == (2 * (24 + 28) + 3 * 6, 3 * 32 + 4 * 6)
    comparison = error_comparison_panel(left, {"ELFNet": prediction, "PCWNet": prediction + 1}, target)
    assert comparison.shape[1] == 3 * 32 + 4 * 6
    path = save_png(tmp_path / "panel.png", panel)
    reread = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(reread, panel)
    with pytest.raises(ValueError, match=r"\.png"):
        save_png(tmp_path / "panel.jpg", panel)


def test_sparsification_plot_without_matplotlib_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    result = sparsification(torch.rand(100), torch.rand(100))
    with pytest.raises(MissingOptionalDependencyError, match=r"pip install evidential-fusion\[plots\]"):
        plot_sparsification({"aleatoric": result})
