"""Scripted reference controllers: what "good" looks like without learning, one per scenario.

Every learned policy is measured against two references on the same starts: the uniform random
policy (0 on the normalised scale) and the scenario's scripted controller. Both controllers here
are **decentralised**: each agent acts from its own ``(group, "observation")`` only (no
``"state"``, no adjacency, no other agent's observation), as a deployed policy would. They are
``TensorDictModuleBase`` modules that write ``(group, "action")``, so they run wherever a policy
runs (``evaluate_fixed_weights``, collectors, matches); the reference ones ignore the objective
weights (``ResourceHeuristic(preference=p)``, ``p != 0``, is weight-aware).

* :class:`ResourceHeuristic`: fly to the nearest consumer that still demands what I carry, else
  hold; step away from a teammate that is too close; do not fly out of reach of the last teammate
  I still hear.
* :class:`AttackDefendHeuristic`: each agent either defends (goes home and chases the nearest
  sensed intruder) or rushes the home of its first opponent, the share of rushers set by ``rush``.

Actions are position references (the scenarios' PD law flies the agent there), in [-1, 1]^dim.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["AttackDefendHeuristic", "ResourceHeuristic", "keep_in_range"]

_EPS = 1e-9

#: who rushes in :class:`AttackDefendHeuristic`: the first agents by index, or the agents
#: farthest from the own home among those each one senses (a function of its observation)
ROLES = ("index", "distance")


def _unit(v: torch.Tensor) -> torch.Tensor:
    """``v / |v|`` over the last dim (zero stays zero)."""
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def _avoid(
    position: torch.Tensor,
    reference: torch.Tensor,
    mate_rel: torch.Tensor,
    mate_mask: torch.Tensor,
    radius: float,
    step: float,
) -> torch.Tensor:
    """``reference``, replaced by a step of ``step`` away from teammates closer than ``radius``.

    ``mate_rel`` ``[*B, n, m, d]`` = p_i - p_j (points away from j), ``mate_mask`` ``[*B, n, m]``.
    """
    dist = mate_rel.norm(dim=-1)  # [*B, n, m]
    close = mate_mask & (dist < radius)
    # nearer teammates push harder: weight 1 - dist / radius
    push = (_unit(mate_rel) * ((1.0 - dist / radius) * close).unsqueeze(-1)).sum(-2)
    away = position + step * _unit(push)
    return torch.where(close.any(-1, keepdim=True), away, reference)


def keep_in_range(
    position: torch.Tensor,
    reference: torch.Tensor,
    mate_rel: torch.Tensor,
    mate_mask: torch.Tensor,
    keep_range: float,
) -> torch.Tensor:
    """``reference``, or the nearest sensed teammate's position where the reference would take
    the agent farther from it while it is already beyond ``keep_range`` (the last link kept).

    ``position``, ``reference`` ``[*B, n, d]``; ``mate_rel`` ``[*B, n, m, d]`` = p_i - p_j,
    ``mate_mask`` ``[*B, n, m]`` (the teammates i senses). With no teammate sensed, or a NaN
    reference, the reference is kept.
    """
    mate_dist = mate_rel.norm(dim=-1).masked_fill(~mate_mask, float("inf"))
    near_dist, near = mate_dist.min(-1, keepdim=True)  # [*B, n, 1]
    near_rel = mate_rel.gather(
        -2, near.unsqueeze(-1).expand(*near.shape, mate_rel.shape[-1])
    ).squeeze(-2)  # p_i - p_j of the nearest sensed teammate j
    mate_pos = position - near_rel
    leaving = (reference - mate_pos).norm(dim=-1, keepdim=True) > near_dist
    stretched = torch.isfinite(near_dist) & (near_dist > keep_range) & leaving
    return torch.where(stretched, mate_pos, reference)


class ResourceHeuristic(TensorDictModuleBase):
    """Greedy delivery with collision avoidance for the resource scenario, per agent.

    Per agent i, from its observation only (batch ``[*B, N]``):

    1. **target**: the nearest consumer k whose ``consumers/resources`` entry is non-zero (it
       still demands something i carries: the entry is ``sd_ik (so_i + de_k)``); its position is
       ``position - consumers/rel_pos[k]``. With ``preference != 0`` and the agent's
       ``(group, "weights")`` in the input, "nearest" is measured as
       ``|p_i - ds_k| / max(r_k, ratio_floor)^p`` with ``r_k = w_k / mean_j w_j`` over the
       delivery objectives (the first ``K`` weights, one per consumer). ``p > 0`` reads a weight
       as importance (the linear utility ``sum_i w_i J_i``): a large ``w_k`` sends agents to k
       from farther away. ``p < 0`` follows the paper's Tchebycheff utility
       ``min_i w_i J_i``, whose optimum on a front has ``J_i`` proportional to ``1 / w_i``: a
       small ``w_k`` makes k's term the binding one, so k is served first. Uniform delivery
       weights give the plain nearest consumer either way. With nothing left to deliver, i regroups
       (``regroup=True``: flies to the centroid of the teammates it senses, or to the arena's
       centre when it senses none, where busy teammates pass) or holds its position.
    2. **connectivity** (``keep_range`` set): when the nearest sensed teammate is farther than
       ``keep_range`` and the target would take i farther from it, i moves toward that teammate
       instead (so the last link it has is not broken); with no teammate sensed, nothing changes.
    3. **collision avoidance**: a teammate closer than ``avoid_radius`` overrides both: i steps
       ``avoid_step`` directly away from the close teammates (nearer ones weigh more).

    The result is clipped to [-1, 1]. With ``preference=0`` (the default, the reference every
    run reports) the objective weights are ignored.

    Args:
        group: the group whose ``(group, "observation")`` is read and ``(group, "action")``
            written.
        avoid_radius: teammates closer than this are stepped away from (the scenario's
            collision shaping starts at ``3 * collision_radius`` = 0.15 by default).
        avoid_step: length of the step away.
        keep_range: distance to the nearest sensed teammate above which i stops flying away
            from it (``None``: no connectivity keeping). The default, 0.9, sits inside the
            default ``comm_range`` of 1.
        regroup: what an agent with nothing left to deliver does: ``True`` flies to its sensed
            teammates' centroid (a relay for the others' links), ``False`` holds.
        preference: how strongly, and which way, the delivery weights bend the choice of
            consumer (the exponent ``p`` above, any finite number); 0 ignores the weights. A
            weight-aware script is a front of its own: the guide of ``algo=cimorl_guided`` uses
            it (docs/experts.md).
        ratio_floor: the smallest weight ratio ``r_k`` the distance is divided by, in
            ``(0, 1]``: with ``p > 0`` a consumer of near-zero weight is at most
            ``ratio_floor^-p`` times farther than it is (so it is not starved below the random
            policy's level), with ``p < 0`` at most ``ratio_floor^-p`` times nearer.

    Examples:
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> env = ResourceAssignmentEnv(num_envs=4, seed=0)
        >>> td = env.rollout(5, ResourceHeuristic())
        >>> td["agents", "action"].shape
        torch.Size([4, 5, 5, 2])
    """

    def __init__(
        self,
        group: str = "agents",
        avoid_radius: float = 0.15,
        avoid_step: float = 0.3,
        keep_range: float | None = 0.9,
        regroup: bool = True,
        preference: float = 0.0,
        ratio_floor: float = 1e-3,
    ) -> None:
        super().__init__()
        for name, value in (("avoid_radius", avoid_radius), ("avoid_step", avoid_step)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if not math.isfinite(preference):
            raise ValueError(f"preference must be a finite number, got {preference}")
        if not 0 < ratio_floor <= 1:  # also rejects NaN
            raise ValueError(f"ratio_floor must lie in (0, 1], got {ratio_floor}")
        self.preference = float(preference)
        self.ratio_floor = float(ratio_floor)
        if keep_range is not None and not keep_range > 0:
            raise ValueError(f"keep_range must be > 0 or None, got {keep_range}")
        self.group = group
        self.avoid_radius = float(avoid_radius)
        self.avoid_step = float(avoid_step)
        self.keep_range = None if keep_range is None else float(keep_range)
        self.regroup = bool(regroup)
        obs = (group, "observation")
        self.in_keys = [
            (*obs, "position"),
            (*obs, "consumers", "rel_pos"),
            (*obs, "consumers", "resources"),
            (*obs, "teammates", "rel_pos"),
            (*obs, "teammates", "mask"),
        ]
        self.out_keys = [(group, "action")]

    @property
    def weight_aware(self) -> bool:
        """Whether the objective weights bend the actions (``preference != 0``): a front, not a point."""
        return self.preference != 0.0

    def _distance(self, tensordict: TensorDictBase, rel: torch.Tensor) -> torch.Tensor:
        """``[*B, N, K]`` distance to each consumer, divided by its weight ratio ``r_k^p``."""
        dist = rel.norm(dim=-1)
        weights = tensordict.get((self.group, "weights"), None) if self.preference else None
        if weights is None:
            return dist
        k = rel.shape[-2]
        if weights.shape[:-1] != dist.shape[:-1] or weights.shape[-1] < k:
            raise ValueError(
                f"ResourceHeuristic: ({self.group!r}, 'weights') has shape "
                f"{tuple(weights.shape)}, expected {(*dist.shape[:-1], '>=' + str(k))} "
                "(one weight per consumer first)"
            )
        w = weights[..., :k].clamp_min(0.0)
        ratio = w / w.mean(-1, keepdim=True).clamp_min(_EPS)  # 1 for uniform delivery weights
        return dist / ratio.clamp_min(self.ratio_floor).pow(self.preference)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get((self.group, "observation"))
        position = obs["position"]  # [*B, N, d]
        rel = obs["consumers", "rel_pos"]  # [*B, N, K, d], p_i - ds_k
        wanted = obs["consumers", "resources"].abs().sum(-1) > 0  # [*B, N, K]
        dist = self._distance(tensordict, rel).masked_fill(~wanted, float("inf"))
        nearest = dist.argmin(-1, keepdim=True)  # [*B, N, 1]
        chosen = rel.gather(-2, nearest.unsqueeze(-1).expand(*nearest.shape, rel.shape[-1]))
        target = position - chosen.squeeze(-2)
        mate_rel, mate_mask = obs["teammates", "rel_pos"], obs["teammates", "mask"]
        idle = position
        if self.regroup:
            sensed = mate_mask.sum(-1, keepdim=True)  # [*B, N, 1]
            # masked rel_pos are zero: the sum runs over sensed teammates only
            centroid = position - mate_rel.sum(-2) / sensed.clamp_min(1)
            idle = torch.where(sensed > 0, centroid, torch.zeros_like(position))
        reference = torch.where(wanted.any(-1, keepdim=True), target, idle)

        if self.keep_range is not None:
            reference = keep_in_range(position, reference, mate_rel, mate_mask, self.keep_range)

        reference = _avoid(
            position, reference, mate_rel, mate_mask, self.avoid_radius, self.avoid_step
        )
        tensordict.set((self.group, "action"), reference.clamp(-1.0, 1.0))
        return tensordict


class AttackDefendHeuristic(TensorDictModuleBase):
    """Defend-home / rush-opponent script for the attacker–defender scenario, per agent.

    In every team, ``round(rush * n)`` agents are **rushers**: they fly into the home region of
    the team's first opponent (``safe_areas`` slot 0, the cyclic order's next team). The others
    are **defenders**: they chase the nearest sensed opponent that is inside or near the own home
    (within ``guard_radius`` of its centre), and otherwise hold the own home's centre. Teammates
    closer than ``avoid_radius`` are stepped away from, as in :class:`ResourceHeuristic`.
    Destroyed agents' actions are ignored by the scenario.

    Who rushes (``roles``): ``"index"`` (the reference) makes the first ``round(rush * n)``
    agents by index rushers. The observation carries no index, so a policy with shared
    parameters cannot imitate that split: two agents that see the same thing are told to do
    opposite things, and a regression onto both actions lands between them. ``"distance"``
    decides from the agent's own observation: among itself and the teammates it senses (``c``
    agents), it rushes when fewer than ``round(rush * c)`` of them are farther from the own home
    than it is. The agents far from home attack and those near it defend, and the script is a
    function of each agent's observation (equivariant to a permutation of the agents), so a
    shared policy can represent it.

    Args:
        groups: the teams to act for (``None``: every group whose observation is in the input,
            found at the first call).
        rush: share of each team's agents that attack, in [0, 1] (0: all defend, 1: all rush).
        guard_radius: how far from the home centre a defender goes after an intruder.
        avoid_radius: teammates closer than this are stepped away from.
        avoid_step: length of the step away.
        roles: who rushes: ``"index"`` (the first agents by index) or ``"distance"`` (the agents
            farthest from the own home among those each one senses).

    Examples:
        >>> from cimorl.envs import AttackDefendEnv
        >>> env = AttackDefendEnv(num_envs=2, seed=0)
        >>> td = env.rollout(3, AttackDefendHeuristic(env.scenario.group_names, rush=0.4))
        >>> td["team_0", "action"].shape
        torch.Size([2, 3, 5, 2])
    """

    def __init__(
        self,
        groups: Sequence[str] | None = None,
        rush: float = 0.5,
        guard_radius: float = 0.5,
        avoid_radius: float = 0.15,
        avoid_step: float = 0.3,
        roles: str = "index",
    ) -> None:
        super().__init__()
        if roles not in ROLES:
            raise ValueError(f"roles must be one of {ROLES}, got {roles!r}")
        if not 0.0 <= rush <= 1.0:
            raise ValueError(f"rush must be in [0, 1], got {rush}")
        for name, value in (
            ("guard_radius", guard_radius),
            ("avoid_radius", avoid_radius),
            ("avoid_step", avoid_step),
        ):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        self.groups = None if groups is None else list(groups)
        self.rush = float(rush)
        self.guard_radius = float(guard_radius)
        self.avoid_radius = float(avoid_radius)
        self.avoid_step = float(avoid_step)
        self.roles = roles
        self.in_keys = [] if groups is None else [(g, "observation") for g in groups]
        self.out_keys = [] if groups is None else [(g, "action") for g in groups]

    #: the script never reads the objective weights: its front is one point
    weight_aware = False

    def _rushers(self, obs: TensorDictBase, home: torch.Tensor) -> torch.Tensor:
        """Which agents rush, ``[n, 1]`` (``roles="index"``) or ``[*B, n, 1]`` (``"distance"``)."""
        position = obs["position"]  # [*B, n, d]
        if self.roles == "index":
            n = position.shape[-2]
            return (torch.arange(n, device=position.device) < round(self.rush * n)).unsqueeze(-1)
        mask = obs["teammates", "mask"]  # [*B, n, n-1]
        mates = position.unsqueeze(-2) - obs["teammates", "rel_pos"]  # [*B, n, n-1, d]
        own = (position - home).norm(dim=-1, keepdim=True)  # [*B, n, 1]
        farther = (((mates - home.unsqueeze(-2)).norm(dim=-1) > own) & mask).sum(-1, keepdim=True)
        count = 1 + mask.sum(-1, keepdim=True)  # itself and the teammates it senses
        return farther < torch.round(self.rush * count)  # round half to even, as round()

    #: the roles of :meth:`roles_of`, by their index
    ROLE_NAMES = ("rush", "chase", "hold")

    def _targets(self, obs: TensorDictBase) -> tuple[torch.Tensor, ...]:
        """``(rushers [*B, n, 1], chasing [*B, n, 1], rush target, chase target, home)`` of one
        team, the targets ``[*B, n, d]`` (before collision avoidance)."""
        position = obs["position"]  # [*B, n, d]
        areas = obs["safe_areas", "rel_pos"]  # [*B, n, T, d]: opponents' homes first, own last
        home = position - areas[..., -1, :]
        target_home = position - areas[..., 0, :]
        rushers = self._rushers(obs, home)  # [*B, n, 1] or [n, 1]
        # defenders: the nearest sensed opponent near the own home
        opp_rel = obs["opponents", "rel_pos"].flatten(-3, -2)  # [*B, n, (T-1) m, d]
        opp_mask = obs["opponents", "mask"].flatten(-2)  # [*B, n, (T-1) m]
        opp_pos = position.unsqueeze(-2) - opp_rel
        near_home = (opp_pos - home.unsqueeze(-2)).norm(dim=-1) < self.guard_radius
        dist = opp_rel.norm(dim=-1).masked_fill(~(opp_mask & near_home), float("inf"))
        nearest_dist, nearest = dist.min(-1, keepdim=True)
        chase = opp_pos.gather(
            -2, nearest.unsqueeze(-1).expand(*nearest.shape, opp_pos.shape[-1])
        ).squeeze(-2)
        return rushers, torch.isfinite(nearest_dist), target_home, chase, home

    def roles_of(self, obs: TensorDictBase) -> torch.Tensor:
        """Each agent's role this step, ``[*B, n]`` indices of :attr:`ROLE_NAMES`: it rushes,
        chases an intruder (a defender with a sensed opponent near home) or holds home."""
        rushers, chasing = self._targets(obs)[:2]
        role = torch.where(chasing, 1, 2)  # [*B, n, 1]
        return torch.where(rushers, 0, role).squeeze(-1)

    def _act(self, obs: TensorDictBase) -> torch.Tensor:
        """Position references ``[*B, n, d]`` of one team from its observation."""
        position = obs["position"]  # [*B, n, d]
        rushers, chasing, target_home, chase, home = self._targets(obs)
        defend = torch.where(chasing, chase, home)
        reference = torch.where(rushers, target_home, defend)
        reference = _avoid(
            position,
            reference,
            obs["teammates", "rel_pos"],
            obs["teammates", "mask"],
            self.avoid_radius,
            self.avoid_step,
        )
        return reference.clamp(-1.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        groups = self.groups
        if groups is None:
            groups = [
                g
                for g in tensordict.keys()
                if isinstance(g, str) and (g, "observation") in tensordict.keys(True)
            ]
        for g in groups:
            tensordict.set((g, "action"), self._act(tensordict.get((g, "observation"))))
        return tensordict
