"""Hydra's ConfigStore entries: the schemas of ``cimorl/conf`` (one per algorithm from the registry)."""

from __future__ import annotations

from importlib import resources

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from cimorl.algorithms import registered
from cimorl.training.config import (
    DeployConfig,
    DeployExpertConfig,
    EnvConfig,
    EvalConfig,
    ExperimentConfig,
    LoggerConfig,
    MatchConfig,
    ModelConfig,
    TrainConfig,
)

__all__ = ["SCHEMA_GROUP", "help_groups", "register_configs"]

#: the hidden config group of the dataclass schemas
SCHEMA_GROUP = "_schema"


def register_configs() -> None:
    """Store the schemas so that Hydra validates every group option against them.

    They live in the hidden group ``_schema`` (``_schema/env``, ``_schema/algo/<name>`` for each
    registered algorithm, ...), which a YAML names first in its defaults list
    (``- /_schema/env@_here_``); being no option of ``env``, ``algo``, ... they are never offered
    as choices (``--help`` lists the real options only, :func:`help_groups`).
    """
    cs = ConfigStore.instance()
    cs.store(group=SCHEMA_GROUP, name="train", node=TrainConfig)
    cs.store(group=SCHEMA_GROUP, name="eval", node=EvalConfig)
    cs.store(group=SCHEMA_GROUP, name="match", node=MatchConfig)
    cs.store(group=SCHEMA_GROUP, name="deploy", node=DeployConfig)
    cs.store(group=SCHEMA_GROUP, name="deploy_expert", node=DeployExpertConfig)
    for group, node in (
        ("env", EnvConfig),
        ("model", ModelConfig),
        ("logger", LoggerConfig),
        ("experiment", ExperimentConfig),
    ):
        cs.store(group=SCHEMA_GROUP, name=group, node=node)
    for name, entry in registered().items():
        cs.store(group=f"{SCHEMA_GROUP}/algo", name=name, node=entry.config_cls)
    if not OmegaConf.has_resolver("cimorl_groups"):
        OmegaConf.register_new_resolver("cimorl_groups", help_groups)


#: groups ``cimorl-train --help`` leaves out: Hydra's own, and cimorl-deploy's ``expert``
_NOT_TRAINING = ("hydra", "expert")


def help_groups() -> str:
    """The config groups and their options, as ``--help`` lists them (hidden groups left out)."""
    conf = resources.files("cimorl.conf")
    lines = []
    for group in sorted(
        p.name
        for p in conf.iterdir()
        if p.is_dir() and not p.name.startswith("_") and p.name not in _NOT_TRAINING
    ):
        options = sorted(
            f.name.removesuffix(".yaml")
            for f in conf.joinpath(group).iterdir()
            if f.name.endswith(".yaml")
        )
        lines.append(f"{group}: {', '.join(options)}")
    return "\n".join(lines)
