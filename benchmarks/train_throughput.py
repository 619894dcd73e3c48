"""Frames per second of one CIMORL training iteration at the paper's sizes, split by phase.

Run: ``python benchmarks/train_throughput.py [--iterations 3] [--threads 2] [--default-run]``.
Phases of an iteration (the default config: 8 envs x 250 steps = 2000 frames, 6 epochs of
minibatches of 200): collection (TorchRL ``Collector`` with the policy), GAE + archive update
(``algo.prepare``), loss/backward/optimiser (the epochs), and one evaluation (metrics: rollouts
with fixed weights + critic front + Pareto metrics). Ratios are against the collection time
measured in the same run. ``--default-run`` also times a whole ``cimorl-train`` default run
in-process.
"""

from __future__ import annotations

import argparse
import time

import torch
from hydra import compose, initialize_config_module

from cimorl.apps.config import register_configs
from cimorl.training import Experiment


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--default-run", action="store_true")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. algo=momappo")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    register_configs()
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                "experiment.progress=false",
                f"experiment.total_frames={2000 * (args.iterations + 1)}",
                *args.overrides,
            ],
        )
    experiment = Experiment(cfg, "/tmp/cimorl_bench_train")
    algorithm = experiment.algorithm
    frames = cfg.algo.frames_per_batch
    collector = experiment.collector(frames * (args.iterations + 1))
    it = iter(collector)
    next(it)  # warm-up
    times = {"collect": 0.0, "gae": 0.0, "update": 0.0}
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        with torch.no_grad():
            algorithm.prepare(batch)
        t2 = time.perf_counter()
        algorithm.update(batch)  # runs prepare again first: its measured time is subtracted
        t3 = time.perf_counter()
        times["collect"] += t1 - t0
        times["gae"] += t2 - t1
        times["update"] += (t3 - t2) - (t2 - t1)
    collector.shutdown()
    t0 = time.perf_counter()
    experiment.evaluate()
    evaluation = time.perf_counter() - t0
    n = args.iterations
    per_iter = {k: v / n for k, v in times.items()}
    total = sum(per_iter.values())
    print(f"# {cfg.env.name}, {cfg.algo.name}, {frames} frames/iteration, {args.threads} threads")
    print(f"{'phase':<22}{'s/iter':>8}{'frames/s':>11}{'x collect':>11}")
    for name, value in per_iter.items():
        print(f"{name:<22}{value:>8.2f}{frames / value:>11.0f}{value / per_iter['collect']:>11.2f}")
    print(
        f"{'iteration (sum)':<22}{total:>8.2f}{frames / total:>11.0f}{total / per_iter['collect']:>11.2f}"
    )
    print(f"{'evaluation (metrics)':<22}{evaluation:>8.2f}")
    if args.default_run:
        with initialize_config_module("cimorl.conf", version_base="1.3"):
            cfg = compose("config", overrides=["experiment.progress=false"])
        t0 = time.perf_counter()
        Experiment(cfg, "/tmp/cimorl_bench_default").run()
        print(f"default cimorl-train run: {time.perf_counter() - t0:.1f} s wall")


if __name__ == "__main__":
    main()
