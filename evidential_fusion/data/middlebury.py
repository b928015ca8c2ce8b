"""Middlebury Stereo 2014 (and the MiddEval3 benchmark layout): calibration, masks and scenes.

MiddEval3 layout (``root`` = the ``MiddEval3`` folder; resolution F = full, H = half, Q = quarter)::

    root/training{F,H,Q}/<Scene>/im0.png, im1.png        left / right images
                                 disp0GT.pfm, disp1GT.pfm left / right ground truth, inf = unknown
                                 mask0nocc.png, mask1nocc.png   255 non-occluded, 128 occluded, 0 unknown
                                 calib.txt
    root/test{F,H,Q}/<Scene>/...                         images and calib only

The full-resolution 2014 release (``<Scene>-perfect/``) names the ground truth ``disp0.pfm`` /
``disp1.pfm`` and has no masks; :func:`load_middlebury_scene` accepts both namings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evidential_fusion.data.errors import DataFormatError
from evidential_fusion.data.image_io import read_gray_u8, read_rgb
from evidential_fusion.data.pfm import read_pfm
from evidential_fusion.data.sample import StereoSample

RESOLUTIONS = ("F", "H", "Q")
NOCC_VISIBLE, NOCC_OCCLUDED, NOCC_UNKNOWN = 255, 128, 0
_INT_FIELDS = ("width", "height", "ndisp", "isint", "vmin", "vmax")
_FLOAT_FIELDS = ("doffs", "baseline", "dyavg", "dymax")


@dataclass(frozen=True)
class MiddleburyCalib:
    """Contents of a Middlebury/ETH3D ``calib.txt``.

    ``cam0``/``cam1`` are the 3×3 intrinsics of the left/right camera, ``doffs`` the x-difference of
    their principal points (px), ``baseline`` in mm, ``ndisp`` a conservative bound on the disparity
    range, ``vmin``/``vmax`` tight bounds, ``isint`` whether disparities are integers, ``dyavg``/
    ``dymax`` the average/maximum residual vertical disparity. Missing optional keys are None; keys
    this class does not know are kept in ``extra`` as text.
    """

    cam0: np.ndarray
    cam1: np.ndarray
    width: int
    height: int
    ndisp: int | None = None
    doffs: float | None = None
    baseline: float | None = None
    isint: int | None = None
    vmin: int | float | None = None
    vmax: int | float | None = None
    dyavg: float | None = None
    dymax: float | None = None
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def focal_length(self) -> float:
        """Focal length of the left camera in pixels (``cam0[0, 0]``)."""
        return float(self.cam0[0, 0])

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """Depth in mm, ``Z = baseline·f / (d + doffs)``; needs ``baseline`` and ``doffs``."""
        if self.baseline is None or self.doffs is None:
            raise ValueError("calib.txt lacks 'baseline' or 'doffs'; depth is undefined")
        return self.baseline * self.focal_length / (np.asarray(disparity, dtype=np.float64) + self.doffs)


def _parse_matrix(text: str, source: str, key: str) -> np.ndarray:
    body = text.strip()
    if not (body.startswith("[") and body.endswith("]")):
        raise DataFormatError(f"{source}: {key} must look like '[a b c; d e f; g h i]', got {text!r}")
    rows = [row.split() for row in body[1:-1].split(";")]
    try:
        matrix = np.array([[float(v) for v in row] for row in rows], dtype=np.float64)
    except ValueError as err:
        raise DataFormatError(f"{source}: {key} holds a non-number: {text!r}") from err
    if matrix.shape != (3, 3):
        raise DataFormatError(f"{source}: {key} must be 3x3, got shape {matrix.shape}")
    return matrix


def _parse_number(text: str, source: str, key: str, integer: bool) -> int | float:
    try:
        value = float(text)
    except ValueError as err:
        raise DataFormatError(f"{source}: {key}={text!r} is not a number") from err
    if integer and value.is_integer():
        return int(value)
    return value


def parse_middlebury_calib(text: str, source: str = "calib.txt") -> MiddleburyCalib:
    """Parse the ``key=value`` lines of a ``calib.txt`` (blank lines ignored)."""
    entries: dict[str, str] = {}
    for line_number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise DataFormatError(f"{source}:{line_number}: expected 'key=value', got {line!r}")
        entries[key.strip()] = value.strip()
    for required in ("cam0", "cam1", "width", "height"):
        if required not in entries:
            raise DataFormatError(f"{source}: missing required key {required!r}")
    values: dict[str, object] = {
        "cam0": _parse_matrix(entries.pop("cam0"), source, "cam0"),
        "cam1": _parse_matrix(entries.pop("cam1"), source, "cam1"),
    }
    for key in _INT_FIELDS + _FLOAT_FIELDS:
        if key in entries:
            values[key] = _parse_number(entries.pop(key), source, key, integer=key in _INT_FIELDS)
    for key in ("width", "height", "ndisp", "isint"):
        if key in values and not isinstance(values[key], int):
            raise DataFormatError(f"{source}: {key} must be an integer, got {values[key]}")
    return MiddleburyCalib(**values, extra=entries)


def read_middlebury_calib(path: str | Path) -> MiddleburyCalib:
    """Read and parse a ``calib.txt``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    try:
        text = path.read_text(encoding="ascii")
    except UnicodeDecodeError as err:
        raise DataFormatError(f"{path}: calib.txt is not ASCII text") from err
    return parse_middlebury_calib(text, source=str(path))


def read_nocc_mask(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a ``mask{0,1}nocc.png``; returns ``(occluded, known)`` bool (H, W) arrays.

    Codes: 255 = visible in the other view, 128 = occluded, 0 = no ground truth.

    Raises:
        DataFormatError: the mask holds other values.
    """
    code = read_gray_u8(path)
    unexpected = ~np.isin(code, (NOCC_VISIBLE, NOCC_OCCLUDED, NOCC_UNKNOWN))
    if unexpected.any():
        values = np.unique(code[unexpected])[:5].tolist()
        raise DataFormatError(f"{path}: occlusion mask holds values other than 0/128/255, e.g. {values}")
    return code == NOCC_OCCLUDED, code != NOCC_UNKNOWN


def read_pfm_disparity(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a single-channel disparity PFM; returns ``(disparity, valid)`` with inf/NaN → invalid, 0.

    Raises:
        DataFormatError: a colour PFM (three channels) was given.
    """
    image, _ = read_pfm(path)
    if image.ndim != 2:
        raise DataFormatError(f"{path}: a disparity PFM must have one channel ('Pf'), got three")
    valid = np.isfinite(image)
    disparity = np.where(valid, image, np.float32(0.0)).astype(np.float32)
    return disparity, valid


def _first_existing(folder: Path, names: tuple[str, ...]) -> Path | None:
    for name in names:
        candidate = folder / name
        if candidate.is_file():
            return candidate
    return None


def _view_ground_truth(folder: Path, view: int, require: bool):
    disp_path = _first_existing(folder, (f"disp{view}GT.pfm", f"disp{view}.pfm"))
    if disp_path is None:
        if require:
            raise FileNotFoundError(
                f"{folder}: no ground truth disparity (looked for disp{view}GT.pfm and disp{view}.pfm)")
        return None, None, None
    disparity, valid = read_pfm_disparity(disp_path)
    occlusion = None
    mask_path = folder / f"mask{view}nocc.png"
    if mask_path.is_file():
        occlusion, known = read_nocc_mask(mask_path)
        if occlusion.shape != disparity.shape:
            raise DataFormatError(f"{mask_path}: shape {occlusion.shape} differs from {disp_path} {disparity.shape}")
        occlusion &= known
    return disparity, valid, occlusion


def load_middlebury_scene(folder: str | Path, with_ground_truth: bool = True) -> StereoSample:
    """Read one scene folder (``im0.png``, ``im1.png``, ground truth, masks, ``calib.txt``).

    Args:
        folder: the scene folder.
        with_ground_truth: if True, a missing ``disp0GT.pfm``/``disp0.pfm`` is an error; if False the
            ground truth is read only when present (test splits have none).

    Returns:
        A :class:`StereoSample`; ``meta`` holds ``dataset``, ``name``, ``folder`` and ``calib``
        (a :class:`MiddleburyCalib`, or None without ``calib.txt``) and ``ndisp``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"Middlebury scene folder not found: {folder}")
    left = read_rgb(folder / "im0.png")
    right = read_rgb(folder / "im1.png")
    if left.shape != right.shape:
        raise DataFormatError(f"{folder}: im0.png {left.shape} and im1.png {right.shape} differ in size")
    disparity, valid, occlusion = _view_ground_truth(folder, 0, require=with_ground_truth)
    disparity_r, valid_r, occlusion_r = _view_ground_truth(folder, 1, require=False)
    for name, value in (("disp0", disparity), ("disp1", disparity_r)):
        if value is not None and value.shape != left.shape[:2]:
            raise DataFormatError(f"{folder}: {name} shape {value.shape} differs from im0.png {left.shape[:2]}")
    calib_path = folder / "calib.txt"
    calib = read_middlebury_calib(calib_path) if calib_path.is_file() else None
    return StereoSample(
        left=left, right=right, disparity=disparity, valid=valid, occlusion=occlusion,
        disparity_right=disparity_r, valid_right=valid_r, occlusion_right=occlusion_r,
        meta={"dataset": "middlebury2014", "name": folder.name, "folder": str(folder), "calib": calib,
              "ndisp": None if calib is None else calib.ndisp},
    )


def discover_middlebury_scenes(root: str | Path, split: str = "training", resolution: str = "Q") -> list[Path]:
    """Sorted scene folders under ``root``.

    ``root`` may be the MiddEval3 folder (scenes under ``{split}{resolution}``) or a folder whose
    sub-folders are scenes (each with ``im0.png``), as in the full-size 2014 release.
    """
    root = Path(root)
    if resolution not in RESOLUTIONS:
        raise ValueError(f"resolution must be one of {RESOLUTIONS}, got {resolution!r}")
    if split not in ("training", "test"):
        raise ValueError(f"split must be 'training' or 'test', got {split!r}")
    if not root.is_dir():
        raise FileNotFoundError(f"Middlebury root not found: {root}")
    base = root / f"{split}{resolution}"
    if not base.is_dir():
        base = root
    scenes = sorted(p for p in base.iterdir() if p.is_dir() and (p / "im0.png").is_file())
    if not scenes:
        raise FileNotFoundError(
            f"no Middlebury scenes under {root}: expected {root}/{split}{resolution}/<Scene>/im0.png "
            f"(MiddEval3) or {root}/<Scene>/im0.png")
    return scenes
