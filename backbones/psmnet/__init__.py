"""PSMNet (stacked hourglass) as an evidential branch, registered as the backbone ``"psmnet"``.

    from evidential_fusion import create_backbone
    branch = create_backbone("psmnet", pretrained=True)   # public KITTI 2015 weights + trained head
    out = branch(left, right)                             # BranchOutput, out.nig fields (B, H, W)

``pretrained=True`` fetches the weights on first use (see :mod:`.weights`); nothing is downloaded on
import.
"""

from __future__ import annotations

import os
from typing import Any

from evidential_fusion.compose import EvidentialFusion, as_composition
from evidential_fusion.registry import register_backbone

from .checkpoint import (
    BUNDLED_HEAD_PATH,
    PSMNET_OUTPUT,
    load_evidence_head,
    load_head_calibration,
    load_official_weights,
)
from .model import EvidentialPSMNet
from .network import PSMNet, PSMNetVolumes, soft_argmin_disparity
from .weights import fetch_kitti2015_weights

PathLike = str | os.PathLike


@register_backbone("psmnet")
def build_psmnet(
    pretrained: bool | PathLike = False,
    head: bool | PathLike | None = None,
    cache_dir: PathLike | None = None,
    download: bool = True,
    **config: Any,
) -> EvidentialPSMNet:
    """Build :class:`EvidentialPSMNet` and optionally load weights.

    Args:
        pretrained: ``True`` for the public KITTI 2015 weights (fetched into the cache on first use),
            a path to a checkpoint in the public format, or ``False`` for random initialisation.
        head: evidence-head weights: ``None`` (default) loads the head shipped with this package when
            ``pretrained is True`` and leaves it freshly initialised otherwise; ``True`` always loads the
            shipped head, ``False`` never does, a path loads a file from ``save_evidence_head``.
        cache_dir, download: passed to :func:`~.weights.fetch_kitti2015_weights` when ``pretrained is True``.
        **config: :class:`EvidentialPSMNet` arguments (``max_disp``, ``head_channels``, ``min_evidence``,
            ``freeze_psmnet``).
    """
    return load_psmnet_weights(EvidentialPSMNet(**config), pretrained, head, cache_dir, download)


def load_psmnet_weights(branch: EvidentialPSMNet, pretrained: bool | PathLike = True,
                        head: bool | PathLike | None = None, cache_dir: PathLike | None = None,
                        download: bool = True) -> EvidentialPSMNet:
    """Load into ``branch`` the weights :func:`build_psmnet` loads for the same arguments (the one place
    they are loaded: the backbone and the zoo's ``psmnet.kitti2015`` both call it); returns ``branch``.

    Example:
        >>> import torch
        >>> branch = EvidentialPSMNet(max_disp=16)
        >>> before = {k: v.clone() for k, v in branch.state_dict().items()}
        >>> again = load_psmnet_weights(branch, pretrained=False, head=False)
        >>> again is branch and all(torch.equal(before[k], v) for k, v in branch.state_dict().items())
        True
    """
    if pretrained is True:
        load_official_weights(branch.psmnet, fetch_kitti2015_weights(cache_dir, download=download))
    elif pretrained:
        load_official_weights(branch.psmnet, pretrained)
    if head is None:  # the shipped head was trained on top of the public KITTI 2015 weights
        head = pretrained is True
    if head is True:
        load_evidence_head(branch.evidence_head, BUNDLED_HEAD_PATH)
    elif head is not False:
        load_evidence_head(branch.evidence_head, head)
    return branch


def psmnet_composition(pretrained: bool | PathLike = True, head: bool | PathLike | None = None,
                       calibrated: bool = True, **kwargs: Any) -> EvidentialFusion:
    """PSMNet alone as a composition, ``EvidentialFusion({"psmnet": branch})``, with the post-hoc
    calibration its head file carries attached when ``calibrated`` (outputs ``psmnet`` and ``fused``,
    the same NIG). Arguments as :func:`build_psmnet`.

    Example:
        >>> model = psmnet_composition(pretrained=False, head=False, max_disp=16)
        >>> model.branch_names, model.calibration is None
        (('psmnet',), True)
    """
    head_file = BUNDLED_HEAD_PATH if (head is True or (head is None and pretrained is True)) else head
    calibration = load_head_calibration(head_file)[0] if calibrated and head_file not in (None, False) else None
    branch = build_psmnet(pretrained=pretrained, head=head, **kwargs)
    return as_composition(branch, PSMNET_OUTPUT, calibration=calibration).eval()


__all__ = [
    "EvidentialPSMNet",
    "PSMNet",
    "PSMNetVolumes",
    "build_psmnet",
    "fetch_kitti2015_weights",
    "load_evidence_head",
    "load_head_calibration",
    "load_official_weights",
    "load_psmnet_weights",
    "psmnet_composition",
    "soft_argmin_disparity",
]
