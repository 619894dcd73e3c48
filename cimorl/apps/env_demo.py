"""Env demo (``cimorl-env-demo``): throughput of the batched env and a PNG of one episode.

Agents follow a greedy heuristic (fly to the nearest consumer that still demands what they carry,
otherwise hold), so the picture shows deliveries; the training app replaces this later.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import torch

from cimorl.envs.resource import ResourceAssignmentEnv

log = logging.getLogger(__name__)


def greedy_action(state, home: torch.Tensor) -> torch.Tensor:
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


def plot_episode(path: Path, seed: int = 0) -> dict[str, float]:
    """Run one greedy episode and draw the agents' trajectories and the consumers; return totals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    traj = torch.stack(positions).numpy()  # [T, N, d]
    state = env.state[0]
    fig, ax = plt.subplots(figsize=(5, 5))
    radius = env.scenario.config.consumer_radius
    for k, c in enumerate(state["consumer_pos"].numpy()):
        ax.add_patch(plt.Circle(c[:2], radius, color="tab:red", alpha=0.25))
        ax.annotate(f"consumer {k}", c[:2], ha="center", fontsize=8)
    for i in range(traj.shape[1]):
        (line,) = ax.plot(traj[:, i, 0], traj[:, i, 1], lw=1.2, label=f"agent {i}")
        ax.plot(*traj[0, i, :2], "o", color=line.get_color())
        ax.plot(*traj[-1, i, :2], "s", color=line.get_color())
    ax.set(xlim=(-1, 1), ylim=(-1, 1), aspect="equal", title="one greedy episode (o start, s end)")
    ax.legend(fontsize=7, loc="lower left")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    delivered = start_demand - state["demand"].sum().item()
    return {"steps": len(positions) - 1, "units_delivered": delivered, "return": returns.tolist()}


def run(argv: list[str] | None = None) -> dict:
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
        "one greedy episode: %d steps, %d units delivered, return per objective %s",
        summary["steps"],
        summary["units_delivered"],
        [round(r, 2) for r in summary["return"]],
    )
    log.info("trajectories written to %s", png)
    return {"agent_steps_per_s": rate, "png": str(png), **summary}


def main(argv: list[str] | None = None) -> None:
    run(argv)


if __name__ == "__main__":
    main()
