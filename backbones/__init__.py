"""Stereo-network adapters for evidential-fusion. Each subpackage registers its builders when imported;
installed, they are also advertised as entry points (group ``evidential_fusion.backbones``), so that
``create_backbone("pcwnet")`` works without importing anything by hand. Nothing is imported here.

This folder installs as the package ``evidential_fusion_backbones`` (a top-level ``backbones`` in
site-packages could clash with another distribution's). Imported by the folder's own name, which
Python finds wherever the repository root is on ``sys.path`` (a script or ``python -c`` run there), it
would be a second copy of every adapter registering its builders again: that import is refused."""

if __name__ == "backbones":
    raise ImportError("import evidential_fusion_backbones (the backbones/ folder installed under that name: "
                      "`make` or `pip install -e .`), not backbones, which would load a second copy of every adapter")
