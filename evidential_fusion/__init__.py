"""evidential-fusion: trustworthy (Normal-Inverse-Gamma) uncertainty for stereo networks, and their fusion.

    from evidential_fusion import NIG, MoNIG, NIGHead, CostVolumeNIGHead, EvidentialLoss
    from evidential_fusion import register_backbone, create_backbone, list_backbones, EvidentialFusion
    from evidential_fusion import create_model, list_models      # the zoo: named models and weight tags
"""

from .compose import BranchOutput, EvidentialFusion, FusionOutput
from .fusion import MoNIG, moe_nig
from .heads import CostVolumeNIGHead, NIGActivation, NIGHead
from .losses import EvidentialLoss, evidence_regularizer, nig_nll
from .nig import (
    NIG,
    NIGValidationError,
    StudentTPredictive,
    Uncertainty,
    UncertaintyDecomposition,
    nig_validation,
    set_nig_validation,
    uncertainty_decomposition,
)
from .registry import (
    BackboneRegistryError,
    create_backbone,
    get_backbone_builder,
    list_backbones,
    register_backbone,
    unregister_backbone,
)
from .validation import StereoInputError, validate_stereo_pair
from .zoo import ModelZooError, WeightSet, create_model, list_models, register_model, register_weights

__version__ = "0.1.0"

__all__ = [
    "NIG",
    "BackboneRegistryError",
    "BranchOutput",
    "CostVolumeNIGHead",
    "EvidentialFusion",
    "EvidentialLoss",
    "FusionOutput",
    "MoNIG",
    "ModelZooError",
    "NIGActivation",
    "NIGHead",
    "NIGValidationError",
    "StereoInputError",
    "StudentTPredictive",
    "Uncertainty",
    "UncertaintyDecomposition",
    "WeightSet",
    "create_backbone",
    "create_model",
    "evidence_regularizer",
    "get_backbone_builder",
    "list_backbones",
    "list_models",
    "moe_nig",
    "nig_nll",
    "nig_validation",
    "register_backbone",
    "register_model",
    "register_weights",
    "set_nig_validation",
    "uncertainty_decomposition",
    "unregister_backbone",
    "validate_stereo_pair",
]
