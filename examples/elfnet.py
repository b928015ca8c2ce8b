"""ELFNet in a page: two registered branches, one evidential fusion, weights by name, the bundled pair.

    python examples/elfnet.py                          # the default model on Middlebury Motorcycle: the table
    python examples/elfnet.py demo|predict|evaluate|train ...   # the whole tool (the `elfnet` command)

ELFNet is a local cost-volume branch and a global transformer branch, each predicting a
Normal-Inverse-Gamma per pixel, fused by the MoNIG ⊕ operator. Here the shipped default, ELFNet-PSM, is
assembled by hand from the registered backbones: PSMNet's cost volume as the local branch, STTR's
attention on PSMNet's features as the global one, one feature trunk shared by both.
"""

from __future__ import annotations

import sys
from pathlib import Path

# The core from this checkout even where it is not installed; the adapters, the folder backbones/, import only
# as installed: evidential_fusion_backbones (`make` or `pip install -e .`).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def assemble_elfnet_psm():
    """PSMNet ⊕ STTR-lite in the default model's configuration, untrained."""
    import evidential_fusion_backbones.psmnet  # noqa: F401  (registers the backbone)
    from evidential_fusion import EvidentialFusion, create_backbone
    from evidential_fusion_backbones.elfnet.psm import PSM_CONFIG
    from evidential_fusion_backbones.psmnet.model import PSMNetFeatures
    from evidential_fusion_backbones.sttr.feature_branch import FeatureSTTRBranch

    local = create_backbone("psmnet", **PSM_CONFIG["psmnet"])  # local: a cost volume and its evidence head
    trunk = local.psmnet.feature_extraction  # computed once per pair, read by both branches
    attention = FeatureSTTRBranch(feature_channels=32, stride=4, pad_multiple=16, features=trunk,
                                  **PSM_CONFIG["sttr"])  # global: attention along epipolar lines
    return EvidentialFusion({"psmnet": local, "sttr": attention}, shared={"features": PSMNetFeatures(trunk)})


def main() -> int:
    import torch

    from evidential_fusion import create_model
    from evidential_fusion.contract import contract_of
    from evidential_fusion.data import load_sample
    from evidential_fusion.data.resize import rescale_sample

    model = assemble_elfnet_psm()
    trained = create_model("elfnet_psm.photo")  # the shipped weights, by name (with their calibration)
    model.calibration = trained.calibration
    model.load_state_dict(trained.state_dict())
    model.eval()

    pair = rescale_sample(load_sample("motorcycle"), 0.5)  # 250x370, the demo's scale
    preprocess = contract_of(trained).preprocess  # the shipped weights' normalisation (their card)
    with torch.inference_mode():
        out = model(preprocess(pair.left[None]), preprocess(pair.right[None]))

    truth, valid = torch.from_numpy(pair.disparity), torch.from_numpy(pair.valid)
    rows = []
    for name, nig in [(n, out[n].nig) for n in out.branches] + [("fused", out.fused)]:
        epe = (nig.delta[0] - truth).abs()[valid].mean()
        rows.append((name, float(epe), float(nig.aleatoric[0][valid].mean()), float(nig.epistemic[0][valid].mean())))
    print("\n".join(table(rows)))
    return 0
#: The columns of the table: a name and its unit (variances are in px², as the model predicts them).
COLUMNS = (("EPE", "px"), ("mean aleatoric variance", "px²"), ("mean epistemic variance", "px²"))


def table(rows: list[tuple[str, float, float, float]]) -> list[str]:
    """The printed table: a header naming each column with its unit, then one line per output
    (name, EPE, mean aleatoric and epistemic variance over the pixels with ground truth)."""
    headers = [f"{name} ({unit})" for name, unit in COLUMNS]
    lines = [f"{'output':<8} " + " ".join(f"{header:>{len(header)}}" for header in headers)]
    for name, *values in rows:
        lines.append(f"{name:<8} " + " ".join(f"{value:>{len(header)}.3f}" for header, value in zip(headers, values)))
    return lines


if __name__ == "__main__":
    if len(sys.argv) > 1:
        from evidential_fusion_backbones.elfnet.cli import main as tool

        sys.exit(tool())
    sys.exit(main())
