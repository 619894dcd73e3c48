"""Pareto fronts and normalised returns per objective."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cimorl._utils import to_numpy
from cimorl.metrics import normalised_returns
from cimorl.plots._common import (
    ArrayLike,
    PathLike,
    _colours,
    _figure,
    _names,
    _point_sets,
    _save,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["plot_front", "plot_normalised_returns"]


def plot_front(
    points: ArrayLike | Mapping[str, ArrayLike] | Sequence[ArrayLike],
    path: PathLike,
    labels: Sequence[str] | None = None,
    objective_names: Sequence[str] | None = None,
    *,
    title: str | None = None,
) -> Path:
    """Scatter plot of one or several Pareto fronts.

    ``K == 2``: one scatter of objective 2 against objective 1. ``K > 2``: the pairwise
    projections, a lower-triangular ``(K - 1) x (K - 1)`` grid whose panel ``(r, c)`` shows
    objective ``r + 2`` against objective ``c + 1``.

    Args:
        points: one set ``[P, K]``, a list of sets (numpy arrays or tensors, e.g. the front from
            the critic and the one from rollouts), or a mapping ``{label: [P, K]}``.
        path: output PNG file.
        labels: legend label of each set (not with a mapping); no legend when ``None``.
        objective_names: ``K`` axis names; default ``"objective 1"``, ...
        title: optional figure title.

    Returns:
        ``path`` as a :class:`pathlib.Path`.

    Examples:
        >>> import tempfile, numpy as np
        >>> front = np.array([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]])
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out = plot_front(front, f"{d}/front.png")
        ...     out.stat().st_size > 0
        True
    """
    sets, labels = _point_sets(points, labels)
    k = sets[0].shape[1]
    names = _names(objective_names, k, "objective_names", "objective")
    colours = _colours(len(sets))
    n = k - 1
    size = 4.5 if k == 2 else 2.4 * n
    fig, axes = _figure(n, n, (size, size))
    for r in range(n):
        for c in range(n):
            ax: Axes = axes[r, c]
            if c > r:
                ax.set_axis_off()
                continue
            i, j = c, r + 1  # x: objective c, y: objective r + 1
            for s, (pts, colour) in enumerate(zip(sets, colours, strict=True)):
                ax.scatter(
                    pts[:, i],
                    pts[:, j],
                    s=14,
                    color=colour,
                    alpha=0.8,
                    label=None if labels is None else labels[s],
                )
            if r == n - 1:
                ax.set_xlabel(names[i])
            if c == 0:
                ax.set_ylabel(names[j])
            ax.grid(alpha=0.3)
    if labels is not None:
        handles, texts = axes[0, 0].get_legend_handles_labels()
        legend_ax = axes[0, 0] if n == 1 else axes[0, n - 1]
        legend_ax.legend(handles, texts, loc="best" if n == 1 else "center", fontsize="small")
    if title is not None:
        fig.suptitle(title)
    return _save(fig, path)


def plot_normalised_returns(
    returns_by_method: Mapping[str, ArrayLike],
    path: PathLike,
    objective_names: Sequence[str] | None = None,
    *,
    bounds: tuple[ArrayLike, ArrayLike] | None = None,
    title: str | None = None,
) -> Path:
    """Bars of the normalised return per objective and method, as the paper's team-size figures.

    With ``bounds=(low, high)`` (a run's :class:`~cimorl.training.bounds.ReturnBounds`) the
    returns are normalised by them (0: the random policy, 1: the best); without, they are shifted
    and scaled to ``[0, 1]`` per objective by the smallest and the largest return over all
    methods and seeds (:func:`cimorl.metrics.normalised_returns`), which only compares the
    methods with each other. Each bar is the mean over seeds, its black line one standard
    deviation.

    Args:
        returns_by_method: ``{method (or method and team size): [seeds, K]}``.
        path: output PNG file.
        objective_names: ``K`` tick labels; default ``"objective 1"``, ...
        bounds: ``(low [K], high [K])`` raw returns mapped to 0 and 1.
        title: optional axes title.

    Returns:
        ``path`` as a :class:`pathlib.Path`.

    Examples:
        >>> import tempfile, numpy as np
        >>> rng = np.random.default_rng(0)
        >>> runs = {"CIMORL": rng.random((3, 4)), "MOMAPPO": rng.random((3, 4))}
        >>> with tempfile.TemporaryDirectory() as d:
        ...     plot_normalised_returns(runs, f"{d}/returns.png").stat().st_size > 0
        True
    """
    if bounds is None:
        normalised = normalised_returns(returns_by_method)
    else:
        low, high = (to_numpy(name, b) for name, b in zip(("low", "high"), bounds, strict=True))
        normalised = {
            m: (np.atleast_2d(to_numpy(f"returns_by_method[{m!r}]", r)) - low) / (high - low)
            for m, r in returns_by_method.items()
        }
    k = next(iter(normalised.values())).shape[1]
    names = _names(objective_names, k, "objective_names", "objective")
    m = len(normalised)
    width = 0.8 / m
    x = np.arange(k)
    fig, axes = _figure(1, 1, (max(4.5, 0.5 * k * m + 2.0), 3.5))
    ax: Axes = axes[0, 0]
    for i, ((method, values), colour) in enumerate(
        zip(normalised.items(), _colours(m), strict=True)
    ):
        ax.bar(
            x + (i - (m - 1) / 2) * width,
            values.mean(axis=0),
            width,
            yerr=values.std(axis=0),
            color=colour,
            ecolor="black",
            capsize=2,
            label=method,
        )
    ax.set_xticks(x, names, rotation=30 if k > 4 else 0, ha="right" if k > 4 else "center")
    top = max(1.1, max(float((v.mean(0) + v.std(0)).max()) for v in normalised.values()) + 0.05)
    bottom = min(0.0, min(float((v.mean(0) - v.std(0)).min()) for v in normalised.values()) - 0.05)
    ax.set_ylim(bottom, top)
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_ylabel("normalised return" + (" (0 random, 1 best)" if bounds is not None else ""))
    ax.grid(axis="y", alpha=0.3)
    fig.legend(loc="outside upper center", ncols=min(m, 4), fontsize="small", frameon=False)
    if title is not None:
        ax.set_title(title)
    return _save(fig, path)
