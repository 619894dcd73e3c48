"""The scenario's scripted controller as an expert: a guide to start PPO from, not a planner.

:class:`ScriptedExpert` answers the experts' call (``{g: {"expert_loc", "expert_scale"}}`` for
every privileged state) with the scenario's scripted controller
(:meth:`~cimorl.envs.Scenario.scripted_policy`, decentralised: each agent's own observation)
and a fixed standard deviation. Trained with ``algo.expert_schedule=guide`` the expert term
comes first and PPO takes over (``algo=cimorl_guided``): the policy starts from the script's safe,
delivering behaviour and the weights then move it away where they pay (docs/experts.md).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase

from cimorl.envs.heuristics import ROLES
from cimorl.experts._base import ExpertPolicy, Planner
from cimorl.objectives.pareto import ParetoArchive

__all__ = ["ScriptedExpert"]


class ScriptedExpert(Planner):
    """``expert_loc`` = the scripted controller's action, ``expert_scale`` = ``std`` (per agent).

    Args:
        scenario: a scenario whose :meth:`scripted_policy` is not ``None``.
        policies: one :class:`ExpertPolicy` per group (checked like every planner's; unused: the
            script does not read the networks).
        archive: the Pareto archive (unused: the script does not score plans).
        gamma: discount (unused; checked like every planner's).
        std: the expert's standard deviation, ``> 0``.
        preference: ``!= 0`` makes the script weight-aware (the script's own ``preference``,
            :class:`~cimorl.envs.heuristics.ResourceHeuristic`: ``> 0`` reads a weight as
            importance, ``< 0`` as the Tchebycheff utility does): each agent's weights bend its
            choice, so the guide is a front, not one point. Refused for a script without it.
        ratio_floor: the script's ``ratio_floor`` (how far a near-zero weight can bend it);
            ``None`` keeps the script's own.
        roles: the script's ``roles`` (who rushes in
            :class:`~cimorl.envs.heuristics.AttackDefendHeuristic`; ``"distance"`` is a function
            of each agent's observation, so a shared policy can imitate it); ``None`` keeps the
            script's own. Refused for a script without it.
        max_states: states scripted per call at most (chunks, as every planner).

    Examples:
        >>> from cimorl.envs import ResourceAssignmentScenario
        >>> from cimorl.objectives import ParetoArchive
        >>> scenario = ResourceAssignmentScenario()
        >>> expert = ScriptedExpert(scenario, {"agents": None}, ParetoArchive(6), 0.99)
        >>> state = scenario.reset((3,), torch.Generator().manual_seed(0))
        >>> out = expert(state, {"agents": torch.full((3, 5, 6), 1 / 6)})
        >>> out["agents", "expert_loc"].shape, round(float(out["agents", "expert_scale"].max()), 6)
        (torch.Size([3, 5, 2]), 0.1)
    """

    name = "ScriptedExpert"

    def __init__(
        self,
        scenario,
        policies: Mapping[str, ExpertPolicy | None],
        archive: ParetoArchive,
        gamma: float = 0.99,
        *,
        std: float = 0.1,
        max_states: int = 1 << 16,
        risk: float = 0.5,
        preference: float = 0.0,
        ratio_floor: float | None = None,
        roles: str | None = None,
    ) -> None:
        super().__init__(scenario, policies, archive, gamma, risk)
        script = scenario.scripted_policy()
        if script is None:
            raise ValueError(
                f"{self.name}: {type(scenario).__name__} has no scripted controller "
                "(Scenario.scripted_policy() returned None)"
            )
        # a copy: the options below must not change the scenario's reference controller (a
        # scenario may hand out one instance, the run's scripted row)
        script = copy.deepcopy(script)
        if not std > 0.0:  # also rejects NaN
            raise ValueError(f"{self.name}: std must be > 0, got {std}")
        if not math.isfinite(preference):
            raise ValueError(f"{self.name}: preference must be a finite number, got {preference}")
        if ratio_floor is not None and not 0.0 < ratio_floor <= 1.0:  # also rejects NaN
            raise ValueError(f"{self.name}: ratio_floor must lie in (0, 1], got {ratio_floor}")
        if preference != 0.0:
            if not hasattr(script, "preference"):
                raise ValueError(
                    f"{self.name}: {type(script).__name__} ignores the weights (it has no "
                    f"'preference'); preference={preference} needs a weight-aware script"
                )
            script.preference = float(preference)
            if ratio_floor is not None:
                script.ratio_floor = float(ratio_floor)
        if roles is not None:
            if not hasattr(script, "roles"):
                raise ValueError(
                    f"{self.name}: {type(script).__name__} has no 'roles' (who rushes is an "
                    f"attacker-defender option); roles={roles!r} needs a script that has it"
                )
            if roles not in ROLES:
                raise ValueError(f"{self.name}: roles must be one of {ROLES}, got {roles!r}")
            script.roles = roles
        self.script, self.std = script, float(std)
        self.max_states = self._check_int("max_states", max_states)
        self.per_env = 1

    def _plan(self, state: TensorDictBase, weights: dict[str, torch.Tensor]) -> TensorDict:
        """:meth:`__call__` on a flat batch ``[E]``: one scripted step of every env."""
        obs = self.scenario.observe(state)  # {g: [E, N] observation}
        td = TensorDict(
            {
                g: TensorDict(
                    {"observation": obs[g], **({"weights": weights[g]} if g in weights else {})},
                    batch_size=obs[g].batch_size,
                )
                for g in obs
            },
            batch_size=state.batch_size,
            device=state.device,
        )
        acted = self.script(td)
        out = {}
        for g in self.groups:
            loc = acted[g, "action"]  # [E, N, dim]
            out[g] = TensorDict(
                {"expert_loc": loc, "expert_scale": torch.full_like(loc, self.std)},
                batch_size=loc.shape[:2],
            )
        return TensorDict(out, batch_size=state.batch_size, device=state.device)
