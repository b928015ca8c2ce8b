"""Declarative sets of generated stereo scenes: what a calibration, a held-out report or a model card
names as "the scenes", as frozen values that print, compare and round-trip through JSON.

A set is a recipe, not the images: :meth:`SyntheticScenes.dataset` and :meth:`PhotoScenes.dataset`
generate them when asked (the generators are imported then, so this module imports nothing of the
package and any module may use it).

Example:
    >>> scenes = SyntheticScenes(num_scenes=2, seed=7, size=(32, 40), disparity=(1.0, 8.0))
    >>> scenes_from_json(scenes.to_json()) == scenes, scenes.to_json()["kind"]
    (True, 'synthetic')
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from evidential_fusion.data.photo_scenes import PhotoStereoDataset
    from evidential_fusion.data.synthetic import SyntheticStereoDataset

__all__ = ["PhotoScenes", "Scenes", "SyntheticScenes", "scenes_from_json"]


@dataclass(frozen=True)
class SyntheticScenes:
    """Held-out synthetic scenes (flat textured layers, :mod:`evidential_fusion.data.synthetic`):
    ``num_scenes`` scenes of ``seed`` (one the model was never trained on), ``size`` (H, W) in px and
    disparities in ``disparity`` (low, high) px.

    Example:
        >>> scenes = SyntheticScenes(num_scenes=2, seed=7, size=(32, 40), disparity=(1.0, 8.0))
        >>> len(scenes.dataset()), scenes.dataset()[0].left.shape, scenes.describe()["disparity_range"]
        (2, (32, 40, 3), [1.0, 8.0])
    """

    num_scenes: int
    seed: int
    size: tuple[int, int]
    disparity: tuple[float, float]

    def dataset(self) -> SyntheticStereoDataset:
        """The scenes as a dataset of :class:`~evidential_fusion.data.sample.StereoSample` (generated on access)."""
        from evidential_fusion.data.synthetic import SyntheticSceneConfig, SyntheticStereoDataset

        config = SyntheticSceneConfig(height=self.size[0], width=self.size[1],
                                      disparity_range=(float(self.disparity[0]), float(self.disparity[1])))
        return SyntheticStereoDataset(self.num_scenes, config, seed=self.seed)

    def describe(self) -> dict[str, Any]:
        """The JSON record of these scenes (``report["data"]`` of a calibration fit)."""
        return {"dataset": "SyntheticStereoDataset", "num_scenes": self.num_scenes, "seed": self.seed,
                "size": list(self.size), "disparity_range": list(self.disparity)}

    def to_json(self) -> dict[str, Any]:
        """The set as JSON data that :func:`scenes_from_json` reads back (``kind`` ``"synthetic"``)."""
        return {"kind": "synthetic", "num_scenes": self.num_scenes, "seed": self.seed, "size": list(self.size),
                "disparity": [float(self.disparity[0]), float(self.disparity[1])]}


@dataclass(frozen=True)
class PhotoScenes:
    """Scenes made from photographs (:mod:`evidential_fusion.data.photo_scenes`): ``num_scenes``
    scenes of ``seed`` from the photographs of ``split``, ``size`` (H, W) in px and disparities below
    ``max_disparity`` px. The same protocol as :class:`SyntheticScenes`.

    Example:
        >>> scenes = PhotoScenes(num_scenes=4, seed=7, size=(32, 40), max_disparity=8.0)
        >>> scenes.describe()["dataset"], scenes.describe()["split"], scenes.disparity
        ('PhotoStereoDataset', 'train', (0.0, 8.0))
    """

    num_scenes: int
    seed: int
    size: tuple[int, int]
    max_disparity: float
    split: str = "train"

    @property
    def disparity(self) -> tuple[float, float]:
        """(0, ``max_disparity``): the range the scenes' disparities lie in, as :class:`SyntheticScenes` has it."""
        return 0.0, float(self.max_disparity)

    def dataset(self) -> PhotoStereoDataset:
        """The scenes as a dataset (the photographs are fetched once, see :mod:`evidential_fusion.data.photos`)."""
        from evidential_fusion.data.photo_scenes import PhotoSceneConfig, PhotoStereoDataset

        config = PhotoSceneConfig(height=self.size[0], width=self.size[1], max_disparity=float(self.max_disparity),
                                  split=self.split)
        return PhotoStereoDataset(self.num_scenes, config, seed=self.seed)

    def describe(self) -> dict[str, Any]:
        """The JSON record of these scenes (``report["data"]`` of a calibration fit)."""
        return {"dataset": "PhotoStereoDataset", "num_scenes": self.num_scenes, "seed": self.seed,
                "size": list(self.size), "max_disparity": float(self.max_disparity), "split": self.split}

    def to_json(self) -> dict[str, Any]:
        """The set as JSON data that :func:`scenes_from_json` reads back (``kind`` ``"photo"``)."""
        return {"kind": "photo", "num_scenes": self.num_scenes, "seed": self.seed, "size": list(self.size),
                "max_disparity": float(self.max_disparity), "split": self.split}


#: Either kind of scene set.
Scenes = SyntheticScenes | PhotoScenes


def scenes_from_json(data: Mapping[str, Any]) -> Scenes:
    """The scene set that ``to_json`` wrote.

    Raises:
        ValueError: ``data`` is not such a record (unknown kind, missing or extra entries, wrong types).

    Example:
        >>> scenes_from_json({"kind": "photo", "num_scenes": 2, "seed": 1, "size": [8, 8], "max_disparity": 4})
        PhotoScenes(num_scenes=2, seed=1, size=(8, 8), max_disparity=4.0, split='train')
        >>> scenes_from_json({"kind": "drawn"})
        Traceback (most recent call last):
        ...
        ValueError: a scene set is {"kind": "synthetic" or "photo", ...}, got kind 'drawn'
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"a scene set is a JSON object, got {type(data).__name__}")
    kind = data.get("kind")
    expected = {"synthetic": {"kind", "num_scenes", "seed", "size", "disparity"},
                "photo": {"kind", "num_scenes", "seed", "size", "max_disparity", "split"}}.get(kind)
    if expected is None:
        raise ValueError(f'a scene set is {{"kind": "synthetic" or "photo", ...}}, got kind {kind!r}')
    required = expected - {"split"}
    if not required <= set(data) <= expected:
        raise ValueError(f"a {kind} scene set has the entries {sorted(expected)}, got {sorted(data)}")
    try:
        count, seed = _whole(data["num_scenes"]), _whole(data["seed"])
        height, width = (_whole(side) for side in data["size"])
        if kind == "synthetic":
            low, high = (float(value) for value in data["disparity"])
            return SyntheticScenes(count, seed, (height, width), (low, high))
        return PhotoScenes(count, seed, (height, width), float(data["max_disparity"]), str(data.get("split", "train")))
    except (TypeError, ValueError) as err:
        raise ValueError(f"a {kind} scene set with entries of the wrong type or shape: {err}") from None


def _whole(value: Any) -> int:
    """``value`` as an int, refusing bools and fractions."""
    if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
        raise TypeError(f"expected a whole number, got {value!r}")
    return int(value)
