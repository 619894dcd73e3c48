"""Work on a snapshot of the run in a forked child process, while the run goes on training.

An evaluation reads the networks and writes nothing the training needs, and it draws nothing from
the global RNGs (:class:`~cimorl.training.evaluator.Evaluator`). ``os.fork`` hands a child an exact
copy-on-write snapshot of the process: the networks as they are at that iteration, with nothing
to serialise or rebuild. The child computes, pickles its result into a file and exits. The parent
collects it later, so an evaluation costs the second core instead of the run's wall time, with
results that are the serial ones exactly (``tests/training/test_background.py``).

``experiment.eval_background`` (:func:`pick_background`) turns it on where it is safe: ``fork``
exists (not Windows; macOS is left out, where forking a process that has used Apple's frameworks
is unsafe), the run is on the CPU (a forked child cannot use CUDA), its collector is in-process,
and torch's threads leave a core free.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import tempfile
import traceback
import warnings
from collections.abc import Callable
from typing import Any

import torch

from cimorl.errors import ConfigError

__all__ = ["BACKGROUND_SETTINGS", "BackgroundError", "BackgroundTask", "pick_background"]

#: what ``experiment.eval_background`` takes
BACKGROUND_SETTINGS = ("auto", "true", "false")


class BackgroundError(RuntimeError):
    """A background task failed; the message carries the child's traceback."""


def fork_available() -> bool:
    """Whether :class:`BackgroundTask` may fork here (a POSIX ``fork``, not macOS)."""
    return hasattr(os, "fork") and sys.platform != "darwin"


def pick_background(
    setting: Any, *, device: str, threads: int, collector_spares_cores: bool
) -> bool:
    """Whether a run evaluates in the background, for ``experiment.eval_background``.

    ``auto``: where :func:`fork_available`, the device is the CPU, the collector leaves the
    machine's other cores free (it runs in this process, or in one pipelined worker that idles
    through most of an update) and ``threads`` (torch's, for the run) is below the machine's
    cores. ``true`` asks for
    it and is refused (``ConfigError``) where it cannot work; ``false`` evaluates inline.
    """
    text = str(setting).strip().lower()
    if text not in BACKGROUND_SETTINGS:
        raise ConfigError(
            f"experiment.eval_background must be one of {list(BACKGROUND_SETTINGS)}, got {setting!r}"
        )
    if text == "false":
        return False
    on_cpu = torch.device(device).type == "cpu"
    if text == "true":
        if not fork_available():
            raise ConfigError(
                f"experiment.eval_background=true needs os.fork, which {sys.platform} does not "
                "offer safely: use experiment.eval_background=auto or false"
            )
        if not on_cpu:
            raise ConfigError(
                f"experiment.eval_background=true runs evaluations in a forked process, which "
                f"cannot use device {device!r}: use experiment.eval_background=false"
            )
        return True
    cores = os.cpu_count() or 1
    return fork_available() and on_cpu and collector_spares_cores and threads < cores


class BackgroundTask:
    """``fn()`` run in a forked child on a snapshot of this process; :meth:`result` returns it.

    The child ignores SIGINT and SIGTERM (the run handles them and waits for it), keeps torch's
    thread count (so its floats are the serial ones), writes ``("ok", fn())`` or
    ``("error", traceback)`` into a temporary file and leaves with ``os._exit`` (no ``atexit``
    hooks of the parent run in it: loggers, wandb, collectors stay the parent's).

    Args:
        fn: what to compute; its result must pickle.
        name: shown in errors (e.g. ``"evaluation at iteration 5"``).
    """

    def __init__(self, fn: Callable[[], Any], name: str = "background task") -> None:
        self.name = name
        handle, self.path = tempfile.mkstemp(prefix="cimorl-background-", suffix=".pkl")
        os.close(handle)
        self._result: tuple[str, Any] | None = None
        sys.stdout.flush()
        sys.stderr.flush()
        with warnings.catch_warnings():
            # Python >= 3.12 warns on forking a process with threads (a progress bar's monitor,
            # wandb's): the child touches none of their locks, it computes and writes a file
            warnings.filterwarnings(
                "ignore", "This process .* is multi-threaded", DeprecationWarning
            )
            self.pid = os.fork()
        if self.pid == 0:  # the child: compute, write, leave without the parent's exit hooks
            code = 0
            try:
                signal.signal(signal.SIGINT, signal.SIG_IGN)
                signal.signal(signal.SIGTERM, signal.SIG_IGN)
                try:
                    data = pickle.dumps(("ok", fn()))
                except BaseException:  # everything goes back to the parent
                    data, code = pickle.dumps(("error", traceback.format_exc())), 1
                with open(self.path, "wb") as f:
                    f.write(data)
            finally:
                os._exit(code)

    @property
    def running(self) -> bool:
        """Whether the child is still computing (a finished one is reaped here)."""
        if self._result is not None:
            return False
        pid, status = os.waitpid(self.pid, os.WNOHANG)
        if pid == 0:
            return True
        self._collect(status)
        return False

    def result(self) -> Any:
        """Wait for the child and return ``fn()``'s result (``BackgroundError`` if it failed)."""
        if self._result is None:
            _, status = os.waitpid(self.pid, 0)
            self._collect(status)
        kind, value = self._result
        if kind != "ok":
            raise BackgroundError(f"{self.name} failed in its background process:\n{value}")
        return value

    def _collect(self, status: int) -> None:
        """Read the child's file (after it exited with ``status``) and remove it."""
        try:
            with open(self.path, "rb") as f:
                self._result = pickle.load(f)
        except (OSError, EOFError, pickle.UnpicklingError):
            code = os.waitstatus_to_exitcode(status)
            self._result = ("error", f"the process ended with exit code {code} and no result")
        finally:
            if os.path.exists(self.path):
                os.remove(self.path)

    def cancel(self) -> None:
        """Stop the child if it still runs (the run is ending on an error)."""
        if self._result is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
            self._result = ("error", "cancelled")
            if os.path.exists(self.path):
                os.remove(self.path)
