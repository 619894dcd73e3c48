"""Multi-resource assignment (paper Sec. VII-A, Appendix "Network Architectures and Reward Structures").

N agents carry integer supplies ``so_i`` of r resource types to K consumers with integer demands
``de_k``. An agent inside the radius ``R_k`` of a consumer that still demands something it carries
delivers there; supply and demand both decrease. Objectives, in the Appendix's order (K + 2):

* ``0 .. K-1`` delivery to consumer k: ``RW_ik`` on a delivery at k; while the agent carries
  something k still demands and is outside ``R_k``, the shaping ``beta (|p^{t-1} - ds_k| -
  |p^t - ds_k|)``; 0 when it carries nothing k still demands (the Appendix's literal "otherwise
  RW_ik" would pay agents with nothing to deliver; its text says the reward is for a delivery).
* ``K`` collision: ``-RW_cl`` when another agent is closer than ``R_cl``, else
  ``gamma_cl (min_j |p_i - p_j| - 3 R_cl)`` when the nearest is closer than ``3 R_cl``, else 0.
* ``K + 1`` connectivity: ``-RW_co`` when agent i's adjacency row is empty.

The paper's team-size figure calls connectivity "objective 6" with K = 4: it counts from 1.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from cimorl.envs._common import motion, scenario_from
from cimorl.envs._geometry import PairDifference, PairSum
from cimorl.envs.configs import ResourceAssignmentConfig
from cimorl.envs.heuristics import ResourceHeuristic, keep_in_range
from cimorl.envs.pettingzoo_env import ScenarioParallelEnv
from cimorl.envs.scenario import LeafSpec, Scenario, check_single
from cimorl.envs.torchrl_env import ScenarioEnv
from cimorl.sim.dynamics import PDDynamics

__all__ = [
    "ResourceAssignmentConfig",
    "ResourceAssignmentEnv",
    "ResourceAssignmentParallelEnv",
    "ResourceAssignmentScenario",
]


class ResourceAssignmentScenario(Scenario):
    """Pure batched functions of the multi-resource assignment scenario (one group, ``"agents"``).

    State (batch ``*B``): ``pos``/``vel`` [N, dim], ``supply`` [N, r] int64, ``demand`` [K, r]
    int64, ``consumer_pos`` [K, dim], ``delivered`` [N, K] bool (deliveries of the last step),
    ``step_count`` [] int64; optionally ``present`` [N] bool (a partial world of
    :meth:`state_from_observation`: absent agents are nobody's teammate or neighbour, never
    collide, deliver nothing, get a zero reward and are out of the agent mask; without it every
    agent is present).

    Observation of agent i (batch ``[*B, N]``), the Appendix's z_i plus the agent's own position:
    ``velocity`` [dim], ``position`` [dim], ``consumers/rel_pos`` [K, dim] = p_i - ds_k,
    ``consumers/resources`` [K, r] = sd_ik (so_i + de_k), ``teammates/rel_pos`` [N-1, dim] =
    p_i - p_j (zero where masked), ``teammates/mask`` [N-1] bool (j within ``sensing_radius``);
    teammate slots list the other agents in index order.

    Objectives (:attr:`objective_names`): ``"consumer 1" .. "consumer K"``, ``"collision"``,
    ``"connectivity"``; :meth:`regions` gives the consumers' delivery discs.

    Examples:
        >>> scenario = ResourceAssignmentScenario(ResourceAssignmentConfig())
        >>> state = scenario.reset((8,), torch.Generator().manual_seed(0))
        >>> state = scenario.step(state, {"agents": torch.zeros(8, 5, 2)})
        >>> scenario.observe(state)["agents"]["consumers", "rel_pos"].shape
        torch.Size([8, 5, 4, 2])
        >>> moved = scenario.dynamics(state, {"agents": torch.zeros(8, 5, 2)})  # motion only
        >>> sorted(moved.keys())
        ['pos', 'step_count', 'vel']
        >>> scenario.events(state, moved)["supply"].shape  # deliveries at the moved positions
        torch.Size([8, 5, 3])
        >>> scenario.observation_from_state(state)["agents", "adjacency"].shape
        torch.Size([8, 5, 5])
        >>> scenario.objective_names[-2:]
        ('collision', 'connectivity')
    """

    group_names = ("agents",)
    encoder = "cimorl.modules.encoders:ResourceEncoder"

    def __init__(self, config: ResourceAssignmentConfig | None = None) -> None:
        self.config = config = config or ResourceAssignmentConfig()
        self.group_size = config.n_agents
        self.num_objectives = config.n_consumers + 2
        self.dim = config.dim
        self.max_steps = config.max_steps
        self.pd = PDDynamics(kp=config.kp, kd=config.kd, dt=config.dt)
        n, k = config.n_agents, config.n_consumers
        # teammate slots: agent i's slot s holds j = others[i, s], the agents j != i in order
        others = torch.tensor([[j for j in range(n) if j != i] for i in range(n)])
        self._others = others.reshape(n, n - 1)  # [N, N-1]
        # the teammate distance of an absent agent: beyond every radius, finite (no 0 * inf)
        self._far = 1.0 + max(config.sensing_radius, config.comm_range, 3 * config.collision_radius)
        self._teammates = PairDifference(
            torch.arange(n).repeat_interleave(n - 1), others.flatten(), n, config.dim
        )
        # flat position of slot (i, s) in an [n, n] matrix, to write adjacency rows
        self._slot_in_matrix = (torch.arange(n).unsqueeze(-1) * n + others).flatten()
        # agent-consumer pairs (i, k) over the points cat(pos, consumer_pos)
        self._consumers = PairDifference(
            torch.arange(n).repeat_interleave(k), n + torch.arange(k).repeat(n), n + k, config.dim
        )
        self._type_bits = 2 ** torch.arange(config.n_resources)
        # so_i + de_k for every pair (i, k) over the rows of cat(supply, demand)
        self._supply_plus_demand = PairSum(
            torch.arange(n).repeat_interleave(k),
            n + torch.arange(k).repeat(n),
            n + k,
            config.n_resources,
        )

    # ------------------------------------------------------------------ metadata
    @property
    def objective_names(self) -> tuple[str, ...]:
        """``("consumer 1", .., "consumer K", "collision", "connectivity")``."""
        consumers = tuple(f"consumer {k + 1}" for k in range(self.config.n_consumers))
        return (*consumers, "collision", "connectivity")

    def regions(self, state: TensorDictBase) -> list[dict[str, Any]]:
        """One delivery disc per consumer of ONE state: ``consumer_pos[k]``, radius ``R_k``."""
        check_single(state, f"{type(self).__name__}.regions")
        return [
            {
                "center": center,
                "radius": float(self.config.consumer_radius),
                "label": f"consumer {k + 1}",
                "kind": "consumer",
            }
            for k, center in enumerate(state["consumer_pos"].unbind(0))
        ]

    def scripted_policy(self) -> ResourceHeuristic:
        """:class:`~cimorl.envs.heuristics.ResourceHeuristic` sized by this scenario's radii."""
        c = self.config
        return ResourceHeuristic(
            avoid_radius=3.0 * c.collision_radius,  # where the collision shaping starts
            keep_range=0.9 * min(c.comm_range, c.sensing_radius),
        )

    # ------------------------------------------------------------------ specs
    @property
    def state_leaves(self) -> dict[str, LeafSpec]:
        c = self.config
        n, k, r, d = c.n_agents, c.n_consumers, c.n_resources, c.dim
        return {
            "pos": LeafSpec((n, d), low=-1.0, high=1.0),
            "vel": LeafSpec((n, d)),
            "supply": LeafSpec((n, r), torch.int64, low=0),
            "demand": LeafSpec((k, r), torch.int64, low=0),
            "consumer_pos": LeafSpec((k, d), low=-1.0, high=1.0),
            "delivered": LeafSpec((n, k), torch.bool),
            "step_count": LeafSpec((), torch.int64, low=0),
        }

    @property
    def observation_leaves(self) -> dict[str, LeafSpec]:
        c = self.config
        n, k, r, d = c.n_agents, c.n_consumers, c.n_resources, c.dim
        return {
            "velocity": LeafSpec((d,)),
            "position": LeafSpec((d,), low=-1.0, high=1.0),
            "consumers/rel_pos": LeafSpec((k, d), low=-2.0, high=2.0),
            "consumers/resources": LeafSpec((k, r), low=0.0, motion="none"),  # at deliveries
            "teammates/rel_pos": LeafSpec((n - 1, d), low=-2.0, high=2.0),
            "teammates/mask": LeafSpec((n - 1,), torch.bool),
        }

    @property
    def local_state_leaves(self) -> dict[str, LeafSpec]:
        """What agent i knows (``docs/experts.md``, "Decentralised experts"): its own position,
        velocity, supply and the step; every consumer's position (fixed points, already in the
        observation) and the demand of those within ``sensing_radius`` (``consumers/mask``, zero
        elsewhere); the absolute positions and velocities of the teammates within
        ``sensing_radius`` (``teammates/mask``, the observation's; zero elsewhere)."""
        c = self.config
        n, k, r, d = c.n_agents, c.n_consumers, c.n_resources, c.dim
        return {
            "position": LeafSpec((d,), low=-1.0, high=1.0),
            "velocity": LeafSpec((d,)),
            "supply": LeafSpec((r,), torch.int64, low=0),
            "step_count": LeafSpec((), torch.int64, low=0),
            "consumers/position": LeafSpec((k, d), low=-1.0, high=1.0),
            "consumers/demand": LeafSpec((k, r), torch.int64, low=0),
            "consumers/mask": LeafSpec((k,), torch.bool),
            "teammates/position": LeafSpec((n - 1, d), low=-1.0, high=1.0),
            "teammates/velocity": LeafSpec((n - 1, d)),
            "teammates/mask": LeafSpec((n - 1,), torch.bool),
        }

    def local_state(
        self, state: TensorDictBase, observation: Mapping[str, TensorDictBase] | None = None
    ) -> dict[str, TensorDict]:
        """``{"agents": [*B, N]}`` of :attr:`local_state_leaves` (gathers, no loop over agents)."""
        c = self.config
        n, k = c.n_agents, c.n_consumers
        obs = (observation or self.observe(state))["agents"]
        pos, vel, batch = state["pos"], state["vel"], state.batch_size
        others = self._others.to(pos.device)
        mates = obs["teammates", "mask"]  # [*B, N, N-1]
        seen = mates.unsqueeze(-1).to(pos.dtype)
        sensed = obs["consumers", "rel_pos"].norm(dim=-1) < c.sensing_radius  # [*B, N, K]
        demand = state["demand"].unsqueeze(-3) * sensed.unsqueeze(-1)  # [*B, N, K, r]
        consumer_pos = state["consumer_pos"].unsqueeze(-3).expand(*batch, n, k, c.dim)
        return {
            "agents": TensorDict(
                {
                    "position": pos,
                    "velocity": vel,
                    "supply": state["supply"],
                    "step_count": state["step_count"].unsqueeze(-1).expand(*batch, n).clone(),
                    "consumers": {
                        "position": consumer_pos.clone(),
                        "demand": demand,
                        "mask": sensed,
                    },
                    "teammates": {
                        "position": pos[..., others, :] * seen,
                        "velocity": vel[..., others, :] * seen,
                        "mask": mates,
                    },
                },
                batch_size=(*batch, n),
                device=state.device,
            )
        }

    def state_from_observation(self, local_state: Mapping[str, TensorDictBase]) -> TensorDict:
        """Agent i's partial world ``[*B, N]`` (world i: agent i): itself at slot i with its
        supply, its sensed teammates at their slots with **no supply** (what they carry is
        unknown; their own plans are not simulated), the others absent (``present`` False,
        parked at the origin, at rest); every consumer at its position with the demand agent i
        senses (zero for the unsensed: it expects nothing from them); no delivery last step."""
        batch = self.check_local_state(local_state, f"{type(self).__name__}.state_from_observation")
        ls = local_state["agents"]
        c = self.config
        n, r, d = c.n_agents, c.n_resources, c.dim
        own = ls["position"]
        dev, dtype = own.device, own.dtype
        rows = torch.arange(n, device=dev)
        diag = (rows, rows)
        slots = (rows.unsqueeze(-1), self._others.to(dev))  # world i, slot of teammate s
        world = (*batch, n, n)

        def scatter(mine: torch.Tensor, theirs: torch.Tensor | None, tail, dt) -> torch.Tensor:
            out = torch.zeros(*world, *tail, dtype=dt, device=dev)
            if theirs is not None:
                out[(..., *slots) + (slice(None),) * len(tail)] = theirs
            out[(..., *diag) + (slice(None),) * len(tail)] = mine
            return out

        mask = ls["teammates", "mask"]
        present = scatter(torch.ones_like(own[..., 0], dtype=torch.bool), mask, (), torch.bool)
        return TensorDict(
            {
                "pos": scatter(own, ls["teammates", "position"], (d,), dtype),
                "vel": scatter(ls["velocity"], ls["teammates", "velocity"], (d,), dtype),
                "supply": scatter(ls["supply"], None, (r,), torch.int64),
                "demand": ls["consumers", "demand"],
                "consumer_pos": ls["consumers", "position"],
                "delivered": torch.zeros(*world, c.n_consumers, dtype=torch.bool, device=dev),
                "step_count": ls["step_count"],
                "present": present,
            },
            batch_size=(*batch, n),
            device=ls.device,
        )

    def reward_bounds(self) -> tuple[list[float], list[float]]:
        c = self.config
        # one step moves an agent by less than the box diagonal: that bounds the shaping
        shaping = c.beta * 2.0 * c.dim**0.5
        low = [-shaping] * c.n_consumers + [-c.rw_collision, -c.rw_connectivity]
        high = [max(c.rw_delivery, shaping)] * c.n_consumers + [0.0, 0.0]
        return low, high

    def return_upper_bound(self, state: TensorDictBase, max_steps: int) -> torch.Tensor:
        """Deliveries: every agent that carries something consumer k demands delivers there once
        (``RW``) after flying straight at it (the shaping telescopes to at most ``beta (|p_i -
        ds_k| - R_k)_+``), averaged over the agents; collision and connectivity: 0."""
        c = self.config
        _, dist = self._consumer_geometry(state["pos"], state["consumer_pos"])  # [*B, N, K]
        match = self._matches(state["supply"], state["demand"]).to(dist.dtype)
        shaping = c.beta * (dist - c.consumer_radius).clamp_min(0.0)
        deliveries = (match * (c.rw_delivery + shaping)).mean(-2)  # [*B, K]
        zeros = deliveries.new_zeros(*deliveries.shape[:-1], 2)
        return torch.cat([deliveries, zeros], -1)

    # ------------------------------------------------------------------ core
    def reset(self, batch_shape, generator=None, device=None) -> TensorDict:
        c = self.config
        batch_shape = torch.Size(batch_shape)
        n, k, r, d = c.n_agents, c.n_consumers, c.n_resources, c.dim
        kw = {"generator": generator, "device": device}

        def uniform(shape, extent):
            return (torch.rand(*batch_shape, *shape, **kw) * 2.0 - 1.0) * extent

        pos = uniform((n, d), c.spawn_extent)
        consumer_pos = uniform((k, d), c.consumer_extent)
        if c.supply is not None:
            supply = torch.tensor(c.supply, dtype=torch.int64, device=device)
            demand = torch.tensor(c.demand, dtype=torch.int64, device=device)
            supply = supply.expand(*batch_shape, n, r).clone()
            demand = demand.expand(*batch_shape, k, r).clone()
        else:
            # each agent carries 1..max_supply units of one random type
            kind = torch.randint(r, (*batch_shape, n), **kw)
            units = torch.randint(1, c.max_supply + 1, (*batch_shape, n), **kw)
            supply = torch.zeros(*batch_shape, n, r, dtype=torch.int64, device=device)
            supply.scatter_(-1, kind.unsqueeze(-1), units.unsqueeze(-1))
            # each agent's units are owed to one random consumer, plus extra demand
            owed_to = torch.randint(k, (*batch_shape, n), **kw)
            demand = torch.randint(c.extra_demand + 1, (*batch_shape, k, r), **kw)
            demand.view(-1, k * r).scatter_add_(
                -1, (owed_to * r + kind).view(-1, n), units.view(-1, n)
            )
        return TensorDict(
            {
                "pos": pos,
                "vel": torch.zeros_like(pos),
                "supply": supply,
                "demand": demand,
                "consumer_pos": consumer_pos,
                "delivered": torch.zeros(*batch_shape, n, k, dtype=torch.bool, device=device),
                "step_count": torch.zeros(batch_shape, dtype=torch.int64, device=device),
            },
            batch_size=batch_shape,
            device=device,
        )

    def dynamics(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]) -> TensorDict:
        """PD motion towards ``actions["agents"]``: ``pos``, ``vel``, ``step_count``."""
        pos, vel, step_count = self._move(state, actions)
        return TensorDict(
            {"pos": pos, "vel": vel, "step_count": step_count},
            batch_size=state.batch_size,
            device=state.device,
        )

    def events(self, state: TensorDictBase, moved: TensorDictBase) -> TensorDict:
        """Deliveries at the moved positions: supply, demand and ``delivered`` updated."""
        return self._events(state, *motion(moved, f"{type(self).__name__}.events"))[0]

    def step(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]) -> TensorDict:
        """``events(state, dynamics(state, actions))``, without building the motion TensorDict."""
        return self._events(state, *self._move(state, actions))[0]

    def adjacency(self, state: TensorDictBase) -> dict[str, torch.Tensor]:
        _, dist = self._teammates(state["pos"])
        dist = self._absent_far(state, dist.unflatten(-1, (self.group_size, -1)))
        return {"agents": self._adjacency_from(dist)}

    def observe(self, state: TensorDictBase) -> dict[str, TensorDict]:
        return self.outputs(state, state)[0]

    def reward(self, prev: TensorDictBase, state: TensorDictBase) -> dict[str, torch.Tensor]:
        return self.outputs(prev, state)[2]

    def agent_mask(self, state: TensorDictBase) -> dict[str, torch.Tensor] | None:
        """``present`` in a partial world (absent agents weigh nothing in a plan's score), else
        ``None``: every agent is always in play."""
        present = state.get("present", None)
        return None if present is None else {"agents": present}

    def terminated(self, state: TensorDictBase) -> torch.Tensor:
        if not self.config.terminate_on_completion:
            return torch.zeros(state.batch_size, dtype=torch.bool, device=state.device)
        return ~self._matches(state["supply"], state["demand"]).flatten(-2).any(-1)

    def outputs(
        self, prev: TensorDictBase, state: TensorDictBase
    ) -> tuple[dict[str, TensorDict], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """``observe(state)``, ``adjacency(state)`` and ``reward(prev, state)``, sharing geometry."""
        rel, dist = self._consumer_geometry(state["pos"], state["consumer_pos"])
        match = self._matches(prev["supply"], prev["demand"])
        return self._outputs(prev, state, match, rel, dist)

    def transition(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]):
        """``step`` then ``outputs`` in one pass (what the faces call): each quantity once."""
        new, match, rel, dist = self._events(state, *self._move(state, actions))
        return (new, *self._outputs(state, new, match, rel, dist))

    @property
    def guarded(self) -> bool:
        return self.config.keep_range is not None

    def guard(
        self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]
    ) -> Mapping[str, torch.Tensor]:
        """With ``keep_range``: each agent's reference, or its nearest sensed teammate's position
        where the reference would stretch that last link beyond ``keep_range``
        (:func:`~cimorl.envs.heuristics.keep_in_range`, from what the agent senses)."""
        if not self.guarded:
            return actions
        c = self.config
        n, pos = c.n_agents, state["pos"]
        mate_rel, mate_dist = self._teammates(pos)  # [*B, N(N-1), d], [*B, N(N-1)]
        mate_dist = self._absent_far(state, mate_dist.unflatten(-1, (n, n - 1)))
        mask = mate_dist < c.sensing_radius  # [*B, N, N-1]: the observation's teammates
        reference = actions["agents"]
        kept = keep_in_range(
            pos.to(reference.dtype),
            reference,
            mate_rel.unflatten(-2, (n, n - 1)).to(reference.dtype),
            mask,
            c.keep_range,
        )
        return {**actions, "agents": kept}

    def _move(
        self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The motion of :meth:`dynamics` as plain tensors ``(pos, vel, step_count)``."""
        reference = actions["agents"].clamp(-1.0, 1.0)
        if self.guarded:
            reference = self.guard(state, {"agents": reference})["agents"]
        pos, vel = self.pd(state["pos"], state["vel"], reference)
        return pos, vel, state["step_count"] + 1

    def _events(
        self,
        state: TensorDictBase,
        pos: torch.Tensor,
        vel: torch.Tensor,
        step_count: torch.Tensor,
    ) -> tuple[TensorDict, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The next state, and the matches / consumer geometry that the outputs reuse."""
        c = self.config
        supply, demand, ds = state["supply"], state["demand"], state["consumer_pos"]
        rel, dist = self._consumer_geometry(pos, ds)  # [*B, N, K, d], [*B, N, K]
        # an agent delivers to the nearest consumer within R_k that still demands what it carries
        match = self._matches(supply, demand)
        present = state.get("present", None)
        if present is not None:  # an absent agent delivers nothing
            match = match & present.unsqueeze(-1)
        new_supply, new_demand, delivered = _deliver(
            supply, demand, dist, match & (dist < c.consumer_radius)
        )
        new = TensorDict(
            {
                "pos": pos,
                "vel": vel,
                "supply": new_supply,
                "demand": new_demand,
                "consumer_pos": ds,
                "delivered": delivered,
                "step_count": step_count,
            },
            batch_size=state.batch_size,
            device=state.device,
        )
        if present is not None:
            new["present"] = present
        return new, match, rel, dist

    def _outputs(self, prev, state, match, cons_rel, cons_dist):
        """Observation, adjacency and reward of ``state`` given ``match`` = matches of ``prev``."""
        c = self.config
        n, k = c.n_agents, c.n_consumers
        pos, batch = state["pos"], state.batch_size
        mate_rel, mate_dist = self._teammates(pos)  # [*B, N(N-1), d], [*B, N(N-1)]
        mate_dist = self._absent_far(state, mate_dist.unflatten(-1, (n, n - 1)))
        adj = self._adjacency_from(mate_dist)
        # observation
        mask = mate_dist < c.sensing_radius  # [*B, N, N-1]
        mate_rel = mate_rel.unflatten(-2, (n, n - 1)) * mask.unsqueeze(-1)
        supply = state["supply"].to(pos.dtype)  # [*B, N, r]
        demand = state["demand"].to(pos.dtype)  # [*B, K, r]
        dot = supply @ demand.transpose(-1, -2)  # so_i . de_k, [*B, N, K]
        norms = supply.norm(dim=-1).unsqueeze(-1) * demand.norm(dim=-1).unsqueeze(-2)
        sd = dot / (norms + c.sd_eps)
        both = self._supply_plus_demand(torch.cat([supply, demand], -2))  # [*B, N*K, r]
        resources = both.unflatten(-2, (n, k)) * sd.unsqueeze(-1)
        obs = TensorDict(
            {
                "velocity": state["vel"],
                "position": pos,
                "consumers": {"rel_pos": cons_rel, "resources": resources},
                "teammates": {"rel_pos": mate_rel, "mask": mask},
            },
            batch_size=(*batch, n),
            device=state.device,
        )
        # reward: RW_ik on a delivery; shaping while carrying something k still demands, outside
        # R_k (a delivery happens inside R_k, so the two never overlap)
        _, prev_dist = self._consumer_geometry(prev["pos"], state["consumer_pos"])
        carrying = match & (cons_dist >= c.consumer_radius)
        deliver = state["delivered"] * c.rw_delivery + carrying * (c.beta * (prev_dist - cons_dist))
        # collision, from the nearest other agent
        nearest = mate_dist.amin(-1)  # [*B, N]
        near = nearest < 3 * c.collision_radius
        hit = nearest < c.collision_radius
        collision = (near & ~hit) * (c.gamma_collision * (nearest - 3 * c.collision_radius))
        collision = collision - hit * c.rw_collision
        # connectivity, from an empty adjacency row
        connectivity = (~adj.any(-1)) * -c.rw_connectivity
        reward = torch.cat([deliver, collision.unsqueeze(-1), connectivity.unsqueeze(-1)], -1)
        present = state.get("present", None)
        if present is not None:  # an absent agent earns nothing
            reward = torch.where(present.unsqueeze(-1), reward, torch.zeros_like(reward))
        return {"agents": obs}, {"agents": adj}, {"agents": reward}

    # ------------------------------------------------------------------ parts
    def _consumer_geometry(
        self, pos: torch.Tensor, ds: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``p_i - ds_k`` [*B, N, K, d] and its norm [*B, N, K]."""
        c = self.config
        rel, dist = self._consumers(torch.cat([pos, ds], -2))
        return rel.unflatten(-2, (c.n_agents, c.n_consumers)), dist.unflatten(
            -1, (c.n_agents, c.n_consumers)
        )

    def _absent_far(self, state: TensorDictBase, mate_dist: torch.Tensor) -> torch.Tensor:
        """Teammate-slot distances ``[*B, N, N-1]`` with pairs involving an absent agent moved
        beyond every radius (unsensed, unheard, no collision); unchanged without ``present``."""
        present = state.get("present", None)
        if present is None:
            return mate_dist
        both = present.unsqueeze(-1) & present[..., self._others.to(present.device)]
        return torch.where(both, mate_dist, torch.full_like(mate_dist, self._far))

    def _adjacency_from(self, mate_dist: torch.Tensor) -> torch.Tensor:
        """Adjacency [*B, N, N] (no self-loops) from the teammate-slot distances [*B, N, N-1]."""
        n = self.config.n_agents
        slots = (mate_dist < self.config.comm_range).flatten(-2)
        adj = slots.new_zeros(*slots.shape[:-1], n * n)
        adj[..., self._slot_in_matrix.to(adj.device)] = slots
        return adj.unflatten(-1, (n, n))

    def _matches(self, supply: torch.Tensor, demand: torch.Tensor) -> torch.Tensor:
        """``[*B, N, K]``: agent i carries a type that consumer k still demands (so_i . de_k > 0).

        Each side's carried / demanded types are packed as bits of one integer, so the test is a
        single ``&`` on [*B, N, K] instead of a broadcast over types.
        """
        bits = self._type_bits.to(supply.device)
        carried = ((supply > 0) * bits).sum(-1)  # [*B, N]
        wanted = ((demand > 0) * bits).sum(-1)  # [*B, K]
        return (carried.unsqueeze(-1) & wanted.unsqueeze(-2)) != 0


def _deliver(
    supply: torch.Tensor, demand: torch.Tensor, dist: torch.Tensor, candidate: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Deliveries of one step: new supply [*B, N, r], demand [*B, K, r], delivered [*B, N, K].

    Each agent delivers at most at one consumer (the nearest candidate); each consumer serves its
    agents in index order until its demand of a type is met. Only envs with a candidate are
    computed (deliveries are rare), the others pass through untouched.
    """
    batch, (n, k), r = supply.shape[:-2], candidate.shape[-2:], supply.shape[-1]
    delivered = torch.zeros_like(candidate)
    flat_cand = candidate.reshape(-1, n, k)
    rows = flat_cand.flatten(1).any(1).nonzero().squeeze(-1)
    if rows.numel() == 0:
        return supply, demand, delivered
    so = supply.reshape(-1, n, r)[rows]
    de = demand.reshape(-1, k, r)[rows]
    cand = flat_cand[rows]
    nearest = torch.where(cand, dist.reshape(-1, n, k)[rows], torch.inf).argmin(-1, keepdim=True)
    assign = torch.zeros_like(cand).scatter_(-1, nearest, True) & cand  # [E, N, K]
    offered = so.unsqueeze(-2) * assign.unsqueeze(-1)  # [E, N, K, r]
    before = offered.cumsum(-3) - offered  # what agents of lower index offered first
    given = torch.minimum(offered, (de.unsqueeze(-3) - before).clamp_min(0))
    supply = supply.reshape(-1, n, r).index_copy(0, rows, so - given.sum(-2)).reshape(*batch, n, r)
    demand = demand.reshape(-1, k, r).index_copy(0, rows, de - given.sum(-3)).reshape(*batch, k, r)
    delivered = (
        delivered.reshape(-1, n, k).index_copy(0, rows, given.sum(-1) > 0).reshape(*batch, n, k)
    )
    return supply, demand, delivered


def _scenario(
    config: ResourceAssignmentConfig | None, options: dict, where: str
) -> ResourceAssignmentScenario:
    return scenario_from(
        ResourceAssignmentScenario, ResourceAssignmentConfig, config, options, where
    )


class ResourceAssignmentEnv(ScenarioEnv):
    """The multi-resource assignment scenario as a batched TorchRL env (one group, ``"agents"``).

    Keyword options are the fields of :class:`ResourceAssignmentConfig` (an unknown one raises).

    Examples:
        >>> env = ResourceAssignmentEnv(num_envs=16, seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "agents", "reward"].shape  # [num_envs, T, N, K + 2]
        torch.Size([16, 3, 5, 6])
    """

    def __init__(
        self,
        num_envs: int = 1,
        device: torch.device | str | None = "cpu",
        seed: int | None = None,
        validate_actions: bool = True,
        config: ResourceAssignmentConfig | None = None,
        local_state: bool = False,
        **options,
    ) -> None:
        super().__init__(
            _scenario(config, options, type(self).__name__),
            num_envs,
            device,
            seed,
            validate_actions,
            local_state,
        )


class ResourceAssignmentParallelEnv(ScenarioParallelEnv):
    """The multi-resource assignment scenario as a PettingZoo ``ParallelEnv`` (MOMAland rewards).

    Flat observation of one agent (``flatten=True``), with n = N - 1 teammate slots:
    ``[velocity (dim), position (dim), consumers/rel_pos (K*dim), consumers/resources (K*r),
    teammates/rel_pos (n*dim), teammates/mask (n)]``; ``observation_layout()`` gives the slices.
    """

    metadata = {"render_modes": [], "name": "cimorl_resource_assignment_v0"}

    def __init__(
        self,
        flatten: bool = True,
        device: str = "cpu",
        config: ResourceAssignmentConfig | None = None,
        keep_inactive: bool = False,
        local_state: bool = False,
        **options,
    ) -> None:
        super().__init__(
            _scenario(config, options, type(self).__name__),
            flatten,
            device,
            keep_inactive,
            local_state,
        )
