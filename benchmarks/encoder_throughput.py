"""Encoder throughput: the lean encoders against the paper's DeepSets encoders, in one process.

Run: ``python benchmarks/encoder_throughput.py [--samples 200 2000] [--threads 1]``.

For each scenario (``resource``: 5 agents, 4 consumers, 3 resource types; ``attack_defend``: the
default teams) and each ``model.encoder`` (``deepsets``, ``lean``), on observations of a few
random env steps, it measures:

* the forward + backward time of one encoder per sample (one sample: one env frame, every agent
  of one group), best of ``--repeats`` rounds in which the two encoders alternate, for each
  batch size in ``--samples`` (200 frames: one minibatch of the ``paper`` preset);
* the forward time of one no-grad call on one env (what acting costs per encoder call);
* the FLOPs per sample (``torch.utils.flop_counter``: matrix products only) and the parameters;

and prints the ratio lean / deepsets of each. A third column, ``entrywise``, is the DeepSets
encoder with every set evaluated element by element (``DeepSet.dedupe`` off: the computation
before scalar sets went through their distinct values), and ``deep/entry`` what that saves.
One CIMORL update runs two encoders (actor and critic), so these ratios bound what the choice
changes in ``benchmarks/train_throughput.py`` (``model.encoder=lean`` as an override).

The last lines bound what evaluating actor and critic encoders in one batched call (stacked
parameters) could gain: one DeepSets forward + backward on ``2 B`` frames against two on ``B``
(the same FLOPs; one call has half the per-op overhead, and a stacked call could do no
better than that).
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch.utils.flop_counter import FlopCounterMode

from cimorl.envs import AttackDefendEnv, ResourceAssignmentEnv
from cimorl.modules import ENCODER_KINDS, DeepSet, encoder_class

SCENARIOS = {
    "resource": (ResourceAssignmentEnv, "agents"),
    "attack_defend": (AttackDefendEnv, "team_0"),
}


def _best(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Least wall time of each of ``fns`` over ``repeats`` rounds after one warm-up call each.

    The functions alternate within a round, so a load from other jobs on a shared machine
    slows both sides of a ratio alike.
    """
    times: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: min(t) for name, t in times.items()}


def _observations(scenario: str, num_envs: int):
    """An env of the scenario and its observations after 2 random steps (some sets masked)."""
    cls, group = SCENARIOS[scenario]
    env = cls(num_envs=num_envs, seed=0)
    td = env.reset()
    for _ in range(2):
        td = env.rand_step(td)["next"]
    return env, group, td


#: the encoders measured: each ``model.encoder``, and DeepSets with its sets entry by entry
VARIANTS = (*ENCODER_KINDS, "entrywise")


def _entrywise(module: TensorDictModule) -> TensorDictModule:
    """``module`` with every :class:`DeepSet` evaluated element by element (same parameters)."""
    for m in module.modules():
        if isinstance(m, DeepSet):
            m.dedupe = False
    return module


def _forward_backward(module: TensorDictModule, obs: TensorDict, group: str) -> Callable[[], None]:
    """One forward + backward of ``module`` on ``obs``."""

    def run() -> None:
        module.zero_grad(set_to_none=True)
        out = module(obs.clone(False))
        # squares: a dense gradient, as a loss gives (a plain sum's is one expanded scalar)
        (out[group, "features"].square().sum() + out[group, "embedding"].square().sum()).backward()

    return run


def _act(module: TensorDictModule, obs: TensorDict) -> Callable[[], None]:
    """One no-grad forward of ``module`` on ``obs`` (acting)."""

    def run() -> None:
        with torch.no_grad():
            module(obs.clone(False))

    return run


def measure(scenario: str, samples: list[int], repeats: int) -> dict[str, dict[str, float]]:
    """Per ``model.encoder``: times (s per sample; acting s per call), FLOPs per sample, parameters."""
    rows: dict[str, dict[str, float]] = {kind: {} for kind in VARIANTS}
    for num_envs in [*samples, 1]:
        env, group, td = _observations(scenario, num_envs)
        modules = {}
        for kind in ENCODER_KINDS:
            torch.manual_seed(0)
            modules[kind] = encoder_class(env, kind).for_env(env, group).as_module(group)
        torch.manual_seed(0)
        deep = encoder_class(env, "deepsets").for_env(env, group).as_module(group)
        modules["entrywise"] = _entrywise(deep)
        obs = td.select(*modules["deepsets"].in_keys)
        if num_envs == 1:
            best = _best({k: _act(m, obs) for k, m in modules.items()}, 5 * repeats)
            for kind, seconds in best.items():
                rows[kind]["act_1"] = seconds
            continue
        runs = {k: _forward_backward(m, obs, group) for k, m in modules.items()}
        for kind, seconds in _best(runs, repeats).items():
            rows[kind][f"fwd_bwd_{num_envs}"] = seconds / num_envs
        for kind, run in runs.items():
            with FlopCounterMode(display=False) as counter:
                run()
            rows[kind]["flops_fwd_bwd"] = counter.get_total_flops() / num_envs
            rows[kind]["params"] = sum(p.numel() for p in modules[kind].parameters())
    return rows


def stacking_bound(scenario: str, samples: list[int], repeats: int) -> dict[int, float]:
    """Per batch size B: one DeepSets fwd + bwd on 2 B frames over two on B (alternated)."""
    bound = {}
    for num_envs in samples:
        runs = {}
        for size in (num_envs, 2 * num_envs):
            env, group, td = _observations(scenario, size)
            torch.manual_seed(0)
            module = encoder_class(env, "deepsets").for_env(env, group).as_module(group)
            runs[size] = _forward_backward(module, td.select(*module.in_keys), group)
        best = _best(runs, repeats)
        bound[num_envs] = best[2 * num_envs] / (2 * best[num_envs])
    return bound


def main(argv: list[str] | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """Print and return, per scenario, each encoder's row and ``stack_bound`` (per batch size)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, nargs="+", default=[200, 2000])
    parser.add_argument(
        "--scenarios", nargs="+", choices=sorted(SCENARIOS), default=sorted(SCENARIOS)
    )
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread(s); one encoder, times per sample (one env frame)"
    )
    results: dict[str, dict[str, dict[str, float]]] = {}
    for scenario in args.scenarios:
        rows = measure(scenario, args.samples, args.repeats)
        results[scenario] = rows
        print(f"\n## {scenario}")
        print(f"{'':28s}" + "".join(f"{k:>12s}" for k in (*VARIANTS, "lean/deep", "deep/entry")))
        for name in rows["deepsets"]:
            deep, lean, entry = (rows[k][name] for k in VARIANTS)
            scale, unit = (1e6, "us") if name.startswith(("fwd", "act")) else (1.0, "")
            label = f"{name} {unit}".strip()
            values = "".join(f"{v * scale:12.1f}" for v in (deep, lean, entry))
            print(f"{label:28s}{values}{lean / deep:12.3f}{deep / entry:12.3f}")
        rows["stack_bound"] = {}
        for size, ratio in stacking_bound(scenario, args.samples, args.repeats).items():
            rows["stack_bound"][f"fwd_bwd_{size}"] = ratio
            gain = f"saves at most {1 - ratio:.0%}" if ratio < 1 else "saves nothing"
            print(
                f"one deepsets call on {2 * size} frames / two on {size}: {ratio:.3f} (a "
                f"stacked actor + critic call {gain} of the two)"
            )
    return results


if __name__ == "__main__":
    main()
