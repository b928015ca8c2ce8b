"""Throughput of the synthetic stereo-scene generator, single thread.

Usage::

    python benchmarks/synthetic_scenes.py [--pairs 30] [--sizes 256x512 384x768 540x960]

Prints one JSON line (machine-readable) followed by a table. Timings are wall-clock per generated
pair (left + right image, both disparities, both occlusion masks) with OpenCV and torch limited to
one thread; the first scene (which loads the texture photographs) is excluded. CPU time of the
process is reported too: on a shared machine it is the better estimate of one idle core's speed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import cv2  # noqa: E402
import torch  # noqa: E402

from evidential_fusion.data import SyntheticSceneConfig, generate_scene  # noqa: E402


def _parse_size(text: str) -> tuple[int, int]:
    height, _, width = text.lower().partition("x")
    return int(height), int(width)


def measure(height: int, width: int, pairs: int, seed: int) -> dict[str, float]:
    """Generate ``pairs`` scenes of one size; return timing statistics in seconds and pairs/s."""
    config = SyntheticSceneConfig(height=height, width=width, disparity_range=(1.0, 0.125 * width))
    generate_scene(config, seed=seed - 1)  # warm-up: photograph bank, allocator
    durations, cpu_durations = [], []
    for index in range(pairs):
        start, cpu_start = time.perf_counter(), time.process_time()
        generate_scene(config, seed=seed + index)
        durations.append(time.perf_counter() - start)
        cpu_durations.append(time.process_time() - cpu_start)
    median = statistics.median(durations)
    cpu_median = statistics.median(cpu_durations)
    return {"height": height, "width": width, "pairs": pairs, "median_s": median,
            "mean_s": statistics.fmean(durations), "p90_s": sorted(durations)[int(0.9 * (pairs - 1))],
            "pairs_per_s": 1.0 / median, "cpu_median_s": cpu_median, "pairs_per_cpu_s": 1.0 / cpu_median}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=30, help="scenes per size (default 30)")
    parser.add_argument("--sizes", nargs="+", default=["256x512", "384x768", "540x960"])
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    results = [measure(*_parse_size(size), pairs=args.pairs, seed=args.seed) for size in args.sizes]
    print(json.dumps({"benchmark": "synthetic_scenes", "threads": 1, "python": platform.python_version(),
                      "opencv": cv2.__version__, "results": results}))
    print(f"{'size':>10} | {'pairs/s':>8} | {'median ms':>9} | {'p90 ms':>7} | {'CPU ms':>7} | {'pairs/CPU s':>11}")
    print("-" * 70)
    for row in results:
        size = f"{row['height']}x{row['width']}"
        print(f"{size:>10} | {row['pairs_per_s']:8.1f} | {1000 * row['median_s']:9.1f} | {1000 * row['p90_s']:7.1f} | "
              f"{1000 * row['cpu_median_s']:7.1f} | {row['pairs_per_cpu_s']:11.1f}")


if __name__ == "__main__":
    main()
