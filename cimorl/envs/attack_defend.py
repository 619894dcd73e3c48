"""Multi-team attackers-defenders (paper Sec. VII-B, Appendix "Multi-team Attackers-Defenders").

T teams (groups ``team_0 .. team_{T-1}``) of n agents each live in the box [-1, 1]^dim. Team t
owns a home region of radius ``home_radius`` around a centre ``d_t`` on the circle of radius
``home_distance`` at angle ``2 pi t / T`` (z = 0 in 3-D), the same centres every episode
(``random_seats=True``: at angle ``2 pi (t + k) / T``, ``k`` drawn per env at each reset, the
teams' cyclic order kept; a training augmentation, matches play the fixed seats). Agents
spawn uniformly in the cube of half-side ``spawn_extent`` around their own home centre (clamped to
the box), at rest, all alive.

**Cyclic opponent order.** For team s, opponent number m = 0 .. T-2 is team
``o(s, m) = (s + 1 + m) % T``: the next team counter-clockwise first. Every per-opponent quantity
(attack objectives, ``safe_areas`` slots, ``opponents`` slots) uses this order, so a policy shared
by all teams (self-play) sees the same *relative* layout from whichever team it plays.

**Objectives** of team s (K + 1 = T entries, K = T - 1 opponents):

* ``m = 0 .. T-2`` attack o(s, m): ``+rw_attack`` per step while the agent is inside that
  opponent's home region (``|p_i - d_o| < home_radius``);
* ``T - 1`` defence: ``-rw_defence`` (once per step, however many intruders) while an alive enemy
  is inside the agent's own home region and within the agent's ``sensing_radius`` (the Appendix's
  "detecting enemy penetration within its observation range");
* teammate collision: ``-rw_collision`` added to *every* objective while an alive teammate is
  closer than ``collision_radius``.

Only agents alive after the step receive a nonzero reward (a destroyed agent gets 0 from the step
in which it is destroyed on).

**Step** = ``events(state, dynamics(state, actions))``. ``dynamics``: alive agents follow the PD
double integrator (:class:`~cimorl.sim.dynamics.PDDynamics`) towards their position
reference; agents that are not alive do not move (position frozen, velocity 0, their actions
ignored). ``events``: at the new positions, every alive agent with an alive opponent (any other
team) closer than ``destroy_radius`` is destroyed and stops (velocity 0); destruction is
simultaneous, so both of a pair die (as do all agents of a cluster). Destroyed agents stay
inactive for the rest of the episode: masked in the TorchRL face (``(group, "mask")``),
terminated in the PettingZoo face, invisible to everyone and absent from the adjacency. The
episode terminates when fewer than two teams have an alive agent and is truncated at
``max_steps``. All comparisons with a radius are strict (``<``).

**Observation** of agent i of team s (batch ``[*B, n]`` per group), the Appendix's z_i plus the
agent's own position; a dead agent's observation is all zeros / False:

* ``velocity`` [dim], ``position`` [dim];
* ``safe_areas/rel_pos`` [T, dim] = p_i - d_k with k ordered ``[o(s, 0), .., o(s, T-2), s]``, so
  slot k belongs to objective k;
* ``teammates/rel_pos`` [n-1, dim] = p_i - p_j for the other teammates j in index order, and
  ``teammates/mask`` [n-1] bool: j alive and within ``sensing_radius`` (rel_pos zero where False);
* ``opponents/rel_pos`` [T-1, n, dim] = p_i - p_j for the agents j of team o(s, m) (slot m), and
  ``opponents/mask`` [T-1, n] bool: j alive and within ``sensing_radius`` (zero where False).

The adjacency of each group ``[*B, n, n]`` links alive teammates closer than ``comm_range``; no
self-loops; a dead agent's row and column are False.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from cimorl.envs._common import motion, scenario_from
from cimorl.envs._geometry import pairwise_distance
from cimorl.envs.configs import AttackDefendConfig
from cimorl.envs.heuristics import AttackDefendHeuristic
from cimorl.envs.opponents import ScriptedOpponents, configured_controller
from cimorl.envs.pettingzoo_env import ScenarioParallelEnv
from cimorl.envs.scenario import LeafSpec, Scenario, check_single
from cimorl.envs.torchrl_env import ScenarioEnv
from cimorl.sim.dynamics import PDDynamics

__all__ = [
    "AttackDefendConfig",
    "AttackDefendEnv",
    "AttackDefendParallelEnv",
    "AttackDefendScenario",
]


class AttackDefendScenario(Scenario):
    """Pure batched functions of the multi-team attackers-defenders scenario.

    Groups ``team_0 .. team_{T-1}``, n agents each, K + 1 = T objectives (module docstring).

    Objectives (:attr:`objective_names`): ``"attack team 1" .. "attack team T-1"``, then
    ``"defence"``. Attack objective m (0-based index m, named ``"attack team {m + 1}"``) of team
    s attacks its m-th opponent in the cyclic order, team ``o(s, m) = (s + 1 + m) % T``: for team
    0 that is literally team m + 1, the name; for team s it is the team ``m + 1`` places further
    counter-clockwise. :meth:`regions` gives the home regions.

    State (batch ``*B``): ``pos``/``vel`` [T, n, dim], ``alive`` [T, n] bool, ``home`` [T, dim]
    (home-region centres), ``step_count`` [] int64; optionally ``present`` [T, n] bool (a partial
    world of :meth:`state_from_observation`: an absent agent is not alive there, so it is inert
    and invisible, but the episode's termination counts it as possibly alive; without it every
    agent is present).

    Examples:
        >>> scenario = AttackDefendScenario(AttackDefendConfig())
        >>> state = scenario.reset((8,), torch.Generator().manual_seed(0))
        >>> actions = {g: torch.zeros(8, 5, 2) for g in scenario.group_names}
        >>> state = scenario.step(state, actions)
        >>> scenario.observe(state)["team_0"]["opponents", "rel_pos"].shape
        torch.Size([8, 5, 3, 5, 2])
        >>> scenario.reward(state, state)["team_1"].shape  # [*B, n, K + 1]
        torch.Size([8, 5, 4])
        >>> scenario.objective_names
        ('attack team 1', 'attack team 2', 'attack team 3', 'defence')
        >>> [r["label"] for r in scenario.regions(state[0])][:2]
        ['home of team 0', 'home of team 1']
    """

    encoder = "cimorl.modules.encoders:AttackDefendEncoder"

    def __init__(self, config: AttackDefendConfig | None = None) -> None:
        self.config = config = config or AttackDefendConfig()
        t, n = config.n_teams, config.n_agents
        self.n_teams = t
        self.group_names = tuple(f"team_{s}" for s in range(t))
        self.group_size = n
        self.num_objectives = t  # K + 1 with K = T - 1 opponents
        self.dim = config.dim
        self.max_steps = config.max_steps
        self.pd = PDDynamics(kp=config.kp, kd=config.kd, dt=config.dt)
        # opp[s, m] = o(s, m) = (s + 1 + m) % T: the cyclic opponent order  [T, T-1]
        self._opp = torch.tensor([[(s + 1 + m) % t for m in range(t - 1)] for s in range(t)])
        # safe-area slots of team s: its opponents in objective order, then itself  [T, T]
        self._areas = torch.cat([self._opp, torch.arange(t).unsqueeze(-1)], -1)
        # the slot of absolute team u in team s's slot order: areas[s, slot_of[s, u]] = u  [T, T]
        self._slot_of = self._areas.argsort(-1)
        # others[i] = teammates j != i in index order: the teammate slots  [n, n-1]
        self._others = torch.tensor(
            [[j for j in range(n) if j != i] for i in range(n)], dtype=torch.int64
        ).reshape(n, n - 1)
        # enemy[a, b]: flat agents a = s * n + i and b belong to different teams  [T*n, T*n]
        team = torch.arange(t).repeat_interleave(n)
        self._enemy = team.unsqueeze(-1) != team.unsqueeze(-2)
        # home centres, the same every episode  [T, dim]
        angle = 2.0 * math.pi * torch.arange(t, dtype=torch.float64) / t
        home = torch.zeros(t, config.dim, dtype=torch.float64)
        home[:, 0] = config.home_distance * torch.cos(angle)
        home[:, 1] = config.home_distance * torch.sin(angle)
        self._home = home.float()

    # ------------------------------------------------------------------ metadata
    @property
    def objective_names(self) -> tuple[str, ...]:
        """``("attack team 1", .., "attack team T-1", "defence")`` (cyclic order, class docstring)."""
        return (*(f"attack team {m}" for m in range(1, self.n_teams)), "defence")

    def regions(self, state: TensorDictBase) -> list[dict[str, Any]]:
        """One home region per team of ONE state: centre ``home[t]``, radius ``home_radius``."""
        check_single(state, f"{type(self).__name__}.regions")
        return [
            {
                "center": center,
                "radius": float(self.config.home_radius),
                "label": f"home of team {t}",
                "kind": "home",
            }
            for t, center in enumerate(state["home"].unbind(0))
        ]

    def scripted_policy(self) -> AttackDefendHeuristic:
        """:class:`~cimorl.envs.heuristics.AttackDefendHeuristic` for every team (half rush)."""
        c = self.config
        return AttackDefendHeuristic(
            self.group_names, rush=0.5, avoid_radius=3.0 * c.collision_radius
        )

    # ------------------------------------------------------------------ specs
    @property
    def state_leaves(self) -> dict[str, LeafSpec]:
        c = self.config
        t, n, d = c.n_teams, c.n_agents, c.dim
        return {
            "pos": LeafSpec((t, n, d), low=-1.0, high=1.0),
            "vel": LeafSpec((t, n, d)),
            "alive": LeafSpec((t, n), torch.bool),
            "home": LeafSpec((t, d), low=-1.0, high=1.0),
            "step_count": LeafSpec((), torch.int64, low=0),
        }

    @property
    def observation_leaves(self) -> dict[str, LeafSpec]:
        c = self.config
        t, n, d = c.n_teams, c.n_agents, c.dim
        return {
            "velocity": LeafSpec((d,)),
            "position": LeafSpec((d,), low=-1.0, high=1.0),
            "safe_areas/rel_pos": LeafSpec((t, d), low=-2.0, high=2.0),
            "teammates/rel_pos": LeafSpec((n - 1, d), low=-2.0, high=2.0),
            "teammates/mask": LeafSpec((n - 1,), torch.bool),
            "opponents/rel_pos": LeafSpec((t - 1, n, d), low=-2.0, high=2.0),
            "opponents/mask": LeafSpec((t - 1, n), torch.bool),
        }

    @property
    def local_state_leaves(self) -> dict[str, LeafSpec]:
        """What agent i of team s knows (``docs/experts.md``, "Decentralised experts"): its own
        position, velocity, ``alive`` flag and the step; the absolute positions and velocities of
        the teammates (slots as in the observation) and opponents (cyclic order) that it senses,
        with the observation's masks (within ``sensing_radius`` and alive: the destroyed are
        invisible, so a mask is also the sensed agent's alive flag; zero elsewhere)."""
        c = self.config
        t, n, d = c.n_teams, c.n_agents, c.dim
        return {
            "position": LeafSpec((d,), low=-1.0, high=1.0),
            "velocity": LeafSpec((d,)),
            "alive": LeafSpec((), torch.bool),
            "step_count": LeafSpec((), torch.int64, low=0),
            "teammates/position": LeafSpec((n - 1, d), low=-1.0, high=1.0),
            "teammates/velocity": LeafSpec((n - 1, d)),
            "teammates/mask": LeafSpec((n - 1,), torch.bool),
            "opponents/position": LeafSpec((t - 1, n, d), low=-1.0, high=1.0),
            "opponents/velocity": LeafSpec((t - 1, n, d)),
            "opponents/mask": LeafSpec((t - 1, n), torch.bool),
        }

    def local_state(
        self, state: TensorDictBase, observation: Mapping[str, TensorDictBase] | None = None
    ) -> dict[str, TensorDict]:
        """Each team's ``[*B, n]`` of :attr:`local_state_leaves` (gathers, no loop over agents)."""
        c = self.config
        t, n = c.n_teams, c.n_agents
        obs = observation or self.observe(state)
        pos, vel, batch = state["pos"], state["vel"], state.batch_size  # [*B, T, n, d]
        dev = pos.device
        others, opp = self._others.to(dev), self._opp.to(dev)
        groups = self.group_names
        mates = torch.stack([obs[g]["teammates", "mask"] for g in groups], -3)  # [*B,T,n,n-1]
        opps = torch.stack([obs[g]["opponents", "mask"] for g in groups], -4)  # [*B,T,n,T-1,n]
        seen_mates = mates.unsqueeze(-1).to(pos.dtype)
        seen_opps = opps.unsqueeze(-1).to(pos.dtype)
        local = TensorDict(
            {
                "position": pos,
                "velocity": vel,
                "alive": state["alive"],
                "step_count": state["step_count"][..., None, None].expand(*batch, t, n).clone(),
                "teammates": {
                    "position": pos[..., others, :] * seen_mates,
                    "velocity": vel[..., others, :] * seen_mates,
                    "mask": mates,
                },
                "opponents": {
                    "position": pos[..., opp, :, :].unsqueeze(-4) * seen_opps,
                    "velocity": vel[..., opp, :, :].unsqueeze(-4) * seen_opps,
                    "mask": opps,
                },
            },
            batch_size=(*batch, t, n),
            device=state.device,
        )
        return self._by_group(local, len(batch))

    def state_from_observation(self, local_state: Mapping[str, TensorDictBase]) -> TensorDict:
        """Every agent's partial world ``[*B, T n]`` (world ``s n + i``: agent i of team s):
        itself, and the teammates and opponents it senses, alive at their sensed states; every
        other agent absent (``present`` and ``alive`` False, at the origin, at rest); the homes
        are the scenario's fixed centres (refused with ``random_seats``: a vehicle's local state
        does not say which seat its team has)."""
        batch = self.check_local_state(local_state, f"{type(self).__name__}.state_from_observation")
        c = self.config
        if c.random_seats:
            raise ValueError(
                f"{type(self).__name__}.state_from_observation: random_seats=True moves the homes "
                "every episode and the local state does not carry them; plan on a scenario with "
                "random_seats=False (the fixed seats a match plays)"
            )
        t, n, d = c.n_teams, c.n_agents, c.dim
        ls = torch.stack([local_state[g] for g in self.group_names], len(batch))  # [*B, T, n]
        own = ls["position"]
        dev = own.device
        rows = torch.arange(n, device=dev)
        diag, slots = (rows, rows), (rows.unsqueeze(-1), self._others.to(dev))
        lead = (*batch, t, n)  # world (s, i)

        def team(mine: torch.Tensor, theirs: torch.Tensor, tail) -> torch.Tensor:
            """The own team ``[*B, T, n(world), n(agent), *tail]``: i itself, its sensed mates."""
            out = mine.new_zeros(*lead, n, *tail)
            rest = (slice(None),) * len(tail)
            out[(..., *slots, *rest)] = theirs
            out[(..., *diag, *rest)] = mine
            return out

        def absolute(slot_first: torch.Tensor, tail) -> torch.Tensor:
            """``[*B, T, n, T(slot), n, *tail]`` in slot order -> absolute team order."""
            index = self._slot_of.to(dev)[
                (slice(None), None, slice(None)) + (None,) * (1 + len(tail))
            ]
            index = index.expand(*slot_first.shape)
            return slot_first.gather(-2 - len(tail), index)

        def world(key: str, own_value: torch.Tensor, tail) -> torch.Tensor:
            mates = team(own_value, ls["teammates", key], tail)
            both = torch.cat(
                [ls["opponents", key], mates.unsqueeze(-2 - len(tail))], -2 - len(tail)
            )
            return absolute(both, tail).flatten(len(batch), len(batch) + 1)

        me = ls["alive"]
        present = world("mask", torch.ones_like(me), ())
        alive = world("mask", me, ())
        home = self._home.to(dev).expand(*batch, t * n, t, d)
        return TensorDict(
            {
                "pos": world("position", own, (d,)),
                "vel": world("velocity", ls["velocity"], (d,)),
                "alive": alive,
                "home": home.clone(),
                "step_count": ls["step_count"].flatten(len(batch), len(batch) + 1),
                "present": present,
            },
            batch_size=(*batch, t * n),
            device=ls.device,
        )

    def reward_bounds(self) -> tuple[list[float], list[float]]:
        c = self.config
        low = [-c.rw_collision] * (c.n_teams - 1) + [-c.rw_defence - c.rw_collision]
        high = [c.rw_attack] * (c.n_teams - 1) + [0.0]
        return low, high

    def return_upper_bound(self, state: TensorDictBase, max_steps: int) -> torch.Tensor:
        """Attack m: ``rw_attack`` at every remaining step (inside that opponent's home all
        episode, a loose bound: the flight there is not subtracted); defence: 0."""
        c = self.config
        steps = (max_steps - state["step_count"]).clamp_min(0).to(torch.float32)  # [*B]
        attack = (steps * c.rw_attack).unsqueeze(-1).expand(*steps.shape, c.n_teams - 1)
        return torch.cat([attack, torch.zeros_like(attack[..., :1])], -1)

    # ------------------------------------------------------------------ core
    def reset(
        self,
        batch_shape: torch.Size | tuple[int, ...],
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ) -> TensorDict:
        c = self.config
        batch_shape = torch.Size(batch_shape)
        t, n, d = c.n_teams, c.n_agents, c.dim
        centres = self._home.to(device)  # [T, d]
        noise = torch.rand(*batch_shape, t, n, d, generator=generator, device=device)
        if c.random_seats:  # team t takes seat (t + k) % T, the same k for every team of an env
            k = torch.randint(t, batch_shape, generator=generator, device=device)  # [*B]
            home = centres[(torch.arange(t, device=device) + k.unsqueeze(-1)) % t]  # [*B, T, d]
        else:
            home = centres.expand(*batch_shape, t, d).clone()  # [*B, T, d]
        pos = (home.unsqueeze(-2) + (2.0 * noise - 1.0) * c.spawn_extent).clamp(-1.0, 1.0)
        return TensorDict(
            {
                "pos": pos,
                "vel": torch.zeros_like(pos),
                "alive": torch.ones(*batch_shape, t, n, dtype=torch.bool, device=device),
                "home": home,
                "step_count": torch.zeros(batch_shape, dtype=torch.int64, device=device),
            },
            batch_size=batch_shape,
            device=device,
        )

    def dynamics(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]) -> TensorDict:
        """PD motion of the alive agents; the others stay frozen (same position, zero velocity)."""
        pos, vel, step_count = self._move(state, actions)
        vel = torch.where(state["alive"].unsqueeze(-1), vel, torch.zeros_like(vel))
        return TensorDict(
            {"pos": pos, "vel": vel, "step_count": step_count},
            batch_size=state.batch_size,
            device=state.device,
        )

    def events(self, state: TensorDictBase, moved: TensorDictBase) -> TensorDict:
        """Mutual destruction at the moved positions; the destroyed stop (zero velocity)."""
        return self._events(state, *motion(moved, f"{type(self).__name__}.events"))

    def step(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]) -> TensorDict:
        """``events(state, dynamics(state, actions))``, without building the motion TensorDict."""
        return self._events(state, *self._move(state, actions))

    def _move(
        self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The motion as plain tensors ``(pos, vel, step_count)``; the dead agents' velocity is
        left to :meth:`_events` (which zeroes it with the destroyed ones')."""
        ref = torch.stack([actions[g] for g in self.group_names], -3).clamp(-1.0, 1.0)
        live = state["alive"].unsqueeze(-1)  # [*B, T, n, 1]
        pos, vel = self.pd(state["pos"], state["vel"], ref)  # [*B, T, n, d]
        pos = torch.where(live, pos, state["pos"])
        return pos, vel, state["step_count"] + 1

    def _events(
        self,
        state: TensorDictBase,
        pos: torch.Tensor,
        vel: torch.Tensor,
        step_count: torch.Tensor,
    ) -> TensorDict:
        """The next state: mutual destruction at ``pos``; dead and destroyed agents stop."""
        c = self.config
        t, n = c.n_teams, c.n_agents
        alive = state["alive"]  # [*B, T, n]
        # mutual destruction at the new positions, over all T * n agents at once
        flat = pos.flatten(-3, -2)  # [*B, T*n, d]
        dist = pairwise_distance(flat)  # [*B, T*n, T*n]
        enemy = self._enemy.to(pos.device)  # [T*n, T*n]
        a = alive.flatten(-2)  # [*B, T*n]
        hit = (dist < c.destroy_radius) & enemy & a.unsqueeze(-1) & a.unsqueeze(-2)
        alive = alive & ~hit.any(-1).unflatten(-1, (t, n))
        vel = torch.where(alive.unsqueeze(-1), vel, torch.zeros_like(vel))
        new = TensorDict(
            {
                "pos": pos,
                "vel": vel,
                "alive": alive,
                "home": state["home"],
                "step_count": step_count,
            },
            batch_size=state.batch_size,
            device=state.device,
        )
        present = state.get("present", None)
        if present is not None:
            new["present"] = present
        return new

    def observe(self, state: TensorDictBase) -> dict[str, TensorDict]:
        geo = self._geometry(state)
        return self._split_obs(self._observe_from(state, geo), state)

    def adjacency(self, state: TensorDictBase) -> dict[str, torch.Tensor]:
        adj = self._adjacency_from(state, self._geometry(state))
        return self._by_group(adj, -3)

    def reward(self, prev: TensorDictBase, state: TensorDictBase) -> dict[str, torch.Tensor]:
        """Each team's ``[*B, n, K + 1]`` reward; every term depends on ``state`` alone."""
        rew = self._reward_from(state, self._geometry(state))
        return self._by_group(rew, -3)

    def outputs(
        self, prev: TensorDictBase, state: TensorDictBase
    ) -> tuple[dict[str, TensorDict], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """``observe``, ``adjacency`` and ``reward`` at once, sharing one distance computation."""
        geo = self._geometry(state)
        obs = self._split_obs(self._observe_from(state, geo), state)
        adj = self._adjacency_from(state, geo)
        rew = self._reward_from(state, geo)
        return obs, self._by_group(adj, -3), self._by_group(rew, -3)

    def terminated(self, state: TensorDictBase) -> torch.Tensor:
        """Fewer than two teams with an agent alive (or, in a partial world, absent: unknown)."""
        alive = state["alive"]
        present = state.get("present", None)
        if present is not None:
            alive = alive | ~present
        return alive.any(-1).sum(-1) < 2

    def agent_mask(self, state: TensorDictBase) -> dict[str, torch.Tensor]:
        return self._by_group(state["alive"], -2)

    # ------------------------------------------------------------------ parts
    def _geometry(self, state: TensorDictBase) -> dict[str, torch.Tensor]:
        """The all-pairs differences and distances (computed once), in each team's objective frame.

        For team s, team slot k = 0 .. T-1 is team ``areas[s, k]``: the opponents o(s, 0 .. T-2)
        in objective order, then s itself (slot T-1). Every agent of team s is compared with all
        T * n agents in that order, so the opponent sets are the slice ``[..., :T-1, :]`` and the
        own team the slot ``T-1``. The agent-to-home distances (T * n * T, small) are computed
        beside it, in slot order and in team order (for the intruders of each home).
        """
        pos, home, alive = state["pos"], state["home"], state["alive"]
        t, n = self.config.n_teams, self.config.n_agents
        dev = pos.device
        areas = self._areas.to(dev)  # [T, T]
        opp = self._opp.to(dev)  # [T, T-1]
        s_idx = torch.arange(t, device=dev)
        pos_ord = pos[..., areas, :, :]  # [*B, T(s), T(k), n, d]
        # p_si - p_j for agent j of team areas[s, k]  [*B, T, n, T, n, d]
        diff = pos.unsqueeze(-2).unsqueeze(-2) - pos_ord.unsqueeze(-4)
        # p_si - d_k for the safe areas in slot order  [*B, T, n, T, d]
        rel_home = pos.unsqueeze(-2) - home[..., areas, :].unsqueeze(-3)
        # |p_tj - d_s| of the agents of opponent slot m of team s: who is inside home s
        raw_home = (pos.unsqueeze(-2) - home[..., None, None, :, :]).norm(dim=-1)  # [*B, T, n, T]
        intrusion = raw_home[
            ..., opp[:, :, None], torch.arange(n, device=dev), s_idx[:, None, None]
        ]
        return {
            "diff": diff,
            "dist": diff.norm(dim=-1),  # [*B, T, n, T, n]
            "rel_home": rel_home,
            "dist_home": rel_home.norm(dim=-1),  # [*B, T, n, T] by slot
            "home_dist_opp": intrusion,  # [*B, T(s), T-1(m), n(j)]
            "alive_ord": alive[..., areas, :],  # [*B, T, T, n] by slot
        }

    def _adjacency_from(self, state: TensorDictBase, geo: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[*B, T, n, n]`` bool: alive teammates closer than ``comm_range``, no self-loops."""
        team_dist = geo["dist"][..., -1, :]  # own team: slot T-1  [*B, T, n, n]
        alive = state["alive"]
        n = alive.shape[-1]
        eye = torch.eye(n, dtype=torch.bool, device=alive.device)
        return (
            (team_dist < self.config.comm_range) & ~eye & alive.unsqueeze(-1) & alive.unsqueeze(-2)
        )

    def _observe_from(self, state: TensorDictBase, geo: dict[str, torch.Tensor]) -> TensorDict:
        """All teams' observations as one TensorDict of batch ``[*B, T, n]``."""
        c = self.config
        n = c.n_agents
        alive = state["alive"]  # [*B, T, n]
        dev = alive.device
        diff, dist, alive_ord = geo["diff"], geo["dist"], geo["alive_ord"]
        me = alive.unsqueeze(-1)  # [*B, T, n, 1]
        # teammates: slot T-1, the other agents j = others[i]  -> [*B, T, n, n-1]
        rows, others = torch.arange(n, device=dev).unsqueeze(-1), self._others.to(dev)
        mate_rel = diff[..., -1, :, :][..., rows, others, :]
        mate_alive = alive[..., others]  # alive[s, others[i]]  [*B, T, n, n-1]
        mate_mask = (dist[..., -1, :][..., rows, others] < c.sensing_radius) & mate_alive & me
        mate_rel = mate_rel * mate_mask.unsqueeze(-1)
        # opponents: slots 0 .. T-2  -> [*B, T, n, T-1, n]
        opp_mask = dist[..., :-1, :] < c.sensing_radius
        opp_mask = opp_mask & alive_ord[..., :-1, :].unsqueeze(-3) & me.unsqueeze(-1)
        opp_rel = diff[..., :-1, :, :] * opp_mask.unsqueeze(-1)
        live = me.to(diff.dtype)  # [*B, T, n, 1]
        return TensorDict(
            {
                "velocity": state["vel"] * live,
                "position": state["pos"] * live,
                "safe_areas": {"rel_pos": geo["rel_home"] * live.unsqueeze(-1)},
                "teammates": {"rel_pos": mate_rel, "mask": mate_mask},
                "opponents": {"rel_pos": opp_rel, "mask": opp_mask},
            },
            batch_size=alive.shape,
            device=state.device,
        )

    def _reward_from(self, state: TensorDictBase, geo: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[*B, T, n, K + 1]``: attack objectives in cyclic order, then defence."""
        c = self.config
        alive = state["alive"]  # [*B, T, n]
        dist, dtype = geo["dist"], geo["dist"].dtype
        # attack: inside the home region of opponent o(s, m)  [*B, T, n, T-1]
        attack = (geo["dist_home"][..., :-1] < c.home_radius).to(dtype) * c.rw_attack
        # defence: an alive enemy inside my home region and within my sensing radius
        intruder = (geo["home_dist_opp"] < c.home_radius) & geo["alive_ord"][..., :-1, :]
        seen = (dist[..., :-1, :] < c.sensing_radius) & intruder.unsqueeze(-3)  # [*B,T,n,T-1,n]
        defence = seen.flatten(-2).any(-1).to(dtype).unsqueeze(-1) * c.rw_defence  # penalty
        # teammate collision, on every objective
        team_dist = dist[..., -1, :]  # [*B, T, n, n]
        n = team_dist.shape[-1]
        eye = torch.eye(n, dtype=torch.bool, device=alive.device)
        close = (team_dist < c.collision_radius) & ~eye & alive.unsqueeze(-2)
        collision = close.any(-1).to(dtype).unsqueeze(-1) * c.rw_collision  # penalty
        # (subtracting the penalties keeps the zeros +0.0)
        reward = torch.cat([attack, 0.0 - defence], -1) - collision
        return torch.where(alive.unsqueeze(-1), reward, torch.zeros_like(reward))

    def _split_obs(self, obs: TensorDict, state: TensorDictBase) -> dict[str, TensorDict]:
        """One TensorDict ``[*B, n]`` per group (views of the ``[*B, T, n]`` one)."""
        return self._by_group(obs, len(state.batch_size))

    def _by_group(self, x, dim: int) -> dict:
        """Split the team dim ``dim`` of a tensor or TensorDict into one entry per group."""
        return dict(zip(self.group_names, x.unbind(dim), strict=True))


def _scenario(
    config: AttackDefendConfig | None,
    options: dict,
    where: str,
    scripted_teams: int = 0,
    script: Mapping[str, Any] | None = None,
) -> AttackDefendScenario | ScriptedOpponents:
    """The scenario of a face; with ``scripted_teams`` its last teams played by the script."""
    scenario = scenario_from(AttackDefendScenario, AttackDefendConfig, config, options, where)
    t = scenario.n_teams
    if isinstance(scripted_teams, bool) or not isinstance(scripted_teams, int):
        raise ValueError(f"{where}: scripted_teams must be an integer, got {scripted_teams!r}")
    if not 0 <= scripted_teams < t:
        raise ValueError(
            f"{where}: scripted_teams must be in [0, n_teams - 1] = [0, {t - 1}] (one team at "
            f"least is learned), got {scripted_teams}"
        )
    if not scripted_teams:
        if script:
            raise ValueError(f"{where}: script options {dict(script)} need scripted_teams >= 1")
        return scenario
    try:
        controller = configured_controller(scenario.scripted_policy(), script)
    except ValueError as err:
        raise ValueError(f"{where}: script {err}") from None
    return ScriptedOpponents(scenario, scenario.group_names[t - scripted_teams :], controller)


class AttackDefendEnv(ScenarioEnv):
    """The multi-team attackers-defenders scenario as a batched TorchRL env.

    One group per team (``"team_0"`` ... ``"team_{T-1}"``), each of n agents, with the keys of
    :class:`~cimorl.envs.torchrl_env.ScenarioEnv` plus ``(group, "mask")`` ``[num_envs, n]``: the
    agents still alive. Keyword options are the fields of :class:`AttackDefendConfig` (an unknown
    one raises). ``scripted_teams=m`` has the last m teams played by the scripted controller
    (:class:`~cimorl.envs.opponents.ScriptedOpponents`; ``script`` overrides
    :class:`~cimorl.envs.heuristics.AttackDefendHeuristic`'s arguments, e.g. ``{"rush": 0.8}``):
    the env's groups are then the first ``T - m`` teams only, trained against the script.

    Examples:
        >>> env = AttackDefendEnv(num_envs=16, seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "team_0", "reward"].shape  # [num_envs, T, n, K + 1]
        torch.Size([16, 3, 5, 4])
    """

    def __init__(
        self,
        num_envs: int = 1,
        device: torch.device | str | None = "cpu",
        seed: int | None = None,
        validate_actions: bool = True,
        config: AttackDefendConfig | None = None,
        local_state: bool = False,
        scripted_teams: int = 0,
        script: Mapping[str, Any] | None = None,
        **options,
    ) -> None:
        super().__init__(
            _scenario(config, options, type(self).__name__, scripted_teams, script),
            num_envs,
            device,
            seed,
            validate_actions,
            local_state,
        )


class AttackDefendParallelEnv(ScenarioParallelEnv):
    """The multi-team attackers-defenders scenario as a PettingZoo ``ParallelEnv`` (MOMAland rewards).

    Agents are ``team_{s}_{i}``; rewards are vectors of K + 1 = T entries (attack objectives in the
    cyclic opponent order, then defence). Destroyed agents are terminated and leave ``agents``
    (PettingZoo's rule); with ``keep_inactive=True`` they stay in ``agents`` until the episode ends,
    with frozen observations and zero rewards, which MOMAland's wrappers need
    (:class:`~cimorl.envs.pettingzoo_env.ScenarioParallelEnv`).

    Flat observation of one agent (``flatten=True``), T teams of n agents:
    ``[velocity (dim), position (dim), safe_areas/rel_pos (T*dim), teammates/rel_pos ((n-1)*dim),
    teammates/mask (n-1), opponents/rel_pos ((T-1)*n*dim), opponents/mask ((T-1)*n)]``, each leaf
    flattened C-order (``opponents`` slot m, agent j at ``(m * n + j) * dim``), masks as 0/1;
    ``observation_layout()`` gives the slices. ``scripted_teams`` and ``script`` as in
    :class:`AttackDefendEnv` (the scripted teams' agents are not PettingZoo agents).
    """

    metadata = {"render_modes": [], "name": "cimorl_attack_defend_v0"}

    def __init__(
        self,
        flatten: bool = True,
        device: str = "cpu",
        config: AttackDefendConfig | None = None,
        keep_inactive: bool = False,
        local_state: bool = False,
        scripted_teams: int = 0,
        script: Mapping[str, Any] | None = None,
        **options,
    ) -> None:
        super().__init__(
            _scenario(config, options, type(self).__name__, scripted_teams, script),
            flatten,
            device,
            keep_inactive,
            local_state,
        )
