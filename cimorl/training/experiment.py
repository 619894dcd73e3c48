"""One training run wired from a config: each part built by its own factory, then the loop.

:class:`Experiment` composes; it does no learning itself. The env comes from
:func:`~cimorl.training.envs.make_env_factory`, the algorithm from the registry, evaluation from
:class:`~cimorl.training.evaluator.Evaluator`, the loop from :class:`~cimorl.training.Trainer`
with its hooks, logging from :mod:`cimorl.training.logging` and files from
:mod:`cimorl.training.report`. A training run owns the process's global RNGs: it seeds them
(network initialisation and the collectors' sampling draw from them) and saves them with every
checkpoint, so that a resumed run continues exactly.
"""

from __future__ import annotations

import json
import logging
import shutil
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import Compose, TransformedEnv

from cimorl._utils import derived_seed
from cimorl.algorithms import get_algorithm
from cimorl.envs import ScenarioEnv
from cimorl.errors import ConfigError, Interrupted
from cimorl.training.background import BackgroundTask, pick_background
from cimorl.training.bounds import ReturnBounds, compute_bounds
from cimorl.training.checkpoint import load_checkpoint, save_checkpoint
from cimorl.training.collectors import EnvMaker, make_collector
from cimorl.training.envs import make_env_factory
from cimorl.training.evaluator import Evaluator
from cimorl.training.hooks import (
    CheckpointEvery,
    EvaluateEvery,
    LogTraining,
    ProgressBar,
    StopAfter,
    StopOnSignal,
    log_evaluation,
)
from cimorl.training.logging import (
    close_logger,
    log_artifact,
    log_images,
    log_summary,
    make_logger,
    wants_media,
)
from cimorl.training.report import (
    SUMMARY_METRICS,
    conditioned_utility,
    objective_names,
    plot_progress,
    plot_run,
    scripted_comparison,
    write_csv,
    write_metrics,
)
from cimorl.training.seeding import rng_state, seed_everything, set_rng_state
from cimorl.training.threads import set_threads
from cimorl.training.trainer import LoopState, Trainer, training_returns
from cimorl.training.validation import check_output_dir, check_resumable, validate_train_config

__all__ = ["Experiment", "train"]

log = logging.getLogger("cimorl.training")

#: random streams of the training seed for the collector workers (cimorl._utils.derived_seed)
_WORKER_STREAM = 100


class Experiment:
    """One training run of ``cfg`` (the composed ``cimorl-train`` config) writing into ``out_dir``.

    Attributes:
        cfg: the config.
        make_env: ``(num_envs, seed) -> env`` of the config's env.
        base_env: the training env (untransformed), ``env`` with the algorithm's transforms.
        algorithm: the registered algorithm, built for ``base_env``.
        evaluator: evaluations during training (``experiment.eval_episodes`` starts per weight).
        final_evaluator: the initial and the final policy's evaluations on
            ``experiment.final_eval_episodes`` starts, normalised by bounds of those starts
            (``evaluator`` itself when the two counts are equal).
        final_evaluations: ``initial`` and (after :meth:`finish`) ``final`` of ``final_evaluator``.
        state: the loop's counters, history and evaluations.
        logger: the TorchRL logger.
    """

    def __init__(self, cfg: DictConfig, out_dir: Path | str = ".") -> None:
        self.cfg = cfg
        self.out = Path(out_dir)
        x, e = cfg.experiment, cfg.env
        algo_cfg = validate_train_config(cfg)  # every value, before anything is built
        entry = get_algorithm(cfg.algo.algorithm)
        check_output_dir(self.out, resume=x.resume, overwrite=x.overwrite)
        entry.cls.check_budget(
            algo_cfg, num_envs=e.num_envs, max_steps=e.max_steps, total_frames=x.total_frames
        )
        if x.total_frames % algo_cfg.frames_per_batch:
            fit = max(1, x.total_frames // algo_cfg.frames_per_batch) * algo_cfg.frames_per_batch
            raise ConfigError(
                f"experiment.total_frames ({x.total_frames}) must be a multiple of "
                f"algo.frames_per_batch ({algo_cfg.frames_per_batch}), e.g. {fit}: every "
                "iteration collects one whole batch"
            )
        self.total_iterations = x.total_frames // algo_cfg.frames_per_batch
        if self._multi_process and getattr(entry.cls, "single_process_collector", False):
            raise ConfigError(
                f"algo={cfg.algo.name} sets its training env's transforms while it learns (e.g. "
                "MO-MIX's exploration guide), which worker processes would not see: use "
                f"experiment.collector=sync with collector_workers=1 (got {x.collector!r} with "
                f"{x.collector_workers} workers)"
            )
        if x.collector == "async":  # one worker already takes collection off the run's path
            self.workers = x.collector_workers
        else:
            self.workers = max(2, x.collector_workers) if self._multi_process else 1
        if e.num_envs % self.workers:
            raise ConfigError(
                f"env.num_envs ({e.num_envs}) must be a multiple of "
                f"experiment.collector_workers ({self.workers}): each worker runs an equal share"
            )
        if not 1 <= x.eval_weights <= algo_cfg.num_eval_weights:
            raise ConfigError(
                f"experiment.eval_weights ({x.eval_weights}) must lie in 1..algo.num_eval_weights "
                f"({algo_cfg.num_eval_weights}): the evaluation weights are the first points of w*"
            )
        self.resume_state = self._load_resume(x.resume) if x.resume else None
        threads = set_threads(x.threads, getattr(algo_cfg, "minibatch_size", None))
        self.threads = threads  # torch's threads for the run (a worker collector moves them)
        #: whether evaluations run in a forked child while training goes on (same results)
        self.background = pick_background(
            x.eval_background,
            device=x.device,
            threads=threads,
            collector_spares_cores=not self._multi_process
            or (x.collector == "async" and self.workers == 1),
        )
        #: the background evaluation in flight: its task, what takes its result, its iteration
        self._task: tuple[BackgroundTask, Callable[[Any], None], int] | None = None
        seed_everything(cfg.seed)
        self.make_env = make_env_factory(e, x.device)
        self.base_env = self.make_env(e.num_envs, cfg.seed)
        self.algorithm = entry.cls(
            algo_cfg,
            self.base_env,
            cfg.model,
            seed=cfg.seed,
            weights_seed=x.weights_seed,
            total_iterations=self.total_iterations,
            device=x.device,
        )
        if x.compile:
            self.algorithm.compile_update()
        self.env = TransformedEnv(self.base_env, Compose(*self.algorithm.transforms))
        k = self.algorithm.num_objectives
        if x.ref_point is not None and len(x.ref_point) not in (1, k):
            raise ConfigError(
                f"experiment.ref_point has {len(x.ref_point)} entries, the env {k} objectives"
            )
        self.names = objective_names(self.base_env, k)
        self._gamma = algo_cfg.gamma
        run = self.resume_state["run"] if self.resume_state is not None else {}
        if "bounds" in run:
            bounds = ReturnBounds.from_dict(run["bounds"])
        else:  # fixed seeds and the policy's own generator: nothing drawn from the global RNG
            bounds = self._bounds(x.eval_episodes)
        self.evaluator = Evaluator(
            self.make_env,
            self.algorithm.archive.weights[: x.eval_weights].clone(),  # [W, K] of w*
            bounds,
            max_steps=e.max_steps,
            seed=x.eval_seed,
            episodes=x.eval_episodes,
            kmeans_clusters=x.kmeans_clusters,
            rho=algo_cfg.rho,
            gamma=algo_cfg.gamma,
            ref_point=x.ref_point,
            cluster_seed=cfg.seed,
            actions=x.eval_actions,
        )
        #: the final evaluation (and the initial policy's on the same starts): its own number of
        #: starts and the bounds measured on them; the evaluator itself when the starts coincide
        self.final_evaluator = self.evaluator
        if x.final_eval_episodes != x.eval_episodes:
            final_bounds = (
                ReturnBounds.from_dict(run["final_bounds"])
                if run.get("final_eval_episodes") == x.final_eval_episodes
                else self._bounds(x.final_eval_episodes)
            )
            self.final_evaluator = self.evaluator.on_starts(x.final_eval_episodes, final_bounds)
        #: ``initial`` (before any update) and ``final`` evaluations on the final evaluation's
        #: starts, when they are not the first and last of ``state.evaluations``
        self.final_evaluations: dict[str, Any] = {}
        if self.final_evaluator is not self.evaluator and self.resume_state is not None:
            self.final_evaluations = self._restored_final_evaluations(run)
        (self.out / "bounds.json").write_text(json.dumps(bounds.to_dict(), indent=2))
        (self.out / "final_bounds.json").write_text(
            json.dumps(self.final_evaluator.bounds.to_dict(), indent=2)
        )
        (self.out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
        self.state = LoopState()
        exp_name = f"{cfg.algo.name}_{e.name}_seed{cfg.seed}"
        if self.resume_state is not None:  # the restored series is replayed, not appended to
            shutil.rmtree(self.out / "logs" / exp_name / "scalars", ignore_errors=True)
        lg = cfg.logger
        self.logger = make_logger(
            lg.backend,
            exp_name,
            self.out,
            project=lg.project,
            mode=lg.mode,
            config=OmegaConf.to_container(cfg, resolve=True),
            entity=lg.entity,
            group=lg.group,
            tags=list(lg.tags),
            name=lg.name,
            notes=lg.notes,
        )
        #: the training rows' logger (they wait while an evaluation of an earlier step is in flight)
        self._train_log = LogTraining(self.logger, self.names)
        #: reference levels drawn as constant series beside the evaluation returns (raw units):
        #: the random policy, and the scenario's scripted controller where it has one
        bounds = self.evaluator.bounds
        self.levels = {"random": bounds.low.tolist()}
        if bounds.scripted is not None:
            self.levels["scripted"] = bounds.scripted.tolist()
        if self.resume_state is not None:
            self._restore(self.resume_state)

    def _bounds(self, episodes: int) -> ReturnBounds:
        """The bounds measured on the starts of an evaluation with ``episodes`` starts per weight."""
        x = self.cfg.experiment
        return compute_bounds(
            self.make_env,
            max_steps=self.cfg.env.max_steps,
            seed=x.eval_seed,
            episodes=episodes,
            gamma=self._gamma,
            copies=x.eval_weights,  # W x episodes envs: the evaluation's very starts
        )

    def _restored_final_evaluations(self, run: dict[str, Any]) -> dict[str, Any]:
        """The checkpoint's evaluations on the final starts; refused if they are on other starts."""
        x = self.cfg.experiment
        saved = run.get("final_evaluations") or {}
        initial = saved.get("initial")
        if initial is None or initial.get("episodes") != x.final_eval_episodes:
            before = x.eval_episodes if initial is None else initial.get("episodes")
            raise ConfigError(
                f"checkpoint {x.resume!r} evaluated its initial policy on {before} starts per "
                f"weight, experiment.final_eval_episodes is {x.final_eval_episodes}: the initial "
                "policy is gone, so resume with "
                f"experiment.final_eval_episodes={before}"
            )
        return dict(saved)

    # ------------------------------------------------------------------ checkpoints
    @property
    def _multi_process(self) -> bool:
        x = self.cfg.experiment
        return x.collector in ("multi", "async", "distributed") or x.collector_workers > 1

    def _load_resume(self, path: str) -> dict[str, Any]:
        state = load_checkpoint(path)
        check_resumable(state["config"], self.cfg, str(path))
        return state

    def _restore(self, state: dict[str, Any]) -> None:
        self.algorithm.load_state_dict(state["algorithm"])
        self.state = LoopState.from_state_dict(state["run"])
        # the logger continues the restored series: every row and evaluation so far, once
        replay = LogTraining(self.logger, self.names)
        rows = {int(row["frames"]): row for row in self.state.history}
        evaluations = {int(e["frames"]): e for e in self.state.evaluations}
        for frames in sorted(rows.keys() | evaluations.keys()):  # one row per step, in order
            if frames in rows:
                replay.log_row(rows[frames], frames)
            if frames in evaluations:
                self._evaluated(evaluations[frames], plots=False)
        pending = state["run"].get("pending_evaluation")
        if pending is not None and pending["iteration"] == self.state.iteration:
            # saved while it ran in the background: the same networks give the same evaluation
            self.state.evaluations.append(self.evaluate())
            self._evaluated(self.state.evaluations[-1], plots=False)

    def generators(self) -> dict[str, torch.Generator]:
        """The env's and the algorithm's own generators (saved for an exact resume)."""
        gens = {}
        if isinstance(self.base_env, ScenarioEnv):  # wrapped PettingZoo envs seed themselves
            gens["env"] = self.base_env.generator
        gens.update(self.algorithm.generators())
        return gens

    def save_checkpoint(self, path: Path | None = None) -> Path:
        """Everything needed to resume exactly (written to a temporary file, then renamed).

        An evaluation of this iteration still in the background is saved as
        ``pending_evaluation`` (a resumed run evaluates the same networks again); one of an
        earlier iteration is waited for.
        """
        pending = None
        if self._task is not None and self._task[2] == self.state.iteration:
            pending = {"iteration": self.state.iteration, "frames": self.state.frames}
        else:
            self.wait_background()
        run = {
            **self.state.state_dict(),
            "pending_evaluation": pending,
            "bounds": self.evaluator.bounds.to_dict(),
            "final_bounds": self.final_evaluator.bounds.to_dict(),
            "final_eval_episodes": self.final_evaluator.episodes,
            "final_evaluations": self.final_evaluations,
        }
        return save_checkpoint(
            path or self.out / "checkpoint.pt",
            {
                "config": OmegaConf.to_container(self.cfg, resolve=True),
                "algorithm": self.algorithm.state_dict(),
                "run": run,
                "rng": rng_state(),
                "generators": {k: g.get_state() for k, g in self.generators().items()},
            },
        )

    # ------------------------------------------------------------------ background
    def submit(
        self, fn: Callable[[], Any], on_result: Callable[[Any], None], *, iteration: int
    ) -> None:
        """``on_result(fn())`` for an evaluation of ``iteration``: in a forked child while the
        run goes on (:attr:`background`), else now.

        One child at a time: a new one first takes the last one's result. Training rows wait
        until the result is in, so the loggers see every step in order.
        """
        if not self.background:
            on_result(fn())
            return
        self.wait_background()
        task = BackgroundTask(fn, f"the evaluation at iteration {iteration}")
        self._task = (task, on_result, iteration)
        self._train_log.hold()

    def poll_background(self, state: LoopState | None = None) -> None:
        """Take a finished background evaluation's result (an ``"iteration"`` hook)."""
        if self._task is not None and not self._task[0].running:
            self.wait_background()

    def wait_background(self) -> None:
        """Wait for the background evaluation in flight, if any, and take its result."""
        if self._task is None:
            return
        task, on_result, _ = self._task
        try:
            result = task.result()
        except BaseException:  # it failed, or a second Ctrl-C came while waiting: stop it
            task.cancel()
            self._task = None
            self._train_log.release()
            raise
        self._task = None
        try:
            on_result(result)
        finally:
            self._train_log.release()

    def cancel_background(self) -> None:
        """Stop the background evaluation in flight (the run is ending on an error)."""
        if self._task is not None:
            self._task[0].cancel()
            self._task = None

    # ------------------------------------------------------------------ running
    def evaluate(self) -> dict[str, Any]:
        """One evaluation of the algorithm now (rollouts at the evaluation weights, critic front)."""
        return self.evaluator.evaluate(
            self.algorithm, iteration=self.state.iteration, frames=self.state.frames
        )

    def _rollout_metrics(self, evaluation: dict[str, Any], evaluator: Evaluator) -> dict[str, Any]:
        """The metrics of an evaluation's rollouts, the conditioned policy's EU included."""
        metrics = evaluator.metrics(np.asarray(evaluation["returns"]))
        metrics["expected_utility_conditioned"] = self._conditioned(evaluation)
        return metrics

    def _conditioned(self, evaluation: dict[str, Any]) -> float:
        return conditioned_utility(
            evaluation["normalised_returns"],
            self.evaluator.weights.cpu().numpy(),
            self.evaluator.rho,
        )

    def _evaluated(self, evaluation: dict[str, Any], *, plots: bool = True) -> None:
        """Complete an evaluation's metrics and log them (and, on wandb, the figures so far)."""
        evaluation["metrics"].setdefault(
            "expected_utility_conditioned", self._conditioned(evaluation)
        )
        log_evaluation(self.logger, evaluation, self.names, self.levels)
        if plots and self.cfg.experiment.plots and wants_media(self.logger):
            files = plot_progress(self.out, self.state, self.names, self.evaluator, self._title)
            log_images(
                self.logger, {f"plots/{k}": p for k, p in files.items()}, evaluation["frames"]
            )

    @property
    def _title(self) -> str:
        return f"{self.cfg.algo.name} on {self.cfg.env.name}"

    def collector(self, total_frames: int):
        """The configured collector of the algorithm's policy for ``total_frames`` frames."""
        x, a = self.cfg.experiment, self.algorithm
        worker_envs = None
        if self._multi_process:  # each worker its own share of the envs and its own seeds
            worker_envs = [
                EnvMaker(
                    self.make_env,
                    self.cfg.env.num_envs // self.workers,
                    a.transforms,
                    seed=derived_seed(self.cfg.seed, _WORKER_STREAM + i),
                )
                for i in range(self.workers)
            ]
        return make_collector(
            x.collector,
            self.env,
            a.policy,
            frames_per_batch=a.frames_per_batch,
            total_frames=total_frames,
            device=torch.device(x.device),
            workers=self.workers,
            worker_envs=worker_envs,
            **a.collector_kwargs(),
        )

    def run(self) -> dict[str, Any]:
        """Train (or resume) to the budget; the summary (``{"stopped_at": n}`` after ``stop_after``)."""
        first = not self.state.evaluations
        initial = (
            self.final_evaluator is not self.evaluator and "initial" not in self.final_evaluations
        )
        if first or initial:  # the policy before any update (the final starts': kept for the end)
            iteration, frames = self.state.iteration, self.state.frames

            def evaluate_initial() -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
                return (
                    self.evaluate() if first else None,
                    self.final_evaluator.evaluate(
                        self.algorithm, iteration=iteration, frames=frames
                    )
                    if initial
                    else None,
                )

            self.submit(evaluate_initial, self._initial_evaluated, iteration=iteration)
        remaining = (self.total_iterations - self.state.iteration) * self.algorithm.frames_per_batch
        try:
            return self._train(remaining) if remaining > 0 else self.finish()
        except BaseException:
            self.cancel_background()
            raise

    def _initial_evaluated(
        self, results: tuple[dict[str, Any] | None, dict[str, Any] | None]
    ) -> None:
        """Record the initial policy's evaluations (during training and on the final starts)."""
        during, on_final_starts = results
        if during is not None:
            self.state.evaluations.append(during)
            self._evaluated(during)
        if on_final_starts is not None:
            self.final_evaluations["initial"] = on_final_starts

    def _train(self, remaining: int) -> dict[str, Any]:
        """The loop over ``remaining`` frames, then :meth:`finish`."""
        x = self.cfg.experiment
        collector = self.collector(remaining)
        if self.resume_state is not None:
            set_rng_state(self.resume_state["rng"])
            for k, g in self.generators().items():
                if k in self.resume_state["generators"]:
                    g.set_state(self.resume_state["generators"][k])
        trainer = Trainer(self.algorithm, collector, self.state)
        groups, max_steps = list(self.algorithm.modules), self.cfg.env.max_steps
        trainer.register_op(
            "update",
            lambda row, batch, state: row.update(
                {**training_returns(batch, groups, max_steps), "frames": state.frames}
            ),
        )
        progress = ProgressBar(
            self.total_iterations, enabled=x.progress, start=self.state.iteration
        )
        stop = StopAfter(x.stop_after, self._save_final)
        interrupt = StopOnSignal()
        for op in (
            self.poll_background,
            self._train_log,
            EvaluateEvery(
                self.evaluator,
                self.algorithm,
                x.eval_every,
                self.total_iterations,
                self._evaluated,
                submit=self.submit,
            ),
            progress,
            CheckpointEvery(self.save_checkpoint, x.checkpoint_every),
            stop,
            interrupt,
        ):
            trainer.register_op("iteration", op)
        try:
            with interrupt:
                trainer.train()
        except BaseException:
            progress.close()
            close_logger(self.logger)  # a wandb run is finished whatever ends the run
            raise
        finally:
            # a worker collector takes a thread per worker from this process while it runs and
            # gives them back on shutdown (torchrl), more than the run had asked for: the final
            # evaluations run on the run's own threads, beside a background one
            torch.set_num_threads(self.threads)
        if interrupt.received is not None:
            progress.close()
            path = self._save_final()
            close_logger(self.logger)
            name = signal.Signals(interrupt.received).name
            raise Interrupted(
                f"{name}: stopped after iteration {self.state.iteration} of "
                f"{self.total_iterations} ({self.state.frames} frames); resume with "
                f"experiment.resume={str(path)!r}",
                interrupt.received,
                str(path),
            )
        if stop.iterations is not None and self.state.iteration >= stop.iterations:
            progress.close()
            close_logger(self.logger)
            return {"stopped_at": self.state.iteration}
        return self.finish(progress)

    def _save_final(self) -> Path:
        """The checkpoint of a run that stops here: every evaluation in it."""
        self.wait_background()
        return self.save_checkpoint()

    def finish(self, progress: ProgressBar | None = None) -> dict[str, Any]:
        """Final evaluation, metrics files, plots, checkpoint; returns the summary.

        ``progress`` (the run's bar) shows the final evaluation before it closes, so the bar's last
        figures are the summary's.
        """
        state = self.state
        self.wait_background()
        if state.evaluations[-1]["iteration"] != state.iteration:
            # in the background, beside the final evaluation on its own starts below
            self.submit(self.evaluate, self._last_evaluated, iteration=state.iteration)
        ev = self.final_evaluator
        if ev is not self.evaluator:
            self.final_evaluations["final"] = ev.evaluate(
                self.algorithm, iteration=state.iteration, frames=state.frames
            )
        self.wait_background()
        if progress is not None:
            progress(state)
            progress.close()
        if ev is self.evaluator:  # the same starts: the first and last evaluations are the ends
            first, last = state.evaluations[0], state.evaluations[-1]
        else:
            first, last = self.final_evaluations["initial"], self.final_evaluations["final"]
        last["metrics"].setdefault("expected_utility_conditioned", self._conditioned(last))
        initial, final = self._rollout_metrics(first, ev), self._rollout_metrics(last, ev)
        cfg = self.cfg
        summary = {
            "algo": cfg.algo.name,
            "env": cfg.env.name,
            "seed": cfg.seed,
            "frames": state.frames,
            "iterations": state.iteration,
            "initial": {k: initial[k] for k in SUMMARY_METRICS},
            "final": {k: final[k] for k in SUMMARY_METRICS},
            "final_eval_episodes": ev.episodes,  # starts per weight of initial, final, bounds
            "ref_point": ev.ref_point.tolist(),
            "units": initial["units"],
            "bounds": ev.bounds.to_dict(),
            "objectives": list(self.names),
            "weights": self.evaluator.weights.tolist(),  # [W, K]: the evaluation weights
        }
        scripted = self._versus_scripted(last, final)
        if scripted is not None:
            summary["vs_scripted"] = scripted
        config = OmegaConf.to_container(cfg, resolve=True)
        write_metrics(
            self.out,
            summary=summary,
            initial=initial,
            final=final,
            state=state,
            config=config,
            final_evaluations={"initial": first, "final": last},
        )
        write_csv(self.out / "metrics.csv", state.history)
        if cfg.experiment.plots:
            files = plot_run(
                self.out, state, self.names, self.evaluator, self._title, final=(ev, first, last)
            )
            log_images(self.logger, {f"plots/{k}": p for k, p in files.items()}, state.frames)
        log_summary(
            self.logger,
            {
                "frames": state.frames,
                **{f"initial/{k}": initial[k] for k in SUMMARY_METRICS},
                **{f"final/{k}": final[k] for k in SUMMARY_METRICS},
            },
        )
        path = self.save_checkpoint()
        if cfg.logger.checkpoint_artifact:
            log_artifact(self.logger, path, f"checkpoint-{cfg.algo.name}-{cfg.env.name}-{cfg.seed}")
        close_logger(self.logger)
        log.info(
            "done: %d frames; on %d starts per weight: expected utility %.4g -> %.4g, "
            "hypervolume %.4g -> %.4g",
            state.frames,
            ev.episodes,
            summary["initial"]["expected_utility"],
            summary["final"]["expected_utility"],
            summary["initial"]["hypervolume"],
            summary["final"]["hypervolume"],
        )
        if scripted is not None:
            log.info(
                "vs scripted: %d of %d objectives above at the weight favouring each; expected "
                "utility of the conditioned policy %.4g vs %.4g; hypervolume %.4g vs %.4g",
                scripted["objectives_above"],
                len(scripted["scripted_normalised"]),
                scripted["expected_utility_conditioned"],
                scripted["scripted_expected_utility"],
                scripted["hypervolume"],
                scripted["scripted_hypervolume"],
            )
        return summary

    def _last_evaluated(self, evaluation: dict[str, Any]) -> None:
        """Record the evaluation at the last iteration."""
        self.state.evaluations.append(evaluation)
        self._evaluated(evaluation)

    def _versus_scripted(
        self, evaluation: dict[str, Any], metrics: dict[str, Any]
    ) -> dict[str, Any] | None:
        """The final evaluation against the scripted controller (``None``: the scenario has none)."""
        ev = self.final_evaluator  # the scripted level measured on the final evaluation's starts
        bounds = ev.bounds
        if bounds.scripted is None:
            return None
        out = scripted_comparison(
            evaluation["normalised_returns"],
            ev.weights.cpu().numpy(),
            bounds.scripted_normalised(),
            ev.rho,
            metrics,
        )
        out["scripted_hypervolume"] = ev.metrics(bounds.scripted[None])["hypervolume"]
        out["episodes"] = ev.episodes
        return out


def train(cfg: DictConfig, out_dir: Path | str = ".") -> dict[str, Any]:
    """Run (or resume) one training run; return its summary."""
    return Experiment(cfg, out_dir).run()
