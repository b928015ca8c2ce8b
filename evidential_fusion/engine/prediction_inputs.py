"""The inputs of a prediction, found and checked before anything is written: the stereo pairs that two
files, folders or glob patterns name, their image headers, the output folder and every destination.

Each check returns or raises one self-contained line per problem, so that :mod:`.predict` can report
all of them together in one :class:`PredictionInputError`.
"""

from __future__ import annotations

import errno
import glob
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from evidential_fusion.data.errors import DataFormatError
from evidential_fusion.data.image_io import image_header

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
_GLOB_CHARACTERS = set("*?[")


class PredictionInputError(ValueError):
    """Unusable prediction inputs; ``problems`` holds one self-contained line per bad input."""

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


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
def one_line(error: BaseException) -> str:
    """The message of ``error`` on one line (each run of whitespace, newlines included, one space)."""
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
                problems.append(one_line(err))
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


# ----------------------------------------------------------------------------- destinations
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
