"""Every command in the README's bash blocks either runs here at a reduced size, or is listed with the
reason it cannot (an external dataset, hours of compute); a new README command fails this test until it
is one or the other. CI's script must run the README's two set-up commands as written, in order."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

# README command → what is appended to run it small (argparse keeps the last value of an option).
LITE_TRAIN = ("--model lite --recipe elfnet_lite --dataset synthetic --num-samples 2 --synthetic-size 128x128 "
              "--max-steps 1")
REDUCED = {
    "python examples/wrap_psmnet.py": "--scale 0.25",
    "python examples/wrap_psmnet.py --elfnet-checkpoint lite --scale 0.5": "--scale 0.3",
    "elfnet predict left.png right.png -o out/": "",
    "elfnet predict 'left/*.png' 'right/*.png' -o out/ --max-uncertainty 4": "",
    "evidential-fusion models": "",
    "evidential-fusion predict left.png right.png -o out/ --model psmnet.kitti2015": "",
    "elfnet predict left.png right.png -o out/ --scale 0.5": "",
    "elfnet evaluate --dataset synthetic --num-samples 8 -o eval/": "--num-samples 1 --synthetic-size 128x160",
    "torchrun --nproc_per_node=2 -m evidential_fusion_backbones.elfnet.cli train --dataset synthetic "
    "--output-dir runs/ddp": LITE_TRAIN,
    "elfnet train ... --gradient-checkpointing all": "",
    "elfnet train ... --resume latest": "",
    "elfnet train --model lite --dataset synthetic ... --output-dir runs/lite": "",
    "python benchmarks/elfnet_speed.py --sizes 128x256,256x512 --threads 2": "--sizes 128x128 --repeats 1 --warmup 0",
    "python benchmarks/elfnet_speed.py --sizes 128x256 --train-step": "--sizes 128x128 --repeats 1 --warmup 0",
    "python benchmarks/elfnet_speed.py --sizes 128x256 --train-step --checkpointing all":
        "--sizes 128x128 --repeats 1 --warmup 0",
    "python benchmarks/elfnet_speed.py --sizes 256x512 --batch 4": "--sizes 128x128 --batch 2 --repeats 1 --warmup 0",
}
# `...` in a README command stands for the options of a training run; here a small one.
ELLIPSIS = f"{LITE_TRAIN} --output-dir runs/small"
NOT_RUN = {
    "make demo": "CI's first set-up command (.ci/run runs it; checked below)",
    "make test": "CI's second set-up command, which runs this test",
    "elfnet evaluate --dataset middlebury --root MiddEval3 --sgbm -o eval/": "needs the MiddEval3 dataset",
    "elfnet train --dataset sceneflow --root FlyingThings3D --output-dir runs/elfnet": "needs Scene Flow",
    "make default-model": "2 hours of training; tests/backbones/test_default_model.py reruns its first steps",
    "make bench": "the whole benchmark set (hours); its scripts run below at a reduced size",
    "python -m venv .venv && . .venv/bin/activate": "the CPU install recipe: `make` builds .venv/ the same way",
    'pip install -c constraints-cpu.txt --extra-index-url https://download.pytorch.org/whl/cpu ".[sample]"':
        "the CPU install recipe: `make` installs with the same constraints file; "
        "test_the_cpu_install_resolves_no_cuda_wheels checks what it resolves",
}
ORDER = [  # the resume needs the run before it
    "elfnet train ... --gradient-checkpointing all", "elfnet train ... --resume latest",
]


def readme_commands() -> list[str]:
    """The commands of the README's ```bash blocks, comments stripped, in order."""
    commands, inside = [], False
    for line in README.read_text().splitlines():
        if line.startswith("```"):
            inside = line.strip() == "```bash"
            continue
        if inside:
            command = re.sub(r"\s+#.*$", "", line).strip()
            if command and not command.startswith("#"):
                commands.append(command)
    return commands


def test_every_readme_command_is_run_here_or_says_why_not():
    commands = readme_commands()
    unknown = [c for c in commands if c not in REDUCED and c not in NOT_RUN]
    assert not unknown, f"README commands neither run by this test nor listed in NOT_RUN: {unknown}"
    assert set(REDUCED) | set(NOT_RUN) <= set(commands), "commands listed here that the README no longer has"


@pytest.mark.slow  # 7 s: pip's dry run of the CPU install
def test_the_cpu_install_resolves_no_cuda_wheels(tmp_path):
    # pip's own resolution of the README's recipe (a dry run: nothing is installed)
    report = tmp_path / "report.json"
    command = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet", "--report",
               str(report), "-c", str(ROOT / "constraints-cpu.txt"), f"{ROOT}[sample]"]
    subprocess.run(command, check=True, capture_output=True, text=True)
    resolved = {item["metadata"]["name"].lower(): item["metadata"]["version"]
                for item in json.loads(report.read_text())["install"]}
    assert resolved["torch"].endswith("+cpu")
    assert not [name for name in resolved if name.startswith("nvidia")]


def test_ci_runs_the_two_setup_commands_as_written_in_order():
    first_block = README.read_text().split("```bash\n", 1)[1].split("```", 1)[0].strip().splitlines()
    assert first_block == ["make demo", "make test"]
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.lstrip().startswith("#")]
    assert ci[-2:] == first_block


def _prepare(folder: Path) -> None:
    from evidential_fusion.data import load_sample

    sample = load_sample("motorcycle")
    left = cv2.resize(sample.left, (185, 125), interpolation=cv2.INTER_AREA)
    right = cv2.resize(sample.right, (185, 125), interpolation=cv2.INTER_AREA)
    for name, image in (("left.png", left), ("right.png", right)):
        cv2.imwrite(str(folder / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    for side, image in (("left", left), ("right", right)):
        (folder / side).mkdir()
        for index in range(2):
            cv2.imwrite(str(folder / side / f"{index}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def _shell(command: str) -> str:
    """The README command as this environment runs it: its Python, the repository's scripts."""
    command = command.replace(" ... ", f" {ELLIPSIS} ")
    command = re.sub(r"^python ", f"{sys.executable} ", command)
    return re.sub(r"(?<= )(examples|benchmarks)/", lambda m: f"{ROOT}/{m.group(1)}/", command)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    folder = tmp_path_factory.mktemp("readme")
    _prepare(folder)
    yield folder
    shutil.rmtree(folder, ignore_errors=True)  # about 0.4 GB of checkpoints


RUN_ORDER = sorted(REDUCED, key=lambda c: ORDER.index(c) if c in ORDER else -1)


@pytest.mark.slow  # 16 CLI subprocesses, each loading a model
@pytest.mark.parametrize("command", RUN_ORDER)
def test_readme_command_runs_at_a_reduced_size(command, workspace):
    # the resume goes one step further than the run before it
    extra = "--max-steps 2" if command == "elfnet train ... --resume latest" else REDUCED[command]
    environment = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
                   "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    done = subprocess.run(["bash", "-c", f"{_shell(command)} {extra}"], cwd=workspace, env=environment,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, (command, done.stdout[-2000:], done.stderr[-2000:])
    assert "Traceback" not in done.stderr
    if command.startswith("torchrun"):
        closing = [line for line in done.stdout.splitlines() if line.startswith("trained to step")]
        progress = [line for line in done.stderr.splitlines() if line.startswith("train: 1/1 steps")]
        assert len(closing) == 1 and len(progress) == 1, (done.stdout, done.stderr)  # rank 0 alone speaks
    if command.endswith("--resume latest"):
        assert "trained to step 2" in done.stdout
