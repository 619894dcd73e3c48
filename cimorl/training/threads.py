"""``experiment.threads``: torch's intra-op threads for a run, picked from the minibatch size."""

from __future__ import annotations

import torch

from cimorl.errors import ConfigError

__all__ = ["AUTO_SINGLE_THREAD_BELOW", "pick_threads", "set_threads"]

#: minibatches smaller than this run faster on one thread (per-op overhead dominates): the
#: ``paper`` preset's 200 samples; the ``throughput`` preset's 2000 gain from more threads
#: (docs/benchmarks.md, "Training throughput")
AUTO_SINGLE_THREAD_BELOW = 1000


def pick_threads(setting: str | int, minibatch_size: int | None) -> int | None:
    """Threads for ``setting`` (``"auto"`` or a count >= 1); ``None``: keep torch's default.

    ``auto`` gives 1 thread to minibatches below :data:`AUTO_SINGLE_THREAD_BELOW` samples and
    keeps torch's default (one per core) for larger ones and for algorithms without minibatches.
    """
    text = str(setting).strip().lower()
    if text == "auto":
        if minibatch_size is not None and minibatch_size < AUTO_SINGLE_THREAD_BELOW:
            return 1
        return None
    try:
        count = int(text)
    except ValueError:
        count = 0
    if count < 1:
        raise ConfigError(f"experiment.threads must be 'auto' or a count >= 1, got {setting!r}")
    return count


def set_threads(setting: str | int, minibatch_size: int | None) -> int:
    """Apply :func:`pick_threads` to torch (process-wide); the thread count now in use."""
    count = pick_threads(setting, minibatch_size)
    if count is not None:
        torch.set_num_threads(count)
    return torch.get_num_threads()
