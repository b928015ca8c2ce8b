"""Render ``benchmarks/README.md`` from the recorded results (``benchmarks/results/*.jsonl``).

    python benchmarks/elfnet_speed.py --sizes 128x256,256x512 --record speed   # measure and record
    python benchmarks/report.py                                                # rewrite the README
    python benchmarks/report.py --check                                        # exit 1 if it is stale

The README is only this script's output: its numbers are the latest recorded run of each benchmark,
each with the machine, commit and command that produced it. Dated sittings, and the comparisons with
the official code (measured outside this repository), are in ``benchmarks/HISTORY.md``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: the repository's benchmarks package
    sys.path.insert(0, str(ROOT))

from benchmarks import elfnet_speed, scene_realism  # noqa: E402
from benchmarks.results import RESULTS_DIR, read_records, write_text_atomically  # noqa: E402

README = Path(__file__).resolve().parent / "README.md"

HEADER = """# Benchmarks

<!-- Written by `python benchmarks/report.py` from benchmarks/results/*.jsonl; edit those or the script. -->

| script | what it measures |
|---|---|
| `elfnet_speed.py` | ELFNet (seed-0 reference weights, a real Motorcycle crop) forward or training step: median wall \
time after warm-up, CPU time, peak RSS, counted GFLOP, GFLOP/s, fraction of the machine's sgemm rate, share of the \
evidential parts. One fresh process per configuration; one JSON line each plus a table. |
| `run_all.py` | `make bench`: the standard set (forward fp32/bf16 at 128×256 and 256×512, the size curve at 384×768 \
and 544×960, a training step at 128×256, 4×256×512 batched inference). `--quick` runs 128×256 only. |
| `bf16_accuracy.py` | disparity change (EPE, max) of bf16 autocast against fp32 on the official fixtures A and B. |
| `memory_per_pixel.py` | activation memory per pixel of each branch (the commands' memory guard). |
| `calibration_methods.py`, `calibration_report.py` | how the post-hoc calibration was chosen and what it gives. |
| `scene_realism.py` | how a real-trained network (frozen PSMNet, KITTI 2015) fails on each scene generator's held-out \
scenes against the Motorcycle pair at one size: EPE, D1, the signed and absolute error distribution, over- and \
under-estimated shares (unrelated to speed). |
| `synthetic_scenes.py` | the time to generate synthetic scenes (unrelated to the model). |
| `report.py` | this page, from the results the scripts recorded with `--record NAME` in `benchmarks/results/`. |

Examples:

    make bench                                             # everything (long on 2 cores)
    python benchmarks/elfnet_speed.py --sizes 128x256,256x512 --threads 2
    python benchmarks/elfnet_speed.py --sizes 128x256 --train-step
    python benchmarks/elfnet_speed.py --sizes 256x512 --batch 4
    python benchmarks/elfnet_speed.py --sizes 128x256 --bf16 both
    python benchmarks/bf16_accuracy.py

On a shared machine compare configurations measured in the same run, and read `cpu_s` next to
`median_s`: when the machine is oversubscribed the wall time mostly measures the other processes. Two
machine kinds run this project and differ about 4× in sgemm rate (an AMD EPYC with AVX2 and an Intel
Xeon with AVX-512): every section below names its machine; compare numbers only within one section.

## Current report

The latest recorded run of each benchmark. Dated sittings, and the side-by-side measurements against
the official implementation (run outside this repository), are in [HISTORY.md](HISTORY.md).
"""


@dataclass(frozen=True)
class Section:
    """One benchmark's part of the report: its results file and how its records become Markdown."""

    title: str
    results: str
    render: Callable[[list[dict[str, Any]]], str]
    about: str


def machine_line(machine: dict[str, Any]) -> str:
    """'Measured DATE at commit C on CPU (ISA, N cores), torch T, K threads.' from a machine record."""
    isa = ", ".join(machine.get("isa") or []) or "no AVX2"
    commit = (machine.get("commit") or "unknown")[:7]
    return (f"Measured {machine.get('date', 'on an unknown date')} at commit `{commit}` on {machine['cpu']} "
            f"({isa}; {machine['cores']} cores), torch {machine['torch']}, {machine['torch_threads']} torch threads.")


def render_speed(records: list[dict[str, Any]]) -> str:
    machine = next(r for r in records if r.get("kind") == "machine")
    rates = [r["gflops"] for r in records if r.get("kind") == "sgemm"]
    loads = sorted({x for r in records if r.get("kind") == "measurement" for x in r["load_average"][:1]})
    lines = [machine_line(machine) + f" sgemm (best of 5, the run's {len(rates)} readings): "
             + ", ".join(f"{rate:.1f}" for rate in rates) + " GFLOP/s"
             + (f"; 1-minute load average {loads[0]:.2f}–{loads[-1]:.2f}" if loads else "") + ".", "",
             f"    {machine['command']}", "", elfnet_speed.markdown(records)]
    return "\n".join(lines)


def render_realism(records: list[dict[str, Any]]) -> str:
    record = records[-1]
    machine = {**record["machine"], "commit": record.get("commit"), "date": record.get("date")}
    command = (f"python benchmarks/scene_realism.py --scenes {record['scenes']} --seed {record['seed']} "
               f"--max-disparity {record['max_disparity']:g}")
    return "\n".join([machine_line(machine) + f" {record['seconds']:.0f} s.", "", f"    {command}", "",
                      scene_realism.markdown(record)])


SECTIONS: tuple[Section, ...] = (
    Section("Speed: the official ELFNet configuration's forward", "speed", render_speed,
            "Seed-0 reference weights, fp32, a Motorcycle crop; each configuration in a fresh process. "
            "\"× bound\" is the median time over the time the counted FLOPs would take at the run's best "
            "sgemm rate."),
    Section("Speed: the official ELFNet configuration's training step", "train_step", render_speed,
            "Forward, the paper's loss and backward in train mode, batch 1, the default gradient checkpointing "
            "(STTR recomputes in backward); otherwise as above."),
    Section("Scene realism: PSMNet on generated scenes and on a real pair", "scene_realism", render_realism,
            "The frozen PSMNet with its public KITTI 2015 weights on held-out scenes of each generator (a seed no "
            "model trains or calibrates on; photo scenes from the held-out photographs) and on Motorcycle at the "
            "same size; pixels with ground truth, pooled. \"× Motorcycle\" is a set's EPE over Motorcycle's: near 1, "
            "a real-trained branch is as reliable on the generated scenes as on the real pair."),
)


def render(results_dir: Path = RESULTS_DIR, sections: Sequence[Section] = SECTIONS) -> str:
    """The whole README from the results in ``results_dir``; a section without results says so."""
    parts = [HEADER]
    for section in sections:
        path = results_dir / f"{section.results}.jsonl"
        parts.append(f"### {section.title}\n\n{section.about}\n")
        if path.exists():
            parts.append(section.render(read_records(path)) + "\n")
        else:
            parts.append(f"Not recorded yet: run the script with `--record {section.results}`.\n")
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if README.md is not the current report")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = README.read_text(encoding="utf-8") if README.exists() else ""
        if current != text:
            print(f"{README} is stale: run `python benchmarks/report.py`", file=sys.stderr)
            return 1
        return 0
    write_text_atomically(README, text)
    print(f"wrote {README}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
