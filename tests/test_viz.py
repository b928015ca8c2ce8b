"""Pictures: OpenCV colour maps, panels, PNG output and the optional matplotlib plot."""

import itertools
import sys

import cv2
import numpy as np
import pytest
import torch

from evidential_fusion.data import MissingOptionalDependencyError
from evidential_fusion.metrics import sparsification
from evidential_fusion.viz import (
    COLORMAPS,
    NO_GROUND_TRUTH_COLOR,
    ColourScale,
    colorbar,
    colorize,
    colorize_disparity,
    colorize_error,
    colorize_uncertainty,
    error_comparison_panel,
    make_panel,
    nice_ceil,
    plot_sparsification,
    save_png,
    uncertainty_panel,
    uncertainty_tiles,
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
    maps = dict(aleatoric=rng.random((24, 32)), epistemic=rng.random((24, 32)), columns=3)
    bare = uncertainty_panel(left, prediction, target, np.ones_like(target, bool), colorbars=False, **maps)
    assert bare.shape[:2] == (2 * (24 + 28) + 3 * 6, 3 * 32 + 4 * 6)
    panel = uncertainty_panel(left, prediction, target, np.ones_like(target, bool), **maps)
    bar_height = colorbar(ColourScale(0.0, 1.0, "magma"), 32, text_height=8).shape[0]
    assert panel.shape[:2] == (2 * (24 + 28 + bar_height) + 3 * 6, 3 * 32 + 4 * 6)  # a bar under every tile row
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


def _lut(colormap):
    """RGB of the 256 codes of an OpenCV colour map, (256, 3)."""
    return _opencv_rgb(np.arange(256)[None], COLORMAPS[colormap])[0]


def _bar_codes(strip, colormap, text_height):
    """The colour-map code of every column of the bar (None where a pixel is not on the map)."""
    row = strip[2 + text_height // 2]
    lut = {tuple(int(c) for c in rgb): code for code, rgb in enumerate(_lut(colormap))}
    return [lut.get(tuple(int(c) for c in pixel)) for pixel in row]


@pytest.mark.parametrize("colormap", ["jet", "magma", "inferno"])
def test_colour_bar_runs_through_the_colormap_in_order_from_vmin_to_vmax(colormap):
    scale = ColourScale(2.0, 7.0, colormap, "px", "disparity")
    strip = colorbar(scale, 300, text_height=11)
    codes = _bar_codes(strip, colormap, 11)
    on_bar = [i for i, code in enumerate(codes) if code is not None and tuple(strip[13, i]) != (255, 255, 255)]
    left, right = on_bar[0], on_bar[-1]
    bar = [codes[i] for i in range(left, right + 1)]
    assert None not in bar and bar[0] == 0 and bar[-1] == 255  # vmin's colour at the left, vmax's at the right
    assert all(a <= b for a, b in itertools.pairwise(bar)) and len(set(bar)) > 200  # in order, nothing skipped much
    n = right - left + 1  # column i shows vmin + i (vmax - vmin) / (n - 1), coloured as the maps are
    np.testing.assert_array_equal(strip[2:13, left:right + 1],
                                  np.repeat(scale.colorize(np.linspace(2.0, 7.0, n)[None]), 11, axis=0))
    assert (strip[13:] != 255).any()  # ticks, labels and caption under the bar


def test_colour_bar_explains_the_invalid_colour_and_marks_clipping():
    scale = ColourScale(0.0, 5.0, "jet", "px", "absolute error", clipped=True)
    plain = colorbar(scale, 360, "caption")
    with_swatch = colorbar(scale, 360, "caption", invalid=(NO_GROUND_TRUTH_COLOR, "no ground truth"))

    def swatch_columns(strip):  # columns grey through the bar's rows (inside the swatch's outline)
        grey = (strip[3:12] == np.asarray(NO_GROUND_TRUTH_COLOR, np.uint8)).all(axis=2)
        return np.flatnonzero(grey.all(axis=0))

    assert len(swatch_columns(with_swatch)) >= 8 and len(swatch_columns(plain)) == 0
    assert swatch_columns(with_swatch).min() > 200  # the swatch sits right of the bar
    codes = [c for c in _bar_codes(with_swatch, "jet", 11) if c is not None]
    assert codes[0] == 0 and codes[-1] == 255  # the shortened bar still spans the whole map
    unclipped = colorbar(ColourScale(0.0, 5.0, "jet", "px", "absolute error"), 360, "caption")
    assert not np.array_equal(unclipped, plain)  # "5" becomes "5+" when values lie above the scale


def test_prediction_and_ground_truth_share_one_stated_disparity_scale():
    rng = np.random.default_rng(1)
    target = rng.uniform(4.0, 27.0, (20, 30))
    valid = rng.random((20, 30)) > 0.2
    prediction = target.copy()
    prediction[:5] += 10.0  # the top rows are wrong, some above the ground truth's range
    tiles = uncertainty_tiles(np.zeros((20, 30, 3), np.uint8), prediction, target, valid, output_name="fused (X)")
    _, shown, truth, error = tiles
    assert [t.title for t in tiles] == ["Left image", "Prediction: fused (X)", "Ground truth", "Error of fused (X)"]
    assert shown.scale is truth.scale and shown.scale.vmax == nice_ceil(target[valid].max()) == 30.0
    assert shown.scale.unit == "px" and shown.scale.clipped  # prediction above 30 px is clipped, and says so
    same = valid.copy()
    same[:5] = False
    np.testing.assert_array_equal(shown.image[same], truth.image[same])  # same disparity, same colour
    np.testing.assert_array_equal(shown.image, colorize(prediction, 0.0, 30.0, "magma"))
    grey = np.asarray(NO_GROUND_TRUTH_COLOR, np.uint8)
    for tile in (truth, error):
        assert (tile.image[~valid] == grey).all() and tile.invalid == (NO_GROUND_TRUTH_COLOR, "no ground truth")
        assert not (tile.image[valid] == grey).all(axis=1).any()
    assert (error.scale.vmax, error.scale.clipped, error.scale.colormap) == (5.0, True, "jet")
    assert "clipped at 5" in error.caption and "(px)" in error.caption


def test_uncertainties_are_standard_deviations_in_px_on_stated_scales():
    rng = np.random.default_rng(2)
    aleatoric = rng.uniform(0.0, 0.8, (20, 30)) ** 2  # variances, px²
    epistemic = (10 * rng.uniform(0.0, 0.8, (20, 30))) ** 2
    aleatoric[0, 0] = 1e4  # one outlier, clipped rather than allowed to flatten the map
    tiles = uncertainty_tiles(np.zeros((20, 30, 3)), aleatoric, aleatoric=aleatoric, epistemic=epistemic)
    (_, _, al, ep) = tiles
    for tile, variance in ((al, aleatoric), (ep, epistemic)):
        std = np.sqrt(variance)
        assert tile.scale.unit == "px" and "standard deviation" in tile.scale.quantity
        assert tile.scale.vmax == nice_ceil(np.percentile(std, 99))
        np.testing.assert_array_equal(tile.image, colorize(std, 0.0, tile.scale.vmax, "inferno"))
        assert "standard deviation (px), own scale" in tile.caption
    assert (al.scale.vmax, ep.scale.vmax, al.scale.clipped) == (0.8, 8.0, True)
    shared = uncertainty_tiles(np.zeros((20, 30, 3)), aleatoric, aleatoric=aleatoric, epistemic=epistemic,
                               shared_uncertainty_scale=True)[2:]
    assert shared[0].scale.vmax == shared[1].scale.vmax == 8.0 and "own scale" not in shared[0].caption
    stated = uncertainty_tiles(np.zeros((20, 30, 3)), aleatoric, aleatoric=aleatoric, epistemic=epistemic,
                               uncertainty_max=2.0)[2:]
    assert [t.scale.vmax for t in stated] == [2.0, 2.0] and all("clipped at 2" in t.caption for t in stated)


def test_panel_heading_lines_sit_above_the_tiles():
    d = np.linspace(1.0, 20.0, 24 * 32).reshape(24, 32)
    plain = uncertainty_panel(np.zeros((24, 32, 3)), d, d, columns=2)
    titled = uncertainty_panel(np.zeros((24, 32, 3)), d, d, columns=2, heading=["model X: EPE 1.000 px", "note"])
    assert titled.shape[0] == plain.shape[0] + 28 + round(0.7 * 28) and titled.shape[1] == plain.shape[1]
    np.testing.assert_array_equal(titled[-plain.shape[0]:], plain)
    assert (titled[:28] != 255).any() and (titled[28:28 + 20] != 255).any()
