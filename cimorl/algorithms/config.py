"""The network config every algorithm shares (sizes and the weight predictor's options)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

__all__ = ["AlgorithmConfig", "ModelConfig", "check_choice", "check_range"]


def check_range(
    name: str,
    value: float,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
) -> None:
    """A ``ValueError`` naming ``name`` unless ``low (<|<=) value <= high`` and ``value`` is finite."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    too_low = low is not None and (value <= low if low_open else value < low)
    if too_low or (high is not None and value > high):
        lo = "-inf" if low is None else f"{low}"
        hi = "inf" if high is None else f"{high}"
        interval = f"{'(' if low_open else '['}{lo}, {hi}]"
        raise ValueError(f"{name} must lie in {interval}, got {value!r}")


def check_choice(name: str, value: Any, choices: tuple[Any, ...]) -> None:
    """A ``ValueError`` naming ``name`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


@dataclass
class AlgorithmConfig:
    """What the training app reads of every algorithm's config (each algorithm extends it)."""

    name: str = MISSING  # a label: run directories, plots, summaries
    algorithm: str = MISSING  # the registered algorithm (or "package.module:Class" of one)
    gamma: float = MISSING  # the discount (critic values and discounted evaluation returns)
    frames_per_batch: int = MISSING  # frames collected per iteration
    num_eval_weights: int = MISSING  # |w*| (the paper: 500)
    rho: float = MISSING  # augmented Tchebycheff rho of the expected utility

    def __post_init__(self) -> None:
        check_range("algo.gamma", self.gamma, 0.0, 1.0, low_open=True)
        check_range("algo.frames_per_batch", self.frames_per_batch, 1)
        check_range("algo.num_eval_weights", self.num_eval_weights, 1)
        check_range("algo.rho", self.rho, 0.0)


@dataclass
class ModelConfig:
    """Network sizes (the paper: every MLP [32, 32], tanh) and the weight predictor's options."""

    features: int = MISSING
    hidden: list[int] = MISSING
    normalisation: str = MISSING  # minmax | softmax
    share_parameters: bool = MISSING  # groups with the same specs share networks (self-play)
    conditioning: str = MISSING  # how the actor takes its weights: concat | scale
    # deepsets (the paper's encoders) | lean (one layer per set and objective); a default, so
    # checkpoints written before the choice existed rebuild the encoder they were trained with
    encoder: str = "deepsets"
    # keyword arguments of the scenario's encoder class (e.g. {intruders: true} for the
    # attacker-defender encoder; null: none); a default, so older checkpoints rebuild without it
    encoder_options: Any = None  # a mapping (Any: Hydra sets a dict over null)
    weights: dict[str, Any] = field(default_factory=dict)  # OpinionDynamicsWeights kwargs
    # the policy mean: absolute (a point of the box, the paper) | relative (own position + offset)
    action_reference: str = "absolute"
    action_reach: float = 0.5  # half-width of the offset with action_reference=relative
    init_scale: float = 0.5  # the policy's standard deviation at initialisation

    def __post_init__(self) -> None:
        check_range("model.features", self.features, 1)
        for size in self.hidden:
            check_range("model.hidden", size, 1)
        check_choice("model.normalisation", self.normalisation, ("minmax", "softmax"))
        check_choice("model.conditioning", self.conditioning, ("concat", "scale"))
        check_choice("model.encoder", self.encoder, ("deepsets", "lean"))
        if self.encoder_options is not None and not isinstance(self.encoder_options, Mapping):
            raise ValueError(
                "model.encoder_options must be a mapping of the encoder's keyword arguments "
                f"(e.g. {{intruders: true}}) or null, got {self.encoder_options!r}"
            )
        check_choice("model.action_reference", self.action_reference, ("absolute", "relative"))
        check_range("model.action_reach", self.action_reach, 0.0, low_open=True)
        check_range("model.init_scale", self.init_scale, 0.0, low_open=True)

    def head_kwargs(self) -> dict[str, Any]:
        """The ``WeightConditionedHead`` options these keys set."""
        return {
            "reference": self.action_reference,
            "reach": self.action_reach,
            "init_scale": self.init_scale,
        }
