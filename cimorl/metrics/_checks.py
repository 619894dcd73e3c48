"""Input checks shared by the metrics: sets of objective vectors ``[P, K]`` and vectors ``[K]``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from cimorl._utils import to_numpy

__all__ = ["ArrayLike", "as_array", "as_points", "as_vector"]

ArrayLike = np.ndarray | torch.Tensor | Sequence[Any]


def as_array(name: str, x: ArrayLike) -> np.ndarray:
    """``x`` as a finite ``float64`` numpy array (tensors are detached and moved to the CPU)."""
    return to_numpy(name, x, finite=True)


def as_points(name: str, x: ArrayLike, k: int | None = None) -> np.ndarray:
    """Check and convert a set of objective vectors ``[P, K]`` (``K = k`` when given)."""
    arr = as_array(name, x)
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape [P, K], got {name} of shape {arr.shape}")
    if k is not None and arr.shape[1] != k:
        raise ValueError(
            f"{name} must have K={k} objectives (last dim), got {name} of shape {arr.shape}"
        )
    return arr


def as_vector(name: str, x: ArrayLike, k: int) -> np.ndarray:
    """Check and convert one objective vector ``[K]`` (a scalar is broadcast to all objectives)."""
    arr = as_array(name, x)
    if arr.ndim == 0:
        arr = np.full(k, float(arr))
    if arr.shape != (k,):
        raise ValueError(f"{name} must have shape [K={k}], got {name} of shape {arr.shape}")
    return arr
