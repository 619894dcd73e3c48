"""Agent-steps per second of each scenario: TorchRL face vs PettingZoo face (via MOPettingZooWrapper).

Run: ``python benchmarks/env_throughput.py [--steps 200] [--sizes 1 64 1024 4096] [--threads 2]``.
Prints one row per (scenario, num_envs): the core's pure functions alone, the TorchRL ``EnvBase``
face (``step_and_maybe_reset``, as a collector calls it), and the PettingZoo face wrapped by
``MOPettingZooWrapper`` (one env: PettingZoo is unbatched), then the ratios TorchRL / PettingZoo
and TorchRL / core measured in the same process. Peak resident memory is read from /proc.
``--local-state`` builds the TorchRL face with ``local_state=True`` (every step also writes each
agent's ``(group, "local_state")``) and adds the column ``local/plain``: its step time against the
default face's, the best of 5 alternating rounds in the same process.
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


def step_time(env, steps: int) -> float:
    """Seconds per ``step_and_maybe_reset`` of ``env`` with fixed random actions."""
    td = env.reset()
    actions = env.full_action_spec.rand()
    td.update(actions)
    start = time.perf_counter()
    for _ in range(steps):
        _, td = env.step_and_maybe_reset(td)
        td.update(actions)
    return (time.perf_counter() - start) / steps


def local_state_cost(env_cls, num_envs: int, steps: int) -> float:
    """Step time with ``local_state=True`` over the default's (best of 5 alternating rounds)."""
    envs = [env_cls(num_envs=num_envs, seed=0, local_state=flag) for flag in (False, True)]
    best = [float("inf"), float("inf")]
    for env in envs:
        step_time(env, 10)
    for _ in range(5):
        for i, env in enumerate(envs):
            best[i] = min(best[i], step_time(env, steps))
    return best[1] / best[0]


def torchrl_face(
    env_cls, num_envs: int, steps: int, local_state: bool = False
) -> tuple[float, float]:
    """Agent-steps/s of ``env.step_and_maybe_reset`` with fixed random actions; and core-only."""
    env = env_cls(num_envs=num_envs, seed=0, local_state=local_state)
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
    parser.add_argument("--local-state", action="store_true", help="write (group, 'local_state')")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{args.threads} threads, {args.steps} steps per size"
    )
    header = f"{'scenario':<14}{'num_envs':>9}{'core M/s':>10}{'TorchRL M/s':>13}"
    header += f"{'PZ k/s':>9}{'TorchRL/PZ':>12}{'TorchRL/core':>14}{'peak MB':>9}"
    header += f"{'local/plain':>13}" if args.local_state else ""
    print(header)
    for name in args.scenarios:
        env_cls, pz_cls = SCENARIOS[name]
        pz = pettingzoo_face(pz_cls, max(20, args.steps // 4))
        for n in args.sizes:
            base = _rss_mb()
            steps = args.steps if n <= 1024 else args.steps // 2
            face, core = torchrl_face(env_cls, n, steps, args.local_state)
            peak = _rss_mb("VmHWM") - base
            row = (
                f"{name:<14}{n:>9}{core / 1e6:>10.3f}{face / 1e6:>13.3f}{pz / 1e3:>9.2f}"
                f"{face / pz:>12.1f}{face / core:>14.2f}{peak:>9.0f}"
            )
            if args.local_state:
                row += f"{local_state_cost(env_cls, n, max(20, steps // 2)):>13.2f}"
            print(row)


if __name__ == "__main__":
    main()
