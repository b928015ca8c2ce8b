"""ELFNet (ICCV 2023) as one composition of two registered evidential branches.

    from evidential_fusion_backbones.elfnet import build_elfnet, normalize_images, official_outputs
    model = build_elfnet(checkpoint="elfnet_sceneflow.tar").eval()
    out = model(normalize_images(left_u8), normalize_images(right_u8))   # FusionOutput
    out.disparity, out.aleatoric, out.epistemic                          # (B, H, W) each
"""

from .checkpoint import load_official_checkpoint, official_state_dict, save_official_checkpoint
from .model import build_elfnet
from .objective import ELFNetLoss, ELFNetLossWeights
from .outputs import official_outputs
from .preprocess import normalize_images
from .reference_weights import make_reference_state_dict

__all__ = [
    "ELFNetLoss",
    "ELFNetLossWeights",
    "build_elfnet",
    "load_official_checkpoint",
    "make_reference_state_dict",
    "normalize_images",
    "official_outputs",
    "official_state_dict",
    "save_official_checkpoint",
]
