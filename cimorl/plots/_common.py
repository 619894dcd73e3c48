"""Shared pieces of the plots: Agg figures, grids, colours, names, titles, point sets."""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cimorl._utils import to_numpy

if TYPE_CHECKING:
    from matplotlib.figure import Figure

ArrayLike = np.ndarray | torch.Tensor | Sequence[Any]
PathLike = str | os.PathLike[str]

_DPI = 120
#: average width of one character, as a fraction of the font size (DejaVu Sans, mixed text)
_CHAR_WIDTH = 0.6


def _figure(
    nrows: int,
    ncols: int,
    figsize: tuple[float, float],
    *,
    sharex: bool | str = False,
    sharey: bool | str = False,
) -> tuple[Figure, np.ndarray]:
    """A figure on its own Agg canvas and its ``[nrows, ncols]`` axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False, sharex=sharex, sharey=sharey)


def _save(
    fig: Figure, path: PathLike, return_figure: bool = False, settle: bool = False
) -> Path | tuple[Path, Figure]:
    """Write ``fig`` to ``path`` as a PNG; return the path (and the figure if asked).

    ``settle``: one layout pass ahead, which constrained layout needs to settle fixed-aspect
    axes (the trajectories) beside an outside legend; other figures settle in one pass, and
    the extra pass cost as much as the save (~0.6 s a figure).
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if settle:
        fig.draw_without_rendering()
    fig.savefig(out, format="png", dpi=_DPI)
    return (out, fig) if return_figure else out


def _wrap(text: str, width_in: float, fontsize: float = 12.0) -> str:
    """``text`` wrapped into lines that fit ``width_in`` inches at ``fontsize`` points."""
    chars = max(int(width_in * 72.0 / (_CHAR_WIDTH * fontsize)), 8)
    return "\n".join(textwrap.wrap(text, chars)) or text


def _compact_number(x: float, _pos: object = None) -> str:
    """``150000 -> '150k'``, ``2500000 -> '2.5M'``: tick labels that do not run into each other."""
    for size, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= size:
            return f"{x / size:g}{suffix}"
    return f"{x:g}"


def _compact_x(ax: Any) -> None:
    """Compact labels and at most 5 ticks on ``ax``'s x axis (frames, iterations)."""
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
    ax.xaxis.set_major_formatter(FuncFormatter(_compact_number))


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


def _groups(groups: ArrayLike, n: int) -> tuple[np.ndarray, list[Any]]:
    """``[N]`` group codes ``0 .. G - 1`` and the ``G`` group values they stand for."""
    g = np.asarray(groups.detach().cpu() if isinstance(groups, torch.Tensor) else groups)
    if g.shape != (n,):
        raise ValueError(f"groups must have shape [N={n}], got groups of shape {g.shape}")
    values, codes = np.unique(g, return_inverse=True)
    return codes.reshape(n), [v.item() if hasattr(v, "item") else v for v in values]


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
