"""How the entry points end on an expected failure: one paragraph, no traceback, a known exit code."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from omegaconf.errors import MissingMandatoryValue

from cimorl.errors import ConfigError, Interrupted

__all__ = ["EXIT_CONFIG", "creatable_run_dir", "one_paragraph_errors"]

#: exit code of a configuration (or checkpoint, or output directory) that cannot run
EXIT_CONFIG = 2


@contextmanager
def one_paragraph_errors(log: logging.Logger, app: str) -> Iterator[None]:
    """Turn the failures a user can cause into one logged paragraph and ``SystemExit``.

    * ``ConfigError`` (a value, a checkpoint, an output directory): exit 2;
    * a missing mandatory value (``checkpoint=`` of ``cimorl-eval``): exit 2;
    * ``OSError`` writing outputs (a full disk, a read-only folder): exit 2;
    * ``Interrupted`` (SIGINT / SIGTERM, after saving): exit ``128 + signal`` (130 for Ctrl-C).
    """
    try:
        yield
    except ConfigError as err:
        log.error("%s: %s", app, err)
        raise SystemExit(EXIT_CONFIG) from None
    except MissingMandatoryValue as err:
        key = getattr(err, "full_key", None) or str(err)
        log.error("%s: %s is required (e.g. %s=...)", app, key, key)
        raise SystemExit(EXIT_CONFIG) from None
    except Interrupted as err:
        log.warning("%s: %s", app, err)
        raise SystemExit(128 + err.signum) from None
    except OSError as err:
        log.error("%s: %s", app, err.strerror or err)
        raise SystemExit(EXIT_CONFIG) from None


def creatable_run_dir(config_name: str, argv: list[str]) -> str | None:
    """Why the run directory that ``argv`` asks for cannot be created, or ``None`` if it can.

    Hydra creates its run directory before the app runs, failing with a traceback when a folder
    above it is a file or cannot be written: this checks first (single runs only; anything Hydra
    itself must parse, flags and sweeps, is left to Hydra).
    """
    if any(a.startswith("-") for a in argv):
        return None
    from hydra import compose, initialize_config_module

    try:
        with initialize_config_module("cimorl.conf", version_base="1.3"):
            cfg = compose(config_name, overrides=argv, return_hydra_config=True)
        run_dir = Path(str(cfg.hydra.run.dir))
    except Exception:  # a bad override: Hydra reports it when the app composes it again
        return None
    ancestor = run_dir
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return (
            f"the output directory {str(run_dir)!r} cannot be created: {str(ancestor)!r} is a file"
        )
    if not os.access(ancestor, os.W_OK | os.X_OK):
        return f"the output directory {str(run_dir)!r} cannot be created: {str(ancestor)!r} is read-only"
    return None
