"""``cimorl-train``: the Hydra training app (``python -m cimorl.apps.train``).

Run ``cimorl-train`` for the default short CIMORL run on the resource scenario; override like any
Hydra app: ``cimorl-train algo=momappo env=attack_defend experiment.total_frames=100000 seed=3``;
sweep with ``--multirun seed=0,1 algo=cimorl,momappo``. The run directory gets ``metrics.json``,
``metrics.csv``, ``front.png``, ``learning_curves.png``, ``checkpoint.pt`` and the logger's files.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from cimorl.apps._errors import EXIT_CONFIG, creatable_run_dir, one_paragraph_errors
from cimorl.apps.config import register_configs
from cimorl.training import train

__all__ = ["main"]

log = logging.getLogger(__name__)


def _summary_text(summary: dict, out: Path) -> str:
    return (
        f"cimorl-train {summary['algo']} on {summary['env']} (seed {summary['seed']}): "
        f"{summary['frames']} frames\n"
        f"  expected utility: initial {summary['initial']['expected_utility']:.4g} -> "
        f"final {summary['final']['expected_utility']:.4g}\n"
        f"  hypervolume:      initial {summary['initial']['hypervolume']:.4g} -> "
        f"final {summary['final']['hypervolume']:.4g}\n"
        f"  outputs in {out}"
    )


@hydra.main(version_base="1.3", config_path="pkg://cimorl.conf", config_name="config")
def _app(cfg: DictConfig) -> None:
    out = Path(HydraConfig.get().runtime.output_dir)
    with one_paragraph_errors(log, "cimorl-train"):
        summary = train(cfg, out)
    if "final" in summary:
        print(_summary_text(summary, out))


def main() -> None:
    """Console entry: ``cimorl-train [overrides]`` (a Hydra app over ``cimorl/conf``)."""
    register_configs()
    problem = creatable_run_dir("config", sys.argv[1:])
    if problem is not None:
        log.error("cimorl-train: %s: choose another hydra.run.dir", problem)
        raise SystemExit(EXIT_CONFIG)
    _app()


if __name__ == "__main__":
    main()
