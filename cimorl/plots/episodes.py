"""One episode: the agents' paths over the regions, and their weights over time."""

from __future__ import annotations

import warnings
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
    _groups,
    _names,
    _save,
    _wrap,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_trajectories", "plot_weight_trajectories"]

#: quantiles of the band drawn around each group's median weight
_BAND = (0.1, 0.9)
#: default colours of the regions, one per ``kind`` in order of appearance (agents use tab10)
_REGION_COLOURS = ("tab:gray", "tab:olive", "tab:cyan", "tab:pink", "tab:brown")
#: line styles that tell apart the agents of one team (same colour)
_STYLES = ("-", "--", ":", "-.")


def _kmeans_groups(final: np.ndarray, n_clusters: int | None, seed: int) -> np.ndarray:
    """``[N]`` cluster of each agent by k-means on its final weights ``[N, K]``.

    ``n_clusters=None`` picks the count in ``2 .. min(6, N - 1)`` (at most the number of
    distinct rows) with the best silhouette score, and one cluster when the final weights hardly
    differ (spread below ``1e-3``).
    """
    from sklearn.cluster import KMeans
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.metrics import silhouette_score

    n = final.shape[0]
    one = np.zeros(n, dtype=np.int64)
    distinct = len(np.unique(final.round(6), axis=0))
    with warnings.catch_warnings():  # fewer distinct points than clusters: fewer clusters
        warnings.simplefilter("ignore", ConvergenceWarning)
        if n_clusters is not None:
            if not 1 <= n_clusters <= n:
                raise ValueError(f"n_clusters must lie in 1..N={n}, got n_clusters={n_clusters}")
            if n_clusters == 1 or distinct == 1:
                return one
            fit = KMeans(min(n_clusters, distinct), random_state=seed, n_init=10)
            return fit.fit_predict(final)
        if n < 3 or distinct < 2 or np.ptp(final, axis=0).max() < 1e-3:
            return one
        best, best_score = one, -np.inf
        for k in range(2, min(6, n - 1, distinct) + 1):
            labels = KMeans(k, random_state=seed, n_init=10).fit_predict(final)
            if not 2 <= len(np.unique(labels)) <= n - 1:
                continue
            score = silhouette_score(final, labels)
            if score > best_score:
                best, best_score = labels, score
    return best


def plot_weight_trajectories(
    concentrations: ArrayLike,
    path: PathLike,
    objective_names: Sequence[str] | None = None,
    *,
    steps: ArrayLike | None = None,
    groups: ArrayLike | None = None,
    group_name: str = "coalition",
    n_clusters: int | None = None,
    max_lines: int = 6,
    seed: int = 0,
    title: str | None = None,
    return_figure: bool = False,
) -> Path | tuple[Path, Figure]:
    """Per-objective weight of every agent over time (the weight-clustering trajectories).

    Rows ``[K]`` that do not already sum to 1 are divided by their sum: Dirichlet
    concentrations ``p_w`` become the mean weights ``E[w] = p_w / sum_k p_w`` (the y axis then
    says "mean weight"), and weights already on the simplex are drawn as they are. One panel per
    objective.

    * At most ``max_lines`` agents and no ``groups``: one line per agent, one legend entry each.
    * Otherwise, per group: the median over its agents (line) and their 10-90 % band, one legend
      entry per group. The groups are ``groups`` (e.g. the team or coalition of each agent) or,
      without, the coalitions found by k-means (scikit-learn, ``random_state=seed``) on the
      agents' final weights, as the legend says.

    Args:
        concentrations: ``[T, N, K]`` concentrations (``> 0``) or weights, e.g. the
            ``(group, "concentration")`` entry of one episode; ``[T, K]`` is one agent.
        path: output PNG file.
        objective_names: ``K`` panel titles; default ``"objective 1"``, ...
        steps: ``[T]`` x values; default ``0, ..., T - 1``.
        groups: ``[N]`` team or coalition of each agent (any values; the legend says
            ``f"{group_name} {value}"``).
        group_name: what a group is called in the legend (``"team"``, ``"coalition"``).
        n_clusters: number of k-means coalitions without ``groups`` (given, k-means runs even
            for few agents); default: the count in ``2 .. 6`` with the best silhouette score.
        max_lines: most agents drawn one line each (without ``groups`` and ``n_clusters``).
        seed: ``random_state`` of k-means.
        title: optional figure title.
        return_figure: also return the matplotlib figure (to inspect it).

    Returns:
        ``path`` as a :class:`pathlib.Path`, or ``(path, figure)`` with ``return_figure=True``.

    Examples:
        >>> import tempfile, torch
        >>> conc = torch.rand(50, 5, 3) + 0.1  # [T, N, K]: 5 agents, one line each
        >>> with tempfile.TemporaryDirectory() as d:
        ...     plot_weight_trajectories(conc, f"{d}/weights.png").stat().st_size > 0
        True
        >>> conc = torch.rand(50, 20, 3) + 0.1  # 20 agents in 2 teams: median and band per team
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out, fig = plot_weight_trajectories(
        ...         conc, f"{d}/w.png", groups=[0] * 10 + [1] * 10, group_name="team",
        ...         return_figure=True)
        ...     [t.get_text() for t in fig.legends[0].get_texts()]
        ['team 0 (10 agents)', 'team 1 (10 agents)']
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
    on_simplex = bool(np.allclose(total, 1.0, atol=1e-4))
    w = c if on_simplex else c / total  # [T, N, K]
    t, n, k = w.shape
    x = np.arange(t) if steps is None else to_numpy("steps", steps)
    if x.shape != (t,):
        raise ValueError(f"steps must have shape [T={t}], got steps of shape {x.shape}")
    names = _names(objective_names, k, "objective_names", "objective")
    found = groups is None and (n > max_lines or n_clusters is not None)
    if groups is not None:
        codes, values = _groups(groups, n)
        group_labels = [f"{group_name} {v}" for v in values]
    elif found:
        codes = _kmeans_groups(w[-1], n_clusters, seed)
        order = np.argsort(-np.bincount(codes), kind="stable")  # largest coalition first
        codes = np.argsort(order)[codes]
        group_labels = [f"{group_name} {i + 1}" for i in range(int(codes.max()) + 1)]
    nrows, ncols = _grid(k)
    fig, axes = _figure(nrows, ncols, (3.6 * ncols, 2.6 * nrows + 0.8), sharex=True)
    for ax in axes.flat[k:]:
        ax.set_axis_off()
    ylabel = "weight" if on_simplex else "mean weight\n(concentration / sum)"
    for obj, ax in enumerate(axes.flat[:k]):
        if groups is None and not found:
            for agent, colour in enumerate(_colours(n)):
                ax.plot(x, w[:, agent, obj], color=colour, linewidth=1.0, label=f"agent {agent}")
        else:
            for g, (label, colour) in enumerate(
                zip(group_labels, _colours(len(group_labels)), strict=True)
            ):
                members = w[:, codes == g, obj]  # [T, members]
                low, mid, high = np.quantile(members, (_BAND[0], 0.5, _BAND[1]), axis=1)
                size = members.shape[1]
                ax.fill_between(x, low, high, color=colour, alpha=0.25, linewidth=0)
                ax.plot(
                    x,
                    mid,
                    color=colour,
                    linewidth=1.5,
                    label=f"{label} ({size} agent{'s' if size > 1 else ''})",
                )
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(names[obj], fontsize="medium")
        if obj % ncols == 0:
            ax.set_ylabel(ylabel)
        if obj + ncols >= k:  # nothing below it
            ax.set_xlabel("step")
            ax.tick_params(labelbottom=True)
        ax.grid(alpha=0.3)
    handles, texts = axes.flat[0].get_legend_handles_labels()
    band = f"{100 * _BAND[0]:.0f}–{100 * _BAND[1]:.0f} %"
    if groups is None and not found:
        legend_title = None
    elif found:
        legend_title = (
            f"{group_name}s found by k-means on the final weights: median and {band} band"
        )
    else:
        legend_title = f"median and {band} band per {group_name}"
    fig.legend(
        handles,
        texts,
        loc="outside lower center",
        ncols=min(len(texts), 6 if groups is None and not found else 4),
        fontsize="small",
        title=legend_title,
        title_fontsize="small",
        frameon=False,
    )
    if title is not None:
        fig.suptitle(_wrap(title, 3.6 * ncols))
    return _save(fig, path, return_figure)


def _region(i: int, region: Any) -> tuple[np.ndarray, float, str | None, str | None, Any]:
    """Center, radius, label, kind and colour (``None``: by kind) of ``regions[i]``."""
    if isinstance(region, Mapping):
        center, radius = region.get("center"), region.get("radius")
        label, kind, colour = region.get("label"), region.get("kind"), region.get("color")
    elif isinstance(region, (list, tuple)) and len(region) == 2:
        (center, radius), label, kind, colour = region, None, None, None
    else:
        raise ValueError(
            f"regions[{i}] must be (center, radius) or {{'center', 'radius', 'label', 'kind', "
            f"'color'}}, got {region!r}"
        )
    c = to_numpy(f"regions[{i}] center", center)
    if c.ndim != 1 or c.shape[0] < 2 or radius is None or float(radius) <= 0:
        raise ValueError(
            f"regions[{i}] needs a center [dim >= 2] and a radius > 0, got center of shape "
            f"{c.shape} and radius {radius!r}"
        )
    return c, float(radius), label, kind, colour


def _draw_regions(ax: Axes, regions: Sequence[Any]) -> tuple[list[Any], np.ndarray]:
    """Discs with their label written at their centre; legend handles; ``[R, 4]`` extents."""
    from matplotlib.patches import Circle, Patch

    defaults: dict[str, Any] = {}  # kind -> its default colour
    legend: dict[str, Any] = {}  # legend entry -> colour (None: its regions' colours differ)
    extents = []
    for i, region in enumerate(regions):
        center, radius, label, kind, colour = _region(i, region)
        if colour is None:
            default = kind if kind is not None else "region"
            if default not in defaults:
                defaults[default] = _REGION_COLOURS[len(defaults) % len(_REGION_COLOURS)]
            colour = defaults[default]
        key = f"{kind} region" if kind is not None else (label or "region")
        if key not in legend:
            legend[key] = colour
        elif legend[key] != colour:
            legend[key] = None  # several colours: the labels in place tell them apart
        ax.add_patch(Circle((center[0], center[1]), radius, color=colour, alpha=0.25, zorder=1))
        if label:
            ax.text(
                center[0],
                center[1],
                label,
                ha="center",
                va="center",
                fontsize="small",
                zorder=5,
                clip_on=True,
                in_layout=False,  # inside the axes: leave the layout to the axes
                bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "alpha": 0.7, "lw": 0},
            )
        extents.append(
            [center[0] - radius, center[0] + radius, center[1] - radius, center[1] + radius]
        )
    handles = [
        Patch(color=colour, alpha=0.25, label=key)
        for key, colour in legend.items()
        if colour is not None
    ]
    return handles, np.asarray(extents).reshape(-1, 4)


def plot_trajectories(
    positions: ArrayLike,
    path: PathLike,
    regions: Sequence[Any] | None = None,
    *,
    groups: ArrayLike | None = None,
    title: str | None = None,
    group_name: str = "team",
    max_agents: int = 8,
    box: tuple[float, float] | None = (-1.0, 1.0),
    return_figure: bool = False,
) -> Path | tuple[Path, Figure]:
    """Paths of the agents in the plane over one episode (x and y; a third coordinate is dropped).

    A circle marks where each agent starts, a cross where it ends (both explained in the
    legend). Each region is a disc with its ``label`` written at its centre; the legend has one
    entry per region ``kind`` (``"consumer region"``) when those share one colour. Agents get one
    legend entry each up to ``max_agents`` agents (same colour per team with ``groups``, told
    apart by the line style), one per team beyond. The axes keep an equal aspect and show the
    whole ``box`` (the arena, dashed) and everything drawn; a long title is wrapped.

    Args:
        positions: ``[T, N, dim]`` with ``dim >= 2``.
        path: output PNG file.
        regions: circles to draw under the paths (consumer areas, home areas): each
            ``(center, radius)`` or ``{"center": [dim], "radius": r, "label": str, "kind": str,
            "color": c}`` (``label``, ``kind`` and ``color`` optional), e.g.
            ``Scenario.regions(state)`` as it is.
        groups: optional ``[N]`` team index of each agent; agents are coloured by team then.
        title: optional axes title.
        group_name: what a group is called in the legend.
        max_agents: most agents with a legend entry each.
        box: ``(low, high)`` of the square arena always shown; ``None``: fit the data only.
        return_figure: also return the matplotlib figure (to inspect it).

    Returns:
        ``path`` as a :class:`pathlib.Path`, or ``(path, figure)`` with ``return_figure=True``.

    Examples:
        >>> import tempfile, numpy as np
        >>> pos = np.cumsum(np.random.default_rng(0).normal(size=(100, 4, 2)), axis=0) * 0.01
        >>> regions = [{"center": [0.5, 0.0], "radius": 0.1, "label": "consumer 1",
        ...             "kind": "consumer"}]
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out, fig = plot_trajectories(pos, f"{d}/traj.png", regions, return_figure=True)
        ...     [t.get_text() for t in fig.legends[0].get_texts()]
        ['agent 0', 'agent 1', 'agent 2', 'agent 3', 'start', 'end', 'consumer region', 'arena']
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    p = to_numpy("positions", positions)
    if p.ndim != 3 or p.shape[-1] < 2:
        raise ValueError(
            f"positions must have shape [T, N, dim] with dim >= 2, got positions of shape {p.shape}"
        )
    _, n, _ = p.shape
    fig, axes = _figure(1, 1, (7.0, 5.2))
    ax: Axes = axes[0, 0]
    region_handles, extents = _draw_regions(ax, regions or [])
    if groups is None:
        codes, values = np.arange(n), list(range(n))
        colours, styles = _colours(n), ["-"] * n
    else:
        codes, values = _groups(groups, n)
        palette = _colours(len(values))
        colours = [palette[c] for c in codes]
        rank = [int((codes[:i] == codes[i]).sum()) for i in range(n)]  # index inside its team
        styles = [_STYLES[r % len(_STYLES)] for r in rank]
    per_agent = n <= max_agents
    for agent in range(n):
        xy = p[:, agent, :2]
        if per_agent:
            label = (
                f"agent {agent}"
                if groups is None
                else f"{group_name} {values[codes[agent]]}, agent {agent}"
            )
        elif groups is not None and agent == int(np.argmax(codes == codes[agent])):
            count = int((codes == codes[agent]).sum())
            label = f"{group_name} {values[codes[agent]]} ({count} agents)"
        else:
            label = None
        ax.plot(
            xy[:, 0],
            xy[:, 1],
            color=colours[agent],
            linestyle=styles[agent] if per_agent else "-",
            linewidth=1.0,
            label=label,
            zorder=2,
        )
        ax.scatter(xy[0, 0], xy[0, 1], color=colours[agent], marker="o", s=20, zorder=3)
        ax.scatter(xy[-1, 0], xy[-1, 1], color=colours[agent], marker="x", s=30, zorder=3)
    handles, _ = ax.get_legend_handles_labels()
    if groups is None and not per_agent:
        handles.append(Line2D([], [], color="tab:gray", label=f"{n} agents, one colour each"))
    handles += [
        Line2D([], [], color="black", marker="o", linestyle="none", markersize=5, label="start"),
        Line2D([], [], color="black", marker="x", linestyle="none", markersize=6, label="end"),
        *region_handles,
    ]
    xs = [p[..., 0].min(), p[..., 0].max(), *extents[:, 0], *extents[:, 1]]
    ys = [p[..., 1].min(), p[..., 1].max(), *extents[:, 2], *extents[:, 3]]
    if box is not None:
        low, high = box
        ax.add_patch(
            Rectangle(
                (low, low),
                high - low,
                high - low,
                fill=False,
                linestyle="--",
                linewidth=0.8,
                edgecolor="0.4",
                zorder=1.5,
            )
        )
        handles.append(Line2D([], [], color="0.4", linestyle="--", linewidth=0.8, label="arena"))
        xs, ys = [*xs, low, high], [*ys, low, high]
    pad = 0.03 * max(max(xs) - min(xs), max(ys) - min(ys), 1e-6)
    ax.set_xlim(min(xs) - pad, max(xs) + pad)
    ax.set_ylim(min(ys) - pad, max(ys) + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.grid(alpha=0.3)
    fig.legend(handles=handles, loc="outside right upper", fontsize="small")
    if title is not None:
        ax.set_title(_wrap(title, 4.3, 10.0), fontsize=10.0)
    return _save(fig, path, return_figure, settle=True)
