"""The command lines that the shipped model files record, read in today's module names.

The files shipped in this package (``elfnet/psm_photo/``, ``elfnet/default/``, ``psmnet/``) record the
command that made them as it was typed then, ``python -m backbones.…``: the adapters were importable as
``backbones`` until they were installed as ``evidential_fusion_backbones``. The files are kept byte for
byte as trained (their weights, records and checksums unchanged), so whatever compares a recorded command
with one of today's code, or shows it to be run, reads it through :func:`current_command`.
"""

from __future__ import annotations

import re

#: The adapters' module prefix when the shipped files were made, and the one they are installed under now.
OLD_PREFIX, NEW_PREFIX = "backbones.", "evidential_fusion_backbones."

# ``-m backbones.X`` (python -m, torchrun -m): the module only, never a path such as backbones/psmnet/....
_OLD_MODULE = re.compile(r"(?<=-m )" + re.escape(OLD_PREFIX) + r"(?=\w)")


def current_command(recorded: str) -> str:
    """``recorded`` with each module run by ``-m`` under its present name; paths (the repository's folder
    ``backbones/``) and commands already in today's names are returned as they are::

        current_command("python -m backbones.elfnet.train_psm --psmnet-head backbones/psmnet/h.pt --export")
        # 'python -m evidential_fusion_backbones.elfnet.train_psm --psmnet-head backbones/psmnet/h.pt --export'
    """
    return _OLD_MODULE.sub(NEW_PREFIX, recorded)
