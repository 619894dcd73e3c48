"""Speed and convergence of the weight predictor (``OpinionDynamicsWeights``, default settings).

Prints, for ``N`` agents x ``num_envs`` envs and ``K`` objectives:

* the time of one env step of the predictor, forward only (``no_grad``, as in a collector) and
  forward + backward (as in a loss), and their ratio;
* the batched module against a naive reference measured in the same run: the same module called
  once per env in a Python loop (N = 20 by default);
* the env steps the default ``dt``/``substeps`` need to converge on the clustering example
  (``examples/weight_clustering.py``, Fig. 2 setting) over several seeds, with the smallest
  distance between cluster centres.

Run ``python benchmarks/weights_step.py`` (``--quick`` for a short run). Timings are the best of
``--repeats`` runs (wall clock, the least disturbed by other jobs), on the device ``--device`` names.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from cimorl.modules import OpinionDynamicsWeights

ROOT = Path(__file__).resolve().parents[1]


def _inputs(num_envs: int, n: int, k: int, device: torch.device, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    agents = TensorDict(
        {
            "embedding": torch.rand(num_envs, n, k, generator=gen),
            "adjacency": torch.rand(num_envs, n, n, generator=gen) < 0.5,
            "x1": 0.1 * torch.randn(num_envs, n, k, generator=gen),
            "x2": 2 * torch.rand(num_envs, n, k, generator=gen) - 1,
        },
        batch_size=[num_envs, n],
    )
    return TensorDict({"agents": agents}, batch_size=[num_envs]).to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _best_time(fn, repeats: int, device: torch.device, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return min(times)  # the least disturbed run: robust to other jobs on a shared machine


def time_step(module: OpinionDynamicsWeights, td: TensorDict, repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` seconds of one env step: (forward under no_grad, forward + backward)."""
    device = td.device

    def forward() -> None:
        with torch.no_grad():
            module(td.clone(False))

    def forward_backward() -> None:
        module.zero_grad(set_to_none=True)
        out = module(td.clone(False))
        out["agents", "concentration"].sum().backward()

    return _best_time(forward, repeats, device), _best_time(forward_backward, repeats, device)


def time_per_env_loop(module: OpinionDynamicsWeights, td: TensorDict, repeats: int) -> float:
    """Best-of-``repeats`` seconds of the naive reference: one module call per env, in a loop."""
    device = td.device
    envs = [td[i] for i in range(td.batch_size[0])]

    def loop() -> None:
        with torch.no_grad():
            for env_td in envs:
                module(env_td.clone(False))

    return _best_time(loop, repeats, device, warmup=1)


def convergence(seeds: int, steps: int) -> list[dict]:
    """The clustering example (defaults of the module) for several seeds."""
    spec = importlib.util.spec_from_file_location(
        "weight_clustering", ROOT / "examples" / "weight_clustering.py"
    )
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    return [dict(example.run(steps=steps, seed=seed), seed=seed) for seed in range(seeds)]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[5, 20, 100])
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--objectives", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument(
        "--loop-agents", type=int, default=20, help="N of the per-env loop reference"
    )
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=250, help="env steps of the clustering run")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="few repeats, small loop reference")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    repeats = 3 if args.quick else args.repeats
    k = args.objectives

    module = OpinionDynamicsWeights(k).to(device)
    evals = module.substeps * (4 if module.integrator == "rk4" else 1)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"device={device} threads={torch.get_num_threads()} load1={load:.2f} "
        f"K={k} integrator={module.integrator} dt={module.dt} substeps={module.substeps} "
        f"({evals} vector-field evaluations per env step)"
    )
    print(
        f"{'N':>5} {'envs':>6} {'fwd ms':>9} {'fwd+bwd ms':>11} {'ratio':>6} {'agent-steps/s':>14}"
    )
    for n in args.agents:
        td = _inputs(args.envs, n, k, device)
        fwd, fwd_bwd = time_step(module, td, repeats)
        rate = args.envs * n / fwd
        print(
            f"{n:>5} {args.envs:>6} {fwd * 1e3:>9.2f} {fwd_bwd * 1e3:>11.2f} "
            f"{fwd_bwd / fwd:>6.2f} {rate:>14.3g}"
        )

    n = args.loop_agents
    envs = 64 if args.quick else args.envs
    td = _inputs(envs, n, k, device)
    batched, _ = time_step(module, td, repeats)
    looped = time_per_env_loop(module, td, 1 if args.quick else 3)
    print(
        f"naive reference, N={n}, {envs} envs: per-env loop {looped * 1e3:.1f} ms, "
        f"batched {batched * 1e3:.2f} ms, speed-up x{looped / batched:.0f}"
    )

    steps = 60 if args.quick else args.steps
    results = convergence(2 if args.quick else args.seeds, steps)
    print(
        f"clustering example (20 agents, 3 objectives, 3 coalitions, {steps} env steps), "
        "env steps until every cluster's spread stays < 1e-3:"
    )
    for r in results:
        after = r["separation_after_convergence"]
        print(
            f"  seed {r['seed']}: clusters found {r['n_clusters']}, steps {r['convergence_steps']}, "
            "min centre distance after convergence "
            + ("n/a" if after is None else f"{after:.3f}")
            + f", max |x2| {r['max_abs_x2']:.3f}"
        )
    worst = max(
        max((s if s is not None else math.inf) for s in r["convergence_steps"]) for r in results
    )
    print(f"worst case over seeds: {worst} env steps")


if __name__ == "__main__":
    main()
