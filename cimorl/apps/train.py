"""``cimorl-train``: the Hydra training app (``python -m cimorl.apps.train``).

Run ``cimorl-train`` for the default short CIMORL run on the resource scenario; override like any
Hydra app: ``cimorl-train algo=momappo env=attack_defend experiment.total_frames=100000 seed=3``;
sweep with ``--multirun seed=0,1 algo=cimorl,momappo`` (a refused job does not stop the others;
the app exits with code 2 at the end, naming it) or search with Optuna (``--multirun
+sweep=optuna``: the app returns the final ``experiment.objective``). The run directory gets
``metrics.json``, ``metrics.csv``, ``front.png``, ``learning_curves.png``, ``checkpoint.pt`` and
the logger's files.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig
from omegaconf.errors import MissingMandatoryValue

from cimorl.apps._errors import EXIT_CONFIG, creatable_run_dir, one_paragraph_errors
from cimorl.apps.config import register_configs
from cimorl.errors import ConfigError
from cimorl.training import train

__all__ = ["main"]

log = logging.getLogger(__name__)

#: the jobs of this process's multirun that were refused (their one paragraph is logged)
_REFUSED: list[str] = []


def _summary_text(summary: dict, out: Path) -> str:
    initial, final = summary["initial"], summary["final"]
    return (
        f"cimorl-train {summary['algo']} on {summary['env']} (seed {summary['seed']}): "
        f"{summary['frames']} frames\n"
        f"  expected utility: initial {initial['expected_utility']:.4g} -> "
        f"final {final['expected_utility']:.4g}\n"
        f"  conditioned EU:   initial {initial['expected_utility_conditioned']:.4g} -> "
        f"final {final['expected_utility_conditioned']:.4g}\n"
        f"  hypervolume:      initial {initial['hypervolume']:.4g} -> "
        f"final {final['hypervolume']:.4g}\n"
        f"  outputs in {out}"
    )


def _file_the_job(cfg: DictConfig) -> None:
    """A multirun job's wandb run: grouped by the sweep, named by the job's overrides (unless set)."""
    hc = HydraConfig.get()
    if cfg.logger.group is None:
        cfg.logger.group = str(hc.sweep.dir)
    if cfg.logger.name is None and hc.job.override_dirname:
        cfg.logger.name = hc.job.override_dirname


def _leave_nothing(out: Path) -> None:
    """A refused run leaves no trace: its log file is closed before the refusal is logged (so a
    run already in ``out`` keeps its ``train.log`` as it was) and ``out`` goes if it is empty."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        if isinstance(handler, logging.FileHandler) and Path(handler.baseFilename).parent == out:
            root.removeHandler(handler)
            handler.close()
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()


@hydra.main(version_base="1.3", config_path="pkg://cimorl.conf", config_name="config")
def _app(cfg: DictConfig) -> float | None:
    """One training run; returns the final ``experiment.objective`` (what a sweeper maximises)."""
    hc = HydraConfig.get()
    out = Path(hc.runtime.output_dir).resolve()
    multirun = hc.mode == RunMode.MULTIRUN
    name = f"cimorl-train job #{hc.job.num}" if multirun else "cimorl-train"
    try:
        with one_paragraph_errors(log, name):
            try:
                if multirun:
                    _file_the_job(cfg)
                summary = train(cfg, out)
            except (ConfigError, MissingMandatoryValue):
                _leave_nothing(out)
                raise
    except SystemExit as stop:
        if not multirun or stop.code != EXIT_CONFIG:
            raise
        # one refused job does not stop the sweep: the others run, main() names it at the end
        _REFUSED.append(f"#{hc.job.num} ({hc.job.override_dirname or 'no overrides'})")
        return None
    if "final" not in summary:  # experiment.stop_after
        return None
    print(_summary_text(summary, out))
    return float(summary["final"][cfg.experiment.objective])


def main() -> None:
    """Console entry: ``cimorl-train [overrides]`` (a Hydra app over ``cimorl/conf``)."""
    register_configs()
    problem = creatable_run_dir("config", sys.argv[1:])
    if problem is not None:
        log.error("cimorl-train: %s: choose another hydra.run.dir", problem)
        raise SystemExit(EXIT_CONFIG)
    _REFUSED.clear()
    _app()
    if _REFUSED:
        log.error(
            "cimorl-train: %d job(s) of the multirun did not run (each one's error is above): %s; "
            "the other jobs ran",
            len(_REFUSED),
            ", ".join(_REFUSED),
        )
        raise SystemExit(EXIT_CONFIG)


if __name__ == "__main__":
    main()
