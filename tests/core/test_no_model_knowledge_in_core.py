"""The core (``evidential_fusion/``) holds no model's numbers or keys (issue 25 item 1): no disparity range
(48, 44, 192), no STTR keyword (``occ_mask``, ``occ_pred``, ``"disp"``), no ImageNet normalisation and no
Scene Flow recipe, outside the model-agnostic defaults of :mod:`evidential_fusion.contract` and the few
lines :data:`ALLOWED` lists, each with its reason. Each adapter declares its own in its input contract.

The allowlist cannot go stale: an entry that no line of the core needs any more fails the test too.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "evidential_fusion"

#: A model's knowledge: the disparity ranges of the shipped models and of the evaluation protocol, STTR's
#: keyword names (with a word boundary before them, so the Middlebury reader's ``read_nocc_mask`` is not
#: one), the ImageNet statistics and the Scene Flow recipe; case-insensitive.
LEAK = re.compile(r"\b(48|44|192)\b|\bocc_(mask|pred)|[\"'](disp|disp_right)[\"']|imagenet|scene[ _-]?flow",
                  re.IGNORECASE)


@dataclass(frozen=True)
class Allowed:
    """Lines of ``path`` (relative to the core) matching ``line`` (a regex) may hit :data:`LEAK`, because ``reason``."""

    path: str
    line: str
    reason: str


ALLOWED = (
    # the contract module's documented model-agnostic defaults
    Allowed("contract.py", r"IMAGENET_(MEAN|STD)\b",
            "the default normalisation, ImageNet's mean and std: what a model without a card gets (documented there)"),
    Allowed("contract.py", r"^#: .*ImageNet",
            "the documentation of why the ImageNet statistics are the model-agnostic default normalisation"),
    Allowed("contract.py", r'EVALUATION_MAX_DISPARITY = 192\.0$|"disparity < 192" convention of the Scene Flow',
            "the evaluation protocol's bound on scored pixels, a property of the benchmark, and its documentation"),
    Allowed("contract.py", r"^SGBM_MAX_DISPARITY = 192\.0$",
            "OpenCV SGBM's search range at full resolution: a classical matcher has no trained range"),
    Allowed("contract.py", r"disparities of 1–44 px|^DEFAULT_CALIBRATION_SCENES = SyntheticScenes\(",
            "the default held-out calibration scenes (the project's protocol), and their documentation"),
    # dataset readers that name their own dataset
    Allowed("data/sceneflow.py", r"", "the Scene Flow reader: discovering and reading that dataset's files"),
    Allowed("data/datasets.py", r"(?i)scene ?flow", "the SceneFlowDataset class, over the Scene Flow reader"),
    Allowed("data/__init__.py", r"SceneFlowDataset", "the package exports the dataset class"),
    Allowed("data/pfm.py", r"as used by Middlebury, Scene Flow and ETH3D",
            "the PFM reader names the datasets that store their ground truth in PFM"),
    Allowed("tool/arguments.py", r'"sceneflow"|--sceneflow-pass|test for sceneflow',
            "the tool's --dataset sceneflow choice, its --sceneflow-pass option and its default split"),
    Allowed("tool/datasets.py", r'"sceneflow"|SceneFlowDataset|synthetic, sceneflow, kitti',
            "the tool opens --dataset sceneflow by name (its reader, its training split)"),
    # true non-model numbers
    Allowed("special.py", r"-1 / 192", "a coefficient of the Stirling series of log Γ (−1/192 x⁻³ …)"),
    Allowed("engine/evaluate_plots.py", r"^_PALETTE = |np\.array\(\(59, 76, 192\)\)", "RGB colour constants"),
    Allowed("data/photos.py", r"header\[48:58\]", "a byte offset of the tar header format (the size field)"),
)


def leaks(root: Path) -> list[tuple[str, int, str]]:
    """Every (path relative to ``root``, line number, line) of the text files under ``root`` that hits :data:`LEAK`."""
    found = []
    for path in sorted(root.rglob("*")):
        if path.is_file() and path.suffix in (".py", ".json", ".md", ".txt"):
            for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                if LEAK.search(line):
                    found.append((path.relative_to(root).as_posix(), number, line))
    return found


def unexplained(found: list[tuple[str, int, str]], allowed: tuple[Allowed, ...]) -> tuple[list[str], list[Allowed]]:
    """(hits that no entry of ``allowed`` covers, as ``path:line: text``; entries that cover no hit)."""
    used: set[Allowed] = set()
    bad = []
    for path, number, line in found:
        covering = [entry for entry in allowed if entry.path == path and re.search(entry.line, line.strip())]
        used.update(covering)
        if not covering:
            bad.append(f"{path}:{number}: {line.strip()}")
    return bad, [entry for entry in allowed if entry not in used]


def test_the_scanner_catches_a_planted_leak_and_spares_lookalikes(tmp_path):
    (tmp_path / "tool").mkdir()
    (tmp_path / "tool" / "demo.py").write_text(
        "DEMO_SCALE = 0.5  # fits a 48-px model\n"            # a model's range
        'KEYS = ("disp", "occ_mask_right")\n'                 # STTR's keywords
        "from x import imagenet_preprocess\n"                 # a model's normalisation
        "augment = sceneflow_training_augmentation()\n"       # a model's recipe
        "occlusion, known = read_nocc_mask(path)\n"           # a reader's name, not STTR's key
        "width = 480; offset = 1.25; code = 0x192f\n")        # numbers that only contain the digits
    (tmp_path / "notes.txt").write_text("disparity < 192\n")
    found = leaks(tmp_path)
    assert [(path, number) for path, number, _ in found] == [
        ("notes.txt", 1), ("tool/demo.py", 1), ("tool/demo.py", 2), ("tool/demo.py", 3), ("tool/demo.py", 4)]
    bad, stale = unexplained(found, (Allowed("notes.txt", r"disparity < 192", "a note"),
                                     Allowed("tool/demo.py", r"no such line", "stale")))
    assert bad == ["tool/demo.py:1: DEMO_SCALE = 0.5  # fits a 48-px model", 'tool/demo.py:2: KEYS = ("disp", '
                   '"occ_mask_right")', "tool/demo.py:3: from x import imagenet_preprocess",
                   "tool/demo.py:4: augment = sceneflow_training_augmentation()"]
    assert [entry.reason for entry in stale] == ["stale"]


def test_the_core_holds_no_model_knowledge_outside_the_allowlist():
    bad, stale = unexplained(leaks(CORE), ALLOWED)
    assert bad == [], "model knowledge in the core; move it into the adapter's input contract:\n" + "\n".join(bad)
    assert stale == [], f"allowlist entries no line needs any more (remove them): {stale}"


#: A duck-typed read of what a model declares (``getattr(model, "min_input_size", ...)``).
DUCK_TYPED = re.compile(r"getattr\((model|module)[a-z_]*, \"")


def test_the_tool_and_the_engine_read_what_a_model_declares_only_through_the_contract_module():
    assert DUCK_TYPED.search('min_h, min_w = getattr(model, "min_input_size", (1, 1))')  # the control
    assert not DUCK_TYPED.search("size = min_input_size(model)")
    reads = [f"{path.relative_to(CORE)}:{number}" for folder in ("tool", "engine")
             for path in sorted((CORE / folder).rglob("*.py"))
             for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1) if DUCK_TYPED.search(line)]
    assert reads == [], "use evidential_fusion.contract's reader (contract_of and its accessors) instead"
