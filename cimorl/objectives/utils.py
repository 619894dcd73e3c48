"""Helpers shared by the losses and the apps: archive insertion, saving a loss without its archive.

* :func:`archive_values` inserts a batch's per-agent value vectors into a
  :class:`~cimorl.objectives.ParetoArchive` (what ``CIMORLLoss.update_archive`` does, and what an
  app that keeps a front for another loss, e.g. MOMAPPO, can call);
* :func:`keep_out_of_state_dict` makes ``module.state_dict()`` skip a submodule that its owner
  saves itself (the archive shared by the losses of several groups).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from cimorl._utils import check_shape, require
from cimorl.objectives.pareto import ParetoArchive

__all__ = ["ARCHIVE_POINTS", "archive_values", "keep_out_of_state_dict"]

# Default number of value vectors inserted per call: the archive's insertion costs a pairwise
# dominance matrix over (entries + points), so a rollout of num_envs x T x N vectors is subsampled.
ARCHIVE_POINTS = 512


@torch.no_grad()
def archive_values(
    tensordict: TensorDictBase,
    archive: ParetoArchive,
    source: NestedKey,
    points: int = ARCHIVE_POINTS,
    *,
    agent_mask: NestedKey | None = None,
) -> Tensor:
    """Insert the per-agent value vectors of a batch into ``archive`` (which updates the utopia).

    The vectors ``tensordict[source]`` ``[*B, N, K]`` are flattened to ``[prod(B) * N, K]``,
    those of agents outside ``tensordict[agent_mask]`` ``[*B, N]`` (when the batch holds that key)
    dropped, and at most ``points`` of them, evenly strided over the flattened batch (first and
    last included), are inserted.

    Args:
        tensordict: the batch.
        archive: the Pareto archive to insert into.
        source: key of the value vectors ``[*B, N, K]`` (e.g. ``(group, "state_value")``).
        points: at most this many vectors are inserted, ``>= 1``.
        agent_mask: optional key of the bool agent mask ``[*B, N]`` (agents alive, e.g.
            ``loss.tensor_keys.agent_mask``); ignored when absent from the batch.

    Returns:
        ``[P]`` bool: which of the ``P`` inserted vectors are archive entries afterwards.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from cimorl.objectives import ParetoArchive, archive_values
        >>> values = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.5, 0.5], [0.2, 0.2]]])  # [B, N, K]
        >>> td = TensorDict({"agents": TensorDict({"state_value": values}, [2, 2])}, [2])
        >>> archive = ParetoArchive(2, num_weights=8)
        >>> # 4 vectors, 3 inserted: rows 0, 2, 3 of the flattened [B * N, K]; (0.2, 0.2) is dominated
        >>> archive_values(td, archive, ("agents", "state_value"), points=3).tolist()
        [True, True, False]
        >>> len(archive), archive.utopia.tolist()
        (2, [1.0, 0.5])
    """
    if points < 1:
        raise ValueError(f"archive_values: points must be >= 1, got points={points}")
    values = require(tensordict, source, "archive_values", "value vectors [*B, N, K]")
    if values.ndim < 2:
        raise ValueError(
            f"archive_values: {source!r} must have shape [*B, N, K], got {list(values.shape)}"
        )
    flat = values.reshape(-1, values.shape[-1])
    mask = None if agent_mask is None else tensordict.get(agent_mask, None)
    if mask is not None:
        if mask.dtype != torch.bool:
            raise ValueError(f"archive_values: {agent_mask!r} must be bool, got {mask.dtype}")
        check_shape("archive_values", agent_mask, mask, values.shape[:-1], " ([*B, N])")
        flat = flat[mask.reshape(-1)]
    if flat.shape[0] > points:
        index = torch.linspace(0, flat.shape[0] - 1, points, device=flat.device)
        flat = flat[index.round().long()]
    return archive.insert(flat)


def _drop_from_state_dict(
    name: str, module: nn.Module, state_dict: dict[str, Any], prefix: str, local_metadata: Any
) -> None:
    """``state_dict`` post-hook: remove the entries of submodule ``name``."""
    child = f"{prefix}{name}"
    for key in [k for k in state_dict if k.startswith(child + ".")]:
        del state_dict[key]
    metadata = getattr(state_dict, "_metadata", None)
    if metadata is not None:
        for key in [k for k in metadata if k == child or k.startswith(child + ".")]:
            del metadata[key]


def _keep_on_load(
    name: str, module: nn.Module, state_dict: dict[str, Any], prefix: str, *_
) -> None:
    """``load_state_dict`` pre-hook: give submodule ``name`` its own current state to load.

    Entries of an older state dict that saved the submodule are replaced (or dropped), so loading
    leaves the submodule exactly as it is and a state dict without it is not missing anything.
    """
    child = f"{prefix}{name}."
    current = getattr(module, name).state_dict(prefix=child, keep_vars=True)
    for key in [k for k in state_dict if k.startswith(child) and k not in current]:
        del state_dict[key]
    state_dict.update(current)


def keep_out_of_state_dict(module: nn.Module, name: str) -> None:
    """Save and load ``module`` without its submodule ``name``, which its owner saves itself.

    The submodule stays registered (``.to(device)``, ``.buffers()``, ``.double()`` ... still reach
    it); only ``module.state_dict()`` leaves its entries out and ``module.load_state_dict(...)``
    leaves it untouched (entries of it in an older state dict are ignored). Works when ``module``
    is itself nested in another module.

    Args:
        module: the owner of the submodule (e.g. a loss).
        name: the attribute name of the submodule (e.g. ``"archive"``).

    Examples:
        >>> from torch import nn
        >>> net = nn.Sequential(nn.Linear(2, 2), nn.Linear(2, 1))
        >>> keep_out_of_state_dict(net, "1")
        >>> sorted(net.state_dict())
        ['0.bias', '0.weight']
        >>> net.load_state_dict(net.state_dict())
        <All keys matched successfully>
    """
    if not isinstance(getattr(module, name, None), nn.Module):
        raise ValueError(
            f"keep_out_of_state_dict: {type(module).__name__} has no submodule {name!r}"
        )
    module.register_state_dict_post_hook(partial(_drop_from_state_dict, name))
    module.register_load_state_dict_pre_hook(partial(_keep_on_load, name))
