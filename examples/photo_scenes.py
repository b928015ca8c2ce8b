"""Show a few photo-based training scenes: left view, right view, disparity and occlusion.

    python examples/photo_scenes.py                       # writes out/photo_scenes.png
    python examples/photo_scenes.py -o docs/photo_scenes.png --seed 7 --scenes 4

The photographs come from the pinned sources of ``evidential_fusion.data.photos`` (fetch them once with
``python -m evidential_fusion.data.fetch_photos``); the scenes use the held-out split unless ``--split`` says
otherwise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from evidential_fusion.data import PhotoSceneConfig, PhotoStereoDataset
from evidential_fusion.data.photos import PhotosUnavailableError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", default="out/photo_scenes.png", help="figure path (default %(default)s)")
    parser.add_argument("--scenes", type=int, default=4, help="rows of the figure (default %(default)s)")
    parser.add_argument("--seed", type=int, default=7, help="scene seed (default %(default)s)")
    parser.add_argument("--split", default="held_out", choices=("train", "held_out", "all"),
                        help="photographs to draw from (default %(default)s)")
    parser.add_argument("--size", default="250x370", help="HxW of the scenes (default %(default)s)")
    parser.add_argument("--max-disparity", type=float, default=48.0, help="disparity range, px (default %(default)s)")
    args = parser.parse_args(argv)
    height, width = (int(v) for v in args.size.lower().split("x"))
    config = PhotoSceneConfig(height=height, width=width, max_disparity=args.max_disparity, split=args.split)
    try:
        data = PhotoStereoDataset(args.scenes, config, seed=args.seed)
    except PhotosUnavailableError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(args.scenes, 4, figsize=(15, 2.9 * args.scenes), squeeze=False,
                                gridspec_kw={"width_ratios": [1, 1, 1.2, 1]})
    for row, sample in zip(axes, data):
        row[0].imshow(sample.left)
        row[0].set_title(f"left: {sample.meta['photo']}", fontsize=9)
        row[1].imshow(sample.right)
        row[1].set_title("right (forward-warped, own camera)", fontsize=9)
        shown = row[2].imshow(sample.disparity, cmap="turbo", vmin=0, vmax=args.max_disparity)
        row[2].set_title(f"disparity ({sample.meta['objects']} objects on {sample.meta['regions']} regions)",
                         fontsize=9)
        figure.colorbar(shown, ax=row[2], fraction=0.046, pad=0.02, label="px")
        overlay = np.where(sample.occlusion[:, :, None], np.array([230, 40, 40], np.uint8), sample.left // 2)
        row[3].imshow(overlay)
        row[3].set_title(f"occluded in the right view ({100 * sample.occlusion.mean():.1f} %, red)", fontsize=9)
        for axis in row:
            axis.set_axis_off()
    figure.suptitle(f"Photo-based training scenes ({args.split} photographs, seed {args.seed}, {height}x{width})")
    figure.tight_layout()
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(output, dpi=64)
    print(output)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
