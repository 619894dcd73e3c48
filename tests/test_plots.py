"""Tests of cimorl.plots: every plot writes a non-empty PNG, for K = 2 and K = 4."""

from __future__ import annotations

import doctest
from pathlib import Path

import numpy as np
import pytest
import torch

import cimorl.plots as plots
from cimorl.plots import (
    plot_front,
    plot_learning_curves,
    plot_normalised_returns,
    plot_trajectories,
    plot_weight_trajectories,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path: Path) -> bool:
    data = path.read_bytes()
    return len(data) > 1000 and data.startswith(PNG_MAGIC)


def _image_size(path: Path) -> tuple[int, int]:
    """Width and height from the PNG header (IHDR)."""
    data = path.read_bytes()
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.mark.parametrize("module", [plots.curves, plots.episodes, plots.fronts])
def test_doctests(module):
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.parametrize("k", [2, 4])
def test_plot_front_writes_png(tmp_path, k):
    rng = np.random.default_rng(k)
    front = rng.random((20, k))
    out = plot_front(front, tmp_path / "sub" / "front.png")  # parent folders are created
    assert out == tmp_path / "sub" / "front.png" and _is_png(out)
    names = [f"J{i}" for i in range(k)]
    both = plot_front(
        [front, torch.from_numpy(rng.random((7, k)))],
        str(tmp_path / "both.png"),
        labels=["critic", "rollouts"],
        objective_names=names,
        title="fronts",
    )
    assert isinstance(both, Path) and _is_png(both)
    mapping = plot_front({"critic": front, "rollouts": front * 0.9}, tmp_path / "map.png")
    assert _is_png(mapping)


def test_plot_front_grid_grows_with_k(tmp_path):
    small = plot_front(np.random.default_rng(0).random((5, 2)), tmp_path / "k2.png")
    large = plot_front(np.random.default_rng(0).random((5, 4)), tmp_path / "k4.png")
    assert _image_size(large)[0] > _image_size(small)[0]  # a 3 x 3 grid of projections


def test_plot_front_errors(tmp_path):
    with pytest.raises(ValueError, match="K >= 2"):
        plot_front(np.ones((3, 1)), tmp_path / "x.png")
    with pytest.raises(ValueError, match="labels must name each of the 1"):
        plot_front(np.ones((3, 2)), tmp_path / "x.png", labels=["a", "b"])
    with pytest.raises(ValueError, match="objective_names must have 2 entries"):
        plot_front(np.ones((3, 2)), tmp_path / "x.png", objective_names=["a"])
    with pytest.raises(ValueError, match="same K"):
        plot_front([np.ones((3, 2)), np.ones((3, 3))], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_plot_learning_curves(tmp_path):
    steps = np.arange(10) * 2000
    rng = np.random.default_rng(0)
    history = {
        "hypervolume": rng.random((3, 10)).cumsum(1),  # [runs, T]: mean and std band
        "expected_utility": rng.random(10).tolist(),
        "sparsity": torch.rand(10),
        "diversity": rng.random(10),
    }
    assert _is_png(plot_learning_curves(history, steps, tmp_path / "curves.png"))
    with pytest.raises(ValueError, match=r"history\['x'\] must have shape \[T=10\]"):
        plot_learning_curves({"x": [1.0, 2.0]}, steps, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="at least one metric"):
        plot_learning_curves({}, steps, tmp_path / "bad.png")


@pytest.mark.parametrize("k", [2, 4])
def test_plot_normalised_returns(tmp_path, k):
    rng = np.random.default_rng(k)
    runs = {
        "CIMORL N=5": rng.random((10, k)) + 1.0,
        "CIMORL-TS N=5": torch.rand(10, k) + 1.5,
        "MOMAPPO N=5": rng.random((10, k)),
    }
    out = plot_normalised_returns(runs, tmp_path / "returns.png", title="team size")
    assert _is_png(out)
    with pytest.raises(ValueError, match="objective_names must have"):
        plot_normalised_returns(runs, tmp_path / "bad.png", objective_names=["a"])


@pytest.mark.parametrize("k", [2, 4])
def test_plot_weight_trajectories(tmp_path, k):
    conc = torch.rand(60, 5, k).cumsum(0) + 0.1  # [T, N, K] Dirichlet concentrations
    assert _is_png(plot_weight_trajectories(conc, tmp_path / "conc.png"))
    weights = torch.distributions.Dirichlet(torch.ones(k)).sample((60, 12))  # many agents
    out = plot_weight_trajectories(
        weights, tmp_path / "w.png", objective_names=[f"J{i}" for i in range(k)], steps=range(60)
    )
    assert _is_png(out)
    assert _is_png(plot_weight_trajectories(np.ones((10, k)), tmp_path / "one.png"))  # [T, K]
    with pytest.raises(ValueError, match="positive sum"):
        plot_weight_trajectories(-conc, tmp_path / "bad.png")
    with pytest.raises(ValueError, match=r"steps must have shape \[T=60\]"):
        plot_weight_trajectories(conc, tmp_path / "bad.png", steps=range(5))


@pytest.mark.parametrize("dim", [2, 3])
def test_plot_trajectories(tmp_path, dim):
    pos = np.cumsum(np.random.default_rng(dim).normal(size=(80, 6, dim)), axis=0) * 0.02
    regions = [
        {"center": [0.2, 0.2], "radius": 0.1, "label": "consumer 1"},
        ([-0.2, 0.1], 0.05),
    ]
    out = plot_trajectories(pos, tmp_path / "traj.png", regions=regions, groups=[0, 0, 0, 1, 1, 1])
    assert _is_png(out)
    assert _is_png(plot_trajectories(torch.from_numpy(pos), tmp_path / "plain.png"))
    with pytest.raises(ValueError, match=r"positions must have shape \[T, N, dim\]"):
        plot_trajectories(pos[..., :1], tmp_path / "bad.png")
    with pytest.raises(ValueError, match=r"groups must have shape \[N=6\]"):
        plot_trajectories(pos, tmp_path / "bad.png", groups=[0, 1])
    with pytest.raises(ValueError, match="radius > 0"):
        plot_trajectories(pos, tmp_path / "bad.png", regions=[([0.0, 0.0], -1.0)])
