"""Decentralised experts: every agent plans in its own partial world, all agents in one call.

A vehicle at deployment knows its observation and its ``(group, "local_state")`` (its own state
and what it senses), not the privileged ``"state"``. :class:`DecentralisedPlanner` wraps a
centralised planner (:class:`~cimorl.experts.MOMPPI`, :class:`~cimorl.experts.MONTS`): the
scenario's :meth:`~cimorl.envs.scenario.Scenario.state_from_observation` builds one partial world
per agent (``[*B, G n]``), the wrapped planner plans all of them in ONE batched call (the worlds
are its env batch), and each agent keeps its own root action distribution from its own world.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase

from cimorl.experts._base import Planner

__all__ = ["DecentralisedPlanner"]


class DecentralisedPlanner:
    """``{g: local_state [*B, n]}`` + weights -> ``{g: {"expert_loc", "expert_scale"}}`` ``[*B, n, dim]``.

    In the world of agent i the agents present act and are scored with the weights of
    ``weights`` (each agent's own: what the weight exchange gives a vehicle about its
    neighbours); the absent ones weigh nothing (the scenario's agent mask).

    Args:
        planner: the centralised planner to run on the partial worlds; its scenario must have a
            local state (``local_state_leaves``).

    Attributes:
        in_keys: what it reads, ``[(g, "local_state") for g in groups]`` (a centralised
            planner's are ``["state"]``).

    Examples:
        >>> import torch
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.experts import MOMPPI, DecentralisedPlanner, ExpertPolicy
        >>> from cimorl.modules import make_resource_modules
        >>> from cimorl.objectives import ParetoArchive
        >>> _ = torch.manual_seed(0)
        >>> env = ResourceAssignmentEnv(num_envs=2, seed=0, local_state=True)
        >>> m = make_resource_modules(env)
        >>> archive = ParetoArchive(6)
        >>> _ = archive.insert(torch.randn(8, 6))
        >>> mppi = MOMPPI(env.scenario, {"agents": ExpertPolicy.from_modules(m)}, archive,
        ...               samples=8, horizon=2)
        >>> expert = DecentralisedPlanner(mppi)
        >>> expert.in_keys
        [('agents', 'local_state')]
        >>> td = env.reset()
        >>> out = expert(td, {"agents": torch.full((2, 5, 6), 1 / 6)})
        >>> out["agents", "expert_loc"].shape
        torch.Size([2, 5, 2])
    """

    def __init__(self, planner: Planner) -> None:
        if not isinstance(planner, Planner):
            raise ValueError(
                f"DecentralisedPlanner: expected a Planner (MOMPPI, MONTS), got "
                f"{type(planner).__name__}"
            )
        sc = planner.scenario
        if not sc.local_state_leaves:
            raise ValueError(
                f"DecentralisedPlanner: {type(sc).__name__} has no local state "
                "(local_state_leaves is empty): nothing to build partial worlds from"
            )
        self.planner, self.scenario, self.groups = planner, sc, planner.groups
        self.name = f"decentralised {planner.name}"
        self.in_keys = [(g, "local_state") for g in self.groups]

    @property
    def archive(self):
        """The wrapped planner's archive (its utopia and nadir score every world)."""
        return self.planner.archive

    def local_states(self, local_state: Mapping | TensorDictBase) -> dict[str, TensorDictBase]:
        """Each group's local state from ``{g: TensorDict}`` or a tensordict holding
        ``(g, "local_state")`` (an env's output)."""
        out = {}
        for g in self.groups:
            value = None
            if isinstance(local_state, TensorDictBase):
                value = local_state.get((g, "local_state"), None)
            if value is None and g in local_state.keys():
                value = local_state.get(g)
                if isinstance(value, TensorDictBase) and "observation" in value.keys():
                    value = None  # an env's output without local states
            if value is None:
                raise ValueError(
                    f"{self.name}: missing ({g!r}, 'local_state'); build the env with "
                    "local_state=True (it is off by default)"
                )
            out[g] = value
        return out

    @torch.no_grad()
    def __call__(
        self, local_state: Mapping | TensorDictBase, weights: Mapping[str, torch.Tensor]
    ) -> TensorDict:
        """Each agent's own root Gaussian ``[*B, n, dim]`` from its partial world.

        Args:
            local_state: each group's ``(g, "local_state")`` ``[*B, n, ...]``, as a mapping
                ``{g: TensorDict}`` or a tensordict holding those keys.
            weights: each group's current weights ``[*B, n, K]``.
        """
        sc = self.scenario
        local = self.local_states(local_state)
        worlds = sc.state_from_observation(local)  # [*B, G n], checks every local state
        batch, n, k = worlds.batch_size[:-1], sc.group_size, sc.num_objectives
        flat = self.planner.flat_weights(weights, batch)  # {g: [prod B, n, K]}
        g_n = worlds.batch_size[-1]
        world_w = {g: w.reshape(*batch, 1, n, k).expand(*batch, g_n, n, k) for g, w in flat.items()}
        planned = self.planner(worlds, world_w)  # {g: [*B, G n, n, dim]}, one batched call
        out = {}
        for index, g in enumerate(self.groups):
            mine = planned[g][..., index * n : (index + 1) * n, :]  # world of agent i: [*B, n, n]
            out[g] = TensorDict(
                {key: _own(mine.get(key)) for key in ("expert_loc", "expert_scale")},
                batch_size=(*batch, n),
            )
        return TensorDict(out, batch_size=batch, device=worlds.device)


def _own(x: torch.Tensor) -> torch.Tensor:
    """Agent i's entry of world i: ``[*B, n(world), n(agent), dim]`` -> ``[*B, n, dim]``."""
    return x.diagonal(dim1=-3, dim2=-2).movedim(-1, -2)
