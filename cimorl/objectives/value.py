"""Vector GAE: TorchRL's GAE on per-agent, per-objective rewards and values (paper Sec. V).

:class:`VectorGAE` is TorchRL's :class:`~torchrl.objectives.value.GAE` extended through one hook,
``_prepare_signals``, so that the team-shared done flags of a TorchRL multi-agent env broadcast
over the agents and the objectives. Shapes: ``*B`` batch dims, ``T`` time, ``N`` agents, ``K``
objectives.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, default_value_kwargs
from torchrl.objectives.value import GAE, ValueEstimatorBase

__all__ = ["VectorGAE", "install_value_estimator", "shared_critic_values"]


def _broadcast_signal(name: str, signal: Tensor, value: Tensor) -> Tensor:
    """Expand a reward/done signal to the value's shape ``[*B, T, N, K]``.

    ``signal`` may have the value's number of dims (per agent: ``[*B, T, N, 1]`` or the full
    shape) or one dim less (team-shared: ``[*B, T, 1]`` or ``[*B, T, K]``), in which case an agent
    dim is inserted before the last dim.
    """
    if signal.ndim == value.ndim - 1:
        signal = signal.unsqueeze(-2)
    if signal.ndim != value.ndim:
        raise ValueError(
            f"VectorGAE: {name} of shape {tuple(signal.shape)} does not match the value of shape "
            f"{tuple(value.shape)}: expected [*B, T, N, K], [*B, T, N, 1] or [*B, T, 1]"
        )
    try:
        return signal.expand(value.shape)
    except RuntimeError as err:
        raise ValueError(
            f"VectorGAE: {name} of shape {tuple(signal.shape)} does not broadcast to the value "
            f"of shape {tuple(value.shape)}"
        ) from err


class VectorGAE(GAE):
    """Generalized advantage estimation on vector rewards, one advantage per agent and objective.

    TorchRL's :class:`~torchrl.objectives.value.GAE` (and the functional
    ``vec_generalized_advantage_estimate`` it calls) already runs on values and rewards with a
    trailing objective dim; this subclass only overrides the ``_prepare_signals`` hook so that the
    team-shared ``("next", "done")``/``("next", "terminated")`` ``[*B, T, 1]`` of a TorchRL
    multi-agent env, and per-agent ``[*B, T, N, 1]`` flags, are broadcast to the value's shape
    ``[*B, T, N, K]`` before the recursion. Per objective ``i`` and agent ``j``::

        delta_t  = r_{t,ji} + gamma (1 - terminated_{t+1}) V(z_{t+1})_ji - V(z_t)_ji
        A_t,ji   = delta_t + gamma lambda (1 - done_{t+1}) A_{t+1,ji}
        target   = A + V

    Keyword arguments are those of :class:`~torchrl.objectives.value.GAE` (``gamma``, ``lmbda``,
    ``value_network``, ``differentiable``, ``time_dim``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> est = VectorGAE(gamma=0.9, lmbda=1.0, value_network=None)
        >>> est.set_keys(value=("agents", "state_value"), reward=("agents", "reward"))
        >>> B, T, N, K = 2, 3, 4, 5
        >>> td = TensorDict({
        ...     "agents": TensorDict({"state_value": torch.zeros(B, T, N, K)}, [B, T, N]),
        ...     "next": TensorDict({
        ...         "agents": TensorDict({"reward": torch.ones(B, T, N, K),
        ...                               "state_value": torch.zeros(B, T, N, K)}, [B, T, N]),
        ...         "done": torch.zeros(B, T, 1, dtype=torch.bool),
        ...         "terminated": torch.zeros(B, T, 1, dtype=torch.bool)}, [B, T]),
        ... }, [B, T])
        >>> est(td)["advantage"].shape  # [*B, T, N, K]
        torch.Size([2, 3, 4, 5])
        >>> td["advantage"][0, :, 0, 0]  # 1 + 0.9 + 0.81, 1 + 0.9, 1
        tensor([2.7100, 1.9000, 1.0000])
    """

    def _prepare_signals(
        self, reward: Tensor, done: Tensor, terminated: Tensor, value: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        return (
            _broadcast_signal("reward", reward, value),
            _broadcast_signal("done", done, value),
            _broadcast_signal("terminated", terminated, value),
        )

    def _broadcast_optional(self, tensor: Tensor, value: Tensor) -> Tensor:
        return _broadcast_signal("truncated", tensor, value)


def install_value_estimator(
    loss: LossModule,
    value_type: ValueEstimators | ValueEstimatorBase | type | None = None,
    **hyperparams: Any,
) -> None:
    """Give a multi-objective loss its value estimator (``loss.make_value_estimator``'s body).

    ``ValueEstimators.GAE`` (the default) is :class:`VectorGAE` on ``loss.critic_network``; a
    ``ValueEstimatorBase`` instance is used as it is, a subclass is built with ``hyperparams``
    (``value_network`` defaulting to the critic). The other ``ValueEstimators`` do not broadcast
    team-shared done flags over the objective dim: a ``ValueError``.
    """
    if value_type is None:
        value_type = loss.default_value_estimator
    if isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase):
        hyperparams.setdefault("value_network", loss.critic_network)
        LossModule.make_value_estimator(loss, value_type, **hyperparams)
    elif isinstance(value_type, ValueEstimatorBase):
        LossModule.make_value_estimator(loss, value_type)
    elif value_type == ValueEstimators.GAE:
        hp: dict[str, Any] = dict(default_value_kwargs(value_type))
        hp["differentiable"] = False
        hp.update(hyperparams)
        hp.setdefault("device", loss._default_device)
        loss._value_estimator = VectorGAE(value_network=loss.critic_network, **hp)
        loss.value_type = value_type
    else:
        raise ValueError(
            f"{type(loss).__name__} supports ValueEstimators.GAE (vector GAE) or a "
            f"ValueEstimatorBase instance or subclass, got value_type={value_type}"
        )


def _split_critic(critic: TensorDictModuleBase) -> tuple[Any, Any] | None:
    """``(encoder, head)`` of a two-stage critic whose encoder reads only observations, or ``None``.

    The encoder is the expensive part (DeepSets over every set element); the head takes its
    features and the weights. A critic of another form is evaluated whole by the estimator.
    """
    if not isinstance(critic, TensorDictSequential) or len(critic.module) != 2:
        return None
    encoder, head = critic.module
    produced = set(encoder.out_keys)
    if not produced & set(head.in_keys) or set(encoder.in_keys) & set(head.in_keys):
        return None
    return encoder, head


def _same_as_following(nxt: TensorDictBase, root: TensorDictBase, ndim: int) -> Tensor:
    """``[*B, T]`` bool: step ``t``'s ``next`` entries equal step ``t + 1``'s root ones, exactly.

    The last step has no following one (``False``); so have steps where an episode ended and the
    env was reset, or where any read key (observations, recurrent state) differs.
    """
    same = torch.zeros(nxt.shape, dtype=torch.bool, device=nxt.device)
    body = same[..., :-1]  # [*B, T - 1], a view
    body.fill_(True)
    ahead, behind = nxt[..., :-1], root[..., 1:]  # batch-dim (time) slices
    for key in root.keys(include_nested=True, leaves_only=True):
        equal = ahead.get(key) == behind.get(key)  # [*B, T - 1, *F]
        body &= equal.reshape(*equal.shape[:ndim], -1).all(-1)
    return same


@torch.no_grad()
def shared_critic_values(
    critic: TensorDictModuleBase, tensordict: TensorDictBase, value_key: NestedKey
) -> tuple[Tensor, Tensor] | None:
    """``V(z_t, w_t)`` and ``V(z_{t+1}, w'_t)`` of a ``[*B, T]`` rollout (time last), one encoder pass.

    The critic's encoder runs on the ``T`` root observations and only on those ``next``
    observations that are not the following step's root observation (the last step, episode
    ends); its features are shifted for the others. The head then runs twice, on the root
    weights and on ``("next", weights)``, so the result is what the critic evaluated on both
    ``tensordict`` and ``tensordict["next"]`` gives (``value`` / ``next value`` ``[*B, T, N, K]``,
    to float rounding), at about half the encoder's work. ``None`` when the critic is not an
    observation encoder followed by a head (evaluate it whole).
    """
    split = _split_critic(critic)
    if split is None or tensordict.ndim < 1:
        return None
    encoder, head = split
    ndim = tensordict.ndim
    nxt_all = tensordict.get("next")
    head_keys = [k for k in head.in_keys if k not in set(encoder.out_keys)]
    for key in (*encoder.in_keys, *head_keys):
        if tensordict.get(key, None) is None or nxt_all.get(key, None) is None:
            return None
    # a NaN next observation (a compact collector's trajectory end) stands for the root one
    data = ValueEstimatorBase._sanitize_next_obs_nan(tensordict, list(encoder.in_keys))
    root = data.select(*encoder.in_keys)
    nxt = data.get("next").select(*encoder.in_keys)
    own = ~_same_as_following(nxt, root, ndim)  # [*B, T]: next observations to encode
    feats = encoder(root.clone(False))  # [*B, T]
    own_feats = encoder(nxt[own])  # [M], M = the number of own next observations
    feature_keys = [k for k in encoder.out_keys if k in set(head.in_keys)]
    root_in = data.select(*head_keys)
    next_in = data.get("next").select(*head_keys)
    for key in feature_keys:
        f = feats.get(key)  # [*B, T, ...]
        steps = f.shape[ndim - 1]
        shifted = torch.empty_like(f)
        shifted.narrow(ndim - 1, 0, steps - 1).copy_(f.narrow(ndim - 1, 1, steps - 1))
        shifted[own] = own_feats.get(key)  # every last step, and the episode ends
        root_in.set(key, f)
        next_in.set(key, shifted)
    return head(root_in).get(value_key), head(next_in).get(value_key)
