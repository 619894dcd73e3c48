"""Latency of the experts (``MOMPPI``, ``MONTS``) on the resource scenario, 5 agents.

Prints, with the default CIMORL networks ([32, 32] tanh, F = 32, the resource encoder):

* one centralised team call at the paper's deployment budgets (MPPI 1000 samples x 10 steps,
  MONTS 50 simulations x 10 levels) for one env, against the paper's 50 ms real-time budget;
* the training cost per collected frame at the CPU preset of ``algo=cimorl_mppi|cimorl_ts``
  (16 x 5, on a batch of ``--frames`` frames, as ``prepare`` calls it) and, for MPPI, at the
  paper's training budget (2000 x 25, one frame);
* the reference measured in the same run: the same MPPI expert called once per sample in a
  Python loop (``T`` calls of one sample each, the naive form), at ``--loop-samples`` samples;
  for MONTS, one env's tree searched alone against the same tree batched over ``--frames``
  envs (time per env);
* the decentralised experts (:class:`~cimorl.experts.DecentralisedPlanner`) at the deployment
  budgets, for each ``--encoders`` kind (``model.encoder``: ``lean``, ``deepsets``): per agent
  (one vehicle plans its own partial world: the wrapped planner on one world) and per team (all
  N worlds in one batched call, as a simulation or a ground station runs it).

Run ``python benchmarks/experts_latency.py [--threads 1] [--quick]``; timings are the best of
``--repeats`` calls.
"""

from __future__ import annotations

import argparse
import time

import torch

from cimorl.envs import ResourceAssignmentEnv
from cimorl.experts import MOMPPI, MONTS, DecentralisedPlanner, ExpertPolicy
from cimorl.modules import make_resource_modules
from cimorl.objectives import ParetoArchive

BUDGET_MS = 50.0


def best_time(fn, repeats: int) -> float:
    """Best wall time of ``repeats`` calls (after one warm-up), in seconds."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def make_expert(env, modules, archive, samples: int, horizon: int) -> MOMPPI:
    return MOMPPI(
        env.scenario,
        {"agents": ExpertPolicy.from_modules(modules)},
        archive,
        samples=samples,
        horizon=horizon,
        max_states=max(samples, 1 << 16),
    )


def make_tree(env, modules, archive, simulations: int, horizon: int) -> MONTS:
    return MONTS(
        env.scenario,
        {"agents": ExpertPolicy.from_modules(modules)},
        archive,
        simulations=simulations,
        horizon=horizon,
        max_states=1 << 20,
    )


def decentralised(env, archive, kind: str, mppi: list[int], tree: list[int], repeats: int):
    """Per-agent and per-team ms of the decentralised MOMPPI and MONTS with encoder ``kind``."""
    torch.manual_seed(0)
    modules = make_resource_modules(env, encoder_kind=kind)
    sc = env.scenario
    n, k = sc.group_size, sc.num_objectives
    local = sc.local_state(env.reset()["state"])  # {agents: [1, N]}
    w = {"agents": torch.full((1, n, k), 1.0 / k)}
    one_world = sc.state_from_observation(local)[:, :1]  # agent 0's world, [1, 1]
    one_w = {"agents": w["agents"].unsqueeze(1)}  # [1, 1, N, K]
    planners = {
        "mppi": make_expert(env, modules, archive, *mppi),
        "monts": make_tree(env, modules, archive, *tree),
    }
    state = env.reset()["state"]  # [1], the centralised baseline's input
    out = {}
    for name, planner in planners.items():
        expert = DecentralisedPlanner(planner)
        out[f"cen_{name}_{kind}_ms"] = 1e3 * best_time(lambda p=planner: p(state, w), repeats)
        out[f"dec_{name}_{kind}_agent_ms"] = 1e3 * best_time(
            lambda p=planner: p(one_world, one_w), repeats
        )
        out[f"dec_{name}_{kind}_team_ms"] = 1e3 * best_time(lambda e=expert: e(local, w), repeats)
    return out


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--frames", type=int, default=2000, help="frames of a training batch")
    parser.add_argument("--deploy", type=int, nargs=2, default=[1000, 10], metavar=("T", "D"))
    parser.add_argument("--train", type=int, nargs=2, default=[16, 5], metavar=("T", "D"))
    parser.add_argument("--paper", type=int, nargs=2, default=[2000, 25], metavar=("T", "D"))
    parser.add_argument("--tree-deploy", type=int, nargs=2, default=[50, 10], metavar=("T", "D"))
    parser.add_argument("--loop-samples", type=int, default=64)
    parser.add_argument(
        "--encoders", nargs="+", default=["lean", "deepsets"], help="decentralised: model.encoder"
    )
    parser.add_argument("--quick", action="store_true", help="tiny sizes (a smoke run)")
    parser.add_argument(
        "--decentralised-only",
        action="store_true",
        help="only the decentralised calls and their centralised baseline",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.deploy, args.train, args.paper = 4, [8, 2], [4, 2], [8, 2]
        args.tree_deploy = [4, 2]
        args.loop_samples, args.repeats = 4, 1
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    env = ResourceAssignmentEnv(num_envs=1, seed=0)
    modules = make_resource_modules(env)
    archive = ParetoArchive(env.scenario.num_objectives)
    archive.insert(torch.randn(64, env.scenario.num_objectives))
    n, k = env.scenario.group_size, env.scenario.num_objectives
    one = env.reset()["state"]  # [1]
    w1 = {"agents": torch.full((1, n, k), 1.0 / k)}
    frames = env.scenario.reset((args.frames,), torch.Generator().manual_seed(1))
    wf = {"agents": torch.full((args.frames, n, k), 1.0 / k)}
    out: dict[str, float] = {}

    if not args.decentralised_only:
        t, d = args.deploy
        out["deploy_ms"] = 1e3 * best_time(
            lambda: make_expert(env, modules, archive, t, d)(one, w1), args.repeats
        )
        t, d = args.train
        out["train_preset_ms_per_frame"] = (
            1e3
            * best_time(lambda: make_expert(env, modules, archive, t, d)(frames, wf), args.repeats)
            / args.frames
        )
        t, d = args.paper
        out["paper_budget_ms_per_frame"] = 1e3 * best_time(
            lambda: make_expert(env, modules, archive, t, d)(one, w1), max(1, args.repeats - 1)
        )
        # the reference: one sample per call, in a Python loop (same D as the deployment budget)
        t, d = loop_t, loop_d = args.loop_samples, args.deploy[1]
        single = make_expert(env, modules, archive, 1, d)
        loop = best_time(lambda: [single(one, w1) for _ in range(t)], args.repeats)
        batched = best_time(lambda: make_expert(env, modules, archive, t, d)(one, w1), args.repeats)
        out["loop_over_batched"] = loop / batched
        t, d = args.tree_deploy
        out["tree_deploy_ms"] = 1e3 * best_time(
            lambda: make_tree(env, modules, archive, t, d)(one, w1), args.repeats
        )
        t, d = args.train
        tree_batch = 1e3 * best_time(
            lambda: make_tree(env, modules, archive, t, d)(frames, wf), args.repeats
        )
        out["tree_train_ms_per_frame"] = tree_batch / args.frames
        out["tree_single_over_batched"] = (
            1e3 * best_time(lambda: make_tree(env, modules, archive, t, d)(one, w1), args.repeats)
        ) / out["tree_train_ms_per_frame"]

    for kind in args.encoders:
        out.update(decentralised(env, archive, kind, args.deploy, args.tree_deploy, args.repeats))

    print(f"resource, {n} agents, {args.threads} thread(s):")
    if not args.decentralised_only:
        print("MOMPPI:")
        print(
            f"  deployment, centralised team call {args.deploy[0]} x {args.deploy[1]}: "
            f"{out['deploy_ms']:.1f} ms ({out['deploy_ms'] / BUDGET_MS:.2f}x the {BUDGET_MS:.0f} ms budget)"
        )
        print(
            f"  training preset {args.train[0]} x {args.train[1]} on {args.frames} frames: "
            f"{out['train_preset_ms_per_frame']:.3f} ms per frame "
            f"({out['train_preset_ms_per_frame'] * args.frames / 1e3:.2f} s per batch)"
        )
        print(
            f"  paper training budget {args.paper[0]} x {args.paper[1]}: "
            f"{out['paper_budget_ms_per_frame']:.0f} ms per frame"
        )
        print(
            f"  reference, a Python loop over {loop_t} samples x {loop_d} steps: "
            f"{out['loop_over_batched']:.1f}x the batched call"
        )
        print(
            f"MONTS: deployment {args.tree_deploy[0]} x {args.tree_deploy[1]}: "
            f"{out['tree_deploy_ms']:.1f} ms ({out['tree_deploy_ms'] / BUDGET_MS:.2f}x the budget); "
            f"training preset {args.train[0]} x {args.train[1]}: "
            f"{out['tree_train_ms_per_frame']:.3f} ms per frame; one env alone: "
            f"{out['tree_single_over_batched']:.0f}x the batched time per env"
        )
    budgets = {"mppi": args.deploy, "monts": args.tree_deploy}
    for kind in args.encoders:
        for name, (t, d) in budgets.items():
            agent, team = out[f"dec_{name}_{kind}_agent_ms"], out[f"dec_{name}_{kind}_team_ms"]
            central = out[f"cen_{name}_{kind}_ms"]
            print(
                f"decentralised {name} {t} x {d}, model.encoder={kind}: per agent {agent:.1f} ms "
                f"({agent / BUDGET_MS:.2f}x the budget), per team of {n} in one call "
                f"{team:.1f} ms ({team / n:.1f} ms per agent); centralised team call "
                f"{central:.1f} ms"
            )
    return out


if __name__ == "__main__":
    main()
