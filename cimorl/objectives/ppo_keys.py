"""The tensordict keys of the multi-objective PPO losses: their defaults, the expert's entries.

:class:`PPOKeys` is the ``_AcceptedKeys`` dataclass of
:class:`~cimorl.objectives.MultiObjectivePPOLoss` (TorchRL's convention: ``set_keys`` renames an
entry, ``loss.tensor_keys`` reads them); :class:`~cimorl.objectives.CIMORLLoss` extends it. The
table of keys, shapes and meanings: ``docs/objectives.md``, "Losses".
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from cimorl._utils import as_tuple

__all__ = ["ROOT_KEYS", "PPOKeys", "expert_entries", "group_defaults"]

#: keys of :class:`PPOKeys` that live at the root of the tensordict (team-shared signals); every
#: other default key lives under the group
ROOT_KEYS = frozenset({"done", "terminated"})


@dataclass
class PPOKeys:
    """Tensordict keys the loss reads and writes (rename with ``set_keys``).

    Attributes:
        advantage: vector advantage ``[*B, N, K]``, written by the value estimator.
        value_target: critic target ``[*B, N, K]``, written by the value estimator.
        value: critic output ``[*B, N, K]``; read by the value estimator, j_max and regret.
        reward: vector reward, read under ``"next"`` by the value estimator.
        done: done flag, read under ``"next"`` by the value estimator.
        terminated: terminated flag, read under ``"next"`` by the value estimator.
        action: the stored action.
        action_log_prob: its log-probability at collection.
        loc: mean ``mu`` of the Gaussian, written by the actor.
        scale: standard deviation ``sigma`` of the Gaussian, written by the actor.
        expert_loc: expert mean ``mu*`` (see ``use_expert``).
        expert_scale: expert standard deviation ``sigma*`` (see ``use_expert``).
        weights: the stored objective weights ``[*B, N, K]``.
        agent_mask: optional ``[*B, N]`` bool, agents that take part (alive).
    """

    advantage: NestedKey = ("agents", "advantage")
    value_target: NestedKey = ("agents", "value_target")
    value: NestedKey = ("agents", "state_value")
    reward: NestedKey = ("agents", "reward")
    done: NestedKey = "done"
    terminated: NestedKey = "terminated"
    action: NestedKey = ("agents", "action")
    action_log_prob: NestedKey = ("agents", "action_log_prob")
    loc: NestedKey = ("agents", "loc")
    scale: NestedKey = ("agents", "scale")
    expert_loc: NestedKey = ("agents", "expert_loc")
    expert_scale: NestedKey = ("agents", "expert_scale")
    weights: NestedKey = ("agents", "weights")
    agent_mask: NestedKey = ("agents", "mask")


def group_defaults(keys: type, group: NestedKey) -> dict[str, NestedKey]:
    """The defaults of the keys dataclass ``keys`` moved under ``group`` (all but
    :data:`ROOT_KEYS`, which stay at the root).

    Examples:
        >>> keys = group_defaults(PPOKeys, "team_1")
        >>> keys["advantage"], keys["done"]
        (('team_1', 'advantage'), 'done')
    """
    prefix = as_tuple(group)
    return {
        f.name: f.default if f.name in ROOT_KEYS else (*prefix, *as_tuple(f.default)[1:])
        for f in fields(keys)
    }


def expert_entries(
    td: TensorDictBase, keys: PPOKeys, use_expert: bool | None, owner: str
) -> tuple[Tensor, Tensor] | None:
    """``(expert_loc, expert_scale)`` of the batch when the expert term is on, else ``None``.

    Args:
        td: the batch.
        keys: the loss's ``tensor_keys``.
        use_expert: ``False``: never on; ``None``: on when the batch holds both entries;
            ``True``: always on, and a batch without them raises ``ValueError``.
        owner: the loss's name, for the error messages.

    Raises:
        ValueError: ``use_expert=True`` and an entry is missing, or the batch holds one of the
            two entries only.
    """
    if use_expert is False:
        return None
    loc, scale = td.get(keys.expert_loc, None), td.get(keys.expert_scale, None)
    missing = [
        f"{key!r} ({name})"
        for name, key, value in (
            ("expert_loc", keys.expert_loc, loc),
            ("expert_scale", keys.expert_scale, scale),
        )
        if value is None
    ]
    if missing and use_expert:
        raise ValueError(
            f"{owner}: use_expert=True but the batch has no {' and '.join(missing)}; collect with "
            "the expert or set use_expert=None/False"
        )
    if len(missing) == 1:
        raise ValueError(
            f"{owner}: the batch has one expert key but not {missing[0]}; give both or neither"
        )
    return None if missing else (loc, scale)
