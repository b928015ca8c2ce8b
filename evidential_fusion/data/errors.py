"""The one exception type the data readers raise for files that exist but cannot be used."""

from __future__ import annotations


class DataFormatError(ValueError):
    """A file is present but is not what its format promises (bad header, truncated, wrong depth...).

    Missing files raise the built-in :class:`FileNotFoundError` instead, so callers can tell
    "not downloaded / wrong root" apart from "downloaded but damaged".
    """
