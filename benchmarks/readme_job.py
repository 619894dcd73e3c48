"""The README's main job, wall clock: a reference setting against the setting under test.

Run: ``python benchmarks/readme_job.py [--pairs 2] [--reference O ...] [--candidate O ...]
[overrides ...]`` (default: the README's ``+preset=guided``, seed 0; the reference evaluates
inline, ``experiment.eval_background=false``, the candidate in the background, ``=true``).
``--reference experiment.collector=sync --candidate experiment.collector=async`` compares the
in-process collector with the pipelined one.

One process trains the same config ``2 × pairs`` times, alternating the reference and the
candidate, the order swapped every pair so that neither gains from running second. It prints
each run's wall time, where its time went (update, evaluations, the final figures), the ratio
of the medians, and whether the two kinds of run gave the same ``metrics.json`` (background
evaluations must: they are the serial ones exactly; the async collector need not: it collects
with the weights one update behind).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch
from hydra import compose, initialize_config_module

import cimorl.training.evaluator as evaluator_module
import cimorl.training.experiment as experiment_module
from cimorl.algorithms import get_algorithm
from cimorl.apps.config import register_configs

#: what the reference's breakdown times (module, attribute, label)
PARTS = (
    (evaluator_module.Evaluator, "evaluate", "evaluations"),
    (experiment_module.Experiment, "_bounds", "bounds"),
    (experiment_module, "plot_run", "final figures"),
)


class Timers:
    """Wall time spent inside a few functions (wrapped in place, unwrapped on exit)."""

    def __init__(self, parts) -> None:
        self.parts, self.seconds, self._saved = list(parts), defaultdict(float), []

    def __enter__(self) -> Timers:
        for owner, name, label in self.parts:
            original = getattr(owner, name)
            self._saved.append((owner, name, original))

            def timed(*args, _f=original, _label=label, **kwargs):
                start = time.perf_counter()
                try:
                    return _f(*args, **kwargs)
                finally:
                    self.seconds[_label] += time.perf_counter() - start

            setattr(owner, name, timed)
        return self

    def __exit__(self, *exc) -> None:
        for owner, name, original in reversed(self._saved):
            setattr(owner, name, original)


def run_once(overrides: list[str], out: Path) -> tuple[float, dict, dict]:
    """One training run: its wall time, its summary and evaluations, where its time went."""
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose("config", overrides=[*overrides, "experiment.progress=false"])
    update_owner = get_algorithm(cfg.algo.algorithm).cls
    parts = [*PARTS, (update_owner, "update", "updates")]
    start = time.perf_counter()
    with Timers(parts) as timers:
        summary = experiment_module.Experiment(cfg, out).run()
    wall = time.perf_counter() - start
    metrics = json.loads((out / "metrics.json").read_text())
    result = {k: metrics[k] for k in ("summary", "evaluations", "final_evaluations")}
    return wall, result, {**timers.seconds, "summary": summary}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=2, help="reference / candidate pairs")
    parser.add_argument(
        "--reference", nargs="+", default=["experiment.eval_background=false"], metavar="O"
    )
    parser.add_argument(
        "--candidate", nargs="+", default=["experiment.eval_background=true"], metavar="O"
    )
    parser.add_argument("--out", default=None, help="where the runs write (default: a temp dir)")
    parser.add_argument("overrides", nargs="*", default=["+preset=guided"])
    args = parser.parse_args(argv)
    register_configs()
    root = Path(args.out or tempfile.mkdtemp(prefix="readme-job-"))
    print(f"# {platform.node()} torch {torch.__version__}, overrides {args.overrides}")
    settings = {"reference": args.reference, "candidate": args.candidate}
    walls: dict[str, list[float]] = {k: [] for k in settings}
    results: dict[str, dict] = {}
    for pair in range(args.pairs):
        order = ("reference", "candidate") if pair % 2 == 0 else ("candidate", "reference")
        for kind in order:
            name = f"{kind}_{pair}"
            wall, result, parts = run_once([*args.overrides, *settings[kind]], root / name)
            walls[kind].append(wall)
            results.setdefault(kind, result)
            same = result == results[kind]
            final = parts.pop("summary")["final"]["expected_utility_conditioned"]
            spent = ", ".join(f"{k} {v:.1f} s" for k, v in sorted(parts.items()))
            print(
                f"{name:12s} wall {wall:7.1f} s  ({spent}); conditioned EU {final:.4f}"
                + ("" if same else "  (differs from this kind's first run)")
            )
    reference, candidate = (statistics.median(walls[k]) for k in settings)
    print(
        f"median wall: reference {reference:.1f} s ({' '.join(args.reference)}), candidate "
        f"{candidate:.1f} s ({' '.join(args.candidate)}), ratio {candidate / reference:.3f}; "
        f"same metrics.json: {results['reference'] == results['candidate']}"
    )


if __name__ == "__main__":
    main()
