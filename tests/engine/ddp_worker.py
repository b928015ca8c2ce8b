"""Worker script for ``test_distributed.py``, launched as
``python -m torch.distributed.run --standalone --nproc_per_node=N ddp_worker.py OUTPUT_DIR BATCH_SIZE``.

It is ordinary single-process training code: the engine notices torchrun's environment, joins the gloo
process group, shards the data and wraps the model in DDP by itself. Rank 0 writes the log and the final
checkpoint into OUTPUT_DIR.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from engine_toys import ToyObjective, augmentation, build_model, ddp_config, train_dataset

from evidential_fusion.engine import train


def main(output_dir: str, batch_size: int) -> None:
    torch.set_num_threads(1)
    model = build_model(seed=1)
    train(model, ToyObjective(), train_dataset(16), ddp_config(output_dir, batch_size), transform=augmentation())


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
