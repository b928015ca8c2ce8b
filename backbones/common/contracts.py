"""The parts of the input contracts (:class:`evidential_fusion.contract.InputContract`) that the shipped
adapters share: each network's own values, stated here once because several networks have them.

* :data:`IMAGENET_NORMALISATION`: the official code of PSMNet, PCWNet, STTR and ELFNet feeds ImageNet-
  normalised images, and so does every model of this package (their weights expect it);
* :data:`SCENE_FLOW_AUGMENTATION`: the training augmentation every shipped model trains with, the
  recipe of Lou et al. 2023 and Li et al. 2021 with STTR's Scene Flow crop of 360×640;
* :data:`STTR_GROUND_TRUTH`: the keywords STTR's forward (and so ELFNet's) takes its training ground
  truth under, onto the batch fields (its attention target is built from them).

Example:
    >>> from evidential_fusion.contract import merge_contracts
    >>> card = merge_contracts(IMAGENET_NORMALISATION, InputContract(ground_truth_inputs=STTR_GROUND_TRUTH))
    >>> card.mean, sorted(card.ground_truth_inputs)
    ((0.485, 0.456, 0.406), ['disp', 'occ_mask', 'occ_mask_right'])
"""

from __future__ import annotations

from evidential_fusion.contract import IMAGENET_MEAN, IMAGENET_STD, InputContract, TrainingAugmentation

__all__ = ["IMAGENET_NORMALISATION", "SCENE_FLOW_AUGMENTATION", "STTR_GROUND_TRUTH", "stereo_contract"]

#: ImageNet's mean and standard deviation (on 0–1 RGB), the normalisation of the networks here.
IMAGENET_NORMALISATION = InputContract(mean=IMAGENET_MEAN, std=IMAGENET_STD)

#: The photometric and geometric recipe with STTR's Scene Flow training crop (H, W).
SCENE_FLOW_AUGMENTATION = TrainingAugmentation("flip_shift_colour", crop=(360, 640))

#: STTR's training keywords → batch fields: the disparity and both views' occlusion masks.
STTR_GROUND_TRUTH = {"disp": "disparity", "occ_mask": "occlusion", "occ_mask_right": "occlusion_right"}


def stereo_contract(max_disparity: float | None = None, ground_truth: dict[str, str] | None = None) -> InputContract:
    """The contract of a network of this package: ImageNet normalisation, the Scene Flow augmentation,
    its ``max_disparity`` (px at the input; None: undeclared) and the ``ground_truth`` its forward
    takes (None: undeclared).

    Example:
        >>> card = stereo_contract(64)
        >>> card.max_disparity, card.augmentation.crop, card.ground_truth_inputs
        (64.0, (360, 640), None)
    """
    return InputContract(mean=IMAGENET_MEAN, std=IMAGENET_STD, max_disparity=max_disparity,
                         ground_truth_inputs=ground_truth, augmentation=SCENE_FLOW_AUGMENTATION)
