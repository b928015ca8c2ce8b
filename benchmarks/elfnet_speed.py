"""Speed, memory and FLOP efficiency of ELFNet (seed-0 reference weights, a real Motorcycle crop).

    python benchmarks/elfnet_speed.py --sizes 128x256,256x512 --threads 2
    python benchmarks/elfnet_speed.py --sizes 128x256 --train-step
    python benchmarks/elfnet_speed.py --sizes 128x256 --train-step --checkpointing all   # lowest memory
    python benchmarks/elfnet_speed.py --sizes 256x512 --batch 4 --bf16

Every configuration runs in a fresh subprocess, so its peak RSS is its own. Each prints one JSON line
(``"kind": "measurement"``) and a table follows. Fields:

* ``median_s``: median wall time of ``--repeats`` runs after ``--warmup`` runs; ``per_pair_s`` divides
  it by the batch; ``cpu_s``: the matching median process CPU time (user + system; on a shared machine
  it shows how much of the wall time the process really ran);
* ``peak_rss_gb``: peak resident memory of the process over the warm-up and timed runs;
  ``model_rss_gb``: after building the model and inputs, before the first run;
* ``gflop``: FLOPs of one run counted by ``torch.utils.flop_counter.FlopCounterMode`` in one extra run
  after the timed ones and the memory reading, with the fused CPU kernels switched off (the counter
  sees only PyTorch operations; both forms do the same arithmetic) (a multiply-add
  is 2 FLOPs; convolutions, matmuls and attention only); ``gflops``: gflop / median_s;
  ``sgemm_gflops``: this machine's sgemm rate with the same threads, read in the configuration's own
  process just before and just after its timed runs (the machines drift by tens of percent within
  minutes); ``sgemm_fraction``: gflops over the faster of the two readings;
  ``bound_s``: the compute bound, gflop / that sgemm rate (the time if every FLOP ran at the sgemm
  rate); ``bound_ratio``: median_s / bound_s (1.0 would be compute-bound); the driver also reads the
  rate before the first and after the last configuration (``"kind": "sgemm"`` lines);
* ``native_kernels``: whether the fused CPU kernels (``backbones/common/native``) were in use;
* ``checkpointing``: which branches recompute activations in backward during a training step
  (``default``: STTR only, the library default; ``all``: PCWNet too; ``none``);
* ``evidential_share``: fraction of the forward spent in the evidential parts (NIG heads, ⊕, and for
  a training step the evidential losses), from timers around those modules and functions.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from torch import nn  # noqa: E402

from benchmarks.results import results_path, write_records  # noqa: E402
from evidential_fusion.compose import CHECKPOINTING_CHOICES, set_gradient_checkpointing  # noqa: E402
from evidential_fusion.engine.provenance import git_commit, machine_description  # noqa: E402
from evidential_fusion_backbones.common import native  # noqa: E402

# ----------------------------------------------------------------------------- sgemm rate


def sgemm_gflops(threads: int, size: int = 2048, repeats: int = 5) -> float:
    """Best-of-``repeats`` float32 matmul rate (GFLOP/s) of a size×size×size product."""
    torch.set_num_threads(threads)
    a, b = torch.randn(size, size), torch.randn(size, size)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best / 1e9


# ----------------------------------------------------------------------------- evidential timers


class SectionTimer:
    """Accumulates wall time of named sections (forward hooks on modules, wrappers on functions)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._depth = 0

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        outermost = self._depth == 0  # nested sections (⊕ inside a head) are counted once
        self._depth += 1
        start = time.perf_counter()
        try:
            yield
        finally:
            self._depth -= 1
            if outermost:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start

    def wrap(self, name: str, function: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.section(name):
                return function(*args, **kwargs)

        return timed

    def attach(self, name: str, module: nn.Module) -> None:
        module.forward = self.wrap(name, module.forward)  # type: ignore[method-assign]


def instrument_evidential_parts(model: nn.Module, loss: nn.Module | None) -> SectionTimer:
    """Time the NIG heads, the ⊕ fusions and (when given) the evidential losses of ELFNet."""
    import evidential_fusion_backbones.pcwnet.model as pcwnet_model
    from evidential_fusion.fusion import MoNIG
    from evidential_fusion.heads import CostVolumeNIGHead, NIGActivation
    from evidential_fusion_backbones.sttr.uncertainty_head import UncertaintyHead

    timer = SectionTimer()
    for module in model.modules():
        if isinstance(module, CostVolumeNIGHead | UncertaintyHead | NIGActivation):
            timer.attach("heads", module)
        elif isinstance(module, MoNIG):
            timer.attach("fusion", module)
    pcwnet_model.fuse_stages = timer.wrap("fusion", pcwnet_model.fuse_stages)
    if loss is not None and hasattr(loss, "uncertainty"):
        timer.attach("losses", loss.uncertainty)
    return timer


# ----------------------------------------------------------------------------- one configuration


def direct_conv_flops() -> dict[Any, Any]:
    """FLOP formulas for the convolution that the model calls directly (``aten.mkldnn_convolution``,
    see ``evidential_fusion_backbones.common.layers.conv3d_inference``), which the counter's registry only knows as
    ``aten.convolution``."""
    from torch.utils.flop_counter import conv_flop_count

    def mkldnn_convolution(x_shape, w_shape, *_args, out_shape=None, **_kwargs) -> int:
        return conv_flop_count(x_shape, w_shape, out_shape, transposed=False)

    return {torch.ops.aten.mkldnn_convolution: mkldnn_convolution}


def run_configuration(args: argparse.Namespace) -> dict[str, Any]:
    """Build, warm up and time one configuration in this process; returns the measurement."""
    from torch.utils.flop_counter import FlopCounterMode

    from benchmarks.inputs import make_inputs, parse_size
    from evidential_fusion_backbones.elfnet import ELFNetLoss, build_elfnet

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    height, width = parse_size(args.size)
    model = build_elfnet(reference_seed=0)
    set_gradient_checkpointing(model, args.checkpointing)  # the same switch as `elfnet train`
    loss_fn = ELFNetLoss() if args.train_step else None
    inputs = make_inputs(height, width, args.batch)
    targets = inputs.targets()
    model.train(args.train_step)
    timer = instrument_evidential_parts(model, loss_fn)
    autocast = torch.autocast(inputs.left.device.type, dtype=torch.bfloat16, enabled=args.bf16)

    def once() -> None:
        if args.train_step:
            model.zero_grad(set_to_none=True)
            with autocast:
                output = model(inputs.left, inputs.right, **targets)
                loss = loss_fn(output, **targets)["aggregated"]
            loss.backward()
        else:
            with torch.no_grad(), autocast:
                model(inputs.left, inputs.right)

    model_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    for _ in range(args.warmup):
        once()
    sgemm_rates = [sgemm_gflops(args.threads)]  # in this process, just before and just after the timed runs
    walls, cpus, shares = [], [], []
    for _ in range(args.repeats):
        timer.seconds.clear()
        wall, cpu = time.perf_counter(), time.process_time()
        once()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
        shares.append({k: v / walls[-1] for k, v in timer.seconds.items()})
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    sgemm_rates.append(sgemm_gflops(args.threads))
    # FLOPs last, in one more run: the counter's dispatch keeps tensors alive longer and would raise
    # the peak RSS measured above (by 0.09 GB at 256×512 when it ran first).
    counter = FlopCounterMode(display=False, custom_mapping=direct_conv_flops())
    with counter, native.switched_off():  # the counter sees PyTorch operations only; same arithmetic
        once()
    median = statistics.median(walls)
    gflop = counter.get_total_flops() / 1e9
    sgemm = max(sgemm_rates)  # the faster reading: the smaller bound, the stricter ratio
    share = {k: statistics.median(s.get(k, 0.0) for s in shares) for k in ("heads", "fusion", "losses")}
    return {
        "kind": "measurement",
        "mode": "train_step" if args.train_step else "forward",
        "size": args.size,
        "batch": args.batch,
        "dtype": "bf16-autocast" if args.bf16 else "fp32",
        "checkpointing": args.checkpointing,
        "threads": args.threads,
        "median_s": round(median, 4),
        "per_pair_s": round(median / args.batch, 4),
        "times_s": [round(t, 4) for t in walls],
        "cpu_s": round(statistics.median(cpus), 4),
        "peak_rss_gb": round(peak_rss, 3),
        "model_rss_gb": round(model_rss, 3),
        "gflop": round(gflop, 2),
        "gflops": round(gflop / median, 2),
        "sgemm_gflops": [round(rate, 1) for rate in sgemm_rates],
        "sgemm_fraction": round(gflop / median / sgemm, 4),
        "bound_s": round(gflop / sgemm, 3),
        "bound_ratio": round(median / (gflop / sgemm), 3),
        "native_kernels": native.available(),
        "evidential_share": {k: round(v, 5) for k, v in share.items()},
        "evidential_share_total": round(sum(share.values()), 5),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


# ----------------------------------------------------------------------------- driver


def configurations(args: argparse.Namespace) -> list[list[str]]:
    """One worker command line per (size, dtype)."""
    dtypes = [False, True] if args.bf16 == "both" else [args.bf16 == "on"]
    common = ["--threads", str(args.threads), "--repeats", str(args.repeats), "--warmup", str(args.warmup),
              "--checkpointing", args.checkpointing]
    out = []
    for size in args.sizes.split(","):
        for bf16 in dtypes:
            command = ["--worker", "--size", size, "--batch", str(args.batch), *common]
            command += ["--train-step"] * args.train_step + ["--bf16"] * bf16
            out.append(command)
    return out


def print_table(rows: list[dict[str, Any]], sgemm: float) -> None:
    header = (
        f"{'mode':10s} {'size':>8s} {'B':>2s} {'dtype':>13s} {'median s':>9s} {'per pair':>9s} {'cpu s':>7s} "
        f"{'peak GB':>8s} {'GFLOP':>8s} {'GFLOP/s':>8s} {'% sgemm':>8s} {'x bound':>8s} {'evid %':>7s}"
    )
    cpu = platform.processor() or platform.machine()
    print(f"\nsgemm (driver, first): {sgemm:.1f} GFLOP/s; per-row rates in the JSON lines; "
          f"load average {os.getloadavg()[0]:.2f}; {cpu}")
    print(header)
    print("-" * len(header))
    for r in rows:
        if "error" in r:
            print(f"{r['command']}: {r['error']}")
            continue
        mode = r["mode"] if r.get("checkpointing", "default") == "default" else f"{r['mode']}/{r['checkpointing']}"
        print(
            f"{mode:10s} {r['size']:>8s} {r['batch']:>2d} {r['dtype']:>13s} {r['median_s']:9.3f} "
            f"{r['per_pair_s']:9.3f} {r['cpu_s']:7.2f} {r['peak_rss_gb']:8.3f} {r['gflop']:8.1f} "
            f"{r['gflops']:8.1f} {100 * r['sgemm_fraction']:8.1f} {r['bound_ratio']:8.2f} "
            f"{100 * r['evidential_share_total']:7.2f}"
        )


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="128x256,256x512", help="comma-separated HxW list")
    parser.add_argument("--size", help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--train-step", action="store_true", help="forward + loss + backward in train mode")
    parser.add_argument("--bf16", nargs="?", const="on", default="off",
                        help="bf16 autocast: --bf16 (on), --bf16 both (fp32 and bf16), default off")
    parser.add_argument("--checkpointing", choices=CHECKPOINTING_CHOICES, default="default",
                        help="gradient checkpointing for --train-step: default (STTR only), all, none")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--timeout", type=float, default=900, help="seconds per configuration")
    parser.add_argument("--record", metavar="NAME", help="also write the JSON lines to benchmarks/results/NAME.jsonl")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        args.bf16 = args.bf16 == "on"
    return args


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    args = parse_args(argv)
    if args.worker:
        print(json.dumps(run_configuration(args)), flush=True)
        return []
    command_line = " ".join(["python benchmarks/elfnet_speed.py", *(sys.argv[1:] if argv is None else argv)])
    machine = {"kind": "machine", **machine_description(), "commit": git_commit(),
               "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "command": command_line}
    print(json.dumps(machine), flush=True)
    sgemm = sgemm_gflops(args.threads)
    records = [machine, {"kind": "sgemm", "threads": args.threads, "gflops": round(sgemm, 1)}]
    print(json.dumps(records[-1]), flush=True)
    rows = []
    for command in configurations(args):
        full = [sys.executable, str(Path(__file__).resolve()), *command]
        try:
            done = subprocess.run(full, capture_output=True, text=True, timeout=args.timeout, check=True)
            row = json.loads(done.stdout.strip().splitlines()[-1])
        except subprocess.TimeoutExpired:
            row = {"kind": "skipped", "command": " ".join(command), "error": f"over {args.timeout:.0f} s"}
        except subprocess.CalledProcessError as error:
            row = {"kind": "failed", "command": " ".join(command), "error": error.stderr.strip()[-500:]}
        print(json.dumps(row), flush=True)
        rows.append(row)
    records += rows
    records.append({"kind": "sgemm", "threads": args.threads, "gflops": round(sgemm_gflops(args.threads), 1),
                    "when": "after"})
    print(json.dumps(records[-1]), flush=True)
    print_table(rows, sgemm)
    if args.record:
        print(f"\nrecorded in {write_records(results_path(args.record), records)}")
    return rows


def markdown(records: list[dict[str, Any]]) -> str:
    """A Markdown table of one run's measurement records (the rows of :func:`run_configuration`)."""
    lines = ["| configuration | median s | rounds s | CPU s | peak RSS GB | GFLOP | GFLOP/s | % sgemm | × bound |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        if r.get("kind") in ("skipped", "failed"):
            lines.append(f"| `{r['command']}` | {r['kind']}: {r['error']} | | | | | | | |")
        if r.get("kind") != "measurement":
            continue
        name = f"{r['mode'].replace('_', ' ')} {r['size'].replace('x', '×')}"
        name = f"{r['batch']} × {name}" if r["batch"] > 1 else name
        name += f", {r['dtype']}" if r["dtype"] != "fp32" else ""
        name += f", checkpointing {r['checkpointing']}" if r["checkpointing"] != "default" else ""
        rounds = ", ".join(f"{t:.2f}" for t in r["times_s"])
        lines.append(f"| {name} | {r['median_s']:.3f} | {rounds} | {r['cpu_s']:.2f} | {r['peak_rss_gb']:.3f} | "
                     f"{r['gflop']:.1f} | {r['gflops']:.1f} | {100 * r['sgemm_fraction']:.1f} | "
                     f"{r['bound_ratio']:.2f} |")
    return "\n".join(lines)

if __name__ == "__main__":
    main()
