"""An expert that acts: a TensorDict module that plans from ``"state"`` at every step.

The training algorithms use the experts as targets (``expert_loc``/``expert_scale`` in
``prepare``); this module puts one in the acting loop instead, e.g. behind a weight predictor in
``env.rollout`` or a collector, to see what the expert itself earns or to act with it at
deployment. A centralised planner reads the privileged ``"state"``; a planner that reads other
keys says so in its ``in_keys`` (e.g. ``(group, "local_state")``) and gets the tensordict
restricted to them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from cimorl.experts._base import Planner

__all__ = ["ExpertActor"]


class ExpertActor(TensorDictModuleBase):
    """``"state"`` + ``(g, "weights")`` -> ``(g, "action")``, ``(g, "expert_loc")``, ``"expert_scale"``.

    The action is the expert's mean (``DETERMINISTIC``/``MODE``/``MEAN`` exploration, the
    default outside an exploration context) or a sample of ``Normal(loc, scale)`` clipped to the
    action box (``RANDOM``).

    Args:
        expert: a planner (:class:`~cimorl.experts.MOMPPI`, :class:`~cimorl.experts.MONTS`);
            its ``in_keys`` (default ``["state"]``) are the keys it plans from.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictSequential
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.experts import MOMPPI, ExpertActor, ExpertPolicy
        >>> from cimorl.modules import make_resource_modules
        >>> from cimorl.objectives import ParetoArchive
        >>> from torchrl.envs import TransformedEnv
        >>> _ = torch.manual_seed(0)
        >>> env = ResourceAssignmentEnv(num_envs=2, seed=0, max_steps=3)
        >>> m = make_resource_modules(env)
        >>> archive = ParetoArchive(6)
        >>> _ = archive.insert(torch.randn(8, 6))
        >>> expert = MOMPPI(env.scenario, {"agents": ExpertPolicy.from_modules(m)}, archive,
        ...                 samples=4, horizon=2)
        >>> acting = TensorDictSequential(m.encoder, m.weights, m.sampler, ExpertActor(expert))
        >>> td = TransformedEnv(env, m.env_transforms()).rollout(3, acting)
        >>> td["agents", "action"].shape, bool((td["agents", "action"] == td["agents", "expert_loc"]).all())
        (torch.Size([2, 3, 5, 2]), True)
    """

    def __init__(self, expert: Planner) -> None:
        super().__init__()
        self.expert = expert
        groups = expert.groups
        self.planner_keys = list(getattr(expert, "in_keys", ["state"]))
        self.in_keys = [*self.planner_keys, *[(g, "weights") for g in groups]]
        self.out_keys = [
            *[(g, name) for g in groups for name in ("action", "expert_loc", "expert_scale")]
        ]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.planner_keys:
            if tensordict.get(key, None) is None:
                if key == "state":
                    raise ValueError(
                        "ExpertActor: the tensordict has no privileged 'state' (it plans from "
                        "it; an env that hides its state cannot host a centralised expert)"
                    )
                hint = ""
                if isinstance(key, tuple) and key[-1] == "local_state":
                    hint = "; build the env with local_state=True (it is off by default)"
                raise ValueError(
                    f"ExpertActor: the tensordict has no {key!r}, which the planner "
                    f"{type(self.expert).__name__} reads (its in_keys: {self.planner_keys}){hint}"
                )
        if self.planner_keys == ["state"]:
            planned_from = tensordict.get("state")
        else:
            planned_from = tensordict.select(*self.planner_keys)
        weights = {}
        for g in self.expert.groups:
            w = tensordict.get((g, "weights"), None)
            if w is None:
                raise ValueError(
                    f"ExpertActor: missing ({g!r}, 'weights'): put the weight predictor (or fixed "
                    "weights) before the expert"
                )
            weights[g] = w
        planned = self.expert(planned_from, weights)
        sample = exploration_type() == ExplorationType.RANDOM
        for g in self.expert.groups:
            loc, scale = planned[g, "expert_loc"], planned[g, "expert_scale"]
            action = (loc + scale * torch.randn_like(loc)).clamp(-1.0, 1.0) if sample else loc
            tensordict.set((g, "expert_loc"), loc)
            tensordict.set((g, "expert_scale"), scale)
            tensordict.set((g, "action"), action)
        return tensordict
