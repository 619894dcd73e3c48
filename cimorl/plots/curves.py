"""Learning curves: losses and diagnostics, and normalised returns per objective."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from cimorl._utils import to_numpy
from cimorl.plots._common import (
    ArrayLike,
    PathLike,
    _compact_x,
    _figure,
    _grid,
    _names,
    _save,
    _wrap,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_learning_curves", "plot_objective_curves"]


def plot_learning_curves(
    history: Mapping[str, ArrayLike],
    steps: ArrayLike,
    path: PathLike,
    *,
    xlabel: str = "frames",
    labels: Mapping[str, str] | None = None,
    title: str | None = None,
    return_figure: bool = False,
) -> Path | tuple[Path, Figure]:
    """One panel per metric against the training step.

    A metric given as ``[T]`` is drawn as one line; one given as ``[runs, T]`` (several seeds)
    as the mean over runs with a band of one standard deviation.

    Args:
        history: ``{metric name: [T] or [runs, T]}``, at least one metric.
        steps: ``[T]`` x values (frames, iterations) shared by all metrics.
        path: output PNG file.
        xlabel: x-axis label.
        labels: panel title of some metrics, ``{key: title}`` (e.g. ``{"return_obj0": "return:
            consumer 1"}``); the other panels are titled by their key. Every key must be in
            ``history``.
        title: optional figure title.
        return_figure: also return the matplotlib figure (to inspect it).

    Returns:
        ``path`` as a :class:`pathlib.Path`, or ``(path, figure)`` with ``return_figure=True``.

    Examples:
        >>> import tempfile
        >>> history = {"hypervolume": [1.0, 2.0, 2.5], "expected_utility": [0.1, 0.3, 0.4]}
        >>> with tempfile.TemporaryDirectory() as d:
        ...     plot_learning_curves(history, [0, 100, 200], f"{d}/curves.png").stat().st_size > 0
        True
        >>> names = {"hypervolume": "hypervolume (normalised)"}
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _, fig = plot_learning_curves(
        ...         history, [0, 100, 200], f"{d}/c.png", labels=names, return_figure=True)
        ...     [ax.get_title() for ax in fig.axes]
        ['hypervolume (normalised)', 'expected_utility']
    """
    if not history:
        raise ValueError("history must hold at least one metric, got an empty mapping")
    labels = dict(labels or {})
    unknown = sorted(set(labels) - set(history))
    if unknown:
        raise ValueError(
            f"labels name metrics that are not in history: {unknown} (history has {list(history)})"
        )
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
        ax.set_title(_wrap(labels.get(name, name), 3.6, 11.0), fontsize=11.0)
        ax.set_xlabel(xlabel)
        _compact_x(ax)
        ax.grid(alpha=0.3)
    if title is not None:
        fig.suptitle(_wrap(title, 4.0 * ncols))
    return _save(fig, path, return_figure)


def plot_objective_curves(
    frames: ArrayLike,
    normalised: ArrayLike,
    weights: ArrayLike,
    path: PathLike,
    objective_names: Sequence[str] | None = None,
    *,
    title: str | None = None,
    scripted: ArrayLike | None = None,
    return_figure: bool = False,
) -> Path | tuple[Path, Figure]:
    """Per objective, the normalised evaluation return against the training frames.

    One panel per objective: the mean over the evaluation weights (solid) and the return at the
    weight that favours that objective most (dashed), with 0 (the random policy) and 1 (the
    scenario's upper bound) marked, and the scripted controller's level where given. A method
    that learns a front raises each dashed line above its start (and above the script's level);
    one that ignores its weight draws the two lines on top of each other.

    Args:
        frames: ``[E]`` frames of each evaluation.
        normalised: ``[E, W, K]`` normalised returns of each evaluation and weight.
        weights: ``[W, K]`` the evaluation weights.
        path: output PNG file.
        objective_names: ``K`` panel titles.
        title: optional figure title.
        scripted: ``[K]`` the scripted controller's normalised return, drawn as a level.
        return_figure: also return the matplotlib figure (to inspect it).

    Returns:
        ``path`` as a :class:`pathlib.Path`, or ``(path, figure)`` with ``return_figure=True``.

    Examples:
        >>> import tempfile, numpy as np
        >>> rng = np.random.default_rng(0)
        >>> w = rng.dirichlet(np.ones(3), size=4)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     out = plot_objective_curves([0, 10], rng.random((2, 4, 3)), w, f"{d}/o.png")
        ...     out.stat().st_size > 0
        True
    """
    x = to_numpy("frames", frames)
    y = to_numpy("normalised", normalised)
    w = to_numpy("weights", weights)
    if y.ndim != 3 or y.shape[0] != x.shape[0] or w.shape != y.shape[1:]:
        raise ValueError(
            f"normalised must be [E={x.shape[0]}, W, K] with weights [W, K], got normalised of "
            f"shape {y.shape} and weights of shape {w.shape}"
        )
    k = y.shape[-1]
    names = _names(objective_names, k, "objective_names", "objective")
    level = None if scripted is None else to_numpy("scripted", scripted)
    if level is not None and level.shape != (k,):
        raise ValueError(f"scripted must be [K={k}], got shape {level.shape}")
    nrows, ncols = _grid(k)
    fig, axes = _figure(nrows, ncols, (3.6 * ncols, 2.8 * nrows))
    for ax in axes.flat[k:]:
        ax.set_axis_off()
    favoured = w.argmax(0)  # [K]: the weight that favours each objective most
    for i, ax in zip(range(k), axes.flat, strict=False):
        ax.axhline(0.0, color="grey", linewidth=0.8, linestyle=":")
        ax.axhline(1.0, color="grey", linewidth=0.8, linestyle=":")
        ax.plot(x, y[:, :, i].mean(1), color="C0", label="mean over weights")
        ax.plot(x, y[:, favoured[i], i], color="C1", linestyle="--", label="weight favouring it")
        if level is not None:
            ax.axhline(level[i], color="C2", linewidth=1.2, linestyle="-.", label="scripted")
        ax.set_title(names[i])
        ax.set_xlabel("frames")
        _compact_x(ax)
        ax.grid(alpha=0.3)
    axes.flat[0].set_ylabel("normalised (0 random, 1 bound)")
    axes.flat[0].legend(fontsize="small")
    if title is not None:
        fig.suptitle(_wrap(title, 3.6 * ncols))
    return _save(fig, path, return_figure)
