"""Does the expert help? CIMORL against CIMORL-MPPI and CIMORL-TS on the same seeds and frames.

Trains each ``--algos`` x ``--seeds`` run with ``cimorl-train`` in-process (compose API) on the
resource scenario at the experts' CPU budget, all on the same collected frames, evaluation
weights (``experiment.weights_seed``) and evaluation starts, and prints per algorithm, as mean
± std over the seeds: the final expected utility and hypervolume (normalised units), each
objective's final normalised return (mean over the evaluation weights) and the wall time.

Run ``python benchmarks/expert_comparison.py --out outputs/experts [--seeds 0 1 2] [--frames
40000] [--algos cimorl cimorl_mppi cimorl_ts] [overrides]``; runs already finished under
``--out`` are read, not retrained (so several processes can share the work: give each its own
``--algos`` and read them all with ``--read``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np


def run_dir(out: Path, algo: str, seed: int) -> Path:
    return out / f"{algo}_seed{seed}"


def train_one(out: Path, algo: str, seed: int, frames: int, overrides: list[str]) -> None:
    """One run of ``cimorl-train`` in this process (skipped if its metrics exist)."""
    from hydra import compose, initialize_config_module

    from cimorl.apps.config import register_configs
    from cimorl.training import train

    where = run_dir(out, algo, seed)
    if (where / "metrics.json").exists():
        return
    register_configs()
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                f"algo={algo}",
                f"seed={seed}",
                f"experiment.total_frames={frames}",
                "experiment.progress=false",
                "experiment.overwrite=true",
                *overrides,
            ],
        )
    start = time.perf_counter()
    train(cfg, where)
    (where / "wall_s.txt").write_text(f"{time.perf_counter() - start:.1f}\n")


def summarise(out: Path, algos: list[str], seeds: list[int]) -> dict[str, Any]:
    """Per algorithm: mean and std over seeds of the final EU, HV, per-objective returns, time."""
    table: dict[str, Any] = {}
    for algo in algos:
        rows = []
        for seed in seeds:
            where = run_dir(out, algo, seed)
            if not (where / "metrics.json").exists():
                continue
            m = json.loads((where / "metrics.json").read_text())
            last = m["evaluations"][-1]
            wall = where / "wall_s.txt"
            rows.append(
                {
                    "eu": last["metrics"]["expected_utility"],
                    "hv": last["metrics"]["hypervolume"],
                    "objectives": np.asarray(last["normalised_returns"]).mean(0),
                    "wall_s": float(wall.read_text()) if wall.exists() else float("nan"),
                    "names": m["summary"]["objectives"],
                }
            )
        if not rows:
            continue
        stack = {
            k: np.stack([np.asarray(r[k], dtype=np.float64) for r in rows])
            for k in ("eu", "hv", "objectives", "wall_s")
        }
        table[algo] = {
            "runs": len(rows),
            "names": rows[0]["names"],
            **{f"{k}_mean": v.mean(0).tolist() for k, v in stack.items()},
            **{f"{k}_std": v.std(0).tolist() for k, v in stack.items()},
        }
    return table


def _pm(row: dict[str, Any], key: str, i: int | None = None) -> str:
    mean, std = row[f"{key}_mean"], row[f"{key}_std"]
    if i is not None:
        mean, std = mean[i], std[i]
    return f"{mean:.3g} ± {std:.2g}"


def report(table: dict[str, Any]) -> str:
    """The summary as a Markdown table."""
    if not table:
        return "no finished runs"
    names = next(iter(table.values()))["names"]
    head = ["algo", "runs", "EU", "HV", *names, "wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for algo, r in table.items():
        cells = [algo, str(r["runs"]), _pm(r, "eu"), _pm(r, "hv")]
        cells += [_pm(r, "objectives", i) for i in range(len(names))]
        cells.append(_pm(r, "wall_s"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/experts"))
    parser.add_argument("--algos", nargs="+", default=["cimorl", "cimorl_mppi", "cimorl_ts"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=40_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--read", action="store_true", help="only summarise finished runs")
    parser.add_argument("overrides", nargs="*", help="more cimorl-train overrides")
    args = parser.parse_args(argv)
    if not args.read:
        import torch

        torch.set_num_threads(args.threads)
        for algo in args.algos:
            for seed in args.seeds:
                train_one(args.out, algo, seed, args.frames, args.overrides)
    table = summarise(args.out, args.algos, args.seeds)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "comparison.json").write_text(json.dumps(table, indent=2))
    print(report(table))
    return table


if __name__ == "__main__":
    main()
