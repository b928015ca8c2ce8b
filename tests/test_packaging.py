"""The adapters install under a name that cannot clash (issue 26 item 2): the folder backbones/ is the
package ``evidential_fusion_backbones``, nothing installs or imports a top-level ``backbones``, and
importing the folder by its own name (the repository root on ``sys.path``) is refused with the fix."""

from __future__ import annotations

import ast
import hashlib
import importlib
import io
import pkgutil
import re
import subprocess
import sys
import tokenize
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OLD, NEW = "backbones", "evidential_fusion_backbones"
FOLDER = REPO / OLD
# A dotted module name under the old name in text (OLD + ".psmnet", "-m " + OLD + ".elfnet.cli", a
# module:function spec); not the folder (backbones/psmnet), nor the entry-point group
# evidential_fusion.backbones, nor list_backbones, nor the new name.
OLD_DOTTED = re.compile(r"(?<![\w/.\-])" + OLD + r"\.[A-Za-z_]")
# The one file that must name the old modules: it reads the shipped files' records, made under that name.
READS_OLD_RECORDS = {FOLDER / "recorded_commands.py"}
SOURCE_ROOTS = ("backbones", "evidential_fusion", "examples", "benchmarks", "tests")
DOCUMENTS = ("README.md", "benchmarks/README.md", "benchmarks/HISTORY.md", "Makefile", "pyproject.toml", ".ci/run",
             "docs/*.md", "backbones/**/MODEL_CARD.md", "backbones/**/*.json")


def imports_of(tree: ast.AST, top: str) -> list[tuple[int, str]]:
    """(line, module) of every absolute import of ``top`` or a module below it, lazy ones included."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names if alias.name.split(".")[0] == top]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] == top:
            found.append((node.lineno, node.module))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str) and node.args[0].value.split(".")[0] == top
              and getattr(node.func, "attr", getattr(node.func, "id", None)) in ("import_module", "__import__")):
            found.append((node.lineno, node.args[0].value))
    return found


def old_name_uses(source: str) -> list[str]:
    """Where ``source`` (Python) imports the old name or names a module under it: its import statements,
    importlib calls, string literals (``-m`` arguments, ``module:function`` specs, patch targets,
    docstrings) and comments."""
    tree = ast.parse(source)
    uses = [f"{line}: import {module}" for line, module in imports_of(tree, OLD)]
    if not OLD_DOTTED.search(source):  # then no string or comment names one (a quicker run)
        return uses
    uses += [f"{node.lineno}: string {node.value[:60]!r}" for node in ast.walk(tree)
             if isinstance(node, ast.Constant) and isinstance(node.value, str) and OLD_DOTTED.search(node.value)]
    uses += [f"{token.start[0]}: comment {token.string[:60]!r}"
             for token in tokenize.generate_tokens(io.StringIO(source).readline)
             if token.type == tokenize.COMMENT and OLD_DOTTED.search(token.string)]
    return uses


def python_sources() -> list[Path]:
    files = [p for root in SOURCE_ROOTS for p in (REPO / root).rglob("*.py") if "__pycache__" not in p.parts]
    return sorted(files + list(REPO.glob("*.py")))


def test_the_check_finds_each_kind_of_use_of_the_old_name():
    old_uses = "\n".join([
        f"import {OLD}", f"import {OLD}.psmnet", f"from {OLD}.elfnet import cli", f"from {OLD} import sttr",
        "def lazy():", f"    import {OLD}.pcwnet.model as model", f"    importlib.__import__('{OLD}')",
        f"    importlib.import_module('{OLD}.sttr')", f"ARGV = ['-m', '{OLD}.psmnet']",
        f"SPEC = '{OLD}.pcwnet:build_pcwnet'", f"x = 1  # see {OLD}.common.native",
    ])
    lines = {int(use.split(":")[0]) for use in old_name_uses(old_uses)}
    assert lines == set(range(1, 12)) - {5}
    fine = "\n".join([
        f"import {NEW}.psmnet", f"from {NEW}.elfnet import cli", f"from .{OLD} import x", f"from . import {OLD}",
        f"PATH = '{OLD}/psmnet/evidence_head_kitti2015.pt'", "GROUP = 'evidential_fusion.backbones'",
        f"from evidential_fusion.registry import list_{OLD}", f"SPEC = '{NEW}.pcwnet:build_pcwnet'",
        f"TEXT = 'the registered {OLD}. Then'  # {OLD}/common/native",
    ])
    assert old_name_uses(fine) == []


def test_no_source_imports_or_names_the_old_module_name():
    files = python_sources()
    assert len(files) > 150 and FOLDER / "psmnet" / "zoo.py" in files and Path(__file__) in files
    uses = {str(p.relative_to(REPO)): found for p in files if p not in READS_OLD_RECORDS
            and (found := old_name_uses(p.read_text(encoding="utf-8")))}
    assert uses == {}


def test_no_command_or_document_names_the_old_module_name():
    files = sorted({p for pattern in DOCUMENTS for p in REPO.glob(pattern) if p.is_file()})
    assert {REPO / "README.md", REPO / "Makefile", FOLDER / "elfnet" / "psm_photo" / "MODEL_CARD.md"} <= set(files)
    naming = [f"{p.relative_to(REPO)}:{i}: {line.strip()[:80]}" for p in files
              for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if OLD_DOTTED.search(line)]
    assert naming == []


def test_importing_the_folder_by_its_own_name_is_refused_with_the_fix(tmp_path):
    # from the repository root, `backbones` is the folder itself: one line says what to import instead
    done = subprocess.run([sys.executable, "-c", f"import {OLD}"], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 1
    assert done.stderr.splitlines()[-1].startswith(f"ImportError: import {NEW} (the backbones/ folder installed")
    done = subprocess.run([sys.executable, "-m", f"{OLD}.psmnet", "--help"], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 1 and f"ImportError: import {NEW} " in done.stderr
    # and the installed name imports from anywhere (here: a folder with no backbones/ in it)
    code = f"import {NEW}, sys; print({NEW}.__name__, '{OLD}' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                          check=True)
    assert done.stdout.split() == [NEW, "False"]


def test_every_adapter_module_imports_under_the_new_name_and_none_under_the_old():
    package = importlib.import_module(NEW)
    names = [info.name for info in pkgutil.walk_packages(package.__path__, NEW + ".")
             if not info.name.endswith(".__main__")]  # __main__ runs the weights fetch
    assert {f"{NEW}.psmnet.zoo", f"{NEW}.elfnet.cli", f"{NEW}.common.native.build", f"{NEW}.timm_gwc"} <= set(names)
    for name in names:
        importlib.import_module(name)
    assert sorted(m for m in sys.modules if m.split(".")[0] == OLD) == []


def _read_pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib", reason="tomllib is Python 3.11's; this check reads pyproject with it")
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))


def _folder_of(package: str, package_dir: dict[str, str]) -> Path:
    """The folder setuptools installs ``package`` from."""
    parts = package.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in package_dir:
            return REPO / package_dir[".".join(parts[:i])] / Path(*parts[i:])
    return REPO / Path(*parts)


def test_the_configuration_installs_every_adapter_package_under_the_new_name():
    config = _read_pyproject()
    tool = config["tool"]["setuptools"]
    packages, package_dir = tool["packages"], tool["package-dir"]
    assert package_dir == {NEW: OLD}
    assert NEW in packages and [p for p in packages if p.split(".")[0] == OLD] == []
    folders = {_folder_of(p, package_dir): p for p in packages}
    assert all(folder.is_dir() for folder in folders), folders
    # every folder with Python code under evidential_fusion/ and backbones/ is installed
    code = {p.parent for root in ("evidential_fusion", OLD) for p in (REPO / root).rglob("*.py")
            if "__pycache__" not in p.parts}
    assert sorted(map(str, code - set(folders))) == []
    # package data names installed packages, each with files to ship
    for package, patterns in tool["package-data"].items():
        assert package == "*" or package in packages, package
        if package != "*":
            assert all(any(_folder_of(package, package_dir).glob(p)) for p in patterns), package
    # the console scripts and the entry points name modules that are there, under the new name
    targets = [*config["project"]["scripts"].values()]
    targets += [v for group in config["project"]["entry-points"].values() for v in group.values()]
    assert set(config["project"]["entry-points"]) == {"evidential_fusion.backbones", "evidential_fusion.models",
                                                      "evidential_fusion.recipes"}
    for target in targets:
        module = target.split(":")[0]
        assert module.split(".")[0] in ("evidential_fusion", NEW), target
        where = _folder_of(module, package_dir)
        assert where.with_suffix(".py").is_file() or (where / "__init__.py").is_file(), target


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.mark.slow  # 9 s on a 2-core box: pip builds the wheel in an isolated environment, as `pip install .`
def test_the_wheel_holds_evidential_fusion_backbones_and_no_top_level_backbones(tmp_path):
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True,
                            text=True, check=True).stdout.splitlines()
    source = tmp_path / "source"
    for name in listed:  # a copy of the checkout: the build writes build/ and *.egg-info where it runs
        if (REPO / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            (source / name).write_bytes((REPO / name).read_bytes())
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "wheel"),
                    str(source)], check=True, capture_output=True, text=True, timeout=600)
    (wheel,) = (tmp_path / "wheel").glob("*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        (dist_info,) = {n.split("/")[0] for n in names if n.split("/")[0].endswith(".dist-info")}
        top_level = archive.read(f"{dist_info}/top_level.txt").decode().split()
        entry_points = archive.read(f"{dist_info}/entry_points.txt").decode()
        shipped = {n: _sha256(archive.read(n)) for n in names if n.endswith((".pt", ".c"))}
    assert sorted(top_level) == ["evidential_fusion", NEW]
    assert {n.split("/")[0] for n in names} == {"evidential_fusion", NEW, dist_info}
    assert not OLD_DOTTED.search(entry_points) and f"= {NEW}.elfnet.cli:main" in entry_points
    # every module and shipped file of the folder, under the new name; the model files byte for byte
    modules = [p for p in FOLDER.rglob("*.py") if "__pycache__" not in p.parts]
    assert {f"{NEW}/{p.relative_to(FOLDER).as_posix()}" for p in modules} <= set(names)
    files = [p for pattern in ("**/*.pt", "**/*.c") for p in FOLDER.glob(pattern)]
    assert len(files) >= 5
    assert {f"{NEW}/{p.relative_to(FOLDER).as_posix()}": _sha256(p.read_bytes()) for p in files} == shipped


def test_a_recorded_command_reads_in_todays_module_names():
    """The shipped model files record their commands under the old name (they are kept byte for byte)."""
    from evidential_fusion_backbones.recorded_commands import current_command

    head = "--psmnet-head backbones/psmnet/evidence_head_kitti2015_photo.pt --export"
    assert current_command(f"python -m {OLD}.elfnet.train_psm {head}") == f"python -m {NEW}.elfnet.train_psm {head}"
    assert (current_command(f"part of torchrun --nproc_per_node=2 -m {OLD}.elfnet.cli train")
            == f"part of torchrun --nproc_per_node=2 -m {NEW}.elfnet.cli train")
    for today in (f"python -m {NEW}.psmnet.calibrate --output {OLD}/psmnet/h.pt", "elfnet calibrate -o x.pt"):
        assert current_command(today) == today
