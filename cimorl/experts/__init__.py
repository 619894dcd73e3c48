"""Privileged sampling experts (paper Sec. V) that plan on a scenario's pure batched dynamics."""

from __future__ import annotations

from cimorl.experts.momppi import MOMPPI, ExpertPolicy, weighted_gaussian

__all__ = ["MOMPPI", "ExpertPolicy", "weighted_gaussian"]
