"""MO-MIX's networks (Hu et al. 2023): weight-conditioned agent Q-vectors and a parallel monotone mixer.

* :class:`VectorQHead`: per agent, ``Q_i(o_i, ·, w) ∈ ℝ^{A×K}``, one Q-value per discrete action
  and objective, from the scenario's objective features and the preference ``w`` (conditioned
  like the PPO heads: ``"scale"`` multiplies objective k's features by ``K w_k``).
* :class:`ScalarisedQ`: ``w · Q_i`` ``[*B, N, A]``, what the greedy choice and ε-greedy read.
* :class:`ParallelMixer`: K TorchRL ``QMixer`` s, one per objective (MO-MIX's "parallel
  architecture"), each a monotone hypernetwork mixer over ``[state, w]``, run in one batched call
  (``torch.vmap`` over the stacked parameters, no loop over objectives).
* :func:`make_momix_modules`: the per-group TensorDict modules.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Categorical
from torchrl.envs import EnvBase
from torchrl.modules import QMixer, QValueModule

from cimorl.modules.builders import encoder_class
from cimorl.modules.encoders import mlp
from cimorl.modules.policy import _check_conditioning

__all__ = [
    "MOMixModules",
    "MixerState",
    "ParallelMixer",
    "ScalarisedQ",
    "VectorQHead",
    "make_momix_modules",
]


class VectorQHead(nn.Module):
    """``[f_1..f_K, w] -> MLP -> Q ∈ ℝ^{A×K}`` per agent: a Q-vector for each discrete action."""

    def __init__(
        self,
        num_objectives: int,
        features: int,
        num_actions: int,
        hidden: Sequence[int] = (32, 32),
        conditioning: str = "scale",
    ) -> None:
        super().__init__()
        self.conditioning = _check_conditioning(conditioning)
        self.num_objectives, self.features, self.num_actions = num_objectives, features, num_actions
        self.net = mlp(
            num_objectives * features + num_objectives, num_actions * num_objectives, hidden
        )

    def forward(self, features: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``features`` [*B, N, K, F], ``weights`` [*B, N, K] -> Q [*B, N, A, K]."""
        k = self.num_objectives
        if features.shape[-2:] != (k, self.features) or weights.shape[-1] != k:
            raise ValueError(
                f"VectorQHead expects features [*B, N, {k}, {self.features}] and weights "
                f"[*B, N, {k}], got {list(features.shape)} and {list(weights.shape)}"
            )
        if self.conditioning == "scale":  # [*B, N, K, F] * [*B, N, K, 1]
            features = features * (k * weights).unsqueeze(-1)
        out = self.net(torch.cat([features.flatten(-2), weights], -1))
        return out.unflatten(-1, (self.num_actions, k))


class ScalarisedQ(nn.Module):
    """``Q`` [*B, N, A, K], ``w`` [*B, N, K] -> ``w · Q`` [*B, N, A] (the preference's action values)."""

    def forward(self, q: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        return (q * weights.unsqueeze(-2)).sum(-1)


class MixerState(nn.Module):
    """The mixer's global state ``[*B, S]``: each leaf's own dims flattened, all concatenated.

    ``event_dims[j]`` is the number of trailing dims of leaf ``j`` that belong to one env (its
    spec's shape after the batch). Leaves with finite bounds ``bounds[j] = (low, high)`` are
    mapped to [-1, 1]; the others (velocities, counts, step counters) through
    ``sign(x) log(1 + |x|)``, so that no input (a step counter at 250) swamps the hypernetworks.
    """

    def __init__(
        self,
        event_dims: Sequence[int],
        bounds: Sequence[tuple[torch.Tensor, torch.Tensor] | None] | None = None,
    ) -> None:
        super().__init__()
        self.event_dims = list(event_dims)
        bounds = list(bounds) if bounds is not None else [None] * len(self.event_dims)
        if len(bounds) != len(self.event_dims):
            raise ValueError(f"{len(bounds)} bounds for {len(self.event_dims)} leaves")
        for j, b in enumerate(bounds):
            low, high = (torch.tensor(0.0), torch.tensor(0.0)) if b is None else b
            self.register_buffer(f"low_{j}", torch.as_tensor(low, dtype=torch.float32))
            self.register_buffer(f"high_{j}", torch.as_tensor(high, dtype=torch.float32))
        self.bounded = [b is not None for b in bounds]

    def forward(self, *leaves: torch.Tensor) -> torch.Tensor:
        flat = []
        for j, (x, d) in enumerate(zip(leaves, self.event_dims, strict=True)):
            x = x.float()
            if self.bounded[j]:
                low, high = getattr(self, f"low_{j}"), getattr(self, f"high_{j}")
                x = 2.0 * (x - low) / (high - low) - 1.0
            else:
                x = torch.sign(x) * torch.log1p(x.abs())
            flat.append(x.flatten(-d) if d else x.unsqueeze(-1))
        return torch.cat(flat, -1)


class ParallelMixer(nn.Module):
    """K monotone QMIX mixers, one per objective, each conditioned on ``[state, w]``.

    ``Q_tot,k = QMixer_k(Q_{1..N,k}; [s, w])``: every mixer is TorchRL's ``QMixer`` (hypernetwork
    weights through ``abs``, so ``∂Q_tot,k / ∂Q_{i,k} ≥ 0`` for every agent); their parameters are
    stacked (``TensorDict.from_modules``) and the K mixers run in one ``torch.vmap`` call.

    Args:
        state_dim: S of the flat global state.
        num_objectives: K (the preference ``w`` ``[K]`` is appended to the state).
        n_agents: N.
        embed_dim: the mixers' hidden size (QMIX's ``mixing_embed_dim``).
    """

    def __init__(self, state_dim: int, num_objectives: int, n_agents: int, embed_dim: int = 32):
        super().__init__()
        self.state_dim, self.num_objectives, self.n_agents = state_dim, num_objectives, n_agents
        mixers = [
            QMixer((state_dim + num_objectives,), embed_dim, n_agents, "cpu")
            for _ in range(num_objectives)
        ]
        self.params = TensorDict.from_modules(*mixers, as_module=True)  # [K] stacked
        self.__dict__["_base"] = copy.deepcopy(mixers[0]).to("meta")  # the structure, no data

    def _one(self, params: TensorDictBase, q: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        with params.to_module(self._base):
            return self._base(q, s)

    def forward(
        self, chosen: torch.Tensor, state: torch.Tensor, weights: torch.Tensor
    ) -> torch.Tensor:
        """``chosen`` [*B, N, K] (each agent's chosen-action Q-vector), ``state`` [*B, S],
        ``weights`` [*B, K] -> ``Q_tot`` [*B, K]."""
        n, k = self.n_agents, self.num_objectives
        if chosen.shape[-2:] != (n, k):
            raise ValueError(f"chosen must be [*B, {n}, {k}], got {list(chosen.shape)}")
        if state.shape[-1] != self.state_dim or weights.shape[-1] != k:
            raise ValueError(
                f"state must be [*B, {self.state_dim}] and weights [*B, {k}], got "
                f"{list(state.shape)} and {list(weights.shape)}"
            )
        inputs = torch.cat([state, weights.to(state.dtype)], -1)  # [*B, S + K]
        q = chosen.movedim(-1, 0).unsqueeze(-1)  # [K, *B, N, 1]
        s = inputs.unsqueeze(0).expand(k, *inputs.shape).contiguous()  # [K, *B, S + K]
        out = torch.vmap(self._one, (0, 0, 0))(self.params, q, s)  # [K, *B, 1]
        return out.squeeze(-1).movedim(0, -1)


@dataclass
class MOMixModules:
    """One group's MO-MIX modules, each a TensorDict module on ``(group, ...)`` keys.

    Attributes:
        group, n_agents, num_objectives, num_actions: sizes.
        encoder, q_head: the trainable agent networks (shared by groups that share).
        mixer: this group's :class:`ParallelMixer`.
        q_network: observation + ``(group, "weights")`` -> ``(group, "q_vector")`` [*B, N, A, K].
        greedy: ``q_network`` -> ``(group, "action_value")`` ``w·Q`` [*B, N, A] -> argmax
            ``(group, "action")`` [*B, N] (TorchRL's ``QValueModule``).
        mixer_state: the global state leaves -> ``("mixer_state", group)`` [*B, S].
        action_spec: the discrete action spec ``Categorical(A)`` of shape [*B, N].
    """

    group: str
    n_agents: int
    num_objectives: int
    num_actions: int
    encoder: nn.Module
    q_head: VectorQHead
    mixer: ParallelMixer
    q_network: TensorDictSequential
    greedy: TensorDictSequential
    mixer_state: TensorDictModule
    action_spec: Categorical


def _state_keys(env: EnvBase) -> tuple[list[NestedKey], list[int], list[Any], int]:
    """The global state leaves (``"state"`` when the env has one, else every group's observation),
    their number of per-env dims, their finite bounds (or ``None``) and the flat size per env."""
    spec = env.full_observation_spec
    batch = len(env.batch_size)
    root = ("state",) if "state" in spec.keys() else None
    if root is not None:
        keys = [
            (*root, *(k if isinstance(k, tuple) else (k,))) for k in spec["state"].keys(True, True)
        ]
    else:
        keys = [
            (g, "observation", *(k if isinstance(k, tuple) else (k,)))
            for g in env.full_action_spec.keys()
            for k in spec[g, "observation"].keys(True, True)
        ]
    shapes = [spec[k].shape[batch:] for k in keys]
    bounds: list[Any] = []
    for k in keys:
        leaf = spec[k]
        box = getattr(leaf, "space", None)
        low, high = getattr(box, "low", None), getattr(box, "high", None)
        finite = (
            isinstance(low, torch.Tensor)
            and leaf.dtype.is_floating_point
            and bool(torch.isfinite(low).all() and torch.isfinite(high).all())
            and bool((high > low).all())
            and float(high.max() - low.min()) < 1e6
        )
        # one env's bounds (the spec is batched over the envs)
        bounds.append((low[(0,) * batch], high[(0,) * batch]) if finite else None)
    size = sum(int(torch.Size(s).numel()) for s in shapes)
    return keys, [len(s) for s in shapes], bounds, size


def make_momix_modules(
    env: EnvBase,
    *,
    num_actions: int,
    features: int = 32,
    hidden: Sequence[int] = (32, 32),
    normalisation: str = "minmax",
    conditioning: str = "scale",
    embed_dim: int = 32,
    share_parameters: bool = True,
    encoder_kind: str = "deepsets",
    encoder_options: dict[str, Any] | None = None,
) -> dict[str, MOMixModules]:
    """MO-MIX modules for every group of ``env`` (untransformed: its specs size every network).

    The agent networks use the scenario's encoder (:func:`~cimorl.modules.encoder_class`); groups
    with the same observation, action and reward sizes share them when ``share_parameters``. Each
    group has its own mixer (its team's value decomposition). ``encoder_kind`` is
    ``model.encoder`` (``"deepsets"`` or ``"lean"``), ``encoder_options`` the encoder's own
    keyword arguments (``model.encoder_options``).
    """
    from cimorl.modules.builders import _group_signature

    cls = encoder_class(env, encoder_kind)
    out: dict[str, MOMixModules] = {}
    built: dict[tuple, tuple[nn.Module, VectorQHead]] = {}
    batch = len(env.batch_size)
    for g in env.full_action_spec.keys():
        action = env.full_action_spec[g, "action"]
        n = action.shape[batch]
        k = env.full_reward_spec[g, "reward"].shape[-1]
        signature = _group_signature(env, g)
        if share_parameters and signature in built:
            encoder, head = built[signature]
        else:
            encoder = cls.for_env(
                env,
                g,
                features=features,
                hidden=hidden,
                normalisation=normalisation,
                **(encoder_options or {}),
            )
            head = VectorQHead(k, features, num_actions, hidden, conditioning)
            built[signature] = (encoder, head)
        q_network = TensorDictSequential(
            encoder.as_module(g),
            TensorDictModule(
                head, in_keys=[(g, "features"), (g, "weights")], out_keys=[(g, "q_vector")]
            ),
        )
        spec = Categorical(num_actions, shape=action.shape[batch:-1], dtype=torch.int64)
        greedy = TensorDictSequential(
            q_network,
            TensorDictModule(
                ScalarisedQ(),
                in_keys=[(g, "q_vector"), (g, "weights")],
                out_keys=[(g, "action_value")],
            ),
            QValueModule(
                action_space="categorical",
                action_value_key=(g, "action_value"),
                out_keys=[(g, "action"), (g, "action_value"), (g, "chosen_action_value")],
                spec=Categorical(num_actions, dtype=torch.int64),  # one agent's choice
            ),
        )
        keys, dims, bounds, size = _state_keys(env)
        mixer_state = TensorDictModule(
            MixerState(dims, bounds), in_keys=keys, out_keys=[("mixer_state", g)]
        )
        out[g] = MOMixModules(
            group=g,
            n_agents=n,
            num_objectives=k,
            num_actions=num_actions,
            encoder=encoder,
            q_head=head,
            mixer=ParallelMixer(size, k, n, embed_dim),
            q_network=q_network,
            greedy=greedy,
            mixer_state=mixer_state,
            action_spec=spec,
        )
    return out
