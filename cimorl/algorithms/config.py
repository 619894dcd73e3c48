"""The network config every algorithm shares (sizes and the weight predictor's options)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

__all__ = ["ModelConfig"]


@dataclass
class ModelConfig:
    """Network sizes (the paper: every MLP [32, 32], tanh) and the weight predictor's options."""

    features: int = MISSING
    hidden: list[int] = MISSING
    normalisation: str = MISSING  # minmax | softmax
    share_parameters: bool = MISSING  # groups with the same specs share networks (self-play)
    weights: dict[str, Any] = field(default_factory=dict)  # OpinionDynamicsWeights kwargs
