"""Input contracts: what a model expects of its images and of its training, declared once, read through
one reader.

A model's *input contract* (:class:`InputContract`, the card of timm's ``PretrainedCfg`` and of
torchvision's ``Weights.transforms``/``meta``) says how its images are normalised, the disparity range
its weights were trained for, the pixels the evaluation scores, its minimum input size and memory per
pixel, the ground truth its forward takes in training and evaluation (keyword → batch field), its
training augmentation (a name of :mod:`evidential_fusion.data.transforms`' registry and its crop), and
the scenes its post-hoc calibration is fitted on. It is a frozen value that prints and round-trips
through JSON (:meth:`InputContract.to_json`), so a model file, a training checkpoint and ``models
--json`` carry it.

Where it comes from, each field from the first source that declares it (:func:`resolve_contract`):

1. the weight set's card (:class:`~evidential_fusion.zoo.WeightSet`'s ``contract``);
2. the model entry's (``register_model(..., contract=...)``);
3. what the model carries already (``model_contract``, set by :func:`~evidential_fusion.zoo.create_model`
   and by loading a model file or a training checkpoint);
4. what the module or its class declares itself (``input_contract``: a ``register_backbone`` network
   or an outside ``module:function`` builder's model may say it), then the architecture facts it
   states as attributes (``min_input_size``, ``inference_bytes_per_pixel``);
5. the model-agnostic defaults below (:data:`DEFAULT_CONTRACT`).

``create_model`` attaches the resolved contract as ``model.model_contract`` (as timm sets
``model.pretrained_cfg``); the tool and the engine read it, and every other attribute a composition or
a branch may declare (:class:`ModelDeclarations`), only through :func:`contract_of` and the small
accessors of this module.

Example:
    >>> import numpy as np
    >>> from torch import nn
    >>> class Raw(nn.Conv2d):  # a network that wants 0-1 RGB: mean 0, standard deviation 1
    ...     input_contract = InputContract(mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))
    >>> contract = contract_of(Raw(3, 1, 1))
    >>> image = np.full((1, 2, 2, 3), 255, np.uint8)
    >>> round(float(contract.preprocess(image).max()), 6), contract_of(nn.Identity()).mean
    (1.0, (0.485, 0.456, 0.406))
"""

from __future__ import annotations

import enum
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Protocol

from .scenes import PhotoScenes, Scenes, SyntheticScenes, scenes_from_json

if TYPE_CHECKING:
    import numpy as np
    from torch import Tensor, nn

    from .data.transforms import Transform

__all__ = [
    "DEFAULT_AUGMENTATION",
    "DEFAULT_CALIBRATION_SCENES",
    "DEFAULT_CONTRACT",
    "DEFAULT_MAX_DISPARITY",
    "DEFAULT_MEAN",
    "DEFAULT_STD",
    "EVALUATION_MAX_DISPARITY",
    "FROM_CONTRACT",
    "GROUND_TRUTH_FIELDS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "SGBM_MAX_DISPARITY",
    "ContractDefault",
    "InputContract",
    "ModelDeclarations",
    "TrainingAugmentation",
    "branch_names",
    "calibration_of",
    "contract_of",
    "ground_truth_inputs",
    "inference_bytes_per_pixel",
    "merge_contracts",
    "min_input_size",
    "model_branch",
    "model_config",
    "model_name",
    "model_tag",
    "objective_presets",
    "output_labels",
    "partial_fusions",
    "resolve_contract",
    "training_objective",
    "training_recipe",
]

# ----------------------------------------------------------------------------- the model-agnostic defaults
#: Normalisation of a model that declares none: ImageNet's channel means and standard deviations on
#: 0–1 RGB. Model-agnostic because it is the statistic of the ImageNet-pretrained feature extractors
#: that most stereo networks start from and keep (the published cost-volume and transformer networks
#: and their official evaluation code all normalise so), not a choice of any one network here.
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
DEFAULT_MEAN, DEFAULT_STD = IMAGENET_MEAN, IMAGENET_STD

#: Pixels scored by evaluation and calibration: ``0 < d < EVALUATION_MAX_DISPARITY``. The
#: "disparity < 192" convention of the Scene Flow evaluation protocol that the stereo literature
#: reports against; a property of the benchmark, not of a model (a card may narrow it).
EVALUATION_MAX_DISPARITY = 192.0

#: The disparity range, in pixels at the network input, assumed for weights whose card states none:
#: the range the common stereo networks are trained for, the same bound as the evaluation protocol.
#: Only the demo's choice of scale reads it (a model trained for this range runs the pair at full size).
DEFAULT_MAX_DISPARITY = EVALUATION_MAX_DISPARITY

#: OpenCV SGBM's search range at full resolution, where it is scored beside a model (the demo and
#: ``evaluate --sgbm`` scale it with the images): the evaluation protocol's range, as a classical
#: matcher has no trained range of its own.
SGBM_MAX_DISPARITY = 192.0

#: The scenes a calibration is fitted on when the card names none: 64 held-out synthetic scenes of
#: seed 2104 (a seed no model of the zoo was trained on) at 250×370 (the demo's Motorcycle pair at half
#: size, the size the uncertainty is shown at) with disparities of 1–44 px (the flat-layer generator's
#: training range). Model-agnostic: the project's held-out calibration protocol, generated offline.
DEFAULT_CALIBRATION_SCENES = SyntheticScenes(num_scenes=64, seed=2104, size=(250, 370), disparity=(1.0, 44.0))

#: The batch fields (names of :class:`~evidential_fusion.data.sample.StereoSample` fields, the keys of
#: :func:`~evidential_fusion.data.sample.collate_stereo`'s batches) ground truth can come from.
GROUND_TRUTH_FIELDS = ("disparity", "valid", "occlusion", "disparity_right", "valid_right", "occlusion_right")


class ContractDefault(enum.Enum):
    """The marker of an argument whose default is the model's input contract (see :data:`FROM_CONTRACT`)."""

    FROM_CONTRACT = "the model's input contract"


#: An argument default meaning "what the model's input contract says" (e.g. the calibration's pixel bound).
FROM_CONTRACT = ContractDefault.FROM_CONTRACT


# ----------------------------------------------------------------------------- the contract
@dataclass(frozen=True)
class TrainingAugmentation:
    """A training augmentation, declared: a recipe of :data:`evidential_fusion.data.transforms.AUGMENTATIONS`
    by ``name`` and its random ``crop`` (H, W) in px (``None``: the full frame).

    Example:
        >>> augmentation = TrainingAugmentation("flip_shift_colour", crop=(64, 96))
        >>> TrainingAugmentation.from_json(augmentation.to_json()) == augmentation
        True
        >>> type(augmentation.build()).__name__
        'Compose'
    """

    name: str
    crop: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"an augmentation is named by a non-empty string, got {self.name!r}")
        if self.crop is not None:
            object.__setattr__(self, "crop", _size(self.crop, "the augmentation's crop"))

    def build(self) -> Transform:
        """The ``transform(sample, rng) -> sample`` this names (see :mod:`evidential_fusion.data.transforms`)."""
        from .data.transforms import training_augmentation

        return training_augmentation(self.name, self.crop)

    def to_json(self) -> dict[str, Any]:
        """``{"name": ..., "crop": [H, W] or null}``."""
        return {"name": self.name, "crop": None if self.crop is None else list(self.crop)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrainingAugmentation:
        """The augmentation :meth:`to_json` wrote (``ValueError`` for anything else)."""
        if not isinstance(data, Mapping) or set(data) - {"name", "crop"} or "name" not in data:
            raise ValueError(f'an augmentation is {{"name": ..., "crop": [H, W] or null}}, got {data!r}')
        return cls(data["name"], None if data.get("crop") is None else tuple(data["crop"]))


@dataclass(frozen=True)
class InputContract:
    """What a model expects of its input and of its training. Every field may be left ``None``
    ("not declared here"): :func:`resolve_contract` takes each field from the first source that
    declares it, so a resolved contract (:func:`contract_of`) has them all but the optional memory.

    Attributes:
        mean, std: the normalisation, per RGB channel on 0–1 values: the network input is
            ``(v/255 − mean)/std`` of the uint8 image ``v`` (computed bit-exactly as the official
            evaluation code of Lou et al. 2023 does:
            :func:`~evidential_fusion.data.normalize.normalize_images`).
        max_disparity: the disparity range the weights were trained for, px at the network input
            (the demo picks its scale so that the pair fits it).
        evaluation_max_disparity: evaluation and calibration score pixels with ``0 < d <`` this.
        min_input_size: the smallest (H, W) the network runs on (smaller inputs are padded).
        inference_bytes_per_pixel: peak inference memory per input pixel in bytes (optional; the
            memory check sums a composition's branches where it declares none).
        ground_truth_inputs: ``{keyword the forward accepts: batch field}`` (fields of
            :data:`GROUND_TRUTH_FIELDS`), the ground truth passed to the model in training and, when
            asked, in evaluation; ``{}``: none.
        augmentation: the training augmentation (:class:`TrainingAugmentation`).
        calibration_scenes: the scenes its post-hoc calibration is fitted on
            (:class:`~evidential_fusion.scenes.SyntheticScenes` or :class:`~evidential_fusion.scenes.PhotoScenes`).

    Example:
        >>> contract = InputContract(max_disparity=64, ground_truth_inputs={"truth": "disparity"})
        >>> InputContract.from_json(json.loads(json.dumps(contract.to_json()))) == contract
        True
        >>> contract.max_disparity, contract.mean
        (64.0, None)
    """

    mean: tuple[float, float, float] | None = None
    std: tuple[float, float, float] | None = None
    max_disparity: float | None = None
    evaluation_max_disparity: float | None = None
    min_input_size: tuple[int, int] | None = None
    inference_bytes_per_pixel: int | None = None
    ground_truth_inputs: Mapping[str, str] | None = None
    augmentation: TrainingAugmentation | None = None
    calibration_scenes: Scenes | None = None

    def __post_init__(self) -> None:
        for name in ("mean", "std"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _channels(value, name, positive=name == "std"))
        for name in ("max_disparity", "evaluation_max_disparity"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _positive(value, name))
        if self.min_input_size is not None:
            object.__setattr__(self, "min_input_size", _size(self.min_input_size, "min_input_size"))
        if self.inference_bytes_per_pixel is not None:
            object.__setattr__(self, "inference_bytes_per_pixel",
                               int(_positive(self.inference_bytes_per_pixel, "inference_bytes_per_pixel")))
        if self.ground_truth_inputs is not None:
            object.__setattr__(self, "ground_truth_inputs", _ground_truth(self.ground_truth_inputs))
        if self.augmentation is not None and not isinstance(self.augmentation, TrainingAugmentation):
            raise TypeError(f"augmentation must be a TrainingAugmentation, got {type(self.augmentation).__name__}")
        if self.calibration_scenes is not None and not isinstance(self.calibration_scenes,
                                                                  SyntheticScenes | PhotoScenes):
            raise TypeError("calibration_scenes must be SyntheticScenes or PhotoScenes, got "
                            f"{type(self.calibration_scenes).__name__}")

    def __hash__(self) -> int:  # the mapping field is a dict: hash the JSON form
        return hash(json.dumps(self.to_json(), sort_keys=True))

    def preprocess(self, images: np.ndarray | Tensor) -> Tensor:
        """(B, H, W, 3) (or (H, W, 3)) uint8 RGB → the (B, 3, H, W) float32 network input, normalised
        with :attr:`mean` and :attr:`std` (of :data:`DEFAULT_CONTRACT` where they are undeclared).

        Example:
            >>> import numpy as np
            >>> batch = DEFAULT_CONTRACT.preprocess(np.zeros((2, 4, 5, 3), np.uint8))
            >>> batch.shape, batch.dtype, round(float(batch[0, 0, 0, 0]), 4)
            (torch.Size([2, 3, 4, 5]), torch.float32, -2.1179)
        """
        import numpy as np

        from .data.normalize import normalize_images

        array = np.ascontiguousarray(images) if isinstance(images, np.ndarray) else images
        return normalize_images(array, self.mean or DEFAULT_MEAN, self.std or DEFAULT_STD)

    def to_json(self) -> dict[str, Any]:
        """Every field as JSON data (``null``: undeclared), as a model card, a model file and ``models
        --json`` write it."""
        return {
            "mean": None if self.mean is None else list(self.mean),
            "std": None if self.std is None else list(self.std),
            "max_disparity": self.max_disparity,
            "evaluation_max_disparity": self.evaluation_max_disparity,
            "min_input_size": None if self.min_input_size is None else list(self.min_input_size),
            "inference_bytes_per_pixel": self.inference_bytes_per_pixel,
            "ground_truth_inputs": None if self.ground_truth_inputs is None else dict(self.ground_truth_inputs),
            "augmentation": None if self.augmentation is None else self.augmentation.to_json(),
            "calibration_scenes": None if self.calibration_scenes is None else self.calibration_scenes.to_json(),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> InputContract:
        """The contract :meth:`to_json` wrote.

        Raises:
            ValueError: ``data`` is not such a record (unknown entries, values of the wrong kind).
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"an input contract is a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(str(key) for key in data if key not in known)
        if unknown:
            raise ValueError(f"an input contract has no entries {', '.join(unknown)}; its entries are {sorted(known)}")
        values = dict(data)
        try:
            if values.get("augmentation") is not None:
                values["augmentation"] = TrainingAugmentation.from_json(values["augmentation"])
            if values.get("calibration_scenes") is not None:
                values["calibration_scenes"] = scenes_from_json(values["calibration_scenes"])
            for name in ("mean", "std", "min_input_size"):
                if values.get(name) is not None:
                    values[name] = tuple(values[name])
            return cls(**values)
        except TypeError as err:
            raise ValueError(f"an input contract with a value of the wrong kind: {err}") from None


def _channels(value: Any, name: str, positive: bool) -> tuple[float, float, float]:
    """Three finite floats (positive ones for a standard deviation)."""
    try:
        channels = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} is three numbers, one per RGB channel, got {value!r}") from None
    if len(channels) != 3 or any(v != v or v in (float("inf"), float("-inf")) for v in channels):
        raise ValueError(f"{name} is three finite numbers, one per RGB channel, got {value!r}")
    if positive and min(channels) <= 0:
        raise ValueError(f"{name} must be > 0 in every channel, got {value!r}")
    return channels[0], channels[1], channels[2]


def _positive(value: Any, name: str) -> float:
    """A finite number > 0 (bools refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < float("inf"):
        raise ValueError(f"{name} must be a number > 0, got {value!r}")
    return float(value)


def _size(value: Any, name: str) -> tuple[int, int]:
    """(H, W) of whole numbers >= 1."""
    try:
        height, width = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} is (H, W), got {value!r}") from None
    if any(isinstance(v, bool) or not isinstance(v, int | float) or int(v) != v or v < 1 for v in (height, width)):
        raise ValueError(f"{name} is (H, W) of whole numbers >= 1, got {value!r}")
    return int(height), int(width)


def _ground_truth(value: Any) -> dict[str, str]:
    """``{keyword: batch field}`` checked: identifiers onto :data:`GROUND_TRUTH_FIELDS`."""
    if not isinstance(value, Mapping):
        raise ValueError("ground_truth_inputs maps the keyword the forward accepts to a batch field, e.g. "
                         f'{{"truth": "disparity"}}; got {type(value).__name__}')
    mapping = dict(value)
    for keyword, name in mapping.items():
        if not (isinstance(keyword, str) and keyword.isidentifier()):
            raise ValueError(f"ground_truth_inputs: {keyword!r} is not a keyword name")
        if name not in GROUND_TRUTH_FIELDS:
            raise ValueError(f"ground_truth_inputs: {keyword!r} maps to {name!r}, not a batch field (one of "
                             f"{', '.join(GROUND_TRUTH_FIELDS)})")
    return mapping


#: The training augmentation of a model that declares none: the photometric and geometric recipe of
#: :func:`~evidential_fusion.data.transforms.flip_shift_colour_augmentation` without a crop (a crop
#: is a model's or a user's choice of training size, so none is assumed).
DEFAULT_AUGMENTATION = TrainingAugmentation("flip_shift_colour", crop=None)

#: Every field's model-agnostic default, the last source of :func:`resolve_contract`. No ground truth
#: goes into a model that declares none (``{}``), and no memory per pixel is assumed.
DEFAULT_CONTRACT = InputContract(
    mean=DEFAULT_MEAN,
    std=DEFAULT_STD,
    max_disparity=DEFAULT_MAX_DISPARITY,
    evaluation_max_disparity=EVALUATION_MAX_DISPARITY,
    min_input_size=(1, 1),
    inference_bytes_per_pixel=None,
    ground_truth_inputs={},
    augmentation=DEFAULT_AUGMENTATION,
    calibration_scenes=DEFAULT_CALIBRATION_SCENES,
)


def merge_contracts(*declared: InputContract | None) -> InputContract:
    """One contract taking each field from the first of ``declared`` that sets it (``None`` entries skipped).

    Example:
        >>> first, later = InputContract(max_disparity=64), InputContract(max_disparity=9, mean=(0, 0, 1))
        >>> card = merge_contracts(first, None, later)
        >>> card.max_disparity, card.mean
        (64.0, (0.0, 0.0, 1.0))
    """
    values: dict[str, Any] = {}
    for spec in fields(InputContract):
        for contract in declared:
            if contract is not None and getattr(contract, spec.name) is not None:
                values[spec.name] = getattr(contract, spec.name)
                break
    return InputContract(**values)


# ----------------------------------------------------------------------------- what a model may declare
class ModelDeclarations(Protocol):
    """Every attribute a composition or a branch MAY declare, and what it means. None is required (a
    bare ``nn.Module`` whose forward returns a ``BranchOutput`` is a branch); the tool and the engine
    read them only through :func:`contract_of` and the accessors below, each with its default. (Not
    runtime-checkable on purpose: ``isinstance`` would demand all of them.)

    Attributes:
        input_contract: what the module or its class states of its input (:class:`InputContract`, any
            fields), below the zoo's cards (see :func:`resolve_contract`).
        model_contract: the resolved contract, set by :func:`~evidential_fusion.zoo.create_model` and by
            loading a model file or a training checkpoint (not declared by hand).
        min_input_size: the smallest (H, W) the network runs on (an architecture fact; a composition's
            is the largest of its branches').
        inference_bytes_per_pixel: peak inference bytes per input pixel (``benchmarks/memory_per_pixel.py``).
        output_labels: display names of outputs, ``{branch or "fused": label}``.
        branch_names: a composition's branches, in ⊕ order.
        partial_fusions: ``{output: (branch names, label)}``: fusions of some branches worth scoring.
        training_objective: ``training_objective(preset=None)`` → ``objective(output, batch)``, the
            loss the trainer uses (batches keyed by :data:`GROUND_TRUTH_FIELDS`).
        objective_presets: the presets ``training_objective`` accepts (``--loss``).
        training_recipe: the registered training recipe it trains with by default (``--recipe``).
        calibration: its post-hoc :class:`~evidential_fusion.calibration.OutputCalibration`, or ``None``.
        model_name, model_tag, model_config: the zoo name (or ``module:function``), the weight tag and
            the keyword configuration that rebuild it (set by ``create_model``).
        model_branch: the branch name when it is the one-branch fusion of a single network.
    """

    input_contract: InputContract
    model_contract: InputContract
    min_input_size: tuple[int, int]
    inference_bytes_per_pixel: int
    output_labels: Mapping[str, str]
    branch_names: tuple[str, ...]
    partial_fusions: Mapping[str, tuple[tuple[str, ...], str]]
    objective_presets: tuple[str, ...]
    training_recipe: str | None
    calibration: Any
    model_name: str | None
    model_tag: str | None
    model_config: Mapping[str, Any]
    model_branch: str | None

    def training_objective(self, preset: str | None = None) -> Callable[[Any, Mapping[str, Any]], Any]: ...


# ----------------------------------------------------------------------------- the reader
def _declared(model: nn.Module, attribute: str) -> InputContract | None:
    """The contract ``model`` carries under ``attribute`` (checked), or None."""
    value = getattr(model, attribute, None)
    if value is None or isinstance(value, InputContract):
        return value
    raise TypeError(f"{type(model).__name__}.{attribute} must be an InputContract (evidential_fusion.contract), got "
                    f"{type(value).__name__}")


def _architecture(model: nn.Module) -> InputContract:
    """The facts a module states as plain attributes: its minimum input size and memory per pixel."""
    size = getattr(model, "min_input_size", None)
    memory = getattr(model, "inference_bytes_per_pixel", None)
    return InputContract(min_input_size=None if size is None else tuple(size),
                         inference_bytes_per_pixel=None if memory is None else int(memory))


def resolve_contract(model: nn.Module, *cards: InputContract | None) -> InputContract:
    """The contract of ``model``: each field from the first of ``cards`` (in order: the weight set's,
    the model entry's) that declares it, then from what the model carries (``model_contract``), what it
    declares (``input_contract``), its architecture attributes, and :data:`DEFAULT_CONTRACT`.

    Example:
        >>> from torch import nn
        >>> class Net(nn.Identity):
        ...     input_contract = InputContract(max_disparity=64, min_input_size=(8, 8))
        >>> card = resolve_contract(Net(), InputContract(max_disparity=32), InputContract(max_disparity=96))
        >>> card.max_disparity, card.min_input_size, card.evaluation_max_disparity == EVALUATION_MAX_DISPARITY
        (32.0, (8, 8), True)
    """
    return merge_contracts(*cards, _declared(model, "model_contract"), _declared(model, "input_contract"),
                           _architecture(model), DEFAULT_CONTRACT)


def contract_of(model: nn.Module) -> InputContract:
    """The resolved contract of ``model`` (:func:`resolve_contract` with no card above the model's own):
    what the tool and the engine read. Never ``None``: a model that declares nothing gets the defaults.

    Example:
        >>> from torch import nn
        >>> contract_of(nn.Identity()).ground_truth_inputs, contract_of(nn.Identity()).augmentation.name
        ({}, 'flip_shift_colour')
    """
    return resolve_contract(model)


def min_input_size(model: nn.Module) -> tuple[int, int]:
    """The smallest (H, W) ``model`` runs on (its contract's; (1, 1) when nothing says).

    Example:
        >>> from torch import nn
        >>> layer = nn.Identity()
        >>> layer.min_input_size = (16, 24)
        >>> min_input_size(layer), min_input_size(nn.Identity())
        ((16, 24), (1, 1))
    """
    size = contract_of(model).min_input_size
    return (1, 1) if size is None else size


def inference_bytes_per_pixel(model: nn.Module) -> int | None:
    """The inference memory per input pixel ``model`` states (None: it states none).

    Example:
        >>> from torch import nn
        >>> layer = nn.Identity()
        >>> layer.inference_bytes_per_pixel = 4400
        >>> inference_bytes_per_pixel(layer), inference_bytes_per_pixel(nn.Identity())
        (4400, None)
    """
    return contract_of(model).inference_bytes_per_pixel


def ground_truth_inputs(model: nn.Module) -> dict[str, str]:
    """``{keyword: batch field}`` of the ground truth ``model``'s forward takes (``{}``: none).

    Example:
        >>> from torch import nn
        >>> class Net(nn.Identity):
        ...     input_contract = InputContract(ground_truth_inputs={"truth": "disparity"})
        >>> ground_truth_inputs(Net()), ground_truth_inputs(nn.Identity())
        ({'truth': 'disparity'}, {})
    """
    return dict(contract_of(model).ground_truth_inputs or {})


def output_labels(model: nn.Module) -> dict[str, str]:
    """The display names ``model`` declares for its outputs (``{}``: none).

    Example:
        >>> from torch import nn
        >>> layer = nn.Identity()
        >>> layer.output_labels = {"fused": "fused (mine)"}
        >>> output_labels(layer), output_labels(nn.Identity())
        ({'fused': 'fused (mine)'}, {})
    """
    return dict(getattr(model, "output_labels", None) or {})


def branch_names(model: nn.Module) -> tuple[str, ...]:
    """A composition's branches in ⊕ order (``()`` for a model that has none).

    Example:
        >>> from torch import nn
        >>> branch_names(nn.Identity())
        ()
    """
    return tuple(getattr(model, "branch_names", None) or ())


def partial_fusions(model: nn.Module) -> dict[str, tuple[tuple[str, ...], str]]:
    """``{output: (branch names, label)}`` of the partial fusions ``model`` declares (``{}``: none).

    Example:
        >>> from torch import nn
        >>> layer = nn.Identity()
        >>> layer.partial_fusions = {"learnt": (("a", "b"), "fused (a ⊕ b)")}
        >>> partial_fusions(layer)
        {'learnt': (('a', 'b'), 'fused (a ⊕ b)')}
    """
    declared = getattr(model, "partial_fusions", None) or {}
    return {name: (tuple(parts), str(label)) for name, (parts, label) in dict(declared).items()}


def training_objective(model: nn.Module) -> Callable[..., Any] | None:
    """``model.training_objective`` (called as ``training_objective(preset=None)``), or None when it
    declares none.

    Example:
        >>> from torch import nn
        >>> training_objective(nn.Identity()) is None
        True
    """
    declared = getattr(model, "training_objective", None)
    return declared if callable(declared) else None


def objective_presets(model: nn.Module) -> tuple[str, ...]:
    """The loss presets ``model`` declares (``()``: none).

    Example:
        >>> from torch import nn
        >>> objective_presets(nn.Identity())
        ()
    """
    return tuple(getattr(model, "objective_presets", None) or ())


def training_recipe(model: nn.Module) -> str | None:
    """The training recipe ``model`` declares (None: none).

    Example:
        >>> from torch import nn
        >>> training_recipe(nn.Identity()) is None
        True
    """
    return getattr(model, "training_recipe", None)


def calibration_of(model: nn.Module) -> Any:
    """The post-hoc calibration ``model`` carries (None: none).

    Example:
        >>> from torch import nn
        >>> calibration_of(nn.Identity()) is None
        True
    """
    return getattr(model, "calibration", None)


def model_name(model: nn.Module) -> str | None:
    """The zoo name (or ``module:function``) that rebuilds ``model`` (None: it has none).

    Example:
        >>> from torch import nn
        >>> layer = nn.Identity()
        >>> layer.model_name = "my_pkg:build"
        >>> model_name(layer), model_name(nn.Identity())
        ('my_pkg:build', None)
    """
    return getattr(model, "model_name", None)


def model_tag(model: nn.Module) -> str | None:
    """The weight tag ``model`` was created with (None: none).

    Example:
        >>> from torch import nn
        >>> model_tag(nn.Identity()) is None
        True
    """
    return getattr(model, "model_tag", None)


def model_config(model: nn.Module) -> dict[str, Any]:
    """The keyword configuration that rebuilds ``model`` (``{}``: none recorded).

    Example:
        >>> from torch import nn
        >>> model_config(nn.Identity())
        {}
    """
    return dict(getattr(model, "model_config", None) or {})


def model_branch(model: nn.Module) -> str | None:
    """The branch name when ``model`` is the one-branch fusion of a single network (None otherwise).

    Example:
        >>> from torch import nn
        >>> model_branch(nn.Identity()) is None
        True
    """
    return getattr(model, "model_branch", None)
