"""Evaluation rollouts with the weights fixed per evaluation weight w* (deterministic policy).

Every method is evaluated the same way (Sec. VII): the policy is conditioned on a given weight
vector instead of its own predicted one, one env per weight, so that the returns of all weights
come from one batched rollout. The team return of a weight is the mean over agents (and teams
sharing the policy) of the episode's undiscounted return vectors.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs import EnvBase, TransformedEnv

from cimorl.envs import FixedWeights

__all__ = ["evaluate_fixed_weights", "same_start"]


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


@torch.no_grad()
def evaluate_fixed_weights(
    make_env: Callable[[int], EnvBase],
    policy: Callable[[TensorDictBase], TensorDictBase],
    weights: torch.Tensor,
    max_steps: int,
    seed: int = 0,
    episodes: int = 1,
) -> dict[str, torch.Tensor]:
    """Roll out ``episodes`` deterministic episodes per weight; return per-weight team returns.

    All weights start from the same ``episodes`` initial states (:func:`same_start`).

    Args:
        make_env: builds the evaluation env with the given number of envs (``W * episodes``).
        policy: a module ``td -> td`` that reads every group's ``(group, "weights")`` (written
            here by :class:`~cimorl.envs.FixedWeights`) and writes its ``(group, "action")``,
            e.g. :meth:`Algorithm.eval_policy <cimorl.algorithms.Algorithm.eval_policy>`.
        weights: ``[W, K]`` evaluation weights.
        max_steps: episode length.
        seed: env seed, the same for every evaluation so that they are comparable.
        episodes: initial states per weight (returns are averaged over them).

    Returns:
        ``returns`` ``[W, K]`` (team mean of the episode return, averaged over the episodes),
        ``per_agent`` ``[W, episodes, N_total, K]`` and ``positions`` ``[T, N_total, dim]`` of the
        first env (for trajectory plots).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    w = weights.shape[0]
    base = make_env(w * episodes)
    base.set_seed(seed)
    # env = (weight, episode): every episode of a weight gets that weight
    env = TransformedEnv(base, FixedWeights(weights.repeat_interleave(episodes, 0)))
    groups = list(env.full_action_spec.keys())
    td = env.reset()
    if env.batch_size:  # the base env branches from the shared starts; the weights stay
        td.update(same_start(base, td, episodes))
    total = None
    positions = []
    with set_interaction_type(InteractionType.DETERMINISTIC):
        for _ in range(max_steps):
            policy(td)
            td = env.step(td)
            rewards = torch.cat([td["next", g, "reward"] for g in groups], -2)  # [W*E, N, K]
            total = rewards if total is None else total + rewards
            state = td.get(("next", "state"), None)
            if isinstance(state, TensorDict) and "pos" in state.keys():
                positions.append(state["pos"][0].reshape(-1, state["pos"].shape[-1]).clone())
            done = td["next", "done"]
            td = td["next"]
            if done.all():
                break
    per_agent = total.reshape(w, episodes, *total.shape[-2:])
    out = {"returns": per_agent.mean((1, 2)), "per_agent": per_agent}
    if positions:
        out["positions"] = torch.stack(positions)
    return out
