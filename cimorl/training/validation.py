"""Everything a run's config promises, checked before anything is built (``ConfigError`` if not).

Each check names the key, the value received and what was expected, so the entry points can print
one paragraph and exit with code 2 instead of failing minutes later in a traceback. The
algorithm's own options are checked by its config dataclass (``__post_init__``), the scenario's
by its config (``cimorl.envs.configs``).
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from cimorl.algorithms import get_algorithm, to_config
from cimorl.algorithms.config import ModelConfig, check_choice, check_range
from cimorl.errors import ConfigError
from cimorl.training.background import BACKGROUND_SETTINGS
from cimorl.training.collectors import COLLECTORS
from cimorl.training.config import EnvConfig, ExperimentConfig, LoggerConfig
from cimorl.training.logging import WANDB_MODES
from cimorl.training.report import SUMMARY_METRICS

__all__ = [
    "RESUME_FIELDS",
    "check_output_dir",
    "check_resumable",
    "validate_device",
    "validate_ref_point",
    "validate_train_config",
]

#: numpy's global RNG takes seeds below 2**32 (torch's below 2**64)
_MAX_SEED = 2**32 - 1
#: how evaluation rollouts act (:func:`~cimorl.training.rollouts.evaluate_fixed_weights`)
EVAL_ACTIONS = ("mean", "sample")
#: what makes a resumed run another run if it changed: refused (``experiment.*`` fields by name)
RESUME_FIELDS = (
    "env",
    "algo",
    "model",
    "seed",
    "experiment.total_frames",
    "experiment.weights_seed",
    "experiment.eval_seed",
    "experiment.eval_weights",
    "experiment.eval_episodes",
    "experiment.eval_actions",
    "experiment.kmeans_clusters",
    "experiment.ref_point",
)
#: files whose presence means a directory holds a run
_RUN_FILES = ("checkpoint.pt", "metrics.json")


def _checked(name: str, fn, *args) -> None:
    try:
        fn(name, *args)
    except ValueError as err:
        raise ConfigError(str(err)) from None


def validate_device(device: Any, where: str = "experiment.device") -> torch.device:
    """The ``torch.device`` of ``device``, which must exist on this machine."""
    try:
        dev = torch.device(str(device))
    except (RuntimeError, TypeError) as err:
        raise ConfigError(
            f"{where}={device!r} is not a device: use cpu, cuda or cuda:<index> ({err})"
        ) from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{where}={device!r}: no CUDA device on this machine; use cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(
                f"{where}={device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    elif dev.type not in ("cpu", "mps"):
        raise ConfigError(f"{where}={device!r}: use cpu, cuda or cuda:<index>")
    return dev


def validate_ref_point(
    ref_point: Any, num_objectives: int | None = None, where: str = "experiment.ref_point"
) -> list[float] | None:
    """``ref_point`` as a list of finite floats (``None`` stays ``None``).

    One entry (every objective) or ``num_objectives`` entries, when that is known: the
    hypervolume's reference point in normalised units.
    """
    if ref_point is None:
        return None
    if OmegaConf.is_config(ref_point):
        ref_point = OmegaConf.to_container(ref_point, resolve=True)
    if isinstance(ref_point, (str, bytes)) or not hasattr(ref_point, "__iter__"):
        raise ConfigError(
            f"{where} must be a list of numbers (one per objective), got {ref_point!r}"
        )
    values = list(ref_point)
    if not values or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values
    ):
        raise ConfigError(f"{where} must be finite numbers, got {values}")
    if num_objectives is not None and len(values) not in (1, num_objectives):
        raise ConfigError(
            f"{where} has {len(values)} entries, the env {num_objectives} objectives: give "
            f"{num_objectives} numbers (or one for every objective)"
        )
    return [float(v) for v in values]


def validate_train_config(cfg: DictConfig) -> Any:
    """Check every section of a ``cimorl-train`` config; return the algorithm's config dataclass.

    Raises:
        ConfigError: the first value that cannot run, with its key and the rule.
    """
    seed = cfg.seed
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= _MAX_SEED:
        raise ConfigError(f"seed must be an integer in [0, {_MAX_SEED}], got {seed!r}")
    env = to_config(EnvConfig, cfg.env)
    _checked("env.num_envs", check_range, env.num_envs, 1)
    _checked("env.max_steps", check_range, env.max_steps, 1)
    if "max_steps" in (env.options or {}):
        raise ConfigError(
            "env.options.max_steps duplicates env.max_steps (the episode length every env gets): "
            "set env.max_steps instead"
        )
    x = to_config(ExperimentConfig, cfg.experiment)
    for name, low in (
        ("total_frames", 1),
        ("eval_every", 0),
        ("eval_weights", 1),
        ("eval_episodes", 1),
        ("final_eval_episodes", 1),
        ("kmeans_clusters", 1),
        ("checkpoint_every", 0),
        ("collector_workers", 1),
    ):
        _checked(f"experiment.{name}", check_range, getattr(x, name), low)
    for name in ("eval_seed", "weights_seed"):
        _checked(f"experiment.{name}", check_range, getattr(x, name), 0, 2**63 - 1)
    if x.stop_after is not None:
        _checked("experiment.stop_after", check_range, x.stop_after, 1)
    _checked("experiment.collector", check_choice, x.collector, COLLECTORS)
    _checked("experiment.eval_actions", check_choice, x.eval_actions, EVAL_ACTIONS)
    _checked(
        "experiment.eval_background",
        check_choice,
        str(x.eval_background).strip().lower(),
        BACKGROUND_SETTINGS,
    )
    validate_ref_point(x.ref_point)
    validate_device(x.device)
    logger = to_config(LoggerConfig, cfg.logger)
    _checked("logger.backend", check_choice, logger.backend, ("csv", "wandb"))
    _checked("logger.mode", check_choice, logger.mode, WANDB_MODES)
    _checked("experiment.objective", check_choice, x.objective, SUMMARY_METRICS)
    to_config(ModelConfig, cfg.model)
    return to_config(get_algorithm(cfg.algo.algorithm).config_cls, cfg.algo)


def check_output_dir(out: Path, *, resume: str | None, overwrite: bool) -> None:
    """Refuse a directory that holds another run (unless resumed into or ``overwrite``) or that
    cannot be written."""
    held = [name for name in _RUN_FILES if (out / name).exists()]
    resuming_here = resume is not None and Path(resume).resolve().parent == out.resolve()
    if held and not (resuming_here or overwrite):
        raise ConfigError(
            f"the output directory {str(out)!r} already holds a run ({', '.join(held)}): resume it "
            f"with experiment.resume={str(out / 'checkpoint.pt')!r}, choose another hydra.run.dir, "
            "or set experiment.overwrite=true to replace it"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as err:
        raise ConfigError(
            f"the output directory {str(out)!r} cannot be written ({os.strerror(err.errno)}): "
            "choose another hydra.run.dir"
        ) from None


def _field(container: dict[str, Any], dotted: str) -> Any:
    node: Any = container
    for part in dotted.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def check_resumable(saved: dict[str, Any], cfg: DictConfig, path: str) -> None:
    """Refuse to resume ``path`` with a config that would make it another run (:data:`RESUME_FIELDS`).

    Logging, checkpoint cadence, progress, evaluation cadence, the collector and the device may
    change (the last two lose bit-for-bit exactness: docs/reliability.md).
    """
    now = OmegaConf.to_container(cfg, resolve=True)
    for name in RESUME_FIELDS:
        before, after = _field(saved, name), _field(now, name)
        if before != after:
            key, old, new = _first_difference(name, before, after)
            raise ConfigError(
                f"checkpoint {path!r} was written with a different {key} ({old!r} in the "
                f"checkpoint, {new!r} now): a resumed run must be the same run; resume with the "
                "settings that wrote it, or start a new run"
            )


def _first_difference(name: str, a: Any, b: Any) -> tuple[str, Any, Any]:
    """The first leaf (dotted key) where two nested configs differ, and its two values."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=str):
            if a.get(key) != b.get(key):
                return _first_difference(f"{name}.{key}", a.get(key), b.get(key))
    return name, a, b
