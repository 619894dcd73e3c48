"""Multi-objective MPPI (paper Sec. V, Alg. 2): the expert's Gaussian from imagined rollouts.

From a privileged state, ``T`` root actions per agent are drawn from the policy ``π(z, w)``; each
sample is rolled out ``D`` steps on the scenario's pure dynamics with later actions from ``π``
too, its discounted vector return gets the critic's ``γ^D V_φ`` at the leaf, and the sample is
scored by the team's worst weighted deviation from the utopia (``V_max``, the same
:func:`~cimorl.objectives.normalised_deviation` as ``j_max``, the archive and the regret). The
importance weights ``softmax(-V_max / λ)`` over the samples give the mean and standard deviation
of the root actions: ``expert_loc``, ``expert_scale`` per agent.

Everything is batched over ``envs × samples`` (one Python step per horizon step, none per sample
or env). The weights are held at the agents' current weights along the imagined rollout (Alg. 2
scores with ``w`` of the root: the weight ODE is not rolled forward).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cimorl.experts._base import ExpertPolicy, Planner
from cimorl.objectives.pareto import ParetoArchive

__all__ = ["MOMPPI", "weighted_gaussian"]


class MOMPPI(Planner):
    """Multi-objective MPPI on a scenario's pure batched dynamics (Alg. 2).

    Args:
        scenario: the scenario core (:class:`~cimorl.envs.Scenario`) whose ``transition`` and
            ``observation_from_state`` the imagined rollouts call.
        policies: one :class:`ExpertPolicy` per TorchRL group (every group plans for its agents;
            the other groups act from their own policy inside the rollouts).
        archive: the Pareto archive whose utopia, nadir and normalisation score the samples
            (read at every call: the expert always plans with the current ones).

    Keyword Args:
        samples: ``T``, root samples per env.
        horizon: ``D``, imagined steps per sample (``D >= 1``).
        gamma: discount of the imagined returns and of the leaf value.
        temperature: ``λ`` of ``softmax(-V_max / λ)``, in deviation units (``V_max`` is about
            ``[0, 1]`` between nadir and utopia); ``inf`` gives the plain sample mean.
        std_floor: smallest ``expert_scale``.
        max_states: at most this many imagined states per batched step (envs are chunked, never
            samples), which bounds the memory.
        risk: ``p`` of the risk-sensitive score with several groups (:meth:`Planner.team_scores`).

    Examples:
        >>> import torch
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.modules import make_resource_modules
        >>> from cimorl.objectives import ParetoArchive
        >>> _ = torch.manual_seed(0)
        >>> env = ResourceAssignmentEnv(num_envs=2, seed=0)
        >>> m = make_resource_modules(env)
        >>> archive = ParetoArchive(6)
        >>> _ = archive.insert(torch.randn(8, 6))
        >>> expert = MOMPPI(env.scenario, {"agents": ExpertPolicy.from_modules(m)}, archive,
        ...                 samples=8, horizon=2)
        >>> state = env.reset()["state"]
        >>> out = expert(state, {"agents": torch.full((2, 5, 6), 1 / 6)})
        >>> out["agents", "expert_loc"].shape, out["agents", "expert_scale"].shape
        (torch.Size([2, 5, 2]), torch.Size([2, 5, 2]))
    """

    name = "MOMPPI"

    def __init__(
        self,
        scenario,
        policies: Mapping[str, ExpertPolicy],
        archive: ParetoArchive,
        *,
        samples: int = 16,
        horizon: int = 5,
        gamma: float = 0.99,
        temperature: float = 0.1,
        std_floor: float = 0.05,
        max_states: int = 1 << 16,
        risk: float = 0.5,
    ) -> None:
        super().__init__(scenario, policies, archive, gamma, risk)
        self.samples = self._check_int("samples", samples)
        self.horizon = self._check_int("horizon", horizon)
        if not temperature > 0.0:  # also rejects NaN
            raise ValueError(f"MOMPPI: temperature must be > 0 (inf allowed), got {temperature}")
        if not std_floor >= 0.0:
            raise ValueError(f"MOMPPI: std_floor must be >= 0, got {std_floor}")
        if max_states < samples:
            raise ValueError(f"MOMPPI: max_states ({max_states}) must be >= samples ({samples})")
        self.temperature, self.std_floor = float(temperature), float(std_floor)
        self.max_states = int(max_states)
        self.per_env = self.samples

    # ---------------------------------------------------------------- the expert
    def _plan(self, state: TensorDictBase, weights: dict[str, torch.Tensor]) -> TensorDict:
        """:meth:`__call__` on a flat batch ``[E]``."""
        e, t = state.shape[0], self.samples
        index = torch.arange(e, device=state.device).repeat_interleave(t)  # [E*T]
        states = state[index]
        w = {g: x[index] for g, x in weights.items()}  # [E*T, N, K]
        nominal = None
        if self.adversarial:  # the opponents' values at the root, once per env
            v0 = self.values(self.scenario.observation_from_state(state), weights)
            nominal = {g: v[index] for g, v in v0.items()}
        root, returns, mask = self.rollout(states, w)
        scores = self.team_scores(w, returns, nominal, mask)  # {g: [E*T]}
        out = {}
        for g in self.groups:
            omega = self.importance(scores[g].view(e, t))  # [E, T]
            actions = root[g].view(e, t, *root[g].shape[1:])  # [E, T, N, dim]
            loc, scale = weighted_gaussian(actions, omega, self.std_floor)
            out[g] = TensorDict(
                {"expert_loc": loc, "expert_scale": scale}, batch_size=(e, loc.shape[1])
            )
        return TensorDict(out, batch_size=(e,), device=state.device)

    def rollout(
        self, states: TensorDictBase, weights: dict[str, torch.Tensor]
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Imagined rollouts of ``D`` steps from ``states`` ``[S]`` with actions from π.

        Returns:
            root actions ``{g: [S, N, dim]}``, discounted returns with the leaf value
            ``{g: [S, N, K]}`` and the agent masks at the root ``{g: [S, N]}`` (scenarios with
            an agent mask only).
        """
        sc = self.scenario
        obs = sc.observation_from_state(states)
        mask = self.masks(obs, self.groups)
        returns = {g: None for g in self.groups}
        alive = torch.ones(states.shape, dtype=torch.bool, device=states.device)
        discount, root = 1.0, {}
        with set_exploration_type(ExplorationType.RANDOM):
            for step in range(self.horizon):
                actions = self.act(obs, weights)
                if step == 0:
                    root = actions
                new, observed, adjacency, reward = sc.transition(states, actions)
                live = alive.view(-1, 1, 1).to(reward[self.groups[0]].dtype)
                for g in self.groups:
                    term = discount * reward[g] * live
                    returns[g] = term if returns[g] is None else returns[g] + term
                alive = alive & ~sc.terminated(new)
                discount *= self.gamma
                states = new
                obs = sc.observation_from_state(new, computed=(observed, adjacency))
            values = self.values(obs, weights)
        live = alive.view(-1, 1, 1)
        for g in self.groups:
            returns[g] = returns[g] + discount * values[g] * live.to(values[g].dtype)
        return root, returns, mask

    def importance(self, scores: torch.Tensor) -> torch.Tensor:
        """``softmax(-V_max / λ)`` over the last dim (``λ = inf``: uniform)."""
        if self.temperature == float("inf"):
            return torch.full_like(scores, 1.0 / scores.shape[-1])
        return torch.softmax(-scores / self.temperature, dim=-1)


def weighted_gaussian(
    actions: torch.Tensor, omega: torch.Tensor, std_floor: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean and std over dim 1 of ``actions`` ``[E, T, *A]`` with ``omega`` ``[E, T]``."""
    w = omega.view(*omega.shape, *([1] * (actions.dim() - 2)))
    loc = (w * actions).sum(1)
    var = (w * (actions - loc.unsqueeze(1)).square()).sum(1)
    return loc, var.sqrt().clamp_min(std_floor)
