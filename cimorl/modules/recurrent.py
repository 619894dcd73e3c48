"""Recurrent state at nested per-agent keys, registered with an env the TorchRL way."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from cimorl._utils import as_tuple

__all__ = ["state_primer"]


def state_primer(keys: Sequence[NestedKey], n_agents: int, size: int) -> TensorDictPrimer:
    """A ``TensorDictPrimer`` of zero states ``[N, size]`` per env at each of ``keys``.

    The composite that holds a leaf is the per-agent one (shape ``[N]``), the ones above it have
    no shape, so the specs expand to any env batch (``expand_specs=True``).

    Examples:
        >>> primer = state_primer([("agents", "x1"), ("agents", "x2")], n_agents=5, size=3)
        >>> primer.primers["agents", "x2"].shape
        torch.Size([5, 3])
    """
    spec = Composite()
    for key in keys:
        path = as_tuple(key)
        for depth in range(1, len(path)):
            if path[:depth] not in spec.keys(include_nested=True):
                spec[path[:depth]] = Composite(shape=(n_agents,) if depth == len(path) - 1 else ())
        spec[path] = Unbounded(shape=(n_agents, size))
    return TensorDictPrimer(spec, expand_specs=True)
