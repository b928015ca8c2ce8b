"""``python -m backbones.psmnet [--cache-dir DIR] [--sdist FILE] [--check]``: fetch the KITTI 2015 weights."""

from .weights import main

raise SystemExit(main())
