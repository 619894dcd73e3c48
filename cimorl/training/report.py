"""A finished run's files: ``metrics.json``, ``metrics.csv``, ``front.png``, ``learning_curves.png``."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cimorl._utils import scenario_of
from cimorl.metrics import front_from_returns
from cimorl.training.trainer import LoopState

__all__ = ["objective_names", "plot_run", "to_jsonable", "write_csv", "write_metrics"]

#: the headline metrics of the summary
SUMMARY_METRICS = ("hypervolume", "expected_utility")


def objective_names(env: Any, k: int) -> list[str]:
    """The scenario's objective names (``Scenario.objective_names``), else ``objective i``."""
    names = getattr(scenario_of(env), "objective_names", None)
    if names is not None and len(names) == k:
        return list(names)
    return [f"objective {i + 1}" for i in range(k)]


def to_jsonable(obj: Any) -> Any:
    """Numpy / torch values inside dicts and lists as plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (np.ndarray, torch.Tensor)):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def write_csv(path: Path, rows: list[dict[str, float]]) -> None:
    """One row per iteration, every key a column (sorted)."""
    if not rows:
        path.write_text("")
        return
    keys = sorted({k for r in rows for k in r})
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def write_metrics(
    out: Path,
    *,
    summary: dict[str, Any],
    initial: dict[str, Any],
    final: dict[str, Any],
    state: LoopState,
    config: dict[str, Any],
) -> Path:
    """``metrics.json``: the summary, initial and final metrics, every evaluation, the config."""
    payload = {
        "summary": summary,
        "initial_metrics": initial,
        "final_metrics": final,
        "evaluations": state.evaluations,
        "config": config,
    }
    path = out / "metrics.json"
    path.write_text(json.dumps(to_jsonable(payload), indent=2))
    return path


def plot_run(
    out: Path, state: LoopState, names: list[str], evaluator: Any, title: str
) -> dict[str, Path]:
    """The run's figures, every front on the normalised scale (0 random policy, 1 best).

    * ``front.png``: the rollout fronts (undiscounted) of the first and the last evaluation;
    * ``critic_front.png``: the paper's critic front (discounted values over ``w*``, k-means)
      beside the last rollouts' discounted returns: one unit, one axis;
    * ``objectives.png``: per objective, the normalised return against the frames;
    * ``learning_curves.png``: losses and training returns per iteration.
    """
    from cimorl.plots import plot_front, plot_learning_curves, plot_objective_curves

    bounds = evaluator.bounds
    first, last = state.evaluations[0], state.evaluations[-1]
    fronts = {
        "initial (rollouts)": bounds.normalise(front_from_returns(np.asarray(first["returns"]))),
        "final (rollouts)": bounds.normalise(front_from_returns(np.asarray(last["returns"]))),
    }
    files = {
        "front": plot_front(
            fronts, out / "front.png", objective_names=names, title=f"{title}: normalised returns"
        )
    }
    if "critic_front" in last:
        discounted = {
            "final rollouts, discounted": bounds.normalise(
                front_from_returns(np.asarray(last["returns_discounted"])), discounted=True
            ),
            "critic V_φ over w*, k-means": bounds.normalise(
                np.asarray(last["critic_front"]), discounted=True
            ),
        }
        files["critic_front"] = plot_front(
            discounted,
            out / "critic_front.png",
            objective_names=names,
            title=f"{title}: discounted (γ={bounds.gamma}), normalised",
        )
    files["objectives"] = plot_objective_curves(
        [e["frames"] for e in state.evaluations],
        np.asarray([e["normalised_returns"] for e in state.evaluations]),
        evaluator.weights.cpu().numpy(),
        out / "objectives.png",
        names,
        title=title,
    )
    if state.history:
        steps = [r["frames"] for r in state.history]
        keys = [k for k in state.history[0] if k.startswith(("loss_", "return_obj"))]
        labels = {
            k: f"return: {names[int(k.removeprefix('return_obj'))]}"
            for k in keys
            if k.startswith("return_obj") and int(k.removeprefix("return_obj")) < len(names)
        }
        files["learning_curves"] = plot_learning_curves(
            {k: [r[k] for r in state.history] for k in keys},
            steps,
            out / "learning_curves.png",
            labels=labels,
            title=title,
        )
    return files
