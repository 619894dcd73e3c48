"""Env demo (``cimorl-env-demo``): throughput of the batched env and a PNG of one episode.

Agents follow a greedy heuristic (fly to the nearest consumer that still demands what they carry,
otherwise hold), so the picture shows deliveries; the training app replaces this later.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from cimorl.envs.resource import ResourceAssignmentEnv

log = logging.getLogger(__name__)


def greedy_action(state: TensorDictBase, home: torch.Tensor) -> torch.Tensor:
    """Position references [*B, N, dim]: the nearest consumer still owed something carried, or home."""
    pos, ds = state["pos"], state["consumer_pos"]  # [*B, N, d], [*B, K, d]
    match = ((state["supply"].unsqueeze(-2) > 0) & (state["demand"].unsqueeze(-3) > 0)).any(-1)
    dist = (pos.unsqueeze(-2) - ds.unsqueeze(-3)).norm(dim=-1).masked_fill(~match, torch.inf)
    target = ds.gather(-2, dist.argmin(-1, keepdim=True).expand(*pos.shape))  # [*B, N, d]
    return torch.where(match.any(-1, keepdim=True), target, home)


def throughput(num_envs: int, steps: int) -> float:
    """Agent-steps per second of the TorchRL face with random actions."""
    env = ResourceAssignmentEnv(num_envs=num_envs, seed=0)
    td = env.reset()
    act = env.full_action_spec.rand()
    td.update(act)
    for _ in range(5):  # warm-up
        _, td = env.step_and_maybe_reset(td)
        td.update(act)
    start = time.perf_counter()
    for _ in range(steps):
        _, td = env.step_and_maybe_reset(td)
        td.update(act)
    return steps * num_envs * env.scenario.group_size / (time.perf_counter() - start)


def plot_episode(path: Path, seed: int = 0) -> dict[str, Any]:
    """Run one greedy episode and draw it (:func:`cimorl.plots.plot_trajectories`); return totals.

    The consumers are drawn from the scenario (``Scenario.regions``, labelled ``consumer 1`` ..
    ``consumer K``), and the totals name the objectives as the scenario does
    (``Scenario.objective_names``).
    """
    from cimorl.plots import plot_trajectories

    env = ResourceAssignmentEnv(num_envs=1, seed=seed)
    td = env.reset()
    positions, returns = [env.state["pos"][0].clone()], 0.0
    home = env.state["pos"].clone()
    start_demand = env.state["demand"][0].sum().item()
    while not td["done"].any():
        td["agents", "action"] = greedy_action(env.state, home)
        td = env.step(td)["next"]
        positions.append(env.state["pos"][0].clone())
        returns = returns + td["agents", "reward"][0].sum(0)
    state = env.state[0]
    plot_trajectories(
        torch.stack(positions),  # [T + 1, N, dim]
        path,
        env.scenario.regions(state),
        title=f"greedy heuristic on resource: one episode (seed {seed})",
    )
    delivered = start_demand - state["demand"].sum().item()
    return {
        "steps": len(positions) - 1,
        "units_delivered": delivered,
        "objectives": list(env.scenario.objective_names),
        "return": returns.tolist(),
    }


def run(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse ``argv``, measure, draw; return the figures (``main`` is the console entry)."""
    parser = argparse.ArgumentParser(description="cimorl env demo: throughput and one episode")
    parser.add_argument("--out", type=Path, default=Path("outputs/env_demo"))
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rate = throughput(args.num_envs, args.steps)
    log.info("resource scenario: %.2f M agent-steps/s with %d envs", rate / 1e6, args.num_envs)
    png = args.out / "episode.png"
    summary = plot_episode(png, args.seed)
    log.info(
        "one greedy episode: %d steps, %d units delivered, return per objective: %s",
        summary["steps"],
        summary["units_delivered"],
        ", ".join(
            f"{name} {value:.2f}"
            for name, value in zip(summary["objectives"], summary["return"], strict=True)
        ),
    )
    log.info("trajectories written to %s", png)
    return {"agent_steps_per_s": rate, "png": str(png), **summary}


def main(argv: list[str] | None = None) -> None:
    run(argv)


if __name__ == "__main__":
    main()
