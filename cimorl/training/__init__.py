"""Training and evaluation runs: env factories, the loop and its hooks, checkpoints, evaluation.

* :class:`Experiment` / :func:`train`: one ``cimorl-train`` run wired from a config;
* :class:`Trainer`: collection -> ``algorithm.update`` -> hooks (on- and off-policy alike);
* :class:`Evaluator`, :func:`evaluate_fixed_weights`: the paper's evaluation protocol;
* :func:`load_policy`, :func:`load_checkpoint`, :func:`save_checkpoint`;
* :func:`evaluate_checkpoint`, :func:`evaluate_scripted`: what ``cimorl-eval`` runs.

Nothing here imports Hydra: the entry points in :mod:`cimorl.apps` compose the configs.
"""

from __future__ import annotations

from cimorl.errors import ConfigError
from cimorl.training.bounds import ReturnBounds, compute_bounds
from cimorl.training.checkpoint import load_checkpoint, load_policy, save_checkpoint
from cimorl.training.checkpoint_eval import FILES, evaluate_checkpoint, evaluate_scripted
from cimorl.training.collectors import EnvMaker, make_collector
from cimorl.training.config import (
    DeployConfig,
    EnvConfig,
    EvalConfig,
    ExperimentConfig,
    LoggerConfig,
    MatchConfig,
    ModelConfig,
    TrainConfig,
)
from cimorl.training.envs import make_env_factory
from cimorl.training.evaluator import Evaluator
from cimorl.training.experiment import Experiment, train
from cimorl.training.logging import make_logger
from cimorl.training.matches import (
    MatchPolicy,
    play_match,
    policy_from_checkpoint,
    policy_from_script,
    rotations,
    run_tournament,
    scripted_policy,
)
from cimorl.training.rollouts import UniformRandomPolicy, evaluate_fixed_weights, same_start
from cimorl.training.scaling import evaluate_team_sizes
from cimorl.training.trainer import STOP, LoopState, Trainer, training_returns

__all__ = [
    "FILES",
    "STOP",
    "ConfigError",
    "DeployConfig",
    "EnvConfig",
    "EnvMaker",
    "EvalConfig",
    "Evaluator",
    "Experiment",
    "ExperimentConfig",
    "LoggerConfig",
    "LoopState",
    "MatchConfig",
    "MatchPolicy",
    "ModelConfig",
    "ReturnBounds",
    "TrainConfig",
    "Trainer",
    "UniformRandomPolicy",
    "compute_bounds",
    "evaluate_checkpoint",
    "evaluate_fixed_weights",
    "evaluate_scripted",
    "evaluate_team_sizes",
    "load_checkpoint",
    "load_policy",
    "make_collector",
    "make_env_factory",
    "make_logger",
    "play_match",
    "policy_from_checkpoint",
    "policy_from_script",
    "rotations",
    "run_tournament",
    "same_start",
    "save_checkpoint",
    "scripted_policy",
    "train",
    "training_returns",
]
