"""The Dirichlet weight sampler ``w ~ Dir(p_w)``, the distribution ``W(w | p_w)`` of Sec. IV-B."""

from __future__ import annotations

import torch
from tensordict.nn import InteractionType, ProbabilisticTensorDictModule
from tensordict.utils import NestedKey

from cimorl._utils import group_key

__all__ = ["make_weight_sampler"]


def make_weight_sampler(
    *,
    group: NestedKey = "agents",
    concentration_key: NestedKey | None = None,
    weights_key: NestedKey | None = None,
    log_prob_key: NestedKey | None = None,
    return_log_prob: bool = True,
    default_interaction_type: InteractionType = InteractionType.RANDOM,
) -> ProbabilisticTensorDictModule:
    """Dirichlet weight sampler ``w ~ Dir(concentration)`` as a ``ProbabilisticTensorDictModule``.

    Under ``set_interaction_type(InteractionType.DETERMINISTIC)`` (or ``MEAN``) it returns the
    Dirichlet mean ``concentration / concentration.sum(-1)``.

    Keys: in ``(group, "concentration")`` ``[*B, N, K]`` > 0; out ``(group, "weights")``
    ``[*B, N, K]`` on the simplex and ``(group, "weights_log_prob")`` ``[*B, N]``.

    Args:
        group: key prefix (string or tuple of strings).
        concentration_key: overrides ``(group, "concentration")``.
        weights_key: overrides ``(group, "weights")``.
        log_prob_key: overrides ``(group, "weights_log_prob")``.
        return_log_prob: write the log-probability of the sample.
        default_interaction_type: how to sample outside ``set_interaction_type`` (random draws by
            default, as in a collector).

    Returns:
        The sampler module.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from cimorl.modules import make_weight_sampler
        >>> sampler = make_weight_sampler()
        >>> td = TensorDict({"agents": TensorDict({"concentration": torch.ones(2, 4, 3)}, [2, 4])}, [2])
        >>> td = sampler(td)
        >>> td["agents", "weights"].sum(-1).allclose(torch.ones(2, 4))
        True
        >>> td["agents", "weights_log_prob"].shape
        torch.Size([2, 4])
    """
    concentration_key = concentration_key or group_key(group, "concentration")
    weights_key = weights_key or group_key(group, "weights")
    log_prob_key = log_prob_key or group_key(group, "weights_log_prob")
    return ProbabilisticTensorDictModule(
        in_keys={"concentration": concentration_key},
        out_keys=[weights_key],
        distribution_class=torch.distributions.Dirichlet,
        return_log_prob=return_log_prob,
        log_prob_key=log_prob_key,
        default_interaction_type=default_interaction_type,
    )
