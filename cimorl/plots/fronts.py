"""Pareto fronts and normalised returns per objective."""

from __future__ import annotations

import textwrap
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
    _wrap,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_front", "plot_normalised_returns"]


def plot_front(
    points: ArrayLike | Mapping[str, ArrayLike] | Sequence[ArrayLike],
    path: PathLike,
    labels: Sequence[str] | None = None,
    objective_names: Sequence[str] | None = None,
    *,
    title: str | None = None,
    return_figure: bool = False,
) -> Path | tuple[Path, Figure]:
    """Scatter plot of one or several Pareto fronts.

    ``K == 2``: one scatter of objective 2 against objective 1. ``K > 2``: the pairwise
    projections, a lower-triangular ``(K - 1) x (K - 1)`` grid whose panel ``(r, c)`` shows
    objective ``r + 2`` against objective ``c + 1``. The panels of a column share their x axis
    and those of a row their y axis, so only the outer panels carry tick labels and axis names
    (the bottom row and the left column); the legend sits in the empty upper-right panel
    (below the axes for ``K == 2``).

    Args:
        points: one set ``[P, K]``, a list of sets (numpy arrays or tensors, e.g. the front from
            the critic and the one from rollouts), or a mapping ``{label: [P, K]}``.
        path: output PNG file.
        labels: legend label of each set (not with a mapping); no legend when ``None``.
        objective_names: ``K`` axis names; default ``"objective 1"``, ...
        title: optional figure title.
        return_figure: also return the matplotlib figure (to inspect it).

    Returns:
        ``path`` as a :class:`pathlib.Path`, or ``(path, figure)`` with ``return_figure=True``.

    Examples:
        >>> import tempfile, numpy as np
        >>> front = np.array([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]])
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out = plot_front(front, f"{d}/front.png")
        ...     out.stat().st_size > 0
        True
        >>> fronts = {"initial": np.random.rand(9, 4), "final": np.random.rand(9, 4)}
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _, fig = plot_front(fronts, f"{d}/f.png", return_figure=True)
        ...     [t.get_text() for t in fig.axes[2].get_legend().get_texts()]  # panel (0, 2)
        ['initial', 'final']
    """
    sets, labels = _point_sets(points, labels)
    k = sets[0].shape[1]
    names = _names(objective_names, k, "objective_names", "objective")
    colours = _colours(len(sets))
    n = k - 1
    panel = 4.5 if k == 2 else (2.4 if k <= 4 else 2.0)
    small = k > 3  # smaller fonts in a grid of 3 x 3 panels or more
    fontsize = 8.0 if small else 10.0
    fig, axes = _figure(n, n, (panel * n, panel * n), sharex="col", sharey="row")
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
                    s=10 if small else 14,
                    color=colour,
                    alpha=0.8,
                    label=None if labels is None else labels[s],
                )
            ax.tick_params(
                labelsize=fontsize - 1, labelbottom=r == n - 1, labelleft=c == 0, length=2
            )
            if r == n - 1:
                ax.set_xlabel(_wrap(names[i], panel, fontsize), fontsize=fontsize)
            if c == 0:
                ax.set_ylabel(_wrap(names[j], panel, fontsize), fontsize=fontsize)
            ax.grid(alpha=0.3)
    if labels is not None:
        handles, texts = axes[0, 0].get_legend_handles_labels()
        if n == 1:  # below the axes: clear of the points and of the title
            fig.legend(
                handles,
                texts,
                loc="outside lower center",
                ncols=min(len(texts), 2),
                fontsize="small",
                frameon=False,
            )
        else:  # in the empty upper-right panel (the top row is empty but for its first panel)
            axes[0, n - 1].legend(
                handles,
                [_wrap(t, panel * (n - 1) - 0.6, 10.0 if n == 2 else 12.0) for t in texts],
                loc="center",
                fontsize="small" if n == 2 else "medium",
                markerscale=1.5,
                title="point sets",
                title_fontsize="small" if n == 2 else "medium",
            )
    if title is not None:
        fig.suptitle(_wrap(title, panel * n))
    return _save(fig, path, return_figure)


#: tick labels of the objectives are wrapped to this many characters per line
_TICK_CHARS = 14


def plot_normalised_returns(
    returns_by_method: Mapping[str, ArrayLike],
    path: PathLike,
    objective_names: Sequence[str] | None = None,
    *,
    bounds: tuple[ArrayLike, ArrayLike] | None = None,
    title: str | None = None,
    return_figure: bool = False,
) -> Path | tuple[Path, Figure]:
    """Bars of the normalised return per objective and method, as the paper's team-size figures.

    With ``bounds=(low, high)`` (a run's :class:`~cimorl.training.bounds.ReturnBounds`) the
    returns are normalised by them, and the lines 0 (``"random policy"``) and 1 (``"upper bound"``)
    are drawn and named; without, they are shifted and scaled to ``[0, 1]`` per objective by the
    smallest and the largest return over all methods and seeds
    (:func:`cimorl.metrics.normalised_returns`), which only compares the methods with each
    other. Each bar is the mean over seeds, its black line one standard deviation; the y axis
    always holds every bar and error bar.

    An objective without spread (every return equal and no bounds, or ``high == low``) cannot
    be normalised: its bars are drawn hatched at 0.5 without error bars and marked
    ``"no spread"``, not as a perfect 1. Tick labels are wrapped onto several lines (never
    rotated) and the figure widens with ``K`` and the methods, so they do not overlap.

    Args:
        returns_by_method: ``{method (or method and team size): [seeds, K]}``.
        path: output PNG file.
        objective_names: ``K`` tick labels; default ``"objective 1"``, ...
        bounds: ``(low [K], high [K])`` raw returns mapped to 0 and 1.
        title: optional axes title.
        return_figure: also return the matplotlib figure (to inspect it).

    Returns:
        ``path`` as a :class:`pathlib.Path`, or ``(path, figure)`` with ``return_figure=True``.

    Examples:
        >>> import tempfile, numpy as np
        >>> rng = np.random.default_rng(0)
        >>> runs = {"CIMORL": rng.random((3, 4)), "MOMAPPO": rng.random((3, 4))}
        >>> with tempfile.TemporaryDirectory() as d:
        ...     plot_normalised_returns(runs, f"{d}/returns.png").stat().st_size > 0
        True
        >>> runs["CIMORL"][:, 0] = runs["MOMAPPO"][:, 0] = 2.0  # objective 1: no spread
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _, fig = plot_normalised_returns(runs, f"{d}/r.png", return_figure=True)
        ...     [t.get_text() for t in fig.axes[0].texts]
        ['no spread']
    """
    if not returns_by_method:
        raise ValueError("returns_by_method must name at least one method, got an empty mapping")
    raw = {
        m: np.atleast_2d(to_numpy(f"returns_by_method[{m!r}]", r))
        for m, r in returns_by_method.items()
    }
    if bounds is None:
        normalised = normalised_returns(raw)
        flat = np.ptp(np.concatenate(list(normalised.values())), axis=0) == 0  # [K]
    else:
        low, high = (to_numpy(name, b) for name, b in zip(("low", "high"), bounds, strict=True))
        span = high - low
        flat = span == 0
        normalised = {m: (r - low) / np.where(flat, 1.0, span) for m, r in raw.items()}
    k = next(iter(normalised.values())).shape[1]
    names = _names(objective_names, k, "objective_names", "objective")
    flat = np.broadcast_to(flat, (k,))
    normalised = {m: np.where(flat, 0.5, v) for m, v in normalised.items()}
    m = len(normalised)
    width = 0.8 / m
    x = np.arange(k)
    ticks = [textwrap.fill(name, _TICK_CHARS) for name in names]
    longest = max(len(line) for t in ticks for line in t.splitlines())
    group_in = max(0.32 * m + 0.3, 0.085 * longest + 0.25)  # inches per objective
    fig, axes = _figure(1, 1, (max(4.5, group_in * k + 1.4), 3.8))
    ax: Axes = axes[0, 0]
    tops, bottoms = [1.0 if bounds is not None else 0.0], [0.0]
    for i, ((method, values), colour) in enumerate(
        zip(normalised.items(), _colours(m), strict=True)
    ):
        mean, std = values.mean(axis=0), np.where(flat, 0.0, values.std(axis=0))
        bars = ax.bar(
            x + (i - (m - 1) / 2) * width,
            mean,
            width,
            yerr=np.where(flat, np.nan, std),
            color=colour,
            ecolor="black",
            capsize=2,
            label=method,
        )
        for bar, is_flat in zip(bars, flat, strict=True):
            if is_flat:
                bar.set_hatch("///")
                bar.set_alpha(0.45)
        tops.append(float((mean + std).max()))
        bottoms.append(float((mean - std).min()))
    for obj in np.flatnonzero(flat):
        ax.annotate(
            "no spread",
            (x[obj], 0.5),
            xytext=(0, 4),
            textcoords="offset points",
            ha="center",
            va="bottom",
            fontsize="small",
            fontstyle="italic",
        )
    top, bottom = max(tops), min(bottoms)
    pad = 0.06 * max(top - bottom, 1e-6)
    ax.set_ylim(bottom - pad, top + 2 * pad)
    ax.set_xticks(x, ticks, fontsize="small")
    ax.set_xlim(-0.5, k - 0.5)
    ax.axhline(0.0, color="black", linewidth=0.8)
    if bounds is not None:
        ax.axhline(1.0, color="black", linewidth=0.8, linestyle="--")
        for level, text in ((0.0, "random policy"), (1.0, "upper bound")):
            ax.annotate(
                text,
                (1.0, level),
                xycoords=("axes fraction", "data"),
                xytext=(3, 0),
                textcoords="offset points",
                ha="left",
                va="center",
                fontsize="small",
                color="0.25",
            )
    ax.set_ylabel(
        "normalised return" + ("\n(0 random policy, 1 upper bound)" if bounds is not None else "")
    )
    ax.grid(axis="y", alpha=0.3)
    fig.legend(loc="outside upper center", ncols=min(m, 4), fontsize="small", frameon=False)
    if title is not None:
        ax.set_title(_wrap(title, group_in * k))
    return _save(fig, path, return_figure)
