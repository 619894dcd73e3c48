"""Hydra's ConfigStore entries: the schemas of ``cimorl/conf`` (one per algorithm from the registry)."""

from __future__ import annotations

from hydra.core.config_store import ConfigStore

from cimorl.algorithms import registered
from cimorl.training.config import (
    EnvConfig,
    EvalConfig,
    ExperimentConfig,
    LoggerConfig,
    ModelConfig,
    TrainConfig,
)

__all__ = ["register_configs"]


def register_configs() -> None:
    """Store the schemas so that Hydra validates every group option against them.

    ``algo/<name>_schema`` is the config dataclass of each registered algorithm; an algorithm's
    YAML starts its defaults list with it.
    """
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(name="eval_schema", node=EvalConfig)
    for group, node in (
        ("env", EnvConfig),
        ("model", ModelConfig),
        ("logger", LoggerConfig),
        ("experiment", ExperimentConfig),
    ):
        cs.store(group=group, name=f"{group}_schema", node=node)
    for name, entry in registered().items():
        cs.store(group="algo", name=f"{name}_schema", node=entry.config_cls)
