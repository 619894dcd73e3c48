"""Evaluation rollouts with the weights fixed per evaluation weight w*.

Every method is evaluated the same way (CIMORL paper Sec. VII): the policy is conditioned on a
given weight vector instead of its own predicted one, one env per weight, so that the returns of
all weights come from one batched rollout. The team return of a weight is the mean over agents (and teams
sharing the policy) of the episode's return vectors, undiscounted and discounted.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
from torchrl.envs import EnvBase, TransformedEnv

from cimorl.envs import FixedWeights

__all__ = ["UniformRandomPolicy", "disconnected", "evaluate_fixed_weights", "same_start"]

#: ``evaluate_fixed_weights``' ``actions`` -> how the policy's distributions are read
_INTERACTION = {"mean": InteractionType.DETERMINISTIC, "sample": InteractionType.RANDOM}


def disconnected(adjacency: torch.Tensor, alive: torch.Tensor | None = None) -> torch.Tensor:
    """``[*B]`` bool: the communication graph ``[*B, n, n]`` of the alive agents is not connected.

    Reachability by repeated squaring of ``A + I`` (``ceil(log2 n)`` boolean matrix products);
    agents outside ``alive`` ``[*B, n]`` are left out, and a team with fewer than two alive agents
    counts as connected.
    """
    n = adjacency.shape[-1]
    alive = (
        torch.ones(adjacency.shape[:-1], dtype=torch.bool, device=adjacency.device)
        if alive is None
        else alive
    )
    eye = torch.eye(n, dtype=torch.bool, device=adjacency.device)
    links = adjacency & alive.unsqueeze(-1) & alive.unsqueeze(-2)
    reach = (links | eye).float()
    for _ in range(max(1, (n - 1).bit_length())):
        reach = (reach @ reach).clamp_max(1.0)
    first = alive.float().argmax(-1)  # [*B] the first alive agent
    row = reach.gather(-2, first[..., None, None].expand(*first.shape, 1, n)).squeeze(-2) > 0
    return ((~row) & alive).any(-1)


def same_start(env: EnvBase, td: TensorDictBase, starts: int) -> TensorDictBase:
    """Reset ``env`` so that env ``i`` starts from the initial state of env ``i % starts``.

    Every weight is then evaluated from the same ``starts`` initial states, so that differences
    between weights' returns come from the weights, not from the draw of the initial state. Envs
    without a privileged ``"state"`` (wrapped PettingZoo envs) keep their own draws. ``env`` is
    the base env (a ``TransformedEnv`` passes only its state-spec keys on to reset).
    """
    state = td.get("state", None)
    if not isinstance(state, TensorDictBase):
        return td
    index = torch.arange(td.shape[0], device=state.device) % starts
    return env.reset(TensorDict({"state": state[index].clone()}, batch_size=td.batch_size))


class UniformRandomPolicy(TensorDictModuleBase):
    """Actions drawn uniformly in each group's action box, from its own generator.

    The reference policy of the metrics' lower bounds: what a user gets without learning.

    Args:
        action_spec: the env's ``full_action_spec`` (one bounded ``(group, "action")`` per group).
        seed: seed of the policy's own ``torch.Generator`` (torch's global RNG is untouched).
    """

    def __init__(self, action_spec, seed: int = 0) -> None:
        super().__init__()
        self.specs = {g: action_spec[g, "action"] for g in action_spec.keys()}
        self.in_keys = []
        self.out_keys = [(g, "action") for g in self.specs]
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for g, spec in self.specs.items():
            low, high = spec.space.low, spec.space.high
            u = torch.rand(spec.shape, generator=self.generator, dtype=low.dtype)
            tensordict.set((g, "action"), (low.cpu() + u * (high - low).cpu()).to(low.device))
        return tensordict


@torch.no_grad()
def evaluate_fixed_weights(
    make_env: Callable[[int], EnvBase],
    policy: Callable[[TensorDictBase], TensorDictBase],
    weights: torch.Tensor,
    max_steps: int,
    seed: int = 0,
    episodes: int = 1,
    gamma: float = 1.0,
    actions: str = "mean",
) -> dict[str, torch.Tensor]:
    """Roll out ``episodes`` episodes per weight; return per-weight team returns.

    All weights start from the same ``episodes`` initial states (:func:`same_start`). Each env's
    own end of episode is honoured: once an env is done its rewards stop counting (it is reset and
    stepped on with the others, so envs that must not be stepped after their end, PettingZoo
    ones, never are).

    Args:
        make_env: builds the evaluation env with the given number of envs (``W * episodes``).
        policy: a module ``td -> td`` that reads every group's ``(group, "weights")`` (written
            here by :class:`~cimorl.envs.FixedWeights`) and writes its ``(group, "action")``,
            e.g. :meth:`Algorithm.eval_policy <cimorl.algorithms.Algorithm.eval_policy>`.
        weights: ``[W, K]`` evaluation weights.
        max_steps: episode length.
        seed: env seed, the same for every evaluation so that they are comparable.
        episodes: initial states per weight (returns are averaged over them).
        gamma: discount of ``returns_discounted`` (``sum_t gamma^t r_t``, the critic's units).
        actions: ``"mean"``: the policy's deterministic action (a Gaussian's mean); ``"sample"``:
            actions drawn as in training, from torch's RNG seeded with ``seed`` inside a forked
            RNG state (reproducible, and the caller's RNG is left as it was).

    Returns:
        ``returns`` and ``returns_discounted`` ``[W, K]`` (team mean of the episode return,
        averaged over the episodes), ``per_agent`` ``[W, episodes, N_total, K]``, ``lengths``
        ``[W, episodes]`` (steps until each episode's end), ``positions`` ``[T, N_total, dim]``
        of the first env (for trajectory plots) and, for envs with an ``(group, "adjacency")``,
        ``disconnection`` ``[W]``: the share of steps in which some team's graph of alive agents is
        not connected (:func:`disconnected`).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if actions not in _INTERACTION:
        raise ValueError(f"actions must be one of {sorted(_INTERACTION)}, got {actions!r}")
    w = weights.shape[0]
    base = make_env(w * episodes)
    base.set_seed(seed)
    # env = (weight, episode): every episode of a weight gets that weight
    env = TransformedEnv(base, FixedWeights(weights.repeat_interleave(episodes, 0)))
    groups = list(env.full_action_spec.keys())
    td = env.reset()
    if env.batch_size:  # the base env branches from the shared starts; the weights stay
        td.update(same_start(base, td, episodes))
    total = discounted = None
    running = None  # [E, 1, 1]: envs whose episode has not ended yet
    lengths = torch.zeros(w * episodes, dtype=torch.long)
    positions = []
    cut = None  # [E]: steps with a disconnected team graph
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    with torch.random.fork_rng(devices), set_interaction_type(_INTERACTION[actions]):
        torch.manual_seed(seed)  # "sample": the same draws in every evaluation
        for t in range(max_steps):
            policy(td)
            out, td = env.step_and_maybe_reset(td)
            rewards = torch.cat([out["next", g, "reward"] for g in groups], -2)  # [E, N, K]
            if running is None:
                running = torch.ones(
                    rewards.shape[0], 1, 1, dtype=torch.bool, device=rewards.device
                )
                total, discounted = torch.zeros_like(rewards), torch.zeros_like(rewards)
            live = running.to(rewards.dtype)
            total = total + rewards * live
            discounted = discounted + rewards * live * gamma**t
            lengths += running.reshape(-1).cpu().long()
            state = out.get(("next", "state"), None)
            if isinstance(state, TensorDict) and "pos" in state.keys():
                positions.append(state["pos"][0].reshape(-1, state["pos"].shape[-1]).clone())
            graphs = [
                disconnected(out["next", g, "adjacency"], out.get(("next", g, "mask"), None))
                for g in groups
                if ("next", g, "adjacency") in out.keys(include_nested=True)
            ]
            if graphs:
                cut_now = (
                    torch.stack(graphs).any(0).reshape(-1).cpu().long()
                    * running.reshape(-1).cpu().long()
                )
                cut = cut_now if cut is None else cut + cut_now
            running = running & ~out["next", "done"].reshape(-1, 1, 1)
            if not running.any():
                break
    per_agent = total.reshape(w, episodes, *total.shape[-2:])
    out = {
        "returns": per_agent.mean((1, 2)),
        "returns_discounted": discounted.reshape(w, episodes, *total.shape[-2:]).mean((1, 2)),
        "per_agent": per_agent,
        "lengths": lengths.reshape(w, episodes),
    }
    if positions:
        out["positions"] = torch.stack(positions)
    if cut is not None:
        rate = cut.double() / lengths.clamp_min(1).double()
        out["disconnection"] = rate.reshape(w, episodes).mean(1)
    return out
