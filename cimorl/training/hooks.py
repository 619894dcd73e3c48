"""The hooks a training run registers on its :class:`~cimorl.training.Trainer`."""

from __future__ import annotations

import logging
import re
import signal
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from torchrl.record.loggers import Logger

from cimorl.algorithms import Algorithm
from cimorl.training.evaluator import Evaluator
from cimorl.training.logging import log_table
from cimorl.training.trainer import STOP, LoopState

__all__ = [
    "EVAL_SCALARS",
    "CheckpointEvery",
    "EvaluateEvery",
    "LogTraining",
    "ProgressBar",
    "StopAfter",
    "StopOnSignal",
    "evaluation_scalars",
    "log_evaluation",
    "run_inline",
    "training_scalars",
]

log = logging.getLogger("cimorl.training")

#: the metrics of an evaluation logged as scalars under ``eval/``
EVAL_SCALARS = (
    "hypervolume",
    "expected_utility",
    "expected_utility_conditioned",
    "sparsity",
    "spacing",
    "diversity",
    "cardinality",
)
#: a training row's per-objective return, ``return_obj<i>`` (:func:`training_returns`)
_RETURN = re.compile(r"return_obj(\d+)")


def evaluation_scalars(
    evaluation: dict[str, Any],
    names: Sequence[str],
    levels: Mapping[str, Sequence[float]] | None = None,
) -> dict[str, float]:
    """An evaluation's scalars under ``eval/``, the per-objective ones named by objective.

    * ``eval/<metric>``: :data:`EVAL_SCALARS` of the rollout front;
    * ``eval/normalised/<objective>`` and ``eval/return/<objective>``: the mean over the
      evaluation weights of the normalised and the raw return;
    * ``eval/<level>/<objective>``: each reference level of ``levels`` (raw returns, e.g.
      ``{"random": bounds.low}``), logged at every evaluation so that it draws a constant line
      beside ``eval/return/<objective>``.
    """
    metrics = evaluation["metrics"]
    out = {f"eval/{m}": float(metrics[m]) for m in EVAL_SCALARS if m in metrics}
    normalised = np.asarray(evaluation["normalised_returns"], dtype=np.float64).mean(0)
    raw = np.asarray(evaluation["returns"], dtype=np.float64).mean(0)
    for i, name in enumerate(names):
        out[f"eval/normalised/{name}"] = float(normalised[i])
        out[f"eval/return/{name}"] = float(raw[i])
        for level, values in (levels or {}).items():
            out[f"eval/{level}/{name}"] = float(values[i])
    return out


def log_evaluation(
    logger: Logger,
    evaluation: dict[str, Any],
    names: Sequence[str],
    levels: Mapping[str, Sequence[float]] | None = None,
) -> None:
    """An evaluation's scalars (:func:`evaluation_scalars`) and its front as a table (wandb)."""
    frames = evaluation["frames"]
    logger.log_metrics(evaluation_scalars(evaluation, names, levels), step=frames)
    log_table(logger, "eval/front", list(names), evaluation["metrics"].get("front", []), frames)


def training_scalars(row: dict[str, float], names: Sequence[str]) -> dict[str, float]:
    """A row of diagnostics as ``train/<key>``, its returns as ``train/return/<objective>``.

    ``frames`` is left out: it is every metric's x-axis.
    """
    out = {}
    for key, value in row.items():
        if key == "frames":
            continue
        match = _RETURN.fullmatch(key)
        if match is not None and int(match[1]) < len(names):
            key = f"return/{names[int(match[1])]}"
        out[f"train/{key}"] = float(value)
    return out


class LogTraining:
    """Logs the last row of diagnostics under ``train/`` at every iteration (one call per row).

    While :meth:`hold` is on (an evaluation of an earlier step runs in the background), rows wait,
    and :meth:`release` logs them after it: every logger sees its steps in order.
    """

    def __init__(self, logger: Logger, names: Sequence[str]) -> None:
        self.logger, self.names = logger, list(names)
        self._held: list[tuple[dict[str, float], int]] | None = None

    def __call__(self, state: LoopState) -> None:
        if self._held is not None:
            self._held.append((state.history[-1], state.frames))
        else:
            self.log_row(state.history[-1], state.frames)

    def log_row(self, row: dict[str, float], frames: int) -> None:
        """One row of diagnostics (:func:`training_scalars`) at ``frames``."""
        self.logger.log_metrics(training_scalars(row, self.names), step=frames)

    def hold(self) -> None:
        """Keep the next rows until :meth:`release`."""
        if self._held is None:
            self._held = []

    def release(self) -> None:
        """Log the rows kept since :meth:`hold`, in order, and log the next ones at once."""
        held, self._held = self._held or [], None
        for row, frames in held:
            self.log_row(row, frames)


def run_inline(
    fn: Callable[[], Any], on_result: Callable[[Any], None], *, iteration: int = 0
) -> None:
    """``on_result(fn())`` now: the serial form of a run's ``submit``."""
    on_result(fn())


class EvaluateEvery:
    """Evaluates every ``every`` iterations (not at the last: the run's end evaluates).

    ``submit(fn, on_result, iteration=...)`` runs the evaluation ``fn`` and hands its result to
    ``on_result``, which appends it to ``state.evaluations`` and calls ``on_result`` of this hook;
    :func:`run_inline` by default, a run's background evaluation
    (:class:`~cimorl.training.background.BackgroundTask`) where it has one.
    """

    def __init__(
        self,
        evaluator: Evaluator,
        algorithm: Algorithm,
        every: int,
        total_iterations: int,
        on_result: Callable[[dict[str, Any]], None],
        submit: Callable[..., None] = run_inline,
    ) -> None:
        self.evaluator, self.algorithm = evaluator, algorithm
        self.every, self.total = every, total_iterations
        self.on_result, self.submit = on_result, submit

    def __call__(self, state: LoopState) -> None:
        if self.every and state.iteration % self.every == 0 and state.iteration < self.total:
            iteration, frames = state.iteration, state.frames

            def evaluate() -> dict[str, Any]:
                return self.evaluator.evaluate(self.algorithm, iteration=iteration, frames=frames)

            def record(result: dict[str, Any]) -> None:
                state.evaluations.append(result)
                self.on_result(result)

            self.submit(evaluate, record, iteration=iteration)


class CheckpointEvery:
    """Calls ``save()`` every ``every`` iterations (0: never)."""

    def __init__(self, save: Callable[[], Any], every: int) -> None:
        self.save, self.every = save, every

    def __call__(self, state: LoopState) -> None:
        if self.every and state.iteration % self.every == 0:
            self.save()


class StopAfter:
    """Saves and stops the run after ``iterations`` iterations (``None``: never)."""

    def __init__(self, iterations: int | None, save: Callable[[], Any]) -> None:
        self.iterations, self.save = iterations, save

    def __call__(self, state: LoopState) -> str | None:
        if self.iterations is not None and state.iteration >= self.iterations:
            self.save()
            return STOP
        return None


class ProgressBar:
    """A tqdm bar with the live utility and hypervolume (a log line per iteration without tqdm)."""

    def __init__(self, total: int, enabled: bool, start: int = 0) -> None:
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=start, desc="cimorl-train", file=sys.stderr)
            except ImportError:  # pragma: no cover
                self.bar = None

    def __call__(self, state: LoopState) -> None:
        metrics = state.evaluations[-1]["metrics"] if state.evaluations else {}
        text = {
            "frames": int(state.frames),
            "EU": f"{metrics.get('expected_utility', float('nan')):.3g}",
            "HV": f"{metrics.get('hypervolume', float('nan')):.3g}",
        }
        if self.bar is not None:
            self.bar.set_postfix(text, refresh=False)
            self.bar.update(state.iteration - self.bar.n)
        else:
            log.info("iteration %d %s", state.iteration, text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class StopOnSignal:
    """Turns SIGINT / SIGTERM into a stop at the end of the iteration in progress.

    Use as a context manager around the loop and register it as an ``"iteration"`` hook: the first
    signal only sets :attr:`received` (the iteration finishes, the run saves and stops); a second
    one interrupts at once (``KeyboardInterrupt``). Outside the main thread (where Python cannot
    install handlers) it does nothing.
    """

    def __init__(self, signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> None:
        self.signals = signals
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum
        log.warning(
            "%s received: finishing the iteration in progress, then saving (again to stop now)",
            signal.Signals(signum).name,
        )

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()

    def __call__(self, state: LoopState) -> str | None:
        return STOP if self.received is not None else None
