"""Building blocks that several backbones share (the PSMNet family: PSMNet, PCWNet, the timm GwcNet).

* :mod:`.cost_volume`: the concatenation volume (PSMNet) and the group-wise correlation volume (GwcNet);
* :mod:`.layers`: conv-BN units (foldable in eval mode), activations, the residual block and stage;
* :mod:`.trunk`: PSMNet's residual trunk to 1/4 resolution, which PCWNet reuses;
* :mod:`.hourglass`: the 3-D encoder-decoder (hourglass) of the cost aggregation.

Each user keeps the attribute names of its own checkpoints; only the code is shared. The core
(``evidential_fusion``) knows nothing of these modules.
"""
