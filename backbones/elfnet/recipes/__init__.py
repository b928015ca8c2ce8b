"""ELFNet's training recipes (``elfnet``: the official Scene Flow pre-training; ``elfnet_lite``: the
shipped default's), registered with the engine on import (the entry point group
``evidential_fusion.recipes`` imports this module when a recipe is asked for by name)."""

from pathlib import Path

from evidential_fusion.engine.config import register_recipes

register_recipes(Path(__file__).parent)
