"""Algorithms: each owns its modules, losses, optimiser, schedules and ``update(batch)``.

A new algorithm (experts, MO-MIX) is a new file that defines a config dataclass and a class
decorated with :func:`register`, plus a YAML in ``cimorl/conf/algo/``; the training app needs
no edit.
"""

from __future__ import annotations

from cimorl.algorithms.base import Algorithm, make_adam
from cimorl.algorithms.config import ModelConfig
from cimorl.algorithms.registry import (
    AlgorithmEntry,
    get_algorithm,
    register,
    registered,
    to_config,
)

from cimorl.algorithms.ppo import PPOAlgorithm, PPOConfig  # isort: skip
from cimorl.algorithms.cimorl import CIMORL, CIMORLConfig  # isort: skip
from cimorl.algorithms.momappo import MOMAPPO, MOMAPPOConfig  # isort: skip
from cimorl.algorithms.momappo_multi import MOMAPPOMulti  # isort: skip
from cimorl.algorithms.expert import CIMORLExpert, ExpertConfig, MOMAPPOExpert  # isort: skip
from cimorl.algorithms.momix import MOMIX, MOMIXConfig  # isort: skip

__all__ = [
    "CIMORL",
    "MOMAPPO",
    "MOMIX",
    "Algorithm",
    "AlgorithmEntry",
    "CIMORLConfig",
    "CIMORLExpert",
    "ExpertConfig",
    "MOMAPPOConfig",
    "MOMAPPOExpert",
    "MOMAPPOMulti",
    "MOMIXConfig",
    "ModelConfig",
    "PPOAlgorithm",
    "PPOConfig",
    "build_algorithm",
    "get_algorithm",
    "make_adam",
    "register",
    "registered",
    "to_config",
]


def build_algorithm(config, env, model, **kwargs) -> Algorithm:
    """The registered algorithm ``config.algorithm`` built for ``env`` (the untransformed env).

    Args:
        config: the algorithm's config (``DictConfig``, mapping or its dataclass).
        env: the untransformed env.
        model: the :class:`ModelConfig` (or mapping).
        **kwargs: ``seed``, ``total_iterations``, ``device``.
    """
    entry = get_algorithm(
        config["algorithm"] if not hasattr(config, "algorithm") else config.algorithm
    )
    return entry.cls(to_config(entry.config_cls, config), env, model, **kwargs)
