"""The training loop: collect a batch, hand it to the algorithm, run the registered hooks.

The loop is the same for on- and off-policy algorithms (an off-policy algorithm's ``update``
extends its replay buffer and samples its own minibatches). What happens around an update is a
hook registered on a stage, the way TorchRL's ``Trainer.register_op`` works:

* ``"batch"``: ``op(batch, state)`` before the update (may return a replacement batch);
* ``"update"``: ``op(row, batch, state)`` after the update, where ``row`` is the iteration's
  diagnostics (the op may add entries to it);
* ``"iteration"``: ``op(state)`` once the iteration is complete (evaluation, logging,
  checkpoints, progress); returning :data:`STOP` ends the run early.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from tensordict import TensorDictBase

from cimorl.algorithms import Algorithm

__all__ = ["STAGES", "STOP", "LoopState", "Trainer"]

STAGES = ("batch", "update", "iteration")
#: returned by an ``"iteration"`` hook to end the run after this iteration
STOP = "stop"


@dataclass
class LoopState:
    """What the loop has done: counters, one row of diagnostics per iteration, evaluations.

    ``elapsed_s`` is the wall time of the iterations before this process (a resumed run continues
    its clock).
    """

    iteration: int = 0
    frames: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    elapsed_s: float = 0.0

    def state_dict(self) -> dict[str, Any]:
        return {
            "iteration": self.iteration,
            "frames": self.frames,
            "history": self.history,
            "evaluations": self.evaluations,
            "elapsed_s": self.elapsed_s,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> LoopState:
        return cls(**{k: state[k] for k in cls.__dataclass_fields__ if k in state})


class Trainer:
    """Drives ``collector`` -> :meth:`Algorithm.update` -> hooks until the collector is exhausted.

    Args:
        algorithm: what learns.
        collector: any TorchRL collector (iterable of batches, ``update_policy_weights_``,
            ``shutdown``). The loop sends the weights after every update, unless the collector
            sends them itself as it hands out a batch (``update_at_each_batch``).
        state: where the counters and the history live (a resumed run passes its own).

    Examples:
        >>> trainer = Trainer(algorithm, collector)  # doctest: +SKIP
        >>> trainer.register_op("iteration", lambda state: STOP if state.iteration == 3 else None)
        ... # doctest: +SKIP
        >>> trainer.train().iteration  # doctest: +SKIP
        3
    """

    def __init__(self, algorithm: Algorithm, collector: Any, state: LoopState | None = None):
        self.algorithm = algorithm
        self.collector = collector
        self.state = state or LoopState()
        self._ops: dict[str, list[Callable[..., Any]]] = {s: [] for s in STAGES}

    def register_op(self, stage: str, op: Callable[..., Any]) -> None:
        """Run ``op`` at ``stage`` of every iteration (stages: :data:`STAGES`), in order of registration."""
        if stage not in self._ops:
            raise ValueError(f"unknown stage {stage!r}; stages are {list(STAGES)}")
        self._ops[stage].append(op)

    def train(self) -> LoopState:
        """Run until the collector's frames are spent or a hook returns :data:`STOP`."""
        state = self.state
        start = time.perf_counter() - state.elapsed_s
        try:
            for batch in self.collector:
                state.iteration += 1
                state.frames += batch.numel()
                for op in self._ops["batch"]:
                    replaced = op(batch, state)
                    batch = batch if replaced is None else replaced
                row = self.algorithm.update(batch)
                if not getattr(self.collector, "update_at_each_batch", False):
                    # workers of multi-process collectors (one that updates them itself when it
                    # hands out a batch must not get weights in the middle of a rollout)
                    self.collector.update_policy_weights_()
                for op in self._ops["update"]:
                    op(row, batch, state)
                state.elapsed_s = time.perf_counter() - start
                row["time_s"] = state.elapsed_s
                state.history.append(row)
                stop = False
                for op in self._ops["iteration"]:
                    stop = (op(state) == STOP) or stop
                if stop:
                    break
        finally:
            self.collector.shutdown()
        return state


def training_returns(batch: TensorDictBase, groups: list[str], max_steps: int) -> dict[str, float]:
    """Per objective, the mean team-mean return of the episodes a batch completes.

    Each env's own ``("next", "done")`` ends its episodes (envs that end early, PettingZoo ones
    that crash, count right); a batch in which no episode ends reports the per-step mean scaled to
    ``max_steps`` steps. Returns ``{"return_obj<i>": value}``.
    """
    import torch

    rewards = torch.cat([batch["next", g, "reward"] for g in groups], -2).mean(-2)  # [*E, T, K]
    steps, k = rewards.shape[-2:]
    rewards = rewards.reshape(-1, steps, k)  # [E, T, K]
    done = batch["next", "done"].reshape(-1, steps)  # [E, T]
    episode = torch.cumsum(done.long(), -1) - done.long()  # episode index of every step
    sums = torch.zeros(done.shape[0], steps + 1, k, dtype=rewards.dtype, device=rewards.device)
    sums.scatter_add_(1, episode.unsqueeze(-1).expand(-1, -1, k), rewards)
    finished = torch.arange(steps + 1, device=done.device) < done.sum(-1, keepdim=True)  # [E, T+1]
    if finished.any():
        per_objective = sums[finished].mean(0)  # [K]
    else:
        per_objective = rewards.mean((0, 1)) * max_steps
    return {f"return_obj{i}": v for i, v in enumerate(per_objective.tolist())}
