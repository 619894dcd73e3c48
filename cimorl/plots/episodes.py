"""One episode: the agents' paths over the regions, and their weights over time."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cimorl._utils import to_numpy
from cimorl.plots._common import (
    ArrayLike,
    PathLike,
    _colours,
    _figure,
    _grid,
    _names,
    _save,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["plot_trajectories", "plot_weight_trajectories"]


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
