"""UFONet: preprocessing, network, ``Policy.predict`` and checkpoints (see DESIGN.md §5)."""

from policy.checkpoint import (
    Checkpoint,
    checkpoint_bytes,
    load_checkpoint,
    save_checkpoint,
)
from policy.config import PAPER, PRESETS, TINY, UFONetConfig, get_config
from policy.policy import Policy
from policy.preprocess import sample_points
from policy.types import Observation, Prediction
from policy.ufonet import UFONet

__all__ = [
    "PAPER", "PRESETS", "TINY", "Checkpoint", "Observation", "Policy", "Prediction", "UFONet",
    "UFONetConfig", "checkpoint_bytes", "get_config", "load_checkpoint", "sample_points",
    "save_checkpoint",
]
