"""The network config every algorithm shares (sizes and the weight predictor's options)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

__all__ = ["AlgorithmConfig", "ModelConfig"]


@dataclass
class AlgorithmConfig:
    """What the training app reads of every algorithm's config (each algorithm extends it)."""

    name: str = MISSING  # a label: run directories, plots, summaries
    algorithm: str = MISSING  # the registered algorithm (or "package.module:Class" of one)
    gamma: float = MISSING  # the discount (critic values and discounted evaluation returns)
    frames_per_batch: int = MISSING  # frames collected per iteration
    num_eval_weights: int = MISSING  # |w*| (the paper: 500)
    rho: float = MISSING  # augmented Tchebycheff rho of the expected utility


@dataclass
class ModelConfig:
    """Network sizes (the paper: every MLP [32, 32], tanh) and the weight predictor's options."""

    features: int = MISSING
    hidden: list[int] = MISSING
    normalisation: str = MISSING  # minmax | softmax
    share_parameters: bool = MISSING  # groups with the same specs share networks (self-play)
    weights: dict[str, Any] = field(default_factory=dict)  # OpinionDynamicsWeights kwargs
