"""Training engine: configuration, optimiser recipe, exact-resume state, torchrun/DDP, logging, the loop
(:class:`OptimiserLoop`, the one optimiser loop, under the :class:`Trainer` and every recipe).

    from evidential_fusion.engine import TrainConfig, load_recipe, train

    config = load_recipe("my_recipe", output_dir="runs/mine", checkpoint_every=1000)
    result = train(model, objective, dataset, config, transform=augment, resume="latest")

The same script runs under ``torchrun --nproc_per_node=N`` without change (DDP, gloo on CPU, NCCL on CUDA).
"""

from .config import ParamGroupRule, TrainConfig, list_recipes, load_recipe
from .distributed import DistributedContext, detect_launch, setup_distributed, teardown_distributed
from .logging import JsonlLog, read_jsonl
from .optim import build_optimizer, build_param_groups, build_scheduler, clip_gradients
from .optim_loop import OptimiserLoop, StepOutcome
from .progress import ProgressDisplay
from .sampling import BatchPlan, EpochDataset, collate_samples, epoch_permutation
from .state import Progress, load_training_state
from .trainer import (
    BatchObjective,
    RunFolderInUseError,
    Trainer,
    TrainResult,
    default_model_inputs,
    latest_checkpoint,
    list_checkpoints,
    model_inputs_for,
    train,
)

__all__ = [
    "BatchObjective",
    "BatchPlan",
    "DistributedContext",
    "EpochDataset",
    "JsonlLog",
    "OptimiserLoop",
    "ParamGroupRule",
    "Progress",
    "ProgressDisplay",
    "RunFolderInUseError",
    "StepOutcome",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "build_optimizer",
    "build_param_groups",
    "build_scheduler",
    "clip_gradients",
    "collate_samples",
    "default_model_inputs",
    "detect_launch",
    "epoch_permutation",
    "latest_checkpoint",
    "list_checkpoints",
    "list_recipes",
    "load_recipe",
    "load_training_state",
    "model_inputs_for",
    "read_jsonl",
    "setup_distributed",
    "teardown_distributed",
    "train",
]
