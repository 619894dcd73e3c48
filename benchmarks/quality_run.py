"""The quality run: does CIMORL learn every objective, and a front? Checks issue 9's criteria.

Run: ``python benchmarks/quality_run.py [--frames 300000] [--out DIR] [--threads 1] [overrides]``
(``overrides`` are ``cimorl-train``'s, e.g. ``+preset=throughput`` or ``algo=momappo``); or read a
finished run: ``python benchmarks/quality_run.py --read outputs/.../``.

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
    hist = np.array([[float(r[f"j_max_hist_{i}"]) for i in range(k)] for r in rows[tenth:]])
    share = hist.mean(0) if len(hist) else np.zeros(k)
    spread = end.max(0) - end.min(0)
    checks = {
        "deliveries improve at their favouring weight": all(g > 0 for g in delivery_gain),
        "collision improves": bool(end[:, COLLISION].mean() > start[:, COLLISION].mean()),
        "no objective holds j_max > 60% after the first tenth": bool(share.max() <= 0.6),
        "critic front has >= 5 points after k-means": last["critic_metrics"]["cardinality"] >= 5,
        "spread >= 0.2 on at least half of the objectives": int((spread >= 0.2).sum()) >= k / 2,
    }
    return {
        "run": str(run),
        "frames": last["frames"],
        "checks": checks,
        "held": sum(checks.values()),
        "delivery_gain_at_favouring_weight": delivery_gain,
        "normalised_mean_initial": start.mean(0).tolist(),
        "normalised_mean_final": end.mean(0).tolist(),
        "collision_initial_final": [
            float(start[:, COLLISION].mean()),
            float(end[:, COLLISION].mean()),
        ],
        "j_max_share_after_first_tenth": share.tolist(),
        "critic_front_points": last["critic_metrics"]["cardinality"],
        "spread_final": spread.tolist(),
        "expected_utility": [
            first["metrics"]["expected_utility"],
            last["metrics"]["expected_utility"],
        ],
        "hypervolume": [first["metrics"]["hypervolume"], last["metrics"]["hypervolume"]],
    }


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


def report(result: dict[str, Any]) -> str:
    """The criteria as a short table, then the figures behind them."""
    lines = [f"quality of {result['run']} after {result['frames']} frames:"]
    for name, held in result["checks"].items():
        lines.append(f"  [{'x' if held else ' '}] {name}")
    lines.append(f"  held: {result['held']} of {len(result['checks'])}")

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
        lines.append(f"  {key}: {fmt(result[key])}")
    lines.append(f"  critic_front_points: {result['critic_front_points']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300_000)
    parser.add_argument("--eval-every", type=int, default=10, help="iterations between evaluations")
    parser.add_argument("--out", type=Path, default=Path("outputs/quality"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--read", type=Path, help="only read this finished run directory")
    parser.add_argument("overrides", nargs="*", help="more cimorl-train overrides")
    args = parser.parse_args(argv)
    run = args.read
    if run is None:
        import torch

        torch.set_num_threads(args.threads)
        train_run(args.frames, args.out, args.eval_every, args.overrides)
        run = args.out
    result = criteria(run)
    (run / "quality.json").write_text(json.dumps(result, indent=2))
    print(report(result))
    return result


if __name__ == "__main__":
    main()
