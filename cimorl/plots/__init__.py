"""Evaluation plots: Pareto fronts, learning curves, normalised returns, weights, trajectories.

Every function takes its data as numpy arrays, torch tensors or nested lists, writes one PNG to
``path`` (parent folders are created) and returns the path as a :class:`pathlib.Path`; with
``return_figure=True`` it returns ``(path, figure)``, the matplotlib figure to inspect (tests do).
Objectives are named by the caller, ideally with the scenario's ``Scenario.objective_names``, and
the trajectory plot takes ``Scenario.regions(state)`` as it is.

Matplotlib is imported inside the functions, and each figure is drawn on its own Agg canvas
(``matplotlib.figure.Figure`` + ``FigureCanvasAgg``), never through ``pyplot``: nothing changes
the user's global backend, no window opens, no figure is left registered, and the functions run
on headless machines. Layouts use matplotlib's constrained layout (no ``tight_layout``
warnings).
"""

from cimorl.plots.curves import plot_learning_curves, plot_objective_curves
from cimorl.plots.episodes import plot_trajectories, plot_weight_trajectories
from cimorl.plots.fronts import plot_front, plot_normalised_returns

__all__ = [
    "plot_front",
    "plot_learning_curves",
    "plot_normalised_returns",
    "plot_objective_curves",
    "plot_trajectories",
    "plot_weight_trajectories",
]
