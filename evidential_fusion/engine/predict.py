"""Plain inference on stereo pairs: any evidential model, any image size, files written atomically.

    from evidential_fusion.engine.predict import predict_files
    report = predict_files(model, "left.png", "right.png", "out/")        # or two folders, or two globs

Inputs. ``left``/``right`` are two image files, two folders (pairs are the files with the same name in
both; other names are an error) or two glob patterns (pairs in sorted order; the counts must agree).
**Every** input is checked before anything is written: first from the image headers alone (each file
exists and is an image, both images of a pair have one size and one colour mode, the output folder is
or can be made a writable folder, no output name is taken by a folder) and, once the estimated memory
of the largest batch is known to fit, by decoding every image once. All problems are reported
together, one line each, in a :class:`PredictionInputError`.

Outputs, for a pair named ``NAME`` (the left file's stem), in the output folder:

==============================  ====================================================================
``NAME_disp.pfm``               fused disparity δ, float32 PFM; filtered pixels are NaN
``NAME_disp.png``               the same as a KITTI 16-bit PNG (value = round(256·d), 0 = invalid)
``NAME_disp_color.png``         colour picture of the disparity, 0 to ``max_disparity`` px (filtered pixels black)
``NAME_aleatoric.pfm``/``.npy`` aleatoric uncertainty β/(α−1), px², float32 (H, W), unfiltered
``NAME_epistemic.pfm``/``.npy`` epistemic uncertainty β/(γ(α−1)), px², float32 (H, W), unfiltered
``NAME_aleatoric_color.png``    colour pictures of the two uncertainties as standard deviations (px),
``NAME_epistemic_color.png``    each from 0 to its 99th percentile rounded up (values above clipped)
``NAME_legend.json``            what every file above holds: quantity, unit, encoding, invalid marker,
                                for each colour picture its colour map and range in px, and the size
                                of the maps, the input's and the scale (``size``)
==============================  ====================================================================

Output size (``output_size``): ``"input"`` (default) writes every map at the input images' size, resized
back from the size the model ran at (``scale``); ``"processed"`` writes them at the size the model ran at,
disparities and bounds in pixels of that size and variances in its px² (the legend's ``size`` gives the
factors back to the input's pixels), so that a huge pair run at a small scale needs no input-size maps.

Confidence filtering (``max_uncertainty``): pixels whose chosen uncertainty (``aleatoric``,
``epistemic`` or ``variance`` = their sum, all px²) is above the threshold are marked invalid in the
disparity outputs. A pair's files are first written to temporary files in the output folder and only
then renamed into place together, so an interruption never leaves a partial file.

Batches: pairs of the same size are stacked into batches of up to ``batch_size``. Images smaller than
the model's ``min_input_size`` are padded (edge replication, right/bottom) and the outputs cropped back.
"""

from __future__ import annotations

import errno
import glob
import io
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from evidential_fusion.calibration import FUSED as FUSED_OUTPUT
from evidential_fusion.calibration import interval_maps
from evidential_fusion.checkpoint import remove_stale_temporaries
from evidential_fusion.compose import check_finite
from evidential_fusion.data.errors import DataFormatError
from evidential_fusion.data.image_io import image_header, read_rgb, reduction_for
from evidential_fusion.data.kitti_png import KITTI_DISPARITY_SCALE, encode_kitti_disparity
from evidential_fusion.data.normalize import normalize_images
from evidential_fusion.data.pfm import encode_pfm
from evidential_fusion.validation import pad_spatial
from evidential_fusion.viz import ColourScale, disparity_scale, standard_deviation, uncertainty_scale

from .memory import check_inference_memory
from .progress import ProgressDisplay

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
UNCERTAINTY_KINDS = ("aleatoric", "epistemic", "variance")
OUTPUT_SIZES = ("input", "processed")  # maps at the input images' size, or at the size the model ran at
PROCESSED_OUTPUT_OPTION = "--output-size processed"  # what the memory guard suggests where only it fits
_GLOB_CHARACTERS = set("*?[")
_MAX_KITTI_DISPARITY = np.iinfo(np.uint16).max / KITTI_DISPARITY_SCALE

ImagePreprocess = Callable[[np.ndarray], Tensor]
Log = Callable[[str], None]


class PredictionInputError(ValueError):
    """Unusable prediction inputs; ``problems`` holds one self-contained line per bad input."""

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


# ----------------------------------------------------------------------------- preprocessing
def imagenet_preprocess(images: np.ndarray) -> Tensor:
    """(B, H, W, 3) uint8 RGB → (B, 3, H, W) float32 with the official ImageNet normalisation
    (:func:`evidential_fusion.data.normalize.normalize_images`, as ``StereoSample.to_tensors``)."""
    return normalize_images(np.ascontiguousarray(images))


def resolve_device(spec: str | torch.device | None) -> torch.device:
    """``"auto"``/None → CUDA when available, else CPU; otherwise the named device, checked to exist.

    Raises:
        ValueError: an unknown device string, or CUDA/MPS asked for where it is not available.
    """
    if spec is None or str(spec) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"unknown device {str(spec)!r}; use cpu, cuda, cuda:N or auto") from err
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {str(spec)!r} asked for, but CUDA is not available here; use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            count = torch.cuda.device_count()
            raise ValueError(f"device {str(spec)!r} does not exist: this machine has {count} GPU(s)")
    if device.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise ValueError(f"device {str(spec)!r} asked for, but MPS is not available here")
    return device


# ----------------------------------------------------------------------------- finding pairs
@dataclass(frozen=True)
class StereoPairFiles:
    """One stereo pair on disk; ``name`` prefixes its output files."""

    name: str
    left: Path
    right: Path


def _is_pattern(text: str) -> bool:
    return any(c in _GLOB_CHARACTERS for c in text)


def _image_files(folder: Path) -> dict[str, Path]:
    return {p.name: p for p in sorted(folder.iterdir()) if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS}


def find_pairs(left: str | os.PathLike, right: str | os.PathLike) -> list[StereoPairFiles]:
    """The stereo pairs that ``left``/``right`` name: two files, two folders or two glob patterns.

    Raises:
        PredictionInputError: nothing matches, the two sides disagree (kinds, counts, names), a file
            is missing, or two pairs would write to the same output names.
    """
    pairs, problems = match_pairs(left, right)
    if problems:
        raise PredictionInputError(problems)
    return pairs


def match_pairs(left: str | os.PathLike, right: str | os.PathLike) -> tuple[list[StereoPairFiles], list[str]]:
    """The pairs that can be formed and one line per problem (see :func:`find_pairs`); folder files
    without a partner are problems, the other pairs are still returned so that they can be checked."""
    left_text, right_text = str(left), str(right)
    problems: list[str] = []
    pairs: list[StereoPairFiles] = []
    if _is_pattern(left_text) or _is_pattern(right_text):
        lefts = sorted(Path(p) for p in glob.glob(left_text) if Path(p).is_file())
        rights = sorted(Path(p) for p in glob.glob(right_text) if Path(p).is_file())
        for side, pattern, found in (("left", left_text, lefts), ("right", right_text, rights)):
            if not found:
                problems.append(f"{side} pattern {pattern!r} matches no file")
        if lefts and rights and len(lefts) != len(rights):
            problems.append(f"left pattern matches {len(lefts)} files but right pattern matches {len(rights)}; "
                            "pairs are formed in sorted order, so the counts must agree")
        if not problems:
            pairs = [StereoPairFiles(lp.stem, lp, rp) for lp, rp in zip(lefts, rights)]
    else:
        left_path, right_path = Path(left_text), Path(right_text)
        if left_path.is_dir() != right_path.is_dir() and left_path.exists() and right_path.exists():
            problems.append(f"left {left_text!r} and right {right_text!r} must both be files or both be folders")
        elif left_path.is_dir() and right_path.is_dir():
            lefts, rights = _image_files(left_path), _image_files(right_path)
            if not lefts:
                problems.append(f"left folder {left_text!r} holds no image file ({', '.join(IMAGE_EXTENSIONS)})")
            problems += [f"left image {lefts[n]} has no right image of the same name in {right_text!r}"
                         for n in lefts if n not in rights]
            problems += [f"right image {rights[n]} has no left image of the same name in {left_text!r}"
                         for n in rights if n not in lefts]
            pairs = [StereoPairFiles(Path(n).stem, lefts[n], rights[n]) for n in lefts if n in rights]
        else:
            for side, path in (("left", left_path), ("right", right_path)):
                if not path.exists():
                    problems.append(missing_input_problem(side, path))
            if not problems:
                pairs = [StereoPairFiles(left_path.stem, left_path, right_path)]
    seen: dict[str, StereoPairFiles] = {}
    for pair in pairs:
        if pair.name in seen:
            problems.append(f"pairs {seen[pair.name].left} and {pair.left} would both write outputs named "
                            f"{pair.name!r}; give the left images distinct names")
        seen.setdefault(pair.name, pair)
    return pairs, problems


def missing_input_problem(side: str, path: Path) -> str:
    """The line for an input image that does not resolve to a file: not found, or a symbolic-link loop.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as root:
        ...     loop = Path(root, "loop.png")
        ...     loop.symlink_to(loop.name)
        ...     "symbolic-link loop" in missing_input_problem("left", loop)
        True
    """
    try:
        os.stat(path)
    except OSError as err:
        if err.errno == errno.ELOOP:
            return (f"{side} image {path} is a symbolic-link loop (its links lead back to themselves); "
                    "point the link at an image file")
    return f"{side} image not found: {path}"


# ----------------------------------------------------------------------------- validation
def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split())


def check_pairs(pairs: Sequence[StereoPairFiles]) -> dict[str, tuple[int, int]]:
    """Read every image's header (no pixel decoding) and check that the two images of each pair have
    one size and one colour mode.

    Returns:
        name → (H, W) of each pair.

    Raises:
        PredictionInputError: one line per unreadable image and per mismatched pair.
    """
    problems: list[str] = []
    sizes: dict[str, tuple[int, int]] = {}
    for pair in pairs:
        headers = []
        for path in (pair.left, pair.right):
            try:
                headers.append(image_header(path))
            except (OSError, DataFormatError) as err:
                problems.append(_one_line(err))
        if len(headers) == 2:
            (lh, lw, left_colour), (rh, rw, right_colour) = headers
            if (lh, lw) != (rh, rw):
                problems.append(f"pair {pair.name!r}: left {pair.left} is {lh}x{lw} (HxW) but right {pair.right} "
                                f"is {rh}x{rw}; the images of a rectified pair must have the same size")
            elif left_colour != right_colour:
                grey, colour = (pair.left, pair.right) if right_colour else (pair.right, pair.left)
                problems.append(f"pair {pair.name!r}: {grey} is greyscale but {colour} is colour; give both "
                                "images in the same mode (convert both to grey or both to RGB)")
            else:
                sizes[pair.name] = (lh, lw)
    if problems:
        raise PredictionInputError(problems)
    return sizes


def check_output_dir(path: str | os.PathLike) -> Path:
    """Check that ``path`` is a writable folder or can be created as one (it is not created here).

    Raises:
        PredictionInputError: ``path`` is empty, it or one of its parents is a file, or the folder is not
            writable.
    """
    if not str(path).strip():  # Path("") is ".": an empty -o would write into the working folder unasked
        raise PredictionInputError(["the output folder is empty (''); name one, e.g. -o out"])
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise PredictionInputError([f"output folder {path} exists and is not a folder"])
    existing = path
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise PredictionInputError([f"output folder {path} cannot be created: {existing} is a file, not a folder"])
    try:
        with tempfile.NamedTemporaryFile(dir=existing, prefix=".write-probe-", delete=True):
            pass
    except OSError as err:
        raise PredictionInputError([f"output folder {path} is not writable ({err.strerror or err})"]) from None
    return path


# ----------------------------------------------------------------------------- encoding and writing
def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 RGB (H, W, 3) picture or a uint8/uint16 (H, W) single-channel image."""
    array = np.ascontiguousarray(image)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(".png", array)
    if not ok:
        raise OSError(f"OpenCV could not encode a PNG of shape {array.shape} and dtype {array.dtype}")
    return encoded.tobytes()


def encode_npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def destination_problems(paths: Sequence[Path]) -> list[str]:
    """One line per path that cannot receive a file: a folder of that name, or a parent that is a file."""
    problems = []
    for path in paths:
        if path.is_dir():
            problems.append(f"cannot write {path}: a folder of that name exists; move it or choose another "
                            "output folder")
            continue
        parent = path.parent
        while not parent.exists() and parent.parent != parent:
            parent = parent.parent
        if not parent.is_dir():
            problems.append(f"cannot write {path}: {parent} is a file, not a folder")
    return problems


def _identity(path: Path) -> tuple[int, int] | Path:
    """What makes two paths one file: device and inode where it exists (links, ``..``, hard links),
    else the resolved path."""
    try:
        found = path.stat()
    except OSError:
        return path.resolve()
    return found.st_dev, found.st_ino


def input_folders(left: str | os.PathLike, right: str | os.PathLike, pairs: Sequence[StereoPairFiles]) -> list[Path]:
    """The folders whose images are inputs: the two folders given, or those holding the files two
    glob patterns matched (two named files name no folder of inputs)."""
    left_text, right_text = str(left), str(right)
    if _is_pattern(left_text) or _is_pattern(right_text):
        return list(dict.fromkeys(path.parent for pair in pairs for path in (pair.left, pair.right)))
    return [Path(text) for text in (left_text, right_text) if Path(text).is_dir()]


def input_overwrite_problems(pairs: Sequence[StereoPairFiles], folders: Sequence[Path], output_dir: Path,
                             targets: Sequence[Path]) -> list[str]:
    """One line per way the outputs would destroy an input: the output folder is an input folder
    (outputs would mix with the images and be read as inputs next time), or an output would replace
    an input file (the same file by name, link or hard link).

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as root:
        ...     pair = StereoPairFiles("a", Path(root, "a.png"), Path(root, "b.png"))
        ...     for path in (pair.left, pair.right):
        ...         _ = path.write_bytes(b"image")
        ...     problems = input_overwrite_problems([pair], [], Path(root), [Path(root, "b.png")])
        >>> "would replace the input image" in problems[0]
        True
    """
    problems = []
    out = _identity(output_dir)
    for folder in dict.fromkeys(folders):
        if _identity(folder) == out:
            problems.append(f"output folder {output_dir} is the input folder {folder}: the outputs would mix with "
                            "the input images (and could replace them); choose another output folder")
            return problems
    inputs = {_identity(path): path for pair in pairs for path in (pair.left, pair.right)}
    for target in targets:
        replaced = inputs.get(_identity(target))
        if replaced is not None:
            problems.append(f"output {target} would replace the input image {replaced}; choose another output folder")
    return problems


class OutputWriteError(OSError):
    """A write of an output file failed (disk full, quota, read-only, no permission): ``filename`` is
    the destination, ``errno`` and ``strerror`` the system's reason; the temporaries are gone."""


def write_files_atomically(files: Mapping[Path, bytes]) -> list[Path]:
    """Write every ``path → content`` all or nothing: each destination is checked first, the folders are
    created, every file goes to a temporary file beside its destination, then all are renamed into place.

    Raises:
        PredictionInputError: a destination is a folder or lies under a file; nothing was written.
        OutputWriteError: a write failed (an OSError naming the destination); every temporary file is
            removed and no destination was touched.
    """
    targets = [Path(p) for p in files]
    problems = destination_problems(targets)
    if problems:
        raise PredictionInputError(problems)
    for parent in dict.fromkeys(p.parent for p in targets):
        parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(parent)  # what writes killed earlier left there
    staged: list[tuple[str, Path]] = []
    mode = 0o666 & ~_current_umask()  # what open() would give; mkstemp alone makes files private (0600)
    path = targets[0] if targets else Path()
    try:
        for path, content in zip(targets, files.values()):
            handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            staged.append((temporary, path))
            os.chmod(temporary, mode)
            with os.fdopen(handle, "wb") as stream:
                stream.write(content)
                stream.flush()
                os.fsync(stream.fileno())
        for temporary, path in staged:
            os.replace(temporary, path)
    except BaseException as err:
        for temporary, _ in staged:
            Path(temporary).unlink(missing_ok=True)
        if isinstance(err, OSError) and not isinstance(err, OutputWriteError) and err.errno is not None:
            raise OutputWriteError(err.errno, err.strerror, str(path)) from err  # name the file, not its temporary
        raise
    return [path for _, path in staged]


@dataclass(frozen=True)
class PairPrediction:
    """The fused prediction of one pair, float32 NumPy (H, W) each; ``keep`` is False where filtered."""

    disparity: np.ndarray
    aleatoric: np.ndarray
    epistemic: np.ndarray
    keep: np.ndarray
    interval: tuple[np.ndarray, np.ndarray] | None = None  # (low, high) of the central predictive interval

    @property
    def variance(self) -> np.ndarray:
        return self.aleatoric + self.epistemic


def confidence_mask(aleatoric: np.ndarray, epistemic: np.ndarray, max_uncertainty: float | None,
                    kind: str = "variance") -> np.ndarray:
    """(H, W) bool: True where the chosen uncertainty is ≤ ``max_uncertainty`` (all True if None)."""
    if kind not in UNCERTAINTY_KINDS:
        raise ValueError(f"uncertainty kind must be one of {UNCERTAINTY_KINDS}, got {kind!r}")
    if max_uncertainty is None:
        return np.ones(aleatoric.shape, dtype=bool)
    value = {"aleatoric": aleatoric, "epistemic": epistemic, "variance": aleatoric + epistemic}[kind]
    return np.isfinite(value) & (value <= max_uncertainty)


def output_names(name: str, interval: float | None = None) -> dict[str, str]:
    """Output kind → file name for the pair ``name`` (with ``interval``, e.g. 0.9, its bounds too)."""
    bounds = {} if interval is None else {
        f"interval_{side}_{kind}": f"{name}_interval{100 * interval:g}_{side}.{kind}"
        for side in ("low", "high") for kind in ("pfm", "npy")}
    return bounds | {
        "disparity_pfm": f"{name}_disp.pfm",
        "disparity_png16": f"{name}_disp.png",
        "disparity_color": f"{name}_disp_color.png",
        "aleatoric_pfm": f"{name}_aleatoric.pfm",
        "aleatoric_npy": f"{name}_aleatoric.npy",
        "aleatoric_color": f"{name}_aleatoric_color.png",
        "epistemic_pfm": f"{name}_epistemic.pfm",
        "epistemic_npy": f"{name}_epistemic.npy",
        "epistemic_color": f"{name}_epistemic_color.png",
        "legend": f"{name}_legend.json",
    }


_PFM = "PFM 'Pf' (one channel), float32 little-endian, (H, W); rows stored bottom first as PFM requires"
_NPY = "NumPy .npy, float32, (H, W), top row first"


def _colour_png(scale: ColourScale, invalid: str | None = None) -> dict[str, object]:
    """The legend entry of an 8-bit RGB colour picture drawn on ``scale``."""
    entry: dict[str, object] = {**scale.as_dict(), "encoding": "8-bit RGB PNG; value v has the colour of code "
                                "round(255 * (v - vmin) / (vmax - vmin)), clipped to 0..255, in the colour map"}
    if invalid is not None:
        entry |= {"invalid": invalid, "invalid_rgb": [0, 0, 0]}
    return entry


def size_legend(shape: tuple[int, int], input_size: tuple[int, int] | None = None,
                scale: float = 1.0) -> dict[str, object]:
    """The legend's ``size`` entry: the (h, w) ``shape`` of the maps, the input's (H, W) (default: the
    maps'), the scale the model ran at, and the factors from a map's pixels to the input's.

    Example:
        >>> size = size_legend((100, 150), (20000, 30000), 0.005)
        >>> size["maps_at"], size["x_to_input"], size["y_to_input"]
        ('processed', 200.0, 200.0)
        >>> size_legend((24, 40))["maps_at"]
        'input'
    """
    height, width = int(shape[0]), int(shape[1])
    input_h, input_w = (height, width) if input_size is None else (int(input_size[0]), int(input_size[1]))
    return {"maps_at": "input" if (height, width) == (input_h, input_w) else "processed",
            "height": height, "width": width, "input_height": input_h, "input_width": input_w,
            "scale": float(scale), "x_to_input": input_w / width, "y_to_input": input_h / height}


def _size_note(size: Mapping[str, object]) -> str:
    """The legend's note on the maps' resolution and units (see :func:`size_legend`)."""
    if size["maps_at"] == "input":
        return "all maps at the input images' resolution; disparities and bounds in px, variances in px^2"
    return (f"all maps at the processed resolution {size['height']}x{size['width']} (the input's "
            f"{size['input_height']}x{size['input_width']} at scale {size['scale']:g}, the size the model ran at); "
            "disparities and bounds in px of that resolution (times size.x_to_input for px of the input), "
            "variances in its px^2 (times size.x_to_input squared); map pixel (i, j) covers the input's rows "
            "i*y_to_input to (i+1)*y_to_input and columns j*x_to_input to (j+1)*x_to_input")


def prediction_legend(name: str, shape: tuple[int, int], disparity: ColourScale,
                      uncertainties: Mapping[str, ColourScale], max_uncertainty: float | None = None,
                      uncertainty_kind: str = "variance", filtered: int = 0,
                      interval: float | None = None, input_size: tuple[int, int] | None = None,
                      scale: float = 1.0) -> dict[str, object]:
    """The ``NAME_legend.json`` content of one pair: per output file its quantity, unit, encoding and
    invalid marker, the colour scales (``disparity``, and ``uncertainties`` = kind → scale of the
    standard deviation) that its pictures were drawn on, and the maps' (h, w) ``shape`` beside the
    input's ``input_size`` (H, W; default the maps') and the ``scale`` (:func:`size_legend`).

    Example:
        >>> from evidential_fusion.viz import ColourScale
        >>> std = ColourScale(0.0, 2.0, "inferno", "px", "aleatoric standard deviation")
        >>> legend = prediction_legend("im0", (2, 3), ColourScale(0.0, 30.0, "magma", "px", "disparity"),
        ...                            {"aleatoric": std, "epistemic": std})
        >>> legend["files"]["im0_disp.png"]["scale"], legend["files"]["im0_aleatoric_color.png"]["vmax"]
        (256.0, 2.0)
    """
    names = output_names(name, interval)
    invalid = "NaN where filtered by the confidence filter or not finite"
    files: dict[str, dict[str, object]] = {
        names["disparity_pfm"]: {"quantity": "fused disparity", "unit": "px", "encoding": _PFM, "invalid": invalid},
        names["disparity_png16"]: {
            "quantity": "fused disparity", "unit": "px", "scale": KITTI_DISPARITY_SCALE,
            "encoding": f"16-bit grey PNG (KITTI): value = round({KITTI_DISPARITY_SCALE:g} * d), "
                        f"d = value / {KITTI_DISPARITY_SCALE:g}; d clipped to 0..{_MAX_KITTI_DISPARITY:.3f} px, a kept "
                        "d below 1/256 px stored as 1",
            "invalid": "value 0 (filtered or not finite)"},
        names["disparity_color"]: _colour_png(disparity, "filtered or not finite") | {"quantity": "fused disparity"},
    }
    variances = {"aleatoric": "beta / (alpha - 1)", "epistemic": "beta / (gamma * (alpha - 1))"}
    for kind, formula in variances.items():
        quantity = f"{kind} variance {formula} of the fused NIG (not filtered)"
        files[names[f"{kind}_pfm"]] = {"quantity": quantity, "unit": "px^2", "encoding": _PFM}
        files[names[f"{kind}_npy"]] = {"quantity": quantity, "unit": "px^2", "encoding": _NPY}
        entry = _colour_png(uncertainties[kind])
        entry["quantity"] = f"{kind} standard deviation sqrt({formula}) (not filtered)"
        files[names[f"{kind}_color"]] = entry
    if interval is not None:
        for side in ("low", "high"):
            quantity = (f"{'lower' if side == 'low' else 'upper'} bound of the central {interval:g} predictive "
                        "interval of the fused disparity (recalibrated when the model carries a calibration; not "
                        "filtered)")
            files[names[f"interval_{side}_pfm"]] = {"quantity": quantity, "unit": "px", "encoding": _PFM}
            files[names[f"interval_{side}_npy"]] = {"quantity": quantity, "unit": "px", "encoding": _NPY}
    confidence = None if max_uncertainty is None else {
        "uncertainty": uncertainty_kind, "max_variance": float(max_uncertainty), "unit": "px^2",
        "filtered_pixels": int(filtered)}
    size = size_legend(shape, input_size, scale)
    return {"pair": name, "height": int(shape[0]), "width": int(shape[1]), "note": _size_note(size),
            "size": size, "confidence_filter": confidence, "files": files}


def encode_prediction(prediction: PairPrediction, name: str, max_disparity: float | None = None,
                      interval: float | None = None, max_uncertainty: float | None = None,
                      uncertainty_kind: str = "variance", input_size: tuple[int, int] | None = None,
                      scale: float = 1.0) -> dict[str, bytes]:
    """File name → bytes of every output of one pair (see the module docstring), the legend
    ``NAME_legend.json`` included (``max_uncertainty``/``uncertainty_kind``: the filter it states;
    ``input_size``/``scale``: the input's (H, W) and the scale, for maps at the processed size)."""
    disparity = prediction.disparity.astype(np.float32)
    keep = prediction.keep & np.isfinite(disparity)
    filtered = np.where(keep, disparity, np.float32(np.nan)).astype(np.float32)
    clipped = np.clip(np.where(keep, disparity, 0.0), 0.0, _MAX_KITTI_DISPARITY)
    names = output_names(name)
    # the top is each map's largest kept value unless given, exactly (no rounding), as before the legend
    disparity_colours = disparity_scale(disparity, keep, max_disparity, round_up=False)
    contents = {
        names["disparity_pfm"]: encode_pfm(filtered),
        names["disparity_png16"]: encode_png(encode_kitti_disparity(clipped, keep)),
        names["disparity_color"]: encode_png(disparity_colours.colorize(disparity, keep)),
    }
    scales = {}
    for kind in ("aleatoric", "epistemic"):
        values = getattr(prediction, kind).astype(np.float32)
        contents[names[f"{kind}_pfm"]] = encode_pfm(values)
        contents[names[f"{kind}_npy"]] = encode_npy(values)
        std = standard_deviation(values)
        scales[kind] = uncertainty_scale(std, quantity=f"{kind} standard deviation")
        contents[names[f"{kind}_color"]] = encode_png(scales[kind].colorize(std))
    if interval is not None and prediction.interval is not None:
        bounds = output_names(name, interval)
        for side, values in zip(("low", "high"), prediction.interval):
            values = values.astype(np.float32)
            contents[bounds[f"interval_{side}_pfm"]] = encode_pfm(values)
            contents[bounds[f"interval_{side}_npy"]] = encode_npy(values)
    legend = prediction_legend(name, disparity.shape, disparity_colours, scales, max_uncertainty, uncertainty_kind,
                               int((~keep).sum()), interval if prediction.interval is not None else None,
                               input_size, scale)
    contents[names["legend"]] = (json.dumps(legend, indent=2, allow_nan=False) + "\n").encode()
    return contents


# ----------------------------------------------------------------------------- running the model
def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _resize_images(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(B, H, W, 3) uint8 resized to ``size`` = (H', W') by area averaging."""
    return np.stack([cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA) for image in images])


def _resize_maps(maps: np.ndarray, size: tuple[int, int], factor: float) -> np.ndarray:
    """(B, h, w) float32 maps resized bilinearly to ``size`` = (H, W) and multiplied by ``factor``."""
    return np.stack([cv2.resize(m, (size[1], size[0]), interpolation=cv2.INTER_LINEAR) * np.float32(factor)
                     for m in maps]).astype(np.float32)


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """The (H, W) a ``scale`` gives (at least 1×1)."""
    return max(1, round(height * scale)), max(1, round(width * scale))


@dataclass(frozen=True)
class ModelMaps:
    """What :func:`run_model` returns: (B, H, W) float32 maps, the interval bounds, the model time."""

    disparity: np.ndarray
    aleatoric: np.ndarray
    epistemic: np.ndarray
    interval: tuple[np.ndarray, np.ndarray] | None
    seconds: float


@torch.inference_mode()
def run_model(model: nn.Module, left: np.ndarray, right: np.ndarray, device: torch.device,
              preprocess: ImagePreprocess = imagenet_preprocess, scale: float = 1.0,
              interval: float | None = None, output_size: tuple[int, int] | None = None) -> ModelMaps:
    """Fused δ, aleatoric and epistemic maps of a batch of pairs (and the bounds of a central interval).

    Args:
        model: an evidential model whose output has ``.fused`` (a NIG with (B, H, W) fields), e.g.
            :class:`~evidential_fusion.compose.EvidentialFusion`; it should be in eval mode.
        left, right: (B, H, W, 3) uint8 RGB.
        scale: run the model on the pair resized by this factor; the maps come back at (H, W), the
            disparity divided by ``scale`` and the variances by ``scale²``.
        interval: also the central predictive interval of this probability (e.g. 0.9) of the fused
            output, recalibrated when the model carries a calibration.
        output_size: the (H, W) the maps come back at (default: the images'), for images read already
            resized; the disparity is multiplied by the width ratio and the variances by its square.
    Returns:
        :class:`ModelMaps`: float32 (B, H, W) NumPy arrays and the model time in seconds.

    Raises:
        NonFiniteOutputError: the model produced NaN/Inf (naming the branch, for a composition).
    """
    height, width = left.shape[1:3]
    run_size = scaled_size(height, width, scale)
    if run_size != (height, width):
        left, right = _resize_images(left, run_size), _resize_images(right, run_size)
    min_size = tuple(getattr(model, "min_input_size", (1, 1)))
    padded = (max(run_size[0], min_size[0]), max(run_size[1], min_size[1]))
    inputs = [pad_spatial(preprocess(images), padded, "replicate").to(device) for images in (left, right)]
    _synchronize(device)
    started = time.perf_counter()
    output = model(*inputs)
    _synchronize(device)
    elapsed = time.perf_counter() - started
    fused = output.fused.float()
    check_finite("the model's fused output", fused)
    fields = [fused.delta, fused.aleatoric, fused.epistemic]
    if interval is not None:
        fields += list(interval_maps(output, FUSED_OUTPUT, interval))
    maps = [value[:, : run_size[0], : run_size[1]].detach().cpu().numpy().astype(np.float32) for value in fields]
    target = output_size or (height, width)
    if run_size != target:
        factor = target[1] / run_size[1]
        factors = (factor, factor**2, factor**2, factor, factor)
        maps = [_resize_maps(m, target, f) for m, f in zip(maps, factors)]
    bounds = (maps[3], maps[4]) if interval is not None else None
    return ModelMaps(maps[0], maps[1], maps[2], bounds, elapsed)


def read_resized(paths: Sequence[Path], full_size: tuple[int, int], run_size: tuple[int, int]) -> np.ndarray:
    """(B, h, w, 3) uint8 RGB of ``paths`` at the model's ``run_size``, each decoded reduced where that
    still leaves at least ``run_size`` (:func:`~evidential_fusion.data.image_io.reduction_for`) and
    resized on its own, so no batch of full-size images is ever held."""
    factor = reduction_for(full_size, run_size)
    images = []
    for path in paths:
        image = read_rgb(path, factor)
        if image.shape[:2] != run_size:
            image = cv2.resize(image, (run_size[1], run_size[0]), interpolation=cv2.INTER_AREA)
        images.append(image)
    return np.stack(images)


def plan_batches(pairs: Sequence[StereoPairFiles], sizes: Mapping[str, tuple[int, int]],
                 batch_size: int) -> list[list[StereoPairFiles]]:
    """Group pairs of equal size (first-seen order of sizes, input order inside a size) into batches."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    by_size: dict[tuple[int, int], list[StereoPairFiles]] = {}
    for pair in pairs:
        by_size.setdefault(sizes[pair.name], []).append(pair)
    return [group[i:i + batch_size] for group in by_size.values() for i in range(0, len(group), batch_size)]


def validate_prediction_inputs(
    left: str | os.PathLike,
    right: str | os.PathLike,
    output_dir: str | os.PathLike,
    *,
    batch_size: int = 1,
    device: str | torch.device | None = "auto",
    max_uncertainty: float | None = None,
    uncertainty_kind: str = "variance",
    scale: float = 1.0,
    interval: float | None = None,
    output_size: str = "input",
) -> tuple[list[StereoPairFiles], dict[str, tuple[int, int]], torch.device]:
    """Check every input of :func:`predict_files` (images by their headers only) and write nothing.

    Returns:
        (pairs, name → (H, W), device).

    Raises:
        PredictionInputError: with one line for every problem found (options, device, pairs, images,
            output folder).
    """
    problems: list[str] = []
    if not str(output_dir).strip():  # Path("") is the current folder
        problems.append("the output folder is empty; name a folder (e.g. -o out)")
    if uncertainty_kind not in UNCERTAINTY_KINDS:
        problems.append(f"uncertainty kind must be one of {', '.join(UNCERTAINTY_KINDS)}, got {uncertainty_kind!r}")
    if max_uncertainty is not None and not max_uncertainty >= 0:
        problems.append(f"the uncertainty threshold must be a number >= 0, got {max_uncertainty}")
    if batch_size < 1:
        problems.append(f"batch size must be >= 1, got {batch_size}")
    if output_size not in OUTPUT_SIZES:
        problems.append(f"the output size must be one of {', '.join(OUTPUT_SIZES)}, got {output_size!r}")
    if not (math.isfinite(scale) and scale > 0):
        problems.append(f"the scale must be a number > 0, got {scale}")
    if interval is not None and not 0 < interval < 1:
        problems.append(f"the interval level must be a probability strictly between 0 and 1 (e.g. 0.9), got {interval}")
    torch_device = torch.device("cpu")
    try:
        torch_device = resolve_device(device)
    except ValueError as err:
        problems.append(str(err))
    pairs: list[StereoPairFiles] = []
    sizes: dict[str, tuple[int, int]] = {}
    pairs, pairing_problems = match_pairs(left, right)
    problems += pairing_problems
    try:
        sizes = check_pairs(pairs)
    except PredictionInputError as err:
        problems += err.problems
    try:
        check_output_dir(output_dir)
    except PredictionInputError as err:
        problems += err.problems
    else:
        out = Path(output_dir)
        targets = [out / name for pair in pairs for name in output_names(pair.name, interval).values()]
        problems += destination_problems(targets)
        problems += input_overwrite_problems(pairs, input_folders(left, right, pairs), out, targets)
    if problems:
        raise PredictionInputError(problems)
    return pairs, sizes, torch_device


def _undecodable(pairs: Sequence[StereoPairFiles], sizes: Mapping[str, tuple[int, int]],
                 scale: float = 1.0) -> list[str]:
    """One line per image of ``pairs`` whose pixels do not decode, each decoded as the run will
    (reduced where the run's size allows, :func:`read_resized`), so the check holds no more than it."""
    problems = []
    reductions = {path: reduction_for(sizes[pair.name], scaled_size(*sizes[pair.name], scale))
                  for pair in pairs for path in (pair.left, pair.right)}
    for path, factor in reductions.items():
        try:
            read_rgb(path, factor)
        except (OSError, DataFormatError) as err:
            problems.append(_one_line(err))
    return problems


def small_input_note(model: nn.Module, height: int, width: int) -> str | None:
    """The notice for a (height, width) input below the model's ``min_input_size`` (None otherwise):
    such inputs are padded (edge replication) and the outputs cropped back."""
    min_h, min_w = getattr(model, "min_input_size", (1, 1))
    if height >= min_h and width >= min_w:
        return None
    return (f"note: {height}x{width} is smaller than the model's minimum input {min_h}x{min_w}; the images are "
            "padded (edge replication) and the outputs cropped back, so expect unreliable disparities")


#: The least side a ``scale`` may bring a pair to (a smaller image keeps its own side): below it a run
#: says nothing (``--scale 1e-9`` ran at 1x1). Between it and a model's ``min_input_size`` the pair is
#: padded and noted, as an image that small on disk is.
MIN_SCALED_SIDE = 16


def smallest_scale(height: int, width: int) -> float:
    """The smallest scale (rounded up to 3 significant digits) that keeps each side of a (height, width)
    image at :data:`MIN_SCALED_SIDE` pixels or more (at its own size where it is smaller: 1 then).

    Example:
        >>> smallest_scale(24, 32), smallest_scale(20000, 20000), smallest_scale(10, 400)
        (0.667, 0.0008, 1.0)
    """
    needed = max(min(MIN_SCALED_SIDE, height) / height, min(MIN_SCALED_SIDE, width) / width)
    digits = 2 - math.floor(math.log10(needed))
    rounded = math.ceil(needed * 10**digits - 1e-9) / 10**digits
    return min(1.0, rounded)


def scale_problems(sizes: Mapping[str, tuple[int, int]], scale: float, option: str = "--scale") -> list[str]:
    """One line when ``scale`` shrinks a pair below :data:`MIN_SCALED_SIDE` pixels on a side, naming the
    smallest scale that works for every pair (none when the scale shrinks nothing that far)."""
    if scale >= 1 or not sizes:
        return []
    shrunk = {name: scaled_size(*size, scale) for name, size in sizes.items()}
    below = [name for name, (h, w) in shrunk.items()
             if h < min(MIN_SCALED_SIDE, sizes[name][0]) or w < min(MIN_SCALED_SIDE, sizes[name][1])]
    if not below:
        return []
    name = below[0]
    needed = max(smallest_scale(*size) for size in sizes.values())
    (height, width), (run_h, run_w) = sizes[name], shrunk[name]
    return [f"{option} {scale:g} makes pair {name!r} ({height}x{width}) {run_h}x{run_w}, smaller than the "
            f"{MIN_SCALED_SIDE} pixels a side that a scaled run keeps; use {option} {needed:g} or more"]


def _note_small_inputs(model: nn.Module, sizes: Mapping[str, tuple[int, int]], scale: float, log: Log | None) -> None:
    """Say once which pairs are below the model's minimum input size."""
    notes = {name: small_input_note(model, *scaled_size(*size, scale)) for name, size in sizes.items()}
    small = [name for name, note in notes.items() if note]
    if small and log is not None:
        log(f"{notes[small[0]]} (pair {small[0]!r}{f' and {len(small) - 1} more' if len(small) > 1 else ''})")


@dataclass
class PredictionReport:
    """What :func:`predict_files` did: files per pair and timings (seconds)."""

    output_dir: Path
    device: str
    files: dict[str, list[Path]] = field(default_factory=dict)
    model_seconds: dict[str, float] = field(default_factory=dict)
    total_seconds: float = 0.0

    @property
    def num_pairs(self) -> int:
        return len(self.files)


def predict_files(
    model: nn.Module | Callable[[], nn.Module],
    left: str | os.PathLike,
    right: str | os.PathLike,
    output_dir: str | os.PathLike,
    *,
    batch_size: int = 1,
    device: str | torch.device | None = "auto",
    preprocess: ImagePreprocess = imagenet_preprocess,
    max_uncertainty: float | None = None,
    uncertainty_kind: str = "variance",
    max_disparity: float | None = None,
    scale: float = 1.0,
    interval: float | None = None,
    memory_check: bool = True,
    output_size: str = "input",
    log: Log | None = print,
    progress: bool = True,
) -> PredictionReport:
    """Predict every pair that ``left``/``right`` name and write its outputs to ``output_dir``.

    Args:
        model: evidential model (see :func:`run_model`), or a function returning one, called only once
            every input has been checked (so a slow model build never delays an input error); it is
            moved to ``device`` and put in eval mode.
        left, right: two files, two folders or two glob patterns (see :func:`find_pairs`).
        output_dir: created if missing (only after every input has been checked).
        batch_size: pairs per forward pass (pairs of the same size only).
        device: ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"``.
        preprocess: (B, H, W, 3) uint8 → (B, 3, H, W) network input.
        max_uncertainty: confidence filter threshold (px²) on ``uncertainty_kind``; None = no filter.
        max_disparity: top of the disparity colour scale (default: each map's largest value).
        scale: run the model on each pair resized by this factor (outputs at the input size unless
            ``output_size`` is ``"processed"``).
        interval: also write the bounds of the fused central predictive interval of this probability
            (``NAME_interval90_low/high`` .pfm/.npy for 0.9), recalibrated when the model carries a
            calibration: the maps whose meaning calibration fixes.
        memory_check: refuse (:class:`~.memory.MemoryBudgetError`) a batch whose estimated peak memory
            exceeds the free memory, before any image is decoded.
        output_size: ``"input"``: every map at its pair's size; ``"processed"``: at the size the model
            ran at, disparities in its pixels (the legend states that size and the scale).
        log: where notices and the closing line go (None: silent).
        progress: one line per pair, or a live bar on a terminal (stderr).

    Raises:
        PredictionInputError: any bad input (all reported together); nothing has been written then.
        MemoryBudgetError: the largest batch would not fit; nothing has been written then.
        NonFiniteOutputError: the model produced NaN/Inf for a pair; nothing is written for it.
    """
    started = time.perf_counter()
    pairs, sizes, torch_device = validate_prediction_inputs(
        left, right, output_dir, batch_size=batch_size, device=device, max_uncertainty=max_uncertainty,
        uncertainty_kind=uncertainty_kind, scale=scale, interval=interval, output_size=output_size)
    processed = output_size == "processed"
    if not isinstance(model, nn.Module):
        model = model()

    out = Path(output_dir)
    model = model.to(torch_device).eval()
    report = PredictionReport(output_dir=out, device=str(torch_device))
    batches = plan_batches(pairs, sizes, batch_size)
    too_small = scale_problems(sizes, scale)
    if too_small:
        raise PredictionInputError(too_small)
    if memory_check:
        largest = max(batches, key=lambda b: len(b) * sizes[b[0].name][0] * sizes[b[0].name][1])
        height, width = scaled_size(*sizes[largest[0].name], scale)
        file_bytes = max(path.stat().st_size for pair in pairs for path in (pair.left, pair.right))
        check_inference_memory(model, height, width, batch=len(largest), device=torch_device,
                               what=f"pair {largest[0].name!r}" + (f" at scale {scale:g}" if scale != 1 else ""),
                               current_scale=scale, input_size=sizes[largest[0].name], file_bytes=file_bytes,
                               processed_outputs=processed, processed_option=PROCESSED_OUTPUT_OPTION)
    undecodable = _undecodable(pairs, sizes, scale)  # headers can be intact where the pixel data is truncated
    if undecodable:
        raise PredictionInputError(undecodable)
    _note_small_inputs(model, sizes, scale, log)
    bar = ProgressDisplay(len(pairs), desc="predict", unit="pair", keys=(), enabled=progress, plain_lines=False)
    done = 0
    for batch in batches:
        full_size = sizes[batch[0].name]
        run_size = scaled_size(*full_size, scale)
        lefts = read_resized([p.left for p in batch], full_size, run_size)
        rights = read_resized([p.right for p in batch], full_size, run_size)
        maps = run_model(model, lefts, rights, torch_device, preprocess, interval=interval,
                         output_size=None if processed else full_size)  # None: at the run size
        disparity, aleatoric, epistemic, seconds = maps.disparity, maps.aleatoric, maps.epistemic, maps.seconds
        for index, pair in enumerate(batch):
            keep = confidence_mask(aleatoric[index], epistemic[index], max_uncertainty, uncertainty_kind)
            bounds = None if maps.interval is None else (maps.interval[0][index], maps.interval[1][index])
            prediction = PairPrediction(disparity[index], aleatoric[index], epistemic[index], keep, bounds)
            contents = encode_prediction(prediction, pair.name, max_disparity, interval, max_uncertainty,
                                         uncertainty_kind, full_size, scale)
            report.files[pair.name] = write_files_atomically({out / n: c for n, c in contents.items()})
            report.model_seconds[pair.name] = seconds / len(batch)
            done += 1
            bar.update(done)
            if log is not None and bar.mode != "bar":
                height, width = sizes[pair.name]
                kept = f", {100 * keep.mean():.1f}% kept" if max_uncertainty is not None else ""
                written = f" (maps at {run_size[0]}x{run_size[1]})" if processed and run_size != full_size else ""
                log(f"[{done}/{len(pairs)}] {pair.name}: {height}x{width}{written}, model {seconds / len(batch):.2f} s"
                    f"{kept}")
    bar.close()
    report.total_seconds = time.perf_counter() - started
    if log is not None:
        model_total = sum(report.model_seconds.values())
        log(f"predicted {report.num_pairs} pair(s) on {report.device} in {report.total_seconds:.2f} s "
            f"(model {model_total:.2f} s, {model_total / max(1, report.num_pairs):.2f} s per pair); "
            f"outputs in {out}")
    return report


