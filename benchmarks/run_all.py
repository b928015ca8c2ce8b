"""``make bench``: the standard ELFNet measurements (see ``elfnet_speed.py`` for the fields).

1. eval forward, fp32 and bf16 autocast, at 128×256 and 256×512;
2. the time/memory curve: eval forward fp32 at 384×768 and 544×960 (fewer repeats);
3. a training step (forward, loss, backward) at 128×256, batch 1, with the default checkpointing (STTR
   recomputes in backward) and with ``--checkpointing all`` (PCWNet too: the low-memory setting);
4. batched inference, 4 pairs of 256×512 (per-pair time).

Each group prints its JSON lines and table; ``--quick`` runs only group 1 at 128×256 (fp32).
A configuration over ``--timeout`` seconds is reported as skipped.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import elfnet_speed


def groups(threads: int, quick: bool) -> list[list[str]]:
    common = ["--threads", str(threads)]
    if quick:
        return [["--sizes", "128x256", *common]]
    return [
        ["--sizes", "128x256,256x512", "--bf16", "both", *common],
        ["--sizes", "384x768,544x960", "--repeats", "2", *common],
        ["--sizes", "128x256", "--train-step", *common],
        ["--sizes", "128x256", "--train-step", "--checkpointing", "all", *common],
        ["--sizes", "256x512", "--batch", "4", "--repeats", "2", *common],
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--timeout", default="900", help="seconds per configuration")
    args = parser.parse_args()
    for group in groups(args.threads, args.quick):
        elfnet_speed.main([*group, "--timeout", args.timeout])


if __name__ == "__main__":
    main()
