"""The names an evaluation report is laid out by, shared by the evaluator and its plots.

``UNCERTAINTIES``: the uncertainty maps scored for every output (sparsification, correlations);
``CORRELATION_VARIABLES``: the variables of the image-level correlation matrix, in its order.
"""

from __future__ import annotations

UNCERTAINTIES = ("aleatoric", "epistemic")
CORRELATION_VARIABLES = ("EPE", "aleatoric", "epistemic")
