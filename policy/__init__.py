"""UFONet: preprocessing, network, ``Policy.predict`` and checkpoints (see DESIGN.md §5).

The names below are imported on first use (PEP 562), so a process that only reads predictions
(the web app, the export) imports ``policy.types`` without paying for torch and spconv.
"""

from __future__ import annotations

import importlib
from typing import Any

_HOMES: dict[str, str] = {
    "Checkpoint": "policy.checkpoint", "checkpoint_bytes": "policy.checkpoint",
    "load_checkpoint": "policy.checkpoint", "save_checkpoint": "policy.checkpoint",
    "PAPER": "policy.config", "PRESETS": "policy.config", "TINY": "policy.config",
    "UFONetConfig": "policy.config", "get_config": "policy.config",
    "Policy": "policy.policy", "sample_points": "policy.preprocess",
    "Observation": "policy.types", "Prediction": "policy.types", "UFONet": "policy.ufonet",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'policy' has no attribute {name!r}")
    return getattr(importlib.import_module(_HOMES[name]), name)
