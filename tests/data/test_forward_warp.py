"""Forward warping with a z-buffer, checked against closed forms and the flat-layer generator's exact renderer."""

from __future__ import annotations

import numpy as np
import pytest

from evidential_fusion.data import SyntheticSceneConfig, generate_scene
from evidential_fusion.data.forward_warp import fill_disocclusions, left_occlusion, render_right_view


def _ramp(height: int, width: int) -> np.ndarray:
    """An image linear in x and y in each channel: linear interpolation reproduces it exactly."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    return np.stack([2 * xs + ys, 100 - xs, 3 * ys], axis=2)


@pytest.mark.parametrize("shift", [0.0, 3.0, 2.25, 7.6])
def test_a_fronto_parallel_plane_shifts_the_image(shift):
    left = _ramp(5, 40)
    right, depth, hole = render_right_view(left, np.full((5, 40), shift))
    columns = np.arange(40)
    seen = columns + shift <= 39  # right pixel x shows left x + d
    np.testing.assert_array_equal(hole[0], ~seen)
    expected = _ramp(5, 80)[:, :40] + np.array([2.0, -1.0, 0.0], np.float32) * shift  # the ramp at x + d
    np.testing.assert_allclose(right[:, seen], expected[:, seen], atol=1e-4)
    np.testing.assert_allclose(depth[:, seen], shift)


def test_a_slanted_plane_maps_each_right_pixel_to_its_left_point():
    # d = 2 + 0.3 x: right pixel u sees left x with x − d(x) = u, i.e. x = (u + 2) / 0.7
    width = 50
    disparity = np.broadcast_to(2 + 0.3 * np.arange(width, dtype=np.float64), (3, width))
    left = _ramp(3, width)
    right, depth, hole = render_right_view(left, disparity)
    u = np.arange(width, dtype=np.float64)
    x = (u + 2) / 0.7
    seen = x <= width - 1
    np.testing.assert_array_equal(hole[1], ~seen)
    np.testing.assert_allclose(right[1, seen, 0], 2 * x[seen] + 1, atol=1e-3)
    np.testing.assert_allclose(depth[1, seen], 2 + 0.3 * x[seen], atol=1e-9)


def test_the_nearer_surface_wins_and_depth_edges_are_not_drawn_across():
    disparity = np.full((1, 30), 2.0)
    disparity[0, 10:15] = 6.0  # a near object: lands at 4..8, over the far plane's 8..12 → it hides 4..7
    left = np.arange(30, dtype=np.float32).reshape(1, 30, 1)
    right, depth, hole = render_right_view(left, disparity)
    np.testing.assert_allclose(depth[0, 4:9], 6.0)
    np.testing.assert_allclose(right[0, 4:9, 0], np.arange(10, 15))
    # right of the object the far plane reappears at left x = u + 2 ≥ 15 (u ≥ 13); 9..12 were behind it
    assert hole[0, 9:13].all() and not hole[0, 13:28].any()
    occluded = left_occlusion(disparity, depth)
    np.testing.assert_array_equal(np.nonzero(occluded[0])[0], [0, 1, 6, 7, 8, 9])


def test_warp_matches_the_exact_renderer_of_flat_layers():
    # The flat-layer generator renders its right view analytically. With linear textures, the forward warp
    # of its left view must give the same right view wherever both see one surface away from depth edges.
    config = SyntheticSceneConfig(height=64, width=96, num_objects=(3, 5), texture_kinds=("gradient",), grain=0.0,
                                  disparity_range=(1.0, 12.0))
    for seed in range(3):
        scene = generate_scene(config, seed=seed)
        sample = scene.sample
        right, depth, hole = render_right_view(sample.left.astype(np.float32), sample.disparity.astype(np.float64),
                                               max_step=0.5)
        ids = scene.right_ids
        interior = np.ones(ids.shape, dtype=bool)  # two columns of the same surface on either side
        for offset in (-2, -1, 1, 2):
            interior &= ids == np.roll(ids, offset, axis=1)
        # right pixels the left camera does not see (hidden there, or beyond its border) cannot be warped
        compare = interior & ~hole & ~sample.occlusion_right
        compare[:, :3] = compare[:, -3:] = False
        assert compare.mean() > 0.5
        np.testing.assert_allclose(depth[compare], sample.disparity_right[compare], atol=1e-3)
        # uint8 rounding of both renderings, nothing more
        assert np.abs(right[compare] - sample.right[compare].astype(np.float32)).max() <= 1.5
        occluded = left_occlusion(sample.disparity.astype(np.float64), depth)
        agree = (occluded == sample.occlusion).mean()
        assert agree > 0.98


def test_holes_are_filled_from_the_far_side_and_none_remain():
    disparity = np.full((2, 40), 3.0)
    disparity[:, 15:22] = 9.0
    rng = np.random.default_rng(0)
    left = rng.uniform(0, 255, (2, 40, 3)).astype(np.float32)
    right, depth, hole = render_right_view(left, disparity)
    filled, filled_depth = fill_disocclusions(right, depth, hole)
    assert hole.any() and np.isfinite(filled_depth).all()
    # the hole right of the object (u = 13..18) shows the far plane: values mirrored from u = 19, 20, ...
    run = np.nonzero(hole[0, :30])[0]
    assert run.tolist() == list(range(13, 19))
    np.testing.assert_array_equal(filled[0, run], right[0, 19 + (run[::-1] - 13)])
    np.testing.assert_allclose(filled_depth[0, run], 3.0)
    # the image's last columns (no left content) take the plane's mirrored pixels too
    tail = np.nonzero(hole[0])[0][np.nonzero(hole[0])[0] > 30]
    np.testing.assert_array_equal(filled[0, tail], right[0, tail[0] - 1 - (tail - tail[0])])


def test_a_row_without_any_surface_is_refused():
    with pytest.raises(ValueError, match="no surface"):
        fill_disocclusions(np.zeros((1, 4, 1), np.float32), np.full((1, 4), -np.inf), np.ones((1, 4), bool))
