"""MOMAPPO as MOMAland runs it and the paper compares it: one policy per training weight.

An outer loop over a fixed set of ``num_policy_weights`` training weights (a stream of the
training seed, never the evaluation's ``w*``): the run's iterations are split evenly, and member
``m`` is trained for its share on the linear scalarisation at its own weight ``w_m`` (a
:class:`~cimorl.algorithms.MOMAPPO` with a one-weight set). For the paper's table, 150e3 frames
per weight: ``experiment.total_frames = num_policy_weights x 150000``.

Evaluation (Sec. VII, "for each weight vector in the evaluation batch, we select the specific
policy from their generated set that maximizes the expected utility"): every member is rolled out
at its own weight, and each evaluation weight ``w*`` takes the member whose returns have the best
utility at ``w*``. The critic front is each member's critic at its own weight.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase

from cimorl._utils import derived_seed
from cimorl.algorithms.base import Algorithm
from cimorl.algorithms.config import ModelConfig
from cimorl.algorithms.momappo import _WEIGHT_SET_STREAM, MOMAPPO, MOMAPPOConfig
from cimorl.algorithms.registry import register
from cimorl.errors import ConfigError
from cimorl.objectives import tchebycheff_scalarisation, uniform_simplex

__all__ = ["MOMAPPOMulti", "MultiPolicy"]


class MultiPolicy(TensorDictModuleBase):
    """The acting policy of a set: writes the active member's weight, then runs that member.

    ``active`` and ``weight_set`` are buffers, so a multi-process collector's weight sync carries
    which member acts.
    """

    active: torch.Tensor
    weight_set: torch.Tensor

    def __init__(self, members: list[TensorDictModuleBase], weight_set: torch.Tensor, groups):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.groups = dict(groups)
        self.register_buffer("weight_set", weight_set.clone())
        self.register_buffer("active", torch.zeros((), dtype=torch.long))
        self.in_keys = sorted({k for m in members for k in m.in_keys}, key=str)
        self.out_keys = sorted({k for m in members for k in m.out_keys}, key=str)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        i = int(self.active)
        w = self.weight_set[i].to(tensordict.device) if tensordict.device else self.weight_set[i]
        batch = tensordict.batch_size
        for g, n in self.groups.items():
            tensordict.set((g, "weights"), w.expand(*batch, n, w.shape[-1]).clone())
        return self.members[i](tensordict)


@register("momappo_multi", MOMAPPOConfig)
class MOMAPPOMulti(Algorithm):
    """A set of MOMAPPO policies, one per training weight, trained one after the other.

    Args:
        config: a :class:`~cimorl.algorithms.MOMAPPOConfig` (``num_policy_weights`` members).
        env: the untransformed env.
        model: the network config.

    Keyword Args:
        seed, weights_seed, total_iterations, device: as :class:`~cimorl.algorithms.PPOAlgorithm`;
            ``total_iterations`` must split evenly over the members.
    """

    config: MOMAPPOConfig

    def __init__(
        self,
        config: MOMAPPOConfig,
        env: EnvBase,
        model: ModelConfig | Mapping[str, Any],
        *,
        seed: int = 0,
        weights_seed: int | None = None,
        total_iterations: int = 1,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(config, seed=seed, total_iterations=total_iterations)
        m = config.num_policy_weights
        if m < 1 or total_iterations % m:
            raise ConfigError(
                f"momappo_multi trains algo.num_policy_weights={m} policies one after the other: "
                f"the run's {total_iterations} iterations must split evenly over them (set "
                "experiment.total_frames = num_policy_weights x frames per policy)"
            )
        self.iterations_per_member = total_iterations // m
        gen = torch.Generator().manual_seed(derived_seed(seed, _WEIGHT_SET_STREAM))
        k = env.full_reward_spec[next(iter(env.full_reward_spec.keys())), "reward"].shape[-1]
        self.weight_set = uniform_simplex(m, k, gen)
        self.members = [
            MOMAPPO(
                config,
                env,
                model,
                seed=derived_seed(seed, 10 + i),
                weights_seed=seed if weights_seed is None else weights_seed,
                total_iterations=self.iterations_per_member,
                device=device,
                weight_set=self.weight_set[i : i + 1],
            )
            for i in range(m)
        ]
        first = self.members[0]
        self.modules, self.archive = first.modules, first.archive
        self.policy = MultiPolicy([a.policy for a in self.members], self.weight_set, self.groups)
        self.transforms = []  # the policy writes the active member's weight itself

    @property
    def active(self) -> int:
        """The member being trained (and acting in the collector)."""
        return int(self.policy.active)

    def collector_kwargs(self) -> dict[str, Any]:
        return self.members[0].collector_kwargs()

    @classmethod
    def check_budget(cls, config, *, num_envs, max_steps, total_frames) -> None:
        MOMAPPO.check_budget(
            config, num_envs=num_envs, max_steps=max_steps, total_frames=total_frames
        )

    def compile_update(self) -> None:
        """Every member's update through ``torch.compile``."""
        for member in self.members:
            member.compile_update()

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One update of the active member; the next member takes over after its share."""
        row = self.members[self.active].update(batch)
        row["member"] = self.active
        self.iteration += 1
        if self.iteration % self.iterations_per_member == 0 and self.active + 1 < len(self.members):
            self.policy.active.fill_(self.active + 1)
        return row

    # ------------------------------------------------------------------ evaluation
    def eval_policy(self) -> TensorDictModuleBase:
        """The active member acting from given weights (evaluation picks per weight instead)."""
        return self.members[self.active].eval_policy()

    def evaluation_rollout(
        self,
        rollout: Callable[..., dict[str, torch.Tensor]],
        weights: torch.Tensor,
        score: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Each member at its own weight; each evaluation weight gets the best member's returns.

        "Best" is the augmented Tchebycheff utility at the evaluation weight (``algo.rho``) of the
        member's returns in the metrics' units (``score``; raw returns without it).
        """
        runs = [
            rollout(a.eval_policy(), w[None])
            for a, w in zip(self.members, self.weight_set, strict=True)
        ]
        out = {key: torch.cat([r[key] for r in runs]) for key in ("returns", "returns_discounted")}
        scored = out["returns"] if score is None else score(out["returns"])  # [M, K]
        utility = tchebycheff_scalarisation(
            weights.to(scored.dtype).unsqueeze(-2),  # [W, 1, K]
            scored.unsqueeze(0),  # [1, M, K]
            rho=self.config.rho,
        )  # [W, M]
        self.selected = utility.argmax(-1)  # [W]
        return {key: value[self.selected] for key, value in out.items()}

    @torch.no_grad()
    def critic_values(self, td: TensorDictBase, weights: torch.Tensor) -> torch.Tensor:
        """For each weight, the critic of the member trained nearest to it, at that member's weight."""
        near = (weights @ self.weight_set.T.to(weights.dtype)).argmax(-1)  # [W]
        values = torch.stack(
            [
                a.critic_values(td, w.expand(td.shape[0], -1))
                for a, w in zip(self.members, self.weight_set, strict=True)
            ]
        )  # [M, W, K]
        return values[near, torch.arange(weights.shape[0])]

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "members": [a.state_dict() for a in self.members],
            "weight_set": self.weight_set.clone(),
            "active": self.active,
            "iteration": self.iteration,
        }

    def load_state_dict(self, state: Mapping[str, Any], *, networks_only: bool = False) -> None:
        if len(state["members"]) != len(self.members):
            raise ConfigError(
                f"the checkpoint holds {len(state['members'])} policies, this set "
                f"{len(self.members)}"
            )
        for member, saved in zip(self.members, state["members"], strict=True):
            member.load_state_dict(saved, networks_only=networks_only)
        self.weight_set.copy_(state["weight_set"])
        self.policy.weight_set.copy_(state["weight_set"])
        self.policy.active.fill_(int(state["active"]))
        if not networks_only:
            self.iteration = int(state["iteration"])

    def generators(self) -> dict[str, torch.Generator]:
        return {}
