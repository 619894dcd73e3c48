"""What a training loop needs from an algorithm: acting modules, env transforms, ``update(batch)``.

An algorithm owns its networks, losses, optimisers and schedules; the loop only collects batches,
hands them to :meth:`Algorithm.update` and runs its hooks (evaluation, logging, checkpoints). An
on-policy algorithm updates on the batch it is given; an off-policy one keeps a replay buffer,
extends it with the batch and samples its own minibatches inside ``update`` (see
``docs/architecture.md``), so both fit the same loop.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Transform

from cimorl.errors import ConfigError
from cimorl.modules import CIMORLModules
from cimorl.objectives import ParetoArchive

__all__ = ["Algorithm", "make_adam"]

#: devices whose Adam has a fused kernel for floating-point parameters
_FUSED_DEVICES = ("cpu", "cuda")


def make_adam(params: Any, lr: float) -> torch.optim.Adam:
    """``torch.optim.Adam`` over ``params`` (tensors or param-group dicts), fused where it can be.

    Fused, one step is one kernel over every tensor instead of a Python loop per tensor (torch's
    default on CPU): 1.5 against 5.8 ms per step inside CIMORL's update (117 parameter tensors,
    one thread, ``docs/benchmarks.md``). The same update to float rounding. Parameters on another
    device, or not floating point, keep torch's default. A group that names ``fused`` itself
    keeps its own choice (as in ``torch.optim``).
    """
    groups = list(params)
    tensors = [p for g in groups for p in (g["params"] if isinstance(g, dict) else [g])]
    fused = bool(tensors) and all(
        p.device.type in _FUSED_DEVICES and p.dtype.is_floating_point for p in tensors
    )
    return torch.optim.Adam(groups, lr=lr, fused=True if fused else None)


class Algorithm(abc.ABC):
    """Base class of the training algorithms.

    Attributes:
        config: the algorithm's config dataclass.
        modules: per group, its modules (groups may share networks).
        archive: the Pareto archive (front, utopia, the fixed weights ``w*``).
        policy: the module a collector runs (every group).
        transforms: env transforms the policy needs (primers, weight setters, ...).
        iteration: completed updates.
        total_iterations: the run's number of updates (schedules decay over it).
    """

    #: whether :meth:`update` learns from the batch just collected (True) or from a replay buffer
    on_policy: ClassVar[bool] = True
    #: whether the algorithm changes its training env's transforms while it learns (they must then
    #: live in this process: multi-process collectors are refused)
    single_process_collector: ClassVar[bool] = False

    config: Any
    modules: dict[str, CIMORLModules]
    archive: ParetoArchive
    policy: TensorDictModuleBase
    transforms: list[Transform]

    def __init__(self, config: Any, *, seed: int, total_iterations: int) -> None:
        if total_iterations < 1:
            raise ValueError(f"total_iterations must be >= 1, got {total_iterations}")
        self.config = config
        self.seed = int(seed)
        self.total_iterations = int(total_iterations)
        self.iteration = 0

    # ------------------------------------------------------------------ the loop's side
    @abc.abstractmethod
    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """Learn from one collected batch; return the iteration's diagnostics (floats)."""

    def collector_kwargs(self) -> dict[str, Any]:
        """Collector options this algorithm relies on (e.g. whole episodes per batch)."""
        return {}

    @classmethod
    def check_budget(cls, config: Any, *, num_envs: int, max_steps: int, total_frames: int) -> None:
        """Raise ``ConfigError`` when the budgets cannot run (before anything is built)."""
        for name, value in (
            ("env.num_envs", num_envs),
            ("env.max_steps", max_steps),
            ("experiment.total_frames", total_frames),
        ):
            if value < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")

    def compile_update(self) -> None:
        """Run the update's forward and backward through ``torch.compile`` (``experiment.compile``).

        Algorithms without a compiled update refuse it, naming the flag to turn off.
        """
        raise ConfigError(
            f"{type(self).__name__} has no compiled update: set experiment.compile=false"
        )

    @property
    def frames_per_batch(self) -> int:
        """Frames the collector gathers per iteration (the config's ``frames_per_batch``)."""
        return int(self.config.frames_per_batch)

    # ------------------------------------------------------------------ acting and values
    @property
    def groups(self) -> dict[str, int]:
        """Group name -> number of agents."""
        return {g: m.n_agents for g, m in self.modules.items()}

    @property
    def num_objectives(self) -> int:
        return self.archive.num_objectives

    @abc.abstractmethod
    def eval_policy(self) -> TensorDictModuleBase:
        """A module acting (every group) from weights written into ``(group, "weights")``."""

    def evaluation_rollout(
        self,
        rollout: Callable[..., dict[str, torch.Tensor]],
        weights: torch.Tensor,
        score: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Per-weight returns at the evaluation weights ``[W, K]``: ``rollout(policy, weights)``.

        ``rollout`` runs fixed-weight rollouts of a policy (the evaluator's); a weight-conditioned
        algorithm hands it :meth:`eval_policy`, a multi-policy one picks per weight from its set,
        comparing returns through ``score`` (raw ``[..., K]`` -> the metrics' normalised units).
        """
        return rollout(self.eval_policy(), weights)

    @abc.abstractmethod
    def critic_values(self, td: TensorDictBase, weights: torch.Tensor) -> torch.Tensor:
        """Team mean of ``V_φ(z, w)`` ``[W, K]`` for each of ``weights`` ``[W, K]`` (``td`` of W envs)."""

    def generators(self) -> dict[str, torch.Generator]:
        """The transforms' own generators (their states make a resumed run exact)."""
        return {
            f"transform_{i}": t.generator
            for i, t in enumerate(self.transforms)
            if isinstance(getattr(t, "generator", None), torch.Generator)
        }

    # ------------------------------------------------------------------ state
    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything to resume exactly: networks (once), loss buffers, archive, optimisers."""

    @abc.abstractmethod
    def load_state_dict(self, state: Mapping[str, Any], *, networks_only: bool = False) -> None:
        """Restore :meth:`state_dict`; ``networks_only`` loads what acting and evaluating need."""
