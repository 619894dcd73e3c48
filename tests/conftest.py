"""Shared fixtures (helpers live in ``_common.py``)."""

from __future__ import annotations

import os

import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `pytest -n 2` on 2 cores: one intra-op thread per worker, not two each competing for a core
    torch.set_num_threads(1)


@pytest.fixture
def quiet_wandb(tmp_path, monkeypatch):
    """wandb offline, silent, and writing under ``tmp_path`` instead of the home folder."""
    for var in ("WANDB_DIR", "WANDB_CACHE_DIR", "WANDB_CONFIG_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(var, str(tmp_path / "wandb_home"))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    return tmp_path


@pytest.fixture
def one_thread():
    """Tiny tensors: one intra-op thread avoids OpenMP wake-up costs on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class _LazyRuns(dict):
    """``runs[name]``: the checkpoint of TINY_RUNS[name], trained (one iteration) on first use."""

    def __init__(self, root) -> None:
        super().__init__()
        self.root = root

    def __missing__(self, name: str):
        from _common import TINY_RUNS, make_cfg

        from cimorl.training import train

        run = self.root / name
        train(make_cfg("experiment.total_frames=20", *TINY_RUNS[name]), run)
        self[name] = run / "checkpoint.pt"
        return self[name]


@pytest.fixture(scope="session")
def tiny_checkpoints(tmp_path_factory) -> dict:
    """Checkpoints of one-iteration TINY runs (``TINY_RUNS``), each trained once per session."""
    return _LazyRuns(tmp_path_factory.mktemp("tiny_runs"))
