"""Scripted opponents: a scenario in which some groups are played by a fixed controller.

Training against fixed opponents is how a team learns a best response to them (the paper's
self-play trains every team against copies of itself). :class:`ScriptedOpponents` wraps a
scenario's pure functions: its groups are the wrapped scenario's minus the scripted ones, and
every step first asks the controller for the scripted groups' actions from their own
observations of the current state. Every face, planner and evaluation built on the wrapped
scenario then sees only the learned groups; the dynamics, events and rewards are the wrapped
scenario's, bit for bit (tested against the full scenario stepped with the controller's actions).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from cimorl.envs.scenario import LeafSpec, Scenario

__all__ = ["ScriptedOpponents", "configured_controller"]


def configured_controller(
    base: TensorDictModuleBase, options: Mapping[str, Any] | None
) -> TensorDictModuleBase:
    """``base`` rebuilt with ``options`` overriding its constructor arguments (the rest kept).

    Raises:
        ValueError: an option is not an argument of ``type(base)`` (the valid ones named), or the
            constructor refuses a value.
    """
    options = dict(options or {})
    if not options:
        return base
    params = [p for p in inspect.signature(type(base)).parameters if p != "self"]
    unknown = sorted(set(options) - set(params))
    if unknown:
        raise ValueError(
            f"option(s) {unknown} are not arguments of {type(base).__name__}; it takes {params}"
        )
    kwargs = {p: getattr(base, p) for p in params if hasattr(base, p)}
    try:
        return type(base)(**{**kwargs, **options})
    except (TypeError, ValueError) as err:
        raise ValueError(f"options {options}: {err}") from None


def _for_groups(controller: TensorDictModuleBase, groups: Sequence[str]) -> TensorDictModuleBase:
    """``controller`` acting for ``groups`` only, where it takes a ``groups`` argument."""
    if "groups" not in inspect.signature(type(controller)).parameters:
        return controller
    return configured_controller(controller, {"groups": list(groups)})


class ScriptedOpponents(Scenario):
    """``scenario`` with the groups ``opponents`` played by ``controller`` at every step.

    Args:
        scenario: the full scenario.
        opponents: names of the groups the controller plays (at least one group must be left).
        controller: a module writing ``(g, "action")`` for (at least) the opponent groups from
            every group's ``(g, "observation")``; default the scenario's
            :meth:`~cimorl.envs.scenario.Scenario.scripted_policy`.

    The wrapper has no local state (a decentralised planner needs the full scenario), and its
    :meth:`scripted_policy` is the controller: the reference a run is measured against is the
    controller playing the learned groups too.

    Examples:
        >>> from cimorl.envs import AttackDefendScenario
        >>> sc = ScriptedOpponents(AttackDefendScenario(), ["team_1", "team_2", "team_3"])
        >>> sc.group_names, sc.num_objectives
        (('team_0',), 4)
    """

    def __init__(
        self,
        scenario: Scenario,
        opponents: Sequence[str],
        controller: TensorDictModuleBase | None = None,
    ) -> None:
        names = tuple(scenario.group_names)
        opponents = tuple(opponents)
        unknown = [g for g in opponents if g not in names]
        if unknown or len(set(opponents)) != len(opponents):
            raise ValueError(
                f"opponents must be distinct groups of the scenario {list(names)}, got "
                f"{list(opponents)}"
            )
        if len(opponents) >= len(names):
            raise ValueError(
                f"opponents {list(opponents)} leave no group to learn: the scenario has "
                f"{list(names)}"
            )
        controller = scenario.scripted_policy() if controller is None else controller
        if controller is None:
            raise ValueError(
                f"{type(scenario).__name__} has no scripted controller: give one to play "
                f"{list(opponents)}"
            )
        self.base, self.opponents = scenario, opponents
        self.group_names = tuple(g for g in names if g not in opponents)
        self.controller = _for_groups(controller, opponents)
        self._reference = _for_groups(controller, self.group_names)
        self.group_size = scenario.group_size
        self.num_objectives = scenario.num_objectives
        self.dim = scenario.dim
        self.max_steps = scenario.max_steps
        self.encoder = scenario.encoder

    def __getattr__(self, name: str) -> Any:
        """Anything else (``config``, ``pd``, ...) is the wrapped scenario's."""
        if name == "base":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.base, name)

    # ------------------------------------------------------------------ the opponents
    def _keep(self, per_group: Mapping[str, Any]) -> dict[str, Any]:
        return {g: per_group[g] for g in self.group_names}

    def full_actions(
        self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """``actions`` of the learned groups plus the controller's for the opponents ``[*B, n, d]``."""
        obs = self.base.observe(state)
        batch = state.batch_size
        td = TensorDict(
            {g: TensorDict({"observation": o}, batch_size=o.batch_size) for g, o in obs.items()},
            batch_size=batch,
        )
        played = self.controller(td)
        full = dict(actions)
        for g in self.opponents:
            full[g] = played.get((g, "action"))
        return full

    # ------------------------------------------------------------------ delegated, filtered
    @property
    def objective_names(self) -> tuple[str, ...]:
        return self.base.objective_names

    def regions(self, state: TensorDictBase) -> list[dict[str, Any]]:
        return self.base.regions(state)

    @property
    def state_leaves(self) -> dict[str, LeafSpec]:
        return self.base.state_leaves

    @property
    def observation_leaves(self) -> dict[str, LeafSpec]:
        return self.base.observation_leaves

    def reset(self, batch_shape, generator=None, device=None) -> TensorDict:
        return self.base.reset(batch_shape, generator, device)

    def dynamics(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]) -> TensorDict:
        return self.base.dynamics(state, self.full_actions(state, actions))

    def events(self, state: TensorDictBase, moved: TensorDictBase) -> TensorDict:
        return self.base.events(state, moved)

    def observe(self, state: TensorDictBase) -> dict[str, TensorDict]:
        return self._keep(self.base.observe(state))

    def adjacency(self, state: TensorDictBase) -> dict[str, torch.Tensor]:
        return self._keep(self.base.adjacency(state))

    def reward(self, prev: TensorDictBase, state: TensorDictBase) -> dict[str, torch.Tensor]:
        return self._keep(self.base.reward(prev, state))

    def outputs(self, prev: TensorDictBase, state: TensorDictBase):
        return tuple(self._keep(part) for part in self.base.outputs(prev, state))

    def transition(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]):
        new, obs, adj, rew = self.base.transition(state, self.full_actions(state, actions))
        return new, self._keep(obs), self._keep(adj), self._keep(rew)

    def terminated(self, state: TensorDictBase) -> torch.Tensor:
        return self.base.terminated(state)

    def truncated(self, state: TensorDictBase) -> torch.Tensor:
        return self.base.truncated(state)

    def agent_mask(self, state: TensorDictBase) -> dict[str, torch.Tensor] | None:
        mask = self.base.agent_mask(state)
        return None if mask is None else self._keep(mask)

    def reward_bounds(self) -> tuple[list[float], list[float]]:
        return self.base.reward_bounds()

    def scripted_policy(self) -> TensorDictModuleBase:
        """The controller, acting for the learned groups (the run's scripted reference)."""
        return self._reference

    def return_upper_bound(self, state: TensorDictBase, max_steps: int) -> torch.Tensor | None:
        return self.base.return_upper_bound(state, max_steps)

    def validate_state(self, state: TensorDictBase, where: str = "state") -> None:
        self.base.validate_state(state, where)
