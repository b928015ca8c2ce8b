"""Render the right view of a left image whose every pixel has a disparity: forward warping with a z-buffer.

Each row of the left view is a chain of samples at ``x`` that land at ``x − d(x)`` in the right view.
Two neighbouring samples whose disparities differ by less than ``max_step`` lie on one surface: the
segment between them is drawn, with colour and disparity interpolated linearly at every right-view pixel
centre it covers. Neighbours further apart in disparity are a depth edge and nothing is drawn between
them. Where segments overlap, the nearer one (larger disparity) wins: the z-buffer. Right pixels that no
segment covers are disocclusions (or outside the left view); they are returned as a mask, to be filled by
:func:`fill_disocclusions`.

A left pixel is occluded when the right camera sees something nearer at ``x − d``, or ``x − d`` falls
outside the right image (:func:`left_occlusion`).
"""

from __future__ import annotations

import numpy as np

_NO_SURFACE = -np.inf


def render_right_view(left: np.ndarray, disparity: np.ndarray, max_step: float = 1.0,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward-warp ``left`` by ``disparity`` into the right view (see the module docstring).

    Args:
        left: (H, W, C) float32 image.
        disparity: (H, W) left-view disparity in pixels (``x_right = x − d``); ``|∂d/∂x| < 1`` on surfaces.
        max_step: neighbours whose disparities differ by less than this are joined (one surface).

    Returns:
        ``(right, right_disparity, hole)``: (H, W, C) float32 image (0 in holes), (H, W) float64
        disparity of the visible surface (−inf in holes) and the (H, W) bool hole mask.

    Example:
        >>> import numpy as np
        >>> left = np.arange(8, dtype=np.float32).reshape(1, 8, 1).repeat(2, axis=0)
        >>> right, d, hole = render_right_view(left, np.full((2, 8), 2.0))
        >>> right[0, :, 0].tolist(), hole[0].tolist()
        ([2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 0.0, 0.0], [False, False, False, False, False, False, True, True])
    """
    height, width, channels = left.shape
    d = disparity.astype(np.float64)
    x = np.arange(width, dtype=np.float64)[None, :] - d  # right-view position of each left sample
    joined = np.abs(np.diff(d, axis=1)) < max_step
    x0, x1 = x[:, :-1], x[:, 1:]
    # each segment owns the right pixels in [first, last]; a sample exactly on a pixel is drawn twice (same value)
    first = np.maximum(np.ceil(np.minimum(x0, x1)), 0)
    last = np.minimum(np.floor(np.maximum(x0, x1)), width - 1)
    count = np.where(joined, last - first + 1, 0).clip(min=0).astype(np.int64)
    rows, cols = np.nonzero(count)
    repeats = count[rows, cols]
    start = first[rows, cols]
    offsets = np.arange(repeats.sum()) - np.repeat(np.cumsum(repeats) - repeats, repeats)
    target = np.repeat(start, repeats) + offsets
    seg_rows, seg_cols = np.repeat(rows, repeats), np.repeat(cols, repeats)
    a, b = x0[seg_rows, seg_cols], x1[seg_rows, seg_cols]
    span = b - a
    t = np.where(np.abs(span) > 1e-12, (target - a) / np.where(np.abs(span) > 1e-12, span, 1.0), 0.0)
    depth = d[seg_rows, seg_cols] * (1 - t) + d[seg_rows, seg_cols + 1] * t
    # z-buffer: sort by (pixel, depth) and keep the last, nearest, sample of every pixel
    pixel = seg_rows * width + target.astype(np.int64)
    order = np.lexsort((depth, pixel))
    pixel, depth, seg_rows, seg_cols, t = pixel[order], depth[order], seg_rows[order], seg_cols[order], t[order]
    keep = np.ones(pixel.shape, dtype=bool)
    keep[:-1] = pixel[1:] != pixel[:-1]
    pixel, depth, seg_rows, seg_cols, t = pixel[keep], depth[keep], seg_rows[keep], seg_cols[keep], t[keep]
    colour = left[seg_rows, seg_cols] * (1 - t)[:, None] + left[seg_rows, seg_cols + 1] * t[:, None]
    right = np.zeros((height * width, channels), dtype=np.float32)
    right_disparity = np.full(height * width, _NO_SURFACE)
    right[pixel] = colour
    right_disparity[pixel] = depth
    right_disparity = right_disparity.reshape(height, width)
    return right.reshape(height, width, channels), right_disparity, ~np.isfinite(right_disparity)


def left_occlusion(disparity: np.ndarray, right_disparity: np.ndarray, tolerance: float = 0.5) -> np.ndarray:
    """(H, W) bool: left pixels the right camera does not see.

    A left pixel with disparity d is visible when ``x − d`` lies in the right image and the visible
    surface there (the larger of the two right pixels around ``x − d``, holes counting as nothing) is not
    nearer than ``d + tolerance``.

    Example:
        >>> import numpy as np
        >>> d = np.array([[1.0, 1.0, 1.0, 3.0, 3.0, 3.0, 1.0, 1.0]])  # a near object in front of a plane
        >>> _, right_d, _ = render_right_view(np.zeros((1, 8, 1), np.float32), d)
        >>> left_occlusion(d, right_d).astype(int).tolist()  # the first column leaves the image, two hide
        [[1, 1, 1, 0, 0, 0, 0, 0]]
    """
    height, width = disparity.shape
    target = np.arange(width, dtype=np.float64)[None, :] - disparity
    outside = (target < 0) | (target > width - 1)
    clipped = np.clip(target, 0, width - 1)
    rows = np.arange(height)[:, None]
    lower = right_disparity[rows, np.floor(clipped).astype(np.int64)]
    upper = right_disparity[rows, np.ceil(clipped).astype(np.int64)]
    return outside | (np.maximum(lower, upper) > disparity + tolerance)


def fill_disocclusions(right: np.ndarray, right_disparity: np.ndarray, hole: np.ndarray,
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Fill holes of a forward-warped right view from the far side, the surface that was hidden.

    A run of hole pixels on a row is bordered by two surfaces; the farther one (smaller disparity, or the
    only one at an image border) is what the hole shows. The run takes that side's pixels mirrored about
    the border, so the fill keeps the texture and noise of that surface instead of smearing it; its
    disparity is the far side's border value.

    Args:
        right: (H, W, C) float32 image with holes; right_disparity: (H, W) with −inf in holes;
        hole: (H, W) bool.

    Returns:
        ``(filled_image, filled_disparity)``, new arrays (float32, float64).

    Example:
        >>> import numpy as np
        >>> image = np.array([[[1.0], [2.0], [0.0], [0.0], [9.0]]], np.float32)
        >>> depth = np.array([[1.0, 1.0, -np.inf, -np.inf, 5.0]])
        >>> filled, _ = fill_disocclusions(image, depth, ~np.isfinite(depth))
        >>> filled[0, :, 0].tolist()
        [1.0, 2.0, 2.0, 1.0, 9.0]
    """
    height, width = hole.shape
    image, depth = right.copy(), right_disparity.copy()
    if hole.all(axis=1).any():
        raise ValueError("a row of the warped view has no surface at all; the disparity leaves the image")
    padded = np.zeros((height, width + 2), dtype=bool)
    padded[:, 1:-1] = hole
    edges = np.diff(padded.astype(np.int8), axis=1)
    starts_r, starts_c = np.nonzero(edges == 1)
    _, ends_c = np.nonzero(edges == -1)  # the same rows in the same order: runs alternate start/end
    runs = list(zip(starts_r.tolist(), starts_c.tolist(), ends_c.tolist()))
    for index, (row, start, end) in enumerate(runs):
        # the surfaces beside the run reach to the neighbouring runs (or the image border)
        before = runs[index - 1][2] if index > 0 and runs[index - 1][0] == row else 0
        after = runs[index + 1][1] if index + 1 < len(runs) and runs[index + 1][0] == row else width
        left_depth = depth[row, start - 1] if start > 0 else np.inf
        right_depth = depth[row, end] if end < width else np.inf
        steps = np.arange(end - start)
        if left_depth <= right_depth:  # the left neighbour is farther: mirror its pixels rightwards
            source = start - 1 - steps % (start - before)
        else:
            source = end + steps[::-1] % (after - end)
        image[row, start:end] = image[row, source]
        depth[row, start:end] = min(left_depth, right_depth)
    return image, depth
