"""``python -m evidential_fusion_backbones.psmnet [--cache-dir DIR] [--sdist FILE] [--check]``: fetch the KITTI
2015 weights."""

import sys

from .weights import main

# argparse names the program after sys.argv[0], which is this file's path under -m: name the command.
sys.argv[0] = "python -m evidential_fusion_backbones.psmnet"
raise SystemExit(main())
