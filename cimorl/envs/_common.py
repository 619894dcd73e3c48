"""Private helpers of the built-in scenario cores: size limits, config checks, motion access."""

from __future__ import annotations

import math
import numbers
import typing
from dataclasses import fields
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from cimorl._utils import require

__all__ = [
    "MAX_ENV_BYTES",
    "MAX_TABLE_BYTES",
    "check_config_fields",
    "check_sizes",
    "config_from_kwargs",
    "motion",
    "scenario_from",
]

#: largest estimated size of ONE env's state + observation + step intermediates (bytes): a config
#: above it is refused upfront instead of hanging in a huge allocation
MAX_ENV_BYTES = 50 * 2**20
#: largest estimated size of a scenario's fixed index tables, shared by all envs (bytes)
MAX_TABLE_BYTES = 256 * 2**20


def check_config_fields(config: Any) -> None:
    """Refuse a config field of the wrong type or a NaN / infinite number, naming field and value.

    ``int`` fields take integers (not ``bool``, not ``2.5``, not ``"8"``), ``float`` fields take
    finite real numbers (integers too), ``bool`` fields take booleans; other fields are checked by
    the config itself.
    """
    owner = type(config).__name__
    hints = typing.get_type_hints(type(config))
    for f in fields(config):
        value, hint = getattr(config, f.name), hints.get(f.name)
        is_bool = isinstance(value, (bool, np.bool_))
        if hint is bool:
            ok, rule = is_bool, "a bool"
        elif hint is int:
            ok, rule = isinstance(value, numbers.Integral) and not is_bool, "an integer"
        elif hint is float:
            ok = isinstance(value, numbers.Real) and not is_bool and math.isfinite(value)
            rule = "a finite number"
        else:
            continue
        if not ok:
            raise ValueError(
                f"{owner}.{f.name} must be {rule}, got {value!r} ({type(value).__name__})"
            )


def check_sizes(where: str, per_env_bytes: int, table_bytes: int, reduce: str) -> None:
    """Refuse sizes whose estimated tensors exceed :data:`MAX_ENV_BYTES` / :data:`MAX_TABLE_BYTES`.

    Args:
        where: the config, for the message.
        per_env_bytes: estimate of one env's state + observation + step intermediates.
        table_bytes: estimate of the scenario's fixed tables (built once, shared by all envs).
        reduce: which fields to reduce, for the message.
    """
    mb = 2**20
    if per_env_bytes > MAX_ENV_BYTES:
        raise ValueError(
            f"{where}: one env's state, observation and step intermediates would take about "
            f"{per_env_bytes / mb:.4g} MB, above the limit of {MAX_ENV_BYTES / mb:.0f} MB per "
            f"env (cimorl.envs._common.MAX_ENV_BYTES); reduce {reduce}"
        )
    if table_bytes > MAX_TABLE_BYTES:
        raise ValueError(
            f"{where}: the scenario's fixed pair tables would take about {table_bytes / mb:.4g} "
            f"MB, above the limit of {MAX_TABLE_BYTES / mb:.0f} MB "
            f"(cimorl.envs._common.MAX_TABLE_BYTES); reduce {reduce}"
        )


def config_from_kwargs(cls, kwargs: dict, where: str):
    """Build the config dataclass ``cls`` from ``kwargs``, naming any unknown option."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise ValueError(f"{where}: unknown option(s) {unknown}; known options are {sorted(known)}")
    return cls(**kwargs)


def scenario_from(scenario_cls, config_cls, config, options: dict, where: str):
    """``scenario_cls(config)`` from a config object or from keyword options (not both)."""
    if config is not None and options:
        raise ValueError(f"{where}: give either config= or keyword options, not both")
    if config is None:
        config = config_from_kwargs(config_cls, options, where)
    return scenario_cls(config)


def motion(moved: TensorDictBase, owner: str) -> tuple[torch.Tensor, ...]:
    """``pos``, ``vel`` and ``step_count`` of ``moved``, or a ``ValueError`` naming the missing one."""
    what = "the motion of the step, as dynamics() returns or a vehicle measures"
    return tuple(require(moved, key, owner, what) for key in ("pos", "vel", "step_count"))
