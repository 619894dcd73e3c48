"""TorchRL loggers from the ``logger`` config, and what only wandb can show (tables, images).

Both backends take the same metric names (``train/return/<objective>``, ``eval/<metric>``, ...)
through TorchRL's :class:`~torchrl.record.loggers.Logger` API. The wandb one,
:class:`FramesWandbLogger`, is TorchRL's :class:`~torchrl.record.loggers.WandbLogger` with the
frames as every metric's x-axis and one ``wandb.log`` call (one history row) per step. wandb is
imported only in this module, and only when a wandb logger is in use.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger, Logger, WandbLogger

from cimorl.errors import ConfigError

__all__ = [
    "FRAMES",
    "WANDB_MODES",
    "FramesWandbLogger",
    "close_logger",
    "log_artifact",
    "log_images",
    "log_summary",
    "log_table",
    "make_logger",
    "wants_media",
]

#: the x-axis of every wandb metric: env frames collected so far
FRAMES = "frames"
#: ``wandb.init``'s modes that ``logger.mode`` takes
WANDB_MODES = ("offline", "online", "disabled")


def _plain(value: Any) -> Any:
    """A tensor or numpy scalar as a Python number (media objects pass through)."""
    return value.item() if hasattr(value, "item") and getattr(value, "ndim", 1) == 0 else value


class FramesWandbLogger(WandbLogger):
    """TorchRL's ``WandbLogger`` with the frames as x-axis and one ``wandb.log`` call per step.

    Everything logged at one step (training scalars, evaluation scalars, tables, images) collects
    into one row, written when a later step is logged or the run closes: a run of ``n`` distinct
    steps has ``n`` history rows. ``wandb.define_metric("*", step_metric="frames")`` makes the
    frames every chart's x-axis.

    Args:
        exp_name: the run's name on wandb.
        save_dir: where ``wandb/`` is written.
        mode: ``offline``, ``online`` or ``disabled`` (``wandb.init(mode=...)``).
        **init_kwargs: the other ``wandb.init`` arguments (``project``, ``entity``, ``group``,
            ``tags``, ``notes``, ``config``).
    """

    def __init__(self, exp_name: str, *, save_dir: str, mode: str, **init_kwargs: Any) -> None:
        # `offline=False`: TorchRL would set WANDB_MODE for the whole process; the mode goes to
        # wandb.init instead. No package list in the config: it would replace the config's `env`.
        super().__init__(
            exp_name=exp_name,
            save_dir=save_dir,
            offline=False,
            log_env_packages=False,
            mode=mode,
            **init_kwargs,
        )
        self._row: dict[str, Any] = {}
        self._row_step: int | None = None
        self.experiment.define_metric(FRAMES)
        self.experiment.define_metric("*", step_metric=FRAMES)

    def log_scalar(
        self,
        name: str,
        value: float,
        step: int | None = None,
        commit: bool = True,
        *,
        override_global_step: bool = False,
    ) -> None:
        """``name`` at ``step`` (frames) in that step's row."""
        self.add({name: float(_plain(value))}, step)

    def log_metrics(
        self,
        metrics: Mapping[str, Any],
        step: int | None = None,
        *,
        keys_sep: str = "/",
        override_global_step: bool = False,
    ) -> dict[str, Any]:
        """Every entry of ``metrics`` at ``step`` (frames) in that step's row."""
        values = {str(k): _plain(v) for k, v in metrics.items()}
        self.add(values, step)
        return values

    def add(self, values: Mapping[str, Any], step: int | None) -> None:
        """Put ``values`` into the row of ``step`` (``None``: the current row); a new step first
        writes the previous row."""
        step = self._row_step if step is None else int(step)
        if self._row_step is not None and step != self._row_step:
            self.flush()
        self._row_step = 0 if step is None else step
        self._row.update(values)

    def flush(self) -> None:
        """Write the pending row (one ``wandb.log`` call)."""
        if self._row_step is not None and self._row:
            self.experiment.log({**self._row, FRAMES: self._row_step})
        self._row, self._row_step = {}, None

    def finish(self) -> None:
        """Write the pending row and finish the wandb run."""
        self.flush()
        self.experiment.finish()


def make_logger(
    backend: str,
    exp_name: str,
    out_dir: Path | str,
    *,
    project: str = "cimorl",
    mode: str = "offline",
    config: dict[str, Any] | None = None,
    entity: str | None = None,
    group: str | None = None,
    tags: Sequence[str] = (),
    name: str | None = None,
    notes: str | None = None,
) -> Logger:
    """A TorchRL ``CSVLogger`` (under ``out_dir/logs/<exp_name>``) or a :class:`FramesWandbLogger`.

    ``name`` is the wandb run's name (default ``exp_name``); ``entity``, ``group``, ``tags`` and
    ``notes`` go to ``wandb.init`` as they are. The CSV logger ignores them.
    """
    out = Path(out_dir)
    if backend == "csv":
        return CSVLogger(exp_name=exp_name, log_dir=str(out / "logs"))
    if backend == "wandb":
        if mode not in WANDB_MODES:
            raise ConfigError(f"logger.mode must be one of {list(WANDB_MODES)}, got {mode!r}")
        return FramesWandbLogger(
            name or exp_name,
            save_dir=str(out),
            mode=mode,
            project=project,
            entity=entity,
            group=group,
            tags=list(tags) or None,
            notes=notes,
            config=config,
        )
    raise ConfigError(f"unknown logger.backend={backend!r}: use csv or wandb")


def wants_media(logger: Logger) -> bool:
    """Whether ``logger`` shows tables and images (wandb); the others only take scalars."""
    return isinstance(logger, FramesWandbLogger)


def log_table(
    logger: Logger, key: str, columns: Sequence[str], rows: Iterable[Sequence[float]], step: int
) -> None:
    """A table of rows (e.g. a front with all K objectives) on wandb; nothing for other loggers."""
    if not isinstance(logger, FramesWandbLogger):
        return
    import wandb

    table = wandb.Table(columns=list(columns), data=[list(map(float, r)) for r in rows])
    logger.add({key: table}, step)


def log_images(logger: Logger, images: Mapping[str, Path], step: int) -> None:
    """PNG files as wandb images (``{key: path}``, missing files skipped); nothing elsewhere.

    The pixels are read now: the run rewrites its figures at every evaluation, and the row is
    written only when the next step begins.
    """
    if not isinstance(logger, FramesWandbLogger):
        return
    import wandb
    from PIL import Image

    logged = {}
    for key, path in images.items():
        if Path(path).exists():
            with Image.open(path) as image:
                logged[key] = wandb.Image(image.copy())
    logger.add(logged, step)


def log_summary(logger: Logger, values: Mapping[str, Any]) -> None:
    """``values`` as the wandb run's summary (its table columns); nothing for other loggers."""
    if isinstance(logger, FramesWandbLogger):
        logger.experiment.summary.update({k: _plain(v) for k, v in values.items()})


def log_artifact(logger: Logger, path: Path, name: str, kind: str = "model") -> None:
    """The file at ``path`` as a wandb artifact ``name`` of type ``kind``; nothing elsewhere."""
    if not isinstance(logger, FramesWandbLogger):
        return
    import wandb

    artifact = wandb.Artifact(re.sub(r"[^\w.-]", "-", name), type=kind)  # wandb's name rule
    artifact.add_file(str(path))
    logger.flush()
    logger.experiment.log_artifact(artifact)


def close_logger(logger: Logger) -> None:
    """Write what is pending and finish the run (wandb); CSV loggers have nothing to close."""
    if isinstance(logger, FramesWandbLogger):
        logger.finish()
    elif isinstance(logger, WandbLogger):
        logger.experiment.finish()
