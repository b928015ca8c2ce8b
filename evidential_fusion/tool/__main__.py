"""``python -m evidential_fusion.tool COMMAND ...``: the same as the ``evidential-fusion`` script."""

import sys

from .app import main

sys.exit(main())
