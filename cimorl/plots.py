"""Evaluation plots: Pareto fronts, learning curves, normalised returns, weights, trajectories.

Every function takes its data as numpy arrays, torch tensors or nested lists, writes one PNG to
``path`` (parent folders are created) and returns the path as a :class:`pathlib.Path`.

Matplotlib is imported inside the functions, and each figure is drawn on its own Agg canvas
(``matplotlib.figure.Figure`` + ``FigureCanvasAgg``), never through ``pyplot``: nothing changes
the user's global backend, no window opens, no figure is left registered, and the functions run
on headless machines. Layouts use matplotlib's constrained layout (no ``tight_layout``
warnings).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cimorl._utils import to_numpy
from cimorl.metrics import normalised_returns

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "plot_front",
    "plot_learning_curves",
    "plot_normalised_returns",
    "plot_trajectories",
    "plot_weight_trajectories",
]

ArrayLike = np.ndarray | torch.Tensor | Sequence[Any]
PathLike = str | os.PathLike[str]

_DPI = 120


def _figure(nrows: int, ncols: int, figsize: tuple[float, float]) -> tuple[Figure, np.ndarray]:
    """A figure on its own Agg canvas and its ``[nrows, ncols]`` axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _save(fig: Figure, path: PathLike) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=_DPI)
    return out


def _grid(n: int) -> tuple[int, int]:
    """Rows and columns for ``n`` panels: one row up to 3, then 2 x 2, then 3 columns."""
    ncols = n if n <= 3 else (2 if n == 4 else 3)
    return -(-n // ncols), ncols


def _colours(n: int) -> list[Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "viridis"]
    return [cmap(i) if n <= 10 else cmap(i / max(n - 1, 1)) for i in range(n)]


def _names(names: Sequence[str] | None, k: int, what: str, default: str) -> list[str]:
    if names is None:
        return [f"{default} {i + 1}" for i in range(k)]
    names = list(names)
    if len(names) != k:
        raise ValueError(f"{what} must have {k} entries, got {len(names)}: {names}")
    return names


def _point_sets(
    points: ArrayLike | Mapping[str, ArrayLike] | Sequence[ArrayLike],
    labels: Sequence[str] | None,
) -> tuple[list[np.ndarray], list[str] | None]:
    """One or several ``[P, K]`` sets, and their legend labels."""
    if isinstance(points, Mapping):
        if labels is not None:
            raise ValueError("pass labels or a mapping {label: points}, not both")
        labels, raw = list(points), list(points.values())
    elif (
        isinstance(points, (list, tuple))
        and len(points) > 0
        and all(isinstance(p, (np.ndarray, torch.Tensor)) for p in points)
    ):
        raw = list(points)
    else:
        raw = [points]
    sets = [to_numpy(f"points[{i}]", p) for i, p in enumerate(raw)]
    for i, s in enumerate(sets):
        if s.ndim != 2 or s.shape[1] < 2:
            raise ValueError(
                f"points must be [P, K] sets with K >= 2 objectives, got points[{i}] of shape "
                f"{s.shape}"
            )
        if s.shape[1] != sets[0].shape[1]:
            raise ValueError(
                f"every set must have the same K, got shapes {[t.shape for t in sets]}"
            )
    if labels is not None:
        labels = list(labels)
        if len(labels) != len(sets):
            raise ValueError(
                f"labels must name each of the {len(sets)} point sets, got {len(labels)} labels"
            )
    return sets, labels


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


def plot_learning_curves(
    history: Mapping[str, ArrayLike],
    steps: ArrayLike,
    path: PathLike,
    *,
    xlabel: str = "frames",
) -> Path:
    """One panel per metric against the training step.

    A metric given as ``[T]`` is drawn as one line; one given as ``[runs, T]`` (several seeds)
    as the mean over runs with a band of one standard deviation.

    Args:
        history: ``{metric name: [T] or [runs, T]}``, at least one metric.
        steps: ``[T]`` x values (frames, iterations) shared by all metrics.
        path: output PNG file.
        xlabel: x-axis label.

    Returns:
        ``path`` as a :class:`pathlib.Path`.

    Examples:
        >>> import tempfile
        >>> history = {"hypervolume": [1.0, 2.0, 2.5], "expected_utility": [0.1, 0.3, 0.4]}
        >>> with tempfile.TemporaryDirectory() as d:
        ...     plot_learning_curves(history, [0, 100, 200], f"{d}/curves.png").stat().st_size > 0
        True
    """
    if not history:
        raise ValueError("history must hold at least one metric, got an empty mapping")
    x = to_numpy("steps", steps)
    if x.ndim != 1:
        raise ValueError(f"steps must have shape [T], got steps of shape {x.shape}")
    nrows, ncols = _grid(len(history))
    fig, axes = _figure(nrows, ncols, (4.0 * ncols, 3.0 * nrows))
    for ax in axes.flat[len(history) :]:
        ax.set_axis_off()
    for ax, (name, values) in zip(axes.flat, history.items(), strict=False):
        y = to_numpy(f"history[{name!r}]", values)
        if y.ndim not in (1, 2) or y.shape[-1] != x.shape[0]:
            raise ValueError(
                f"history[{name!r}] must have shape [T={x.shape[0]}] or [runs, T={x.shape[0]}] "
                f"like steps, got history[{name!r}] of shape {y.shape}"
            )
        if y.ndim == 2:
            mean, std = y.mean(axis=0), y.std(axis=0)
            ax.plot(x, mean, color="C0")
            ax.fill_between(x, mean - std, mean + std, color="C0", alpha=0.25, linewidth=0)
        else:
            ax.plot(x, y, color="C0")
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_normalised_returns(
    returns_by_method: Mapping[str, ArrayLike],
    path: PathLike,
    objective_names: Sequence[str] | None = None,
    *,
    title: str | None = None,
) -> Path:
    """Bars of the normalised return per objective and method, as the paper's team-size figures.

    Returns are shifted and scaled to ``[0, 1]`` per objective by the smallest and the largest
    return over all methods and seeds (:func:`cimorl.metrics.normalised_returns`); each bar is
    the mean over seeds, its black line one standard deviation.

    Args:
        returns_by_method: ``{method (or method and team size): [seeds, K]}``.
        path: output PNG file.
        objective_names: ``K`` tick labels; default ``"objective 1"``, ...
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
    normalised = normalised_returns(returns_by_method)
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
    ax.set_xticks(x, names)
    ax.set_ylim(0.0, 1.1)
    ax.set_ylabel("normalised return")
    ax.grid(axis="y", alpha=0.3)
    fig.legend(loc="outside upper center", ncols=min(m, 4), fontsize="small", frameon=False)
    if title is not None:
        ax.set_title(title)
    return _save(fig, path)


def plot_weight_trajectories(
    concentrations: ArrayLike,
    path: PathLike,
    objective_names: Sequence[str] | None = None,
    *,
    steps: ArrayLike | None = None,
) -> Path:
    """Per-objective weight of every agent over time (the weight-clustering trajectories).

    Each row ``[K]`` is divided by its sum: Dirichlet concentrations ``p_w`` become the mean
    weights ``E[w] = p_w / sum_k p_w``, and weights already on the simplex are unchanged, so both
    can be passed. One panel per objective, one line per agent.

    Args:
        concentrations: ``[T, N, K]`` concentrations (``> 0``) or weights, e.g. the
            ``(group, "concentration")`` entry of one episode; ``[T, K]`` is one agent.
        path: output PNG file.
        objective_names: ``K`` panel titles; default ``"objective 1"``, ...
        steps: ``[T]`` x values; default ``0, ..., T - 1``.

    Returns:
        ``path`` as a :class:`pathlib.Path`.

    Examples:
        >>> import tempfile, torch
        >>> conc = torch.rand(50, 5, 3) + 0.1  # [T, N, K]
        >>> with tempfile.TemporaryDirectory() as d:
        ...     plot_weight_trajectories(conc, f"{d}/weights.png").stat().st_size > 0
        True
    """
    c = to_numpy("concentrations", concentrations)
    if c.ndim == 2:
        c = c[:, None, :]
    if c.ndim != 3 or c.shape[-1] < 1:
        raise ValueError(
            f"concentrations must have shape [T, N, K] (or [T, K]), got concentrations of shape "
            f"{c.shape}"
        )
    total = c.sum(-1, keepdims=True)
    if (c < 0).any() or not (total > 0).all() or not np.isfinite(c).all():
        raise ValueError("concentrations must be finite, >= 0 and with a positive sum over K")
    w = c / total  # [T, N, K]
    t, n, k = w.shape
    x = np.arange(t) if steps is None else to_numpy("steps", steps)
    if x.shape != (t,):
        raise ValueError(f"steps must have shape [T={t}], got steps of shape {x.shape}")
    names = _names(objective_names, k, "objective_names", "objective")
    nrows, ncols = _grid(k)
    fig, axes = _figure(nrows, ncols, (3.6 * ncols, 2.8 * nrows))
    for ax in axes.flat[k:]:
        ax.set_axis_off()
    colours = _colours(n)
    for obj, ax in enumerate(axes.flat[:k]):
        for agent in range(n):
            ax.plot(x, w[:, agent, obj], color=colours[agent], linewidth=1.0, label=f"{agent}")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(names[obj])
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("weight")
    if n <= 10:
        axes[0, 0].legend(title="agent", fontsize="x-small", ncols=2)
    return _save(fig, path)


def _region(i: int, region: Any) -> tuple[np.ndarray, float, str | None, Any]:
    if isinstance(region, Mapping):
        center, radius = region.get("center"), region.get("radius")
        label, colour = region.get("label"), region.get("color", "tab:red")
    elif isinstance(region, (list, tuple)) and len(region) == 2:
        (center, radius), label, colour = region, None, "tab:red"
    else:
        raise ValueError(
            f"regions[{i}] must be (center, radius) or {{'center', 'radius', 'label', 'color'}}, "
            f"got {region!r}"
        )
    c = to_numpy(f"regions[{i}] center", center)
    if c.ndim != 1 or c.shape[0] < 2 or radius is None or float(radius) <= 0:
        raise ValueError(
            f"regions[{i}] needs a center [dim >= 2] and a radius > 0, got center of shape "
            f"{c.shape} and radius {radius!r}"
        )
    return c, float(radius), label, colour


def plot_trajectories(
    positions: ArrayLike,
    path: PathLike,
    regions: Sequence[Any] | None = None,
    *,
    groups: ArrayLike | None = None,
    title: str | None = None,
) -> Path:
    """Paths of the agents in the plane over one episode (x and y; a third coordinate is dropped).

    A circle marks where each agent starts, a cross where it ends.

    Args:
        positions: ``[T, N, dim]`` with ``dim >= 2``.
        path: output PNG file.
        regions: circles to draw under the paths (consumer areas, safe areas): each
            ``(center, radius)`` or ``{"center": [dim], "radius": r, "label": str, "color": c}``.
        groups: optional ``[N]`` team index of each agent; agents are coloured by team then.
        title: optional axes title.

    Returns:
        ``path`` as a :class:`pathlib.Path`.

    Examples:
        >>> import tempfile, numpy as np
        >>> pos = np.cumsum(np.random.default_rng(0).normal(size=(100, 4, 2)), axis=0) * 0.01
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out = plot_trajectories(pos, f"{d}/traj.png", regions=[([0.0, 0.0], 0.1)])
        ...     out.stat().st_size > 0
        True
    """
    from matplotlib.patches import Circle

    p = to_numpy("positions", positions)
    if p.ndim != 3 or p.shape[-1] < 2:
        raise ValueError(
            f"positions must have shape [T, N, dim] with dim >= 2, got positions of shape {p.shape}"
        )
    _, n, _ = p.shape
    if groups is None:
        colours = _colours(n)
    else:
        g = to_numpy("groups", groups)
        if g.shape != (n,):
            raise ValueError(f"groups must have shape [N={n}], got groups of shape {g.shape}")
        codes = np.unique(g, return_inverse=True)[1]
        palette = _colours(int(codes.max()) + 1)
        colours = [palette[c] for c in codes]
    fig, axes = _figure(1, 1, (5.0, 5.0))
    ax: Axes = axes[0, 0]
    for i, region in enumerate(regions or []):
        center, radius, label, colour = _region(i, region)
        ax.add_patch(Circle((center[0], center[1]), radius, color=colour, alpha=0.25, label=label))
    for agent in range(n):
        xy = p[:, agent, :2]
        ax.plot(xy[:, 0], xy[:, 1], color=colours[agent], linewidth=1.0)
        ax.scatter(xy[0, 0], xy[0, 1], color=colours[agent], marker="o", s=20)
        ax.scatter(xy[-1, 0], xy[-1, 1], color=colours[agent], marker="x", s=30)
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.grid(alpha=0.3)
    if any(h.get_label() and not h.get_label().startswith("_") for h in ax.patches):
        ax.legend(fontsize="small")
    if title is not None:
        ax.set_title(title)
    return _save(fig, path)
