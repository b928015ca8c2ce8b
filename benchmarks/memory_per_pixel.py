"""Inference memory per pixel of each ELFNet branch: the numbers behind the commands' memory guard.

    python benchmarks/memory_per_pixel.py --sizes 128x256,256x512 --configs official,lite

Each (configuration, branch, size) runs in a fresh subprocess: build the branch (reference weights of
seed 0 for the official configuration, random ones for ELFNet-lite), read the resident memory, run one
fp32 forward under ``torch.inference_mode`` on a Motorcycle crop, and read the peak resident memory.
``activation_gb`` = peak − before, ``bytes_per_pixel`` = activation / (H·W). One JSON line per run
(``"kind": "memory"``), then a table. The branches' ``inference_bytes_per_pixel`` declare the largest
value measured for the official configuration, rounded up.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _resident_bytes() -> int:
    with open("/proc/self/statm") as stream:
        return int(stream.read().split()[1]) * resource.getpagesize()


def measure(config: str, branch: str, height: int, width: int) -> dict:
    """One measurement in this process (call it in a fresh one)."""
    import torch

    from benchmarks.inputs import make_inputs
    from evidential_fusion_backbones.elfnet.lite import build_elfnet_lite
    from evidential_fusion_backbones.elfnet.model import build_elfnet

    torch.set_num_threads(2)
    model = build_elfnet(reference_seed=0) if config == "official" else build_elfnet_lite()
    module = model if branch == "both" else model.branch(branch)
    module.eval()
    inputs = make_inputs(height, width, batch=1)
    before = _resident_bytes()
    with torch.inference_mode():
        module(inputs.left, inputs.right)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    activation = peak - before
    return {"kind": "memory", "config": config, "branch": branch, "size": f"{height}x{width}",
            "before_gb": round(before / 2**30, 3), "peak_gb": round(peak / 2**30, 3),
            "activation_gb": round(activation / 2**30, 3), "bytes_per_pixel": round(activation / (height * width))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="128x256,256x512")
    parser.add_argument("--configs", default="official,lite")
    parser.add_argument("--branches", default="pcwnet,sttr,both")
    parser.add_argument("--one", nargs=4, metavar=("CONFIG", "BRANCH", "H", "W"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(args.one[0], args.one[1], int(args.one[2]), int(args.one[3]))))
        return
    rows = []
    for config in args.configs.split(","):
        for branch in args.branches.split(","):
            for size in args.sizes.split(","):
                height, width = size.lower().split("x")
                done = subprocess.run([sys.executable, __file__, "--one", config, branch, height, width],
                                      capture_output=True, text=True, check=True)
                row = json.loads(done.stdout.strip().splitlines()[-1])
                print(json.dumps(row), flush=True)
                rows.append(row)
    print(f"\n{'config':<9} {'branch':<7} {'size':<8} {'activation GB':>13} {'bytes/px':>9}")
    for row in rows:
        print(f"{row['config']:<9} {row['branch']:<7} {row['size']:<8} {row['activation_gb']:>13.3f} "
              f"{row['bytes_per_pixel']:>9d}")


if __name__ == "__main__":
    main()
