"""Encoder throughput: the lean encoders against the paper's DeepSets encoders, in one process.

Run: ``python benchmarks/encoder_throughput.py [--samples 200 2000] [--threads 1]``.

For each scenario (``resource``: 5 agents, 4 consumers, 3 resource types; ``attack_defend``: the
default teams) and each ``model.encoder`` (``deepsets``, ``lean``), on observations of a few
random env steps, it measures:

* the forward + backward time of one encoder per sample (one sample: one env frame, every agent
  of one group), best of ``--repeats``, for each batch size in ``--samples`` (200 frames: one
  minibatch of the ``paper`` preset);
* the forward time of one no-grad call on one env (what acting costs per encoder call);
* the FLOPs per sample (``torch.utils.flop_counter``: matrix products only) and the parameters;

and prints the ratio lean / deepsets of each. One CIMORL update runs two encoders (actor and
critic), so these ratios bound what the choice changes in ``benchmarks/train_throughput.py``
(``model.encoder=lean`` as an override).
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

from cimorl.envs import AttackDefendEnv, ResourceAssignmentEnv
from cimorl.modules import ENCODER_KINDS, encoder_class

SCENARIOS = {
    "resource": (ResourceAssignmentEnv, "agents"),
    "attack_defend": (AttackDefendEnv, "team_0"),
}


def _best(fn: Callable[[], object], repeats: int) -> float:
    """Least wall time of ``fn`` over ``repeats`` calls after one warm-up (robust to other jobs)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _observations(scenario: str, num_envs: int):
    """An env of the scenario and its observations after 2 random steps (some sets masked)."""
    cls, group = SCENARIOS[scenario]
    env = cls(num_envs=num_envs, seed=0)
    td = env.reset()
    for _ in range(2):
        td = env.rand_step(td)["next"]
    return env, group, td


def measure(scenario: str, kind: str, samples: list[int], repeats: int) -> dict[str, float]:
    """Times (s per sample), FLOPs per sample and parameters of one encoder of ``kind``."""
    torch.manual_seed(0)
    row: dict[str, float] = {}
    for num_envs in samples:
        env, group, td = _observations(scenario, num_envs)
        encoder = encoder_class(env, kind).for_env(env, group)
        module = encoder.as_module(group)
        obs = td.select(*module.in_keys)

        def forward_backward(module=module, obs=obs, group=group) -> None:
            module.zero_grad(set_to_none=True)
            out = module(obs.clone(False))
            (out[group, "features"].sum() + out[group, "embedding"].sum()).backward()

        row[f"fwd_bwd_{num_envs}"] = _best(forward_backward, repeats) / num_envs
    with FlopCounterMode(display=False) as counter:
        forward_backward()
    row["flops_fwd_bwd"] = counter.get_total_flops() / samples[-1]
    row["params"] = sum(p.numel() for p in encoder.parameters())
    env, group, td = _observations(scenario, 1)
    one = td.select(*module.in_keys)

    def act() -> None:
        with torch.no_grad():
            module(one.clone(False))

    row["act_1"] = _best(act, 5 * repeats)
    return row


def main(argv: list[str] | None = None) -> dict[str, dict[str, dict[str, float]]]:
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
        rows = {kind: measure(scenario, kind, args.samples, args.repeats) for kind in ENCODER_KINDS}
        results[scenario] = rows
        print(f"\n## {scenario}")
        print(f"{'':28s}" + "".join(f"{k:>12s}" for k in (*ENCODER_KINDS, "lean/deep")))
        for name in rows["deepsets"]:
            deep, lean = rows["deepsets"][name], rows["lean"][name]
            scale, unit = (1e6, "us") if name.startswith(("fwd", "act")) else (1.0, "")
            label = f"{name} {unit}".strip()
            print(f"{label:28s}{deep * scale:12.1f}{lean * scale:12.1f}{lean / deep:12.3f}")
    return results


if __name__ == "__main__":
    main()
