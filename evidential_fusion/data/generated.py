"""One entry to the two scene generators, for recipes that let their configuration choose between them."""

from __future__ import annotations

from collections.abc import Callable

from .photo_scenes import PhotoSceneConfig, photo_scene_item
from .sample import StereoSample
from .synthetic import SyntheticSceneConfig, synthetic_item

#: ``"flat"``: flat textured layers (:mod:`.synthetic`); ``"photo"``: pairs made from photographs
#: (:mod:`.photo_scenes`).
SCENE_KINDS = ("flat", "photo")


def generated_item(kind: str, seed: int, index: int, *, flat: SyntheticSceneConfig, photo: PhotoSceneConfig,
                   transform: Callable | None = None) -> StereoSample:
    """Item ``index`` of stream ``seed`` of the generator ``kind``, with that generator's configuration.

    Example:
        >>> flat = SyntheticSceneConfig(height=32, width=40, disparity_range=(1.0, 8.0))
        >>> generated_item("flat", 0, 1, flat=flat, photo=PhotoSceneConfig()).meta["dataset"]
        'synthetic'
    """
    if kind == "photo":
        return photo_scene_item(photo, seed, index, transform)
    if kind != "flat":
        raise ValueError(f"scene_kind must be one of {SCENE_KINDS}, got {kind!r}")
    return synthetic_item(flat, seed, index, transform)
