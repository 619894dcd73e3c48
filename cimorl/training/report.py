"""A finished run's files: ``metrics.json``, ``metrics.csv``, ``front.png``, ``learning_curves.png``."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cimorl._utils import scenario_of
from cimorl.metrics import expected_utility, front_from_returns
from cimorl.training.trainer import LoopState

__all__ = [
    "SUMMARY_METRICS",
    "conditioned_utility",
    "learning_curves",
    "objective_names",
    "plot_progress",
    "plot_run",
    "scripted_comparison",
    "tchebycheff_favouring",
    "to_jsonable",
    "write_csv",
    "write_metrics",
]

#: the headline metrics of the summary (each one can be a sweep's ``experiment.objective``)
SUMMARY_METRICS = ("hypervolume", "expected_utility", "expected_utility_conditioned")


def conditioned_utility(normalised_returns: Any, weights: Any, rho: float) -> float:
    """The expected utility of the conditioned policy: ``mean_w U(w, J_w)``.

    ``J_w`` is the normalised return the policy reaches *when given* ``w`` (row ``w`` of
    ``normalised_returns [W, K]``, the evaluation at ``weights [W, K]``), scored with the utility
    of the front's ``expected_utility`` (augmented Tchebycheff with ``rho``, from 0, the random
    policy). The front's EU lets each weight pick the best return of any weight; this one asks
    whether the policy follows the weight it is given, so it is never larger.
    """
    returns = np.asarray(normalised_returns, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if returns.ndim != 2 or returns.shape != w.shape:
        raise ValueError(
            f"conditioned_utility needs returns and weights of one shape [W, K], got returns "
            f"{returns.shape} and weights {w.shape}"
        )
    zero = np.zeros(returns.shape[1])
    return float(
        np.mean(
            [
                expected_utility(j[None], wi[None], rho=rho, reference=zero)
                for j, wi in zip(returns, w, strict=True)
            ]
        )
    )


def tchebycheff_favouring(weights: Any) -> np.ndarray:
    """Per objective k, the index of the weight whose Tchebycheff optimum gives k the largest share.

    ``max min_i w_i J_i`` on a front of fixed sum is reached at ``J_i`` proportional to
    ``1 / w_i``: the utility favours objective k most at the weight maximising
    ``(1 / w_k) / sum_j (1 / w_j)``, the one whose ``w_k`` is smallest relative to the others.
    That is the opposite of ``weights[:, k].argmax()`` (a weight read as importance, the linear
    utility's reading). ``weights [W, K]`` on the simplex; zeros count as ``1e-12``.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[0] == 0:
        raise ValueError(f"tchebycheff_favouring needs weights [W, K], got shape {w.shape}")
    inverse = 1.0 / np.maximum(w, 1e-12)  # [W, K]
    return (inverse / inverse.sum(-1, keepdims=True)).argmax(0)  # [K]


def scripted_comparison(
    normalised_returns: Any, weights: Any, scripted: Any, rho: float, metrics: dict[str, Any]
) -> dict[str, Any]:
    """How an evaluation compares with the scripted controller's level ``scripted [K]``.

    Per objective k, the policy's normalised return at the evaluation weight that favours k most
    (``weights[:, k].argmax()``, a weight read as importance) against the script's; the same at
    the weight the Tchebycheff utility favours k most (:func:`tchebycheff_favouring`); the
    script's expected utility (one point: the front's and the conditioned one coincide) and
    hypervolume against the policy's (``metrics``: the evaluation's rollout metrics).
    """
    returns = np.asarray(normalised_returns, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    level = np.asarray(scripted, dtype=np.float64)
    k = np.arange(w.shape[1])
    favoured = returns[w.argmax(0), k]  # [K]
    tchebycheff = returns[tchebycheff_favouring(w), k]  # [K]
    script_eu = conditioned_utility(np.tile(level, (w.shape[0], 1)), w, rho)
    return {
        "scripted_normalised": level.tolist(),
        "at_favouring_weight": favoured.tolist(),
        "at_tchebycheff_favouring_weight": tchebycheff.tolist(),
        "objectives_above": int((favoured > level).sum()),
        "scripted_expected_utility": script_eu,
        "expected_utility_conditioned": metrics["expected_utility_conditioned"],
        "expected_utility": metrics["expected_utility"],
        "hypervolume": metrics["hypervolume"],
    }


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
    final_evaluations: dict[str, Any] | None = None,
) -> Path:
    """``metrics.json``: the summary, initial and final metrics, every evaluation, the config.

    ``final_evaluations`` (``initial``, ``final``): the two evaluations the summary compares, on
    the final evaluation's starts (``experiment.final_eval_episodes`` per weight); ``evaluations``
    are those of the curves, on ``experiment.eval_episodes`` starts.
    """
    payload = {
        "summary": summary,
        "initial_metrics": initial,
        "final_metrics": final,
        "final_evaluations": final_evaluations or {},
        "evaluations": state.evaluations,
        "config": config,
    }
    path = out / "metrics.json"
    path.write_text(json.dumps(to_jsonable(payload), indent=2))
    return path


def learning_curves(history: list[dict[str, float]]) -> dict[str, list[float]]:
    """Each ``loss_*`` / ``return_obj*`` key of any row, NaN in the rows without it.

    A loss may log on some iterations only (``loss_imitation`` while a guide lasts): the curve
    has a gap there instead of the plot failing on the first row that lacks it.
    """
    keys = dict.fromkeys(k for r in history for k in r if k.startswith(("loss_", "return_obj")))
    return {k: [float(r.get(k, float("nan"))) for r in history] for k in keys}


def plot_progress(
    out: Path,
    state: LoopState,
    names: list[str],
    evaluator: Any,
    title: str,
    final: tuple[Any, dict[str, Any], dict[str, Any]] | None = None,
) -> dict[str, Path]:
    """The figures of the evaluations so far (drawn again at every evaluation).

    * ``front.png``: the rollout fronts (undiscounted, normalised) of the first and the last
      evaluation, or of ``final`` = ``(evaluator, initial, final)``: the final evaluation's
      (its own starts and bounds), and the scripted controller's point on the same starts;
    * ``objectives.png``: per objective, the normalised return against the frames.
    """
    from cimorl.plots import plot_front, plot_objective_curves

    ends, first, last = final or (evaluator, state.evaluations[0], state.evaluations[-1])
    starts = f"{ends.episodes} starts per weight"
    fronts = {
        f"initial (rollouts, {starts})": ends.bounds.normalise(
            front_from_returns(np.asarray(first["returns"]))
        ),
        f"final (rollouts, {starts})": ends.bounds.normalise(
            front_from_returns(np.asarray(last["returns"]))
        ),
    }
    script = ends.bounds.scripted_normalised()
    if script is not None:  # the reference a learned front should reach beyond
        fronts["scripted controller"] = script[None]
    bounds = evaluator.bounds
    front = plot_front(
        fronts, out / "front.png", objective_names=names, title=f"{title}: normalised returns"
    )
    objectives = plot_objective_curves(
        [e["frames"] for e in state.evaluations],
        np.asarray([e["normalised_returns"] for e in state.evaluations]),
        evaluator.weights.cpu().numpy(),
        out / "objectives.png",
        names,
        title=title,
        scripted=bounds.scripted_normalised(),
    )
    return {"front": front, "objectives": objectives}


def plot_run(
    out: Path,
    state: LoopState,
    names: list[str],
    evaluator: Any,
    title: str,
    final: tuple[Any, dict[str, Any], dict[str, Any]] | None = None,
) -> dict[str, Path]:
    """The run's figures, every front on the normalised scale (0 random policy, 1 upper bound).

    :func:`plot_progress`'s ``front.png`` (of ``final`` where given) and ``objectives.png``, and

    * ``critic_front.png``: the paper's critic front (discounted values over ``w*``, k-means)
      beside the last rollouts' discounted returns: one unit, one axis;
    * ``learning_curves.png``: losses and training returns per iteration.
    """
    from cimorl.plots import plot_front, plot_learning_curves

    files = plot_progress(out, state, names, evaluator, title, final)
    ends, _, last = final or (evaluator, None, state.evaluations[-1])
    bounds = ends.bounds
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
    if state.history:
        steps = [r["frames"] for r in state.history]
        curves = learning_curves(state.history)
        labels = {
            k: f"return: {names[int(k.removeprefix('return_obj'))]}"
            for k in curves
            if k.startswith("return_obj") and int(k.removeprefix("return_obj")) < len(names)
        }
        files["learning_curves"] = plot_learning_curves(
            curves,
            steps,
            out / "learning_curves.png",
            labels=labels,
            title=title,
        )
    return files
