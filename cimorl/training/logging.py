"""TorchRL loggers from the ``logger`` config, and what only wandb can show (tables, images).

wandb is imported only when a :class:`~torchrl.record.loggers.WandbLogger` is in use.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger, Logger, WandbLogger

from cimorl.errors import ConfigError

__all__ = ["close_logger", "log_images", "log_table", "make_logger"]


def make_logger(
    backend: str,
    exp_name: str,
    out_dir: Path | str,
    *,
    project: str = "cimorl",
    mode: str = "offline",
    config: dict[str, Any] | None = None,
) -> Logger:
    """A TorchRL ``CSVLogger`` (under ``out_dir/logs``) or ``WandbLogger`` (offline by default)."""
    out = Path(out_dir)
    if backend == "csv":
        return CSVLogger(exp_name=exp_name, log_dir=str(out / "logs"))
    if backend == "wandb":
        return WandbLogger(
            exp_name=exp_name,
            save_dir=str(out),
            project=project,
            offline=mode != "online",
            config=config,
        )
    raise ConfigError(f"unknown logger.backend={backend!r}: use csv or wandb")


def log_table(
    logger: Logger, key: str, columns: Sequence[str], rows: Iterable[Sequence[float]], step: int
) -> None:
    """A table of rows (e.g. a front with all K objectives) on wandb; nothing for other loggers."""
    if not isinstance(logger, WandbLogger):
        return
    import wandb

    table = wandb.Table(columns=list(columns), data=[list(map(float, r)) for r in rows])
    logger.experiment.log({key: table, "frames": step})


def log_images(logger: Logger, images: dict[str, Path], step: int) -> None:
    """PNG files as wandb images (``{key: path}``, missing files skipped); nothing elsewhere."""
    if not isinstance(logger, WandbLogger):
        return
    import wandb

    logged = {k: wandb.Image(str(p)) for k, p in images.items() if Path(p).exists()}
    logger.experiment.log({**logged, "frames": step})


def close_logger(logger: Logger) -> None:
    """Finish the logger's run (wandb); CSV loggers have nothing to close."""
    if isinstance(logger, WandbLogger):
        logger.experiment.finish()
