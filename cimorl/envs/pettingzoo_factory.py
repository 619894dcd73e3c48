"""A batched TorchRL env from any multi-objective PettingZoo ``ParallelEnv``, by import path.

What ``cimorl-train env=pettingzoo`` builds: ``num_envs`` copies of the ``ParallelEnv`` (each
seeded differently), each wrapped in :class:`~cimorl.envs.MOPettingZooWrapper` with a step
counter and a fully connected adjacency, stacked by a ``SerialEnv``.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Mapping
from typing import Any

import torch
from torchrl.envs import Compose, EnvBase, SerialEnv, StepCounter, TransformedEnv

from cimorl._utils import locate
from cimorl.envs.pettingzoo_env import MOPettingZooWrapper
from cimorl.envs.transforms import FullAdjacency

__all__ = ["make_pettingzoo_env"]

#: attributes by which PettingZoo envs commonly state the episode length they end at
_LIMIT_NAMES = ("max_steps", "max_cycles", "max_episode_steps")


def _reward_shape(env: Any) -> tuple[int, ...] | None:
    reward_space = getattr(env, "reward_space", None)
    if not callable(reward_space):
        return None
    return getattr(reward_space(env.possible_agents[0]), "shape", None) or None


def _own_episode_limit(env: Any) -> tuple[int, str] | None:
    """The number of steps after which ``env`` ends its episodes by itself, and where it says so.

    Read from the attributes PettingZoo envs use (``max_steps``, ``max_cycles``,
    ``max_episode_steps``; a cimorl scenario face's ``scenario.max_steps``); ``None`` if none.
    """
    owners = [("scenario", getattr(env, "scenario", None)), ("", env)]
    for prefix, owner in owners:
        for name in _LIMIT_NAMES:
            value = getattr(owner, name, None) if owner is not None else None
            if isinstance(value, int) and not isinstance(value, bool) and value > 0:
                return value, ".".join(p for p in (prefix, name) if p)
    return None


def make_pettingzoo_env(
    num_envs: int = 1,
    device: torch.device | str | None = "cpu",
    seed: int | None = None,
    max_steps: int = 250,
    *,
    import_path: str,
    kwargs: Mapping[str, Any] | None = None,
) -> EnvBase:
    """``num_envs`` wrapped copies of the ``ParallelEnv`` at ``import_path``, as one batched env.

    Args:
        num_envs: copies (env ``i`` is seeded ``seed + i`` so that the copies differ).
        device: where the wrapped envs put their tensors.
        seed: the seed of copy 0; ``None`` leaves the copies unseeded.
        max_steps: episode length (a ``StepCounter`` truncates there).
        import_path: ``"package.module:ClassOrFactory"`` of a ``ParallelEnv`` with vector
            rewards (MOMAland's ``reward_space(agent)``).
        kwargs: its constructor's keyword arguments.

    Raises:
        ValueError: the path cannot be imported, or the env has no vector reward.

    Warns:
        UserWarning: ``max_steps`` is above the episode length the env ends at by itself (its
            ``max_steps``, ``max_cycles`` or ``max_episode_steps``), naming both numbers: the
            episodes would silently be shorter than asked.

    Examples:
        >>> env = make_pettingzoo_env(2, seed=0, max_steps=5,
        ...                           import_path="cimorl.envs:ResourceAssignmentParallelEnv")
        >>> env.rollout(5)["next", "agents", "reward"].shape
        torch.Size([2, 5, 5, 6])
    """
    try:
        cls = locate(import_path)
    except ImportError as err:
        raise ValueError(
            f"env.options.import_path={import_path!r} cannot be imported ({err}); it must look "
            "like 'package.module:ClassName' (a PettingZoo ParallelEnv class or factory)"
        ) from None
    kwargs = dict(kwargs or {})
    probe = cls(**kwargs)
    if _reward_shape(probe) is None:
        raise ValueError(
            f"{import_path} has no vector reward: a multi-objective PettingZoo env must expose "
            "reward_space(agent) with the shape of its reward vector (MOMAland's API); wrap a "
            "single-objective env in a multi-objective one first"
        )

    limit = _own_episode_limit(probe)
    if limit is not None and limit[0] < max_steps:
        own, name = limit
        warnings.warn(
            f"env.max_steps={max_steps}, but {import_path} ends its own episodes after {own} "
            f"steps ({type(probe).__name__}.{name}={own}): episodes will last at most {own} "
            f"steps; set env.max_steps={own}, or give the env a longer episode through "
            "env.options.kwargs",
            UserWarning,
            stacklevel=2,
        )

    def one(copy_seed: int | None) -> EnvBase:
        env = MOPettingZooWrapper(cls(**kwargs), seed=copy_seed, use_mask=True, device=device)
        return TransformedEnv(env, Compose(StepCounter(max_steps), FullAdjacency()))

    seeds = [None if seed is None else seed + i for i in range(num_envs)]  # copies must differ
    return SerialEnv(num_envs, [functools.partial(one, s) for s in seeds], device=device)
