"""Env factories from the ``env`` config: the class or function named by ``env._target_``."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from omegaconf import OmegaConf
from torchrl.envs import EnvBase

from cimorl._utils import locate
from cimorl.errors import ConfigError

__all__ = ["EnvFactory", "make_env_factory"]

#: ``factory(num_envs, seed) -> EnvBase``
EnvFactory = Callable[[int, "int | None"], EnvBase]


def _plain(config: Any) -> dict[str, Any]:
    if OmegaConf.is_config(config):
        return OmegaConf.to_container(config, resolve=True)  # type: ignore[return-value]
    return dict(config)


class _Factory:
    """Picklable ``(num_envs, seed) -> env`` (multi-process collectors build envs in workers)."""

    def __init__(self, target: str, max_steps: int, options: dict[str, Any], device: str) -> None:
        self.target, self.max_steps, self.options, self.device = target, max_steps, options, device

    def __call__(self, num_envs: int, seed: int | None = None) -> EnvBase:
        build = locate(self.target)
        try:
            return build(
                num_envs=num_envs,
                device=self.device,
                seed=seed,
                max_steps=self.max_steps,
                **self.options,
            )
        except (TypeError, ValueError) as err:
            raise ConfigError(f"env {self.target} refused its options: {err}") from None


def make_env_factory(env: Mapping[str, Any] | Any, device: torch.device | str = "cpu") -> _Factory:
    """``factory(num_envs, seed)`` building the untransformed env of an ``env`` config.

    ``env._target_`` (``"package.module:Name"``) is called as ``target(num_envs=, device=,
    seed=, max_steps=, **env.options)``: a :class:`~cimorl.envs.ScenarioEnv` subclass, or a
    function such as :func:`~cimorl.envs.make_pettingzoo_env`.

    Raises:
        ConfigError: the target cannot be imported (checked here, before any env is built).

    Examples:
        >>> make = make_env_factory({"_target_": "cimorl.envs:ResourceAssignmentEnv",
        ...                          "max_steps": 10, "options": {"n_agents": 3}})
        >>> make(4, 0).batch_size
        torch.Size([4])
    """
    env = _plain(env)
    target = env.get("_target_")
    if not target:
        raise ConfigError("env._target_ must name the env class or factory ('package.module:Name')")
    try:
        locate(target)
    except ImportError as err:
        raise ConfigError(f"env._target_={target!r} cannot be imported: {err}") from None
    return _Factory(target, int(env["max_steps"]), dict(env.get("options") or {}), str(device))
