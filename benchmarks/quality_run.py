"""The quality run: does CIMORL learn every objective, and a front? Checks issue 9's criteria.

Run: ``python benchmarks/quality_run.py [--frames 300000] [--out DIR] [--threads 1] [overrides]``
(``overrides`` are ``cimorl-train``'s, e.g. ``+preset=throughput`` or ``algo=momappo``); or read a
finished run: ``python benchmarks/quality_run.py --read outputs/.../``.

With ``--sample`` the final checkpoint is also evaluated with sampled actions (the figures only:
the criteria are read from the run's own, mean-action evaluations).

It trains ``cimorl-train`` in-process (compose API) on the resource scenario and then reads the
run's ``metrics.json`` and ``metrics.csv`` to report, each as held or not:

1. **deliveries**: at the evaluation weight that favours each delivery objective, that
   objective's normalised return ends above the initial policy's;
2. **collision**: the normalised collision return (mean over the evaluation weights) improves;
3. **j_max balance**: after the first tenth of the run no objective is the worst weighted one for
   more than 60 % of the samples (``j_max_hist_*`` averaged over those iterations);
4. **critic front**: the paper's critic front after k-means has at least 5 points;
5. **spread**: the final rollouts at the evaluation weights spread, normalised per-objective
   range across weights >= 0.2, on at least half of the objectives.

The figures and the per-objective curves (``objectives.png`` in the run directory) go to
``docs/benchmarks.md``, "Learning quality".
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

#: the resource scenario's objectives: deliveries of each type, then collision and connectivity
COLLISION = -2


def criteria(run: Path, *, deliveries: int | None = None) -> dict[str, Any]:
    """Issue 9's learning criteria from a finished run's ``metrics.json`` and ``metrics.csv``."""
    metrics = json.loads((run / "metrics.json").read_text())
    evaluations = metrics["evaluations"]
    first, last = evaluations[0], evaluations[-1]
    start = np.asarray(first["normalised_returns"], dtype=np.float64)  # [W, K]
    end = np.asarray(last["normalised_returns"], dtype=np.float64)
    weights = np.asarray(metrics["summary"]["weights"], dtype=np.float64)  # [W, K]
    k = end.shape[-1]
    deliveries = k - 2 if deliveries is None else deliveries
    favour = weights[:, :deliveries].argmax(0)  # the weight favouring each delivery objective
    delivery_gain = [float(end[favour[i], i] - start[favour[i], i]) for i in range(deliveries)]

    with (run / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    tenth = max(1, len(rows) // 10)
    share = None  # MOMAPPO and other methods without a worst objective log no j_max_hist
    if rows and "j_max_hist_0" in rows[0]:
        hist = np.array([[float(r[f"j_max_hist_{i}"]) for i in range(k)] for r in rows[tenth:]])
        share = hist.mean(0) if len(hist) else np.zeros(k)
    spread = end.max(0) - end.min(0)
    critic_points = _distinct(last["critic_front"], metrics["summary"]["bounds"])
    checks = {
        "deliveries improve at their favouring weight": all(g > 0 for g in delivery_gain),
        "collision improves": bool(end[:, COLLISION].mean() > start[:, COLLISION].mean()),
        "no objective holds j_max > 60% after the first tenth": (
            None if share is None else bool(share.max() <= 0.6)
        ),
        "critic front has >= 5 points after k-means": critic_points >= 5,
        "spread >= 0.2 on at least half of the objectives": int((spread >= 0.2).sum()) >= k / 2,
    }
    return {
        "run": str(run),
        "frames": last["frames"],
        "checks": checks,
        "held": sum(bool(v) for v in checks.values()),
        "delivery_gain_at_favouring_weight": delivery_gain,
        "normalised_mean_initial": start.mean(0).tolist(),
        "normalised_mean_final": end.mean(0).tolist(),
        "collision_initial_final": [
            float(start[:, COLLISION].mean()),
            float(end[:, COLLISION].mean()),
        ],
        "j_max_share_after_first_tenth": None if share is None else share.tolist(),
        "critic_front_points": critic_points,
        "spread_final": spread.tolist(),
        "expected_utility": [
            first["metrics"]["expected_utility"],
            last["metrics"]["expected_utility"],
        ],
        "hypervolume": [first["metrics"]["hypervolume"], last["metrics"]["hypervolume"]],
    }


def _distinct(front: list[list[float]], bounds: dict[str, Any]) -> int:
    """Points of the critic front at least ``FRONT_RESOLUTION`` of random-to-best apart.

    The run's evaluator applies the same resolution; this recount also reads runs written
    before it did (k-means then split 1e-6 of critic noise into 20 "points").
    """
    from cimorl.training.evaluator import FRONT_RESOLUTION

    span = np.asarray(bounds["high_discounted"]) - np.asarray(bounds["low_discounted"])
    cells = np.floor(np.asarray(front, dtype=np.float64) / (FRONT_RESOLUTION * span))
    return int(np.unique(cells, axis=0).shape[0])


def train_run(frames: int, out: Path, eval_every: int, overrides: list[str]) -> None:
    """``cimorl-train`` in this process, writing into ``out``."""
    from hydra import compose, initialize_config_module

    from cimorl.apps.config import register_configs
    from cimorl.training import train

    register_configs()
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                f"experiment.total_frames={frames}",
                f"experiment.eval_every={eval_every}",
                "experiment.progress=false",
                *overrides,
            ],
        )
    train(cfg, out)


def sampled(run: Path) -> dict[str, Any]:
    """The final checkpoint evaluated with sampled actions (``cimorl-eval actions=sample``)."""
    from cimorl.training import evaluate_checkpoint

    r = evaluate_checkpoint(run / "checkpoint.pt", run / "eval_sample", eval_actions="sample")
    n = np.asarray(r["normalised_returns"], dtype=np.float64)
    return {
        "normalised_mean": n.mean(0).tolist(),
        "spread": (n.max(0) - n.min(0)).tolist(),
        "expected_utility": r["rollouts"]["expected_utility"],
        "hypervolume": r["rollouts"]["hypervolume"],
    }


def report(result: dict[str, Any]) -> str:
    """The criteria as a short table, then the figures behind them."""
    lines = [f"quality of {result['run']} after {result['frames']} frames:"]
    applicable = [held for held in result["checks"].values() if held is not None]
    for name, held in result["checks"].items():
        mark = "-" if held is None else "x" if held else " "
        lines.append(f"  [{mark}] {name}" + (" (not applicable)" if held is None else ""))
    lines.append(f"  held: {result['held']} of {len(applicable)}")

    def fmt(values: list[float]) -> str:
        return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"

    for key in (
        "delivery_gain_at_favouring_weight",
        "normalised_mean_initial",
        "normalised_mean_final",
        "j_max_share_after_first_tenth",
        "spread_final",
        "expected_utility",
        "hypervolume",
    ):
        value = result[key]
        lines.append(f"  {key}: {'n/a' if value is None else fmt(value)}")
    lines.append(f"  critic_front_points: {result['critic_front_points']}")
    if "sampled" in result:
        lines.append("  final checkpoint with sampled actions (seeded):")
        for key, value in result["sampled"].items():
            lines.append(f"    {key}: {fmt(value) if isinstance(value, list) else f'{value:.3g}'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300_000)
    parser.add_argument("--eval-every", type=int, default=10, help="iterations between evaluations")
    parser.add_argument("--out", type=Path, default=Path("outputs/quality"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--read", type=Path, help="only read this finished run directory")
    parser.add_argument(
        "--sample", action="store_true", help="also evaluate the final policy with sampled actions"
    )
    parser.add_argument("overrides", nargs="*", help="more cimorl-train overrides")
    args = parser.parse_args(argv)
    run = args.read
    if run is None:
        import torch

        torch.set_num_threads(args.threads)
        train_run(args.frames, args.out, args.eval_every, args.overrides)
        run = args.out
    result = criteria(run)
    if args.sample:
        result["sampled"] = sampled(run)
    (run / "quality.json").write_text(json.dumps(result, indent=2))
    print(report(result))
    return result


if __name__ == "__main__":
    main()
