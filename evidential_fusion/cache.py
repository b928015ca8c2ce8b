"""The one cache folder of the project, and the one variable that moves it.

Everything fetched or built once per machine lives under :func:`cache_root`, one folder per kind
(pretrained weights, the training photographs in ``photos/``, compiled CPU kernels).
``$EVIDENTIAL_FUSION_CACHE`` moves all of it; otherwise it is ``$XDG_CACHE_HOME/evidential_fusion``
(``~/.cache/evidential_fusion`` when ``XDG_CACHE_HOME`` is unset or empty).
"""

from __future__ import annotations

import os
from pathlib import Path

#: The environment variable that moves every cache folder of the project.
CACHE_VARIABLE = "EVIDENTIAL_FUSION_CACHE"


def cache_root() -> Path:
    """``$EVIDENTIAL_FUSION_CACHE``, else ``$XDG_CACHE_HOME/evidential_fusion`` (``~`` expanded).

    Example:
        >>> import os
        >>> os.environ[CACHE_VARIABLE] = "/tmp/ef-cache"
        >>> str(cache_root()), str(cache_dir("photos"))
        ('/tmp/ef-cache', '/tmp/ef-cache/photos')
        >>> del os.environ[CACHE_VARIABLE]
    """
    override = os.environ.get(CACHE_VARIABLE)
    if override:
        return Path(override).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "evidential_fusion"


def cache_dir(name: str) -> Path:
    """The cache folder ``name`` (e.g. ``"photos"``) under :func:`cache_root`."""
    return cache_root() / name
