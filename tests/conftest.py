"""Shared fixtures (helpers live in ``_common.py``)."""

from __future__ import annotations

import pytest


@pytest.fixture
def quiet_wandb(tmp_path, monkeypatch):
    """wandb offline, silent, and writing under ``tmp_path`` instead of the home folder."""
    for var in ("WANDB_DIR", "WANDB_CACHE_DIR", "WANDB_CONFIG_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(var, str(tmp_path / "wandb_home"))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    return tmp_path
