"""What every expert shares: the policies it plans with, their calls on imagined states, V_max."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from cimorl.objectives.pareto import ParetoArchive
from cimorl.objectives.scalarisation import normalised_deviation

__all__ = ["ExpertPolicy", "Planner"]


@dataclass
class ExpertPolicy:
    """What an expert plans with for one group: an actor on given weights and the vector critic.

    Attributes:
        acting: observation + ``(group, "weights")`` -> ``(group, "action")`` (sampled in an
            exploration context): :attr:`CIMORLModules.acting`.
        critic: observation + weights -> ``(group, "state_value")`` ``[*B, N, K]``.
        value_key: where the critic writes its values.
    """

    acting: TensorDictModuleBase
    critic: TensorDictModuleBase
    value_key: tuple[str, ...]

    @classmethod
    def from_modules(cls, modules) -> ExpertPolicy:
        """From a group's :class:`~cimorl.modules.CIMORLModules`."""
        return cls(modules.acting, modules.critic, (modules.group, "state_value"))


class Planner:
    """The parts of a planner on a scenario's pure functions, for one or more groups.

    Args:
        scenario: the scenario core (:class:`~cimorl.envs.Scenario`).
        policies: one :class:`ExpertPolicy` per TorchRL group of the scenario.
        archive: the Pareto archive whose utopia, nadir and normalisation score the plans (read
            at every call: a planner always plans with the current ones).
        gamma: discount of the imagined returns and of the leaf value.
        risk: the conservatism ``p`` of the risk-sensitive ``V_max`` (the paper's Appendix, adversarial
            scenarios): with several groups each group's score adds ``p`` times the opponents'
            deviation from their nominal values (:meth:`team_scores`); no effect with one group.
    """

    name = "planner"

    def __init__(
        self,
        scenario,
        policies: Mapping[str, ExpertPolicy],
        archive: ParetoArchive,
        gamma: float,
        risk: float = 0.5,
    ) -> None:
        groups = tuple(scenario.group_names)
        if set(policies) != set(groups):
            raise ValueError(
                f"{self.name}: policies for groups {sorted(policies)}, the scenario has "
                f"{list(groups)}"
            )
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"{self.name}: gamma must be in (0, 1], got {gamma}")
        if not risk >= 0.0:
            raise ValueError(f"{self.name}: risk must be >= 0, got {risk}")
        self.scenario, self.policies, self.archive = scenario, dict(policies), archive
        self.groups, self.gamma, self.risk = groups, float(gamma), float(risk)
        #: what an acting module reads for it: the privileged state (a centralised planner)
        self.in_keys: list = ["state"]

    @property
    def adversarial(self) -> bool:
        """Whether scores carry the opponents' term (several groups and ``risk > 0``)."""
        return len(self.groups) > 1 and self.risk > 0.0

    #: imagined states (or tree nodes) one env costs; subclasses set it, chunks keep max_states
    per_env: int = 1
    max_states: int = 1 << 16

    @torch.no_grad()
    def __call__(self, state: TensorDictBase, weights: Mapping[str, torch.Tensor]) -> TensorDict:
        """``{g: {"expert_loc", "expert_scale"}}`` ``[*B, N, dim]`` for every state of ``state``.

        Envs are planned in chunks of ``max_states // per_env`` (never splitting one env's plan)
        by the subclass's ``_plan(state [E], weights {g: [E, N, K]})``.

        Args:
            state: privileged states, batch ``[*B]``.
            weights: each group's current weights ``[*B, N, K]`` (what its agents act with).
        """
        batch = state.batch_size
        flat = state.reshape(-1)
        flat_w = self.flat_weights(weights, batch)
        chunk = max(1, self.max_states // self.per_env)
        parts = [
            self._plan(flat[i : i + chunk], {g: w[i : i + chunk] for g, w in flat_w.items()})
            for i in range(0, flat.shape[0], chunk)
        ]
        out = torch.cat(parts, 0) if len(parts) > 1 else parts[0]
        return out.reshape(batch)

    def _check_int(self, name: str, value: int, low: int = 1) -> int:
        if isinstance(value, bool) or int(value) != value or value < low:
            raise ValueError(f"{self.name}: {name} must be an integer >= {low}, got {value!r}")
        return int(value)

    def flat_weights(
        self, weights: Mapping[str, torch.Tensor], batch: torch.Size
    ) -> dict[str, torch.Tensor]:
        """Each group's ``[*B, N, K]`` weights as ``[prod(B), N, K]``, checked."""
        n, k = self.scenario.group_size, self.scenario.num_objectives
        out = {}
        for g in self.groups:
            w = weights.get(g) if g in weights else None
            if w is None:
                raise ValueError(f"{self.name}: missing the weights of group {g!r}")
            if w.shape != (*batch, n, k):
                raise ValueError(
                    f"{self.name}: weights of group {g!r} have shape {tuple(w.shape)}, expected "
                    f"{(*batch, n, k)} (the state's batch, agents, objectives)"
                )
            out[g] = w.reshape(-1, n, k)
        return out

    def act(self, obs: TensorDictBase, weights: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every group's actions sampled from π on ``obs`` (call in an exploration context),
        clipped to the action box."""
        td = obs.select(*self.groups)
        out = {}
        for g in self.groups:
            td.set((g, "weights"), weights[g])
            out[g] = self.policies[g].acting(td).get((g, "action")).clamp(-1.0, 1.0)
        return out

    def values(
        self, obs: TensorDictBase, weights: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """Every group's critic values ``[*S, N, K]`` on ``obs``."""
        td = obs.select(*self.groups)
        out = {}
        for g in self.groups:
            td.set((g, "weights"), weights[g])
            policy = self.policies[g]
            out[g] = policy.critic(td).get(policy.value_key)
        return out

    def score(
        self,
        weights: torch.Tensor,
        values: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``V_max = max_i Σ_j w_ji d_ji`` ``[...]`` of ``[..., N, K]`` values, with the archive's
        current utopia and nadir (the deviation of ``j_max``, the archive and the regret)."""
        a = self.archive
        if not torch.isfinite(a.utopia).all():
            raise ValueError(
                f"{self.name}: the archive has no utopia yet (insert value vectors first: the "
                "expert scores plans by their deviation from it)"
            )
        if mask is not None:  # agents out of play weigh nothing
            weights = weights * mask.unsqueeze(-1).to(weights.dtype)
        return normalised_deviation(
            weights,
            values,
            a.utopia.to(values.dtype),
            nadir=a.deviation_nadir().to(values.dtype),
            normalisation=a.normalisation,
            eps=a.eps,
            agents=True,
            reduction="max_sum",
        )

    def team_scores(
        self,
        weights: Mapping[str, torch.Tensor],
        values: Mapping[str, torch.Tensor],
        nominal: Mapping[str, torch.Tensor] | None = None,
        masks: Mapping[str, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Each group's score ``[...]`` of ``[..., N, K]`` values: its ``V_max``, plus, in
        adversarial scenarios, the Appendix's risk term
        ``p Σ_{j ∈ opponents} |Σ_i ŵ_i (V_ji - v0_ji) / s_i|``.

        ``ŵ`` is the mean weight of the group's agents in play (the opponents' preference is
        read from the team's own, as the Appendix does), ``v0`` the opponents' nominal values
        (the critic's at the root of the search) and ``s`` the archive's deviation scale, so the
        term is in the deviation's units (the printed formula leaves it in raw units, beside a
        normalised ``V_max``).
        """
        masks = {} if masks is None else masks
        out = {}
        for g in self.groups:
            mask = masks.get(g)
            score = self.score(weights[g], values[g], mask)
            if self.adversarial and nominal is not None:
                w = weights[g]
                if mask is not None:
                    m = mask.unsqueeze(-1).to(w.dtype)
                    w_hat = (w * m).sum(-2) / m.sum(-2).clamp_min(1.0)
                else:
                    w_hat = w.mean(-2)  # [..., K]
                scale = self.archive.scale().to(w.dtype)
                for h in self.groups:
                    if h == g:
                        continue
                    gap = (values[h] - nominal[h]) / scale  # [..., N_h, K]
                    term = (gap * w_hat.unsqueeze(-2)).sum(-1).abs()  # [..., N_h]
                    if masks.get(h) is not None:
                        term = term * masks[h].to(term.dtype)
                    score = score + self.risk * term.sum(-1)
            out[g] = score
        return out

    @staticmethod
    def masks(obs: TensorDictBase, groups: tuple[str, ...]) -> dict[str, torch.Tensor]:
        """Each group's agent mask in ``obs`` (scenarios with one only)."""
        return {g: obs[g, "mask"] for g in groups if "mask" in obs[g].keys()}
