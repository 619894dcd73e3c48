"""Vector GAE: TorchRL's GAE on per-agent, per-objective rewards and values (paper Sec. V).

:class:`VectorGAE` is TorchRL's :class:`~torchrl.objectives.value.GAE` extended through one hook,
``_prepare_signals``, so that the team-shared done flags of a TorchRL multi-agent env broadcast
over the agents and the objectives. Shapes: ``*B`` batch dims, ``T`` time, ``N`` agents, ``K``
objectives.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, default_value_kwargs
from torchrl.objectives.value import GAE, ValueEstimatorBase

__all__ = ["VectorGAE", "install_value_estimator"]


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
