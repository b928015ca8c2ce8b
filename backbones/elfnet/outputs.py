"""ELFNet outputs under the official code's key names, for migration and for parity checks."""

from __future__ import annotations

from torch import Tensor

from evidential_fusion.compose import FusionOutput

# STTR extras exposed under the same name in the official output dict.
_STTR_EXTRAS = (
    "gt_response",
    "gt_response_occ_left",
    "gt_response_occ_right",
    "occ_pred_low_res",
    "disp_pred_low_res",
    "occ_pred",
)


def official_outputs(output: FusionOutput, pcwnet: str = "pcwnet", sttr: str = "sttr") -> dict[str, Tensor]:
    """The official ``ELFNet.forward`` dict: ``disp_pred``, ``la``, ``alpha``, ``beta`` (STTR), the ``_pcw``
    and ``_combine`` variants, ``aleatoric``, ``epistemic`` and STTR's ``occ_pred``, ``disp_pred_low_res``,
    ``occ_pred_low_res`` and (with ground truth) ``gt_response*``. Fields are (B, H, W) unless noted."""
    sttr_out, pcw_out, fused = output.branches[sttr], output.branches[pcwnet], output.fused
    view: dict[str, Tensor] = {k: sttr_out.extras[k] for k in _STTR_EXTRAS if sttr_out.extras.get(k) is not None}
    for suffix, nig in (("", sttr_out.nig), ("_pcw", pcw_out.nig), ("_combine", fused)):
        delta_name = {"": "disp_pred", "_pcw": "disp_pcw", "_combine": "disp_combine"}[suffix]
        view[delta_name] = nig.delta
        view[f"la{suffix}"] = nig.gamma
        view[f"alpha{suffix}"] = nig.alpha
        view[f"beta{suffix}"] = nig.beta
    view["aleatoric"] = fused.aleatoric
    view["epistemic"] = fused.epistemic
    return view
