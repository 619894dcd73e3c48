"""Small helpers shared by every layer: nested keys, checked lookups and shapes, numpy views, imports.

Nothing here knows about scenarios, losses or apps; every layer may import it.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = [
    "as_tuple",
    "check_shape",
    "derived_seed",
    "group_key",
    "locate",
    "require",
    "scenario_of",
    "to_numpy",
]


def as_tuple(key: NestedKey) -> tuple[str, ...]:
    """A nested key as a tuple of strings (``"a"`` -> ``("a",)``)."""
    return key if isinstance(key, tuple) else (key,)


def group_key(group: NestedKey, name: str) -> tuple[str, ...]:
    """``(group, name)`` as a flat tuple (``group`` may itself be a tuple)."""
    return (*as_tuple(group), name)


def require(tensordict: TensorDictBase, key: NestedKey, owner: str, what: str = "") -> Any:
    """``tensordict[key]``, or a ``ValueError`` that names the owner, the key and what it holds."""
    value = tensordict.get(key, None)
    if value is None:
        detail = f" ({what})" if what else ""
        raise ValueError(f"{owner}: missing key {key!r}{detail} in the input tensordict")
    return value


def check_shape(
    owner: str, key: Any, value: torch.Tensor, shape: Sequence[int], what: str = ""
) -> None:
    """Raise a ``ValueError`` naming ``key``, the expected and the received shape."""
    if tuple(value.shape) != tuple(shape):
        raise ValueError(
            f"{owner}: {key!r} must have shape {list(shape)}{what}, got {list(value.shape)}"
        )


def to_numpy(name: str, x: Any, *, finite: bool = False) -> np.ndarray:
    """``x`` as a ``float64`` numpy array (tensors are detached and moved to the CPU).

    Args:
        name: how the caller calls ``x``, for the error message.
        x: an array, a tensor or nested lists of numbers.
        finite: also refuse NaN and infinite entries.
    """
    if isinstance(x, torch.Tensor):
        x = x.detach().to("cpu", torch.float64).numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be an array of numbers, got {type(x).__name__}") from err
    if finite and not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite (no nan / inf), got {name} of shape {arr.shape}")
    return arr


def locate(path: str) -> Any:
    """The object named by ``"package.module:Name"`` or ``"package.module.Name"``.

    Raises:
        ImportError: the module or the name does not exist (the message names both).

    Examples:
        >>> locate("cimorl._utils:as_tuple") is as_tuple
        True
    """
    if ":" in path:
        module_name, _, attr = path.partition(":")
    else:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise ImportError(f"{path!r} must look like 'package.module:Name' or 'package.module.Name'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ImportError(f"cannot import module {module_name!r} of {path!r}: {err}") from err
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ImportError(f"module {module_name!r} has no attribute {attr!r} (from {path!r})")
        obj = getattr(obj, part)
    return obj


def scenario_of(env: Any) -> Any:
    """The scenario core of a cimorl env (through ``TransformedEnv``), or ``None`` for other envs.

    Reads the instance's own attributes: batched envs (``SerialEnv``) forward unknown attribute
    lookups to workers that may not exist yet.
    """
    seen = set()
    while env is not None and id(env) not in seen:
        seen.add(id(env))
        own = vars(env) if hasattr(env, "__dict__") else {}
        if own.get("scenario") is not None:
            return own["scenario"]
        env = own.get("_modules", {}).get("base_env")  # TransformedEnv (an nn.Module child)
    return None


def derived_seed(seed: int, stream: int) -> int:
    """A seed for random stream ``stream`` of a run seeded ``seed``, independent of the others.

    Different streams of one seed (training weights, episode draws) and equal streams of different
    seeds never share draws the way ``seed + i`` schemes do (numpy's ``SeedSequence``).

    Examples:
        >>> derived_seed(0, 1) != derived_seed(0, 2) != derived_seed(1, 1)
        True
    """
    state = np.random.SeedSequence([int(seed), int(stream)]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))  # fits torch.Generator.manual_seed
