"""CIMORL-MPPI (Sec. V): CIMORL whose policy is also pulled toward a multi-objective MPPI expert."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from cimorl._utils import scenario_of
from cimorl.algorithms.cimorl import CIMORL, CIMORLConfig
from cimorl.algorithms.config import check_range
from cimorl.algorithms.registry import register
from cimorl.errors import ConfigError
from cimorl.experts import MOMPPI, ExpertPolicy

__all__ = ["CIMORLMPPI", "CIMORLMPPIConfig", "MPPIConfig"]


@dataclass
class MPPIConfig:
    """The MOMPPI expert's budget and shape (``algo.expert.*``)."""

    samples: int = MISSING  # T, root samples per state (the paper: 2000, GPU-sized)
    horizon: int = MISSING  # D, imagined steps per sample (the paper: 25)
    temperature: float = MISSING  # lambda of softmax(-V_max / lambda), in deviation units
    std_floor: float = MISSING  # smallest expert_scale
    max_states: int = MISSING  # imagined states per batched step at most (memory)

    def check(self) -> None:
        """A ``ValueError`` naming the first field out of range (called by the algorithm's config:
        the schema builds this dataclass with every field still missing)."""
        check_range("algo.expert.samples", self.samples, 1)
        check_range("algo.expert.horizon", self.horizon, 1)
        check_range("algo.expert.temperature", self.temperature, 0.0, low_open=True)
        check_range("algo.expert.std_floor", self.std_floor, 0.0)
        check_range("algo.expert.max_states", self.max_states, self.samples)


@dataclass
class CIMORLMPPIConfig(CIMORLConfig):
    """CIMORL's options plus the expert's (``use_expert`` must be true)."""

    expert: MPPIConfig = field(default_factory=MPPIConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.expert.check()
        if not self.use_expert:
            raise ValueError(
                f"algo.use_expert must be true for {self.name!r}: it trains with its MPPI expert "
                "(use algo=cimorl for CIMORL without one)"
            )


@register("cimorl_mppi", CIMORLMPPIConfig)
class CIMORLMPPI(CIMORL):
    """CIMORL + the MOMPPI expert of Alg. 2, planned on the privileged ``"state"`` of each frame.

    After the vector GAE and the archive update of :meth:`CIMORL.prepare`, the expert plans from
    every collected state with the agents' stored weights, the current actor and critic and the
    archive's current utopia and nadir, and writes ``(g, "expert_loc")``/``(g, "expert_scale")``;
    the loss's expert term (Eq. (12), blended by α* decaying 1 -> 0) pulls the policy toward it.
    Planning in ``prepare`` rather than in the collector means the expert is always the main
    process's current one (no frozen copy in a collector worker) and every frame of the batch is
    planned in one batched call; it never runs in evaluation episodes.
    """

    config: CIMORLMPPIConfig

    def __init__(self, config: CIMORLMPPIConfig, env: EnvBase, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, env, *args, **kwargs)
        scenario = scenario_of(env)
        if scenario is None:
            raise ConfigError(
                f"algo={config.name} plans on a cimorl scenario's pure dynamics; "
                f"{type(env).__name__} has none (a PettingZoo env cannot be branched)"
            )
        e = self.config.expert
        self.expert = MOMPPI(
            scenario,
            {g: ExpertPolicy.from_modules(m) for g, m in self.modules.items()},
            self.archive,
            samples=e.samples,
            horizon=e.horizon,
            gamma=self.config.gamma,
            temperature=e.temperature,
            std_floor=e.std_floor,
            max_states=e.max_states,
        )

    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """CIMORL's preparation, then the expert's Gaussian for every collected frame."""
        super().prepare(batch)
        state = batch.get("state", None)
        if state is None:
            raise ValueError(
                f"{type(self).__name__}: the batch has no privileged 'state' to plan from"
            )
        weights = {g: batch.get(self.losses[g].tensor_keys.weights) for g in self.modules}
        planned = self.expert(state, weights)
        for g, loss in self.losses.items():
            batch.set(loss.tensor_keys.expert_loc, planned[g, "expert_loc"])
            batch.set(loss.tensor_keys.expert_scale, planned[g, "expert_scale"])
        return batch
