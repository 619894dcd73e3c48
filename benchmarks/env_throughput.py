"""Agent-steps per second of each scenario: TorchRL face vs PettingZoo face (via MOPettingZooWrapper).

Run: ``python benchmarks/env_throughput.py [--steps 200] [--sizes 1 64 1024 4096] [--threads 2]``.
Prints one row per (scenario, num_envs): the core's pure functions alone, the TorchRL ``EnvBase``
face (``step_and_maybe_reset``, as a collector calls it), and the PettingZoo face wrapped by
``MOPettingZooWrapper`` (one env: PettingZoo is unbatched), then the ratios TorchRL / PettingZoo
and TorchRL / core measured in the same process. Peak resident memory is read from /proc.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from cimorl.envs import MOPettingZooWrapper
from cimorl.envs.attack_defend import AttackDefendEnv, AttackDefendParallelEnv
from cimorl.envs.resource import ResourceAssignmentEnv, ResourceAssignmentParallelEnv

SCENARIOS = {
    "resource": (ResourceAssignmentEnv, ResourceAssignmentParallelEnv),
    "attack_defend": (AttackDefendEnv, AttackDefendParallelEnv),
}


def _rss_mb(field: str = "VmRSS") -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1]) / 1024
    return float("nan")


def _agents(env) -> int:
    return sum(env.full_action_spec[g, "action"].shape[-2] for g in env.full_action_spec.keys())


def torchrl_face(env_cls, num_envs: int, steps: int) -> tuple[float, float]:
    """Agent-steps/s of ``env.step_and_maybe_reset`` with fixed random actions; and core-only."""
    env = env_cls(num_envs=num_envs, seed=0)
    td = env.reset()
    actions = env.full_action_spec.rand()
    td.update(actions)
    for _ in range(10):
        _, td = env.step_and_maybe_reset(td)
        td.update(actions)
    start = time.perf_counter()
    for _ in range(steps):
        _, td = env.step_and_maybe_reset(td)
        td.update(actions)
    face = steps * num_envs * _agents(env) / (time.perf_counter() - start)
    sc, state = env.scenario, env.state
    act = {g: actions[g, "action"] for g in sc.group_names}
    start = time.perf_counter()
    for _ in range(steps):
        state = sc.transition(state, act)[0]
    core = steps * num_envs * _agents(env) / (time.perf_counter() - start)
    return face, core


def pettingzoo_face(pz_cls, steps: int) -> float:
    env = MOPettingZooWrapper(pz_cls(), seed=0, use_mask=True)
    td = env.reset()
    n = sum(len(v) for v in env.group_map.values())
    for _ in range(5):
        td.update(env.full_action_spec.rand())
        _, td = env.step_and_maybe_reset(td)
    start = time.perf_counter()
    for _ in range(steps):
        td.update(env.full_action_spec.rand())
        _, td = env.step_and_maybe_reset(td)
    return steps * n / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{args.threads} threads, {args.steps} steps per size"
    )
    header = f"{'scenario':<14}{'num_envs':>9}{'core M/s':>10}{'TorchRL M/s':>13}"
    header += f"{'PZ k/s':>9}{'TorchRL/PZ':>12}{'TorchRL/core':>14}{'peak MB':>9}"
    print(header)
    for name in args.scenarios:
        env_cls, pz_cls = SCENARIOS[name]
        pz = pettingzoo_face(pz_cls, max(20, args.steps // 4))
        for n in args.sizes:
            base = _rss_mb()
            face, core = torchrl_face(env_cls, n, args.steps if n <= 1024 else args.steps // 2)
            peak = _rss_mb("VmHWM") - base
            print(
                f"{name:<14}{n:>9}{core / 1e6:>10.3f}{face / 1e6:>13.3f}{pz / 1e3:>9.2f}"
                f"{face / pz:>12.1f}{face / core:>14.2f}{peak:>9.0f}"
            )


if __name__ == "__main__":
    main()
