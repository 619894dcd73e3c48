"""Team-size evaluation: one trained policy run with other team sizes (paper, team-size figures).

The encoders are set-based, so a policy trained with n agents per team acts with any other n
(:func:`~cimorl.training.load_policy` rebuilds it onto the resized env). For each size, the
fixed-weight rollouts at the run's evaluation weights give per-objective returns normalised by
that size's own bounds (0 = the random policy at that size, 1 = the upper bound), and the
disconnection rate: the share of steps in which some team's communication graph of alive agents is not
connected. A size the policy cannot take (a network sized by the team, such as MO-MIX's mixer,
is not needed to act and is not loaded; anything else that does not fit) stops with a
``ConfigError`` naming the size.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import OmegaConf

from cimorl.errors import ConfigError

__all__ = ["evaluate_team_sizes"]

#: the files written into the output directory
FILES = {
    "json": "team_sizes.json",
    "csv": "team_sizes.csv",
    "md": "team_sizes.md",
    "plot": "team_sizes.png",
}


def evaluate_team_sizes(
    checkpoint: Path | str,
    sizes: Sequence[int],
    out: Path | str,
    *,
    eval_weights: int | None = None,
    eval_seed: int | None = None,
    episodes: int | None = None,
    eval_actions: str | None = None,
) -> dict[str, Any]:
    """Evaluate ``checkpoint`` with ``sizes`` agents per team; write the table and the plot.

    Returns ``{"sizes", "objectives", "normalised_returns" [S][K] (mean over the weights),
    "disconnection" [S], "trained_size", ...}`` (also ``team_sizes.json``).
    """
    from cimorl.training.bounds import compute_bounds
    from cimorl.training.checkpoint import load_checkpoint, load_policy
    from cimorl.training.envs import make_env_factory
    from cimorl.training.evaluator import Evaluator
    from cimorl.training.report import objective_names

    sizes = [int(s) for s in sizes]
    if not sizes or min(sizes) < 1:
        raise ConfigError(f"team_sizes must be positive integers, got {sizes}")
    state = load_checkpoint(checkpoint)
    cfg = OmegaConf.create(state["config"])
    if "n_agents" not in (cfg.env.get("options") or {}):
        raise ConfigError(
            f"the checkpoint's env {cfg.env.name!r} has no env.options.n_agents: its team size "
            "cannot be changed"
        )
    x = cfg.experiment
    seed = x.eval_seed if eval_seed is None else int(eval_seed)
    episodes = x.eval_episodes if episodes is None else int(episodes)
    actions = x.eval_actions if eval_actions is None else eval_actions
    rows, table = [], []
    names: list[str] = []
    for size in sizes:
        env_cfg = cfg.env.copy()
        env_cfg.options.n_agents = size
        make_env = make_env_factory(env_cfg, x.device)
        try:
            algorithm = load_policy(state, make_env(1, 0))
        except (ConfigError, ValueError) as err:  # the env refuses the size, or the networks
            raise ConfigError(f"team size {size}: the policy cannot act with it: {err}") from None
        w = eval_weights or x.eval_weights
        weights = algorithm.archive.weights[:w].clone()
        bounds = compute_bounds(
            make_env,
            max_steps=env_cfg.max_steps,
            seed=seed,
            episodes=episodes,
            gamma=cfg.algo.gamma,
            copies=w,
        )
        evaluator = Evaluator(
            make_env,
            weights,
            bounds,
            max_steps=env_cfg.max_steps,
            seed=seed,
            episodes=episodes,
            rho=cfg.algo.rho,
            gamma=cfg.algo.gamma,
            actions=actions,
        )
        result = algorithm.evaluation_rollout(evaluator.rollout, weights, score=evaluator._score)
        normalised = bounds.normalise(result["returns"].double().cpu().numpy())  # [W, K]
        names = objective_names(make_env(1, 0), normalised.shape[-1])
        cut = result.get("disconnection")
        rate = float(cut.mean()) if cut is not None else float("nan")
        rows.append({"size": size, "returns": normalised.mean(0).tolist(), "disconnection": rate})
        table.append([size, *normalised.mean(0).round(3).tolist(), round(rate, 4)])
    report = {
        "checkpoint": str(checkpoint),
        "algo": cfg.algo.name,
        "env": cfg.env.name,
        "trained_size": int(cfg.env.options.n_agents),
        "sizes": sizes,
        "objectives": names,
        "normalised_returns": [r["returns"] for r in rows],
        "disconnection": [r["disconnection"] for r in rows],
        "eval_seed": seed,
        "episodes": episodes,
        "units": "undiscounted returns, normalised per size (0 = random, 1 = upper bound), mean over w*",
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / FILES["json"]).write_text(json.dumps(report, indent=2))
    header = ["agents per team", *names, "disconnection rate"]
    with (out / FILES["csv"]).open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(table)
    lines = [
        f"{cfg.algo.name} trained with {report['trained_size']} agents per team on "
        f"{cfg.env.name}; {report['units']}.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---:" for _ in header) + "|",
        *["| " + " | ".join(str(v) for v in row) + " |" for row in table],
    ]
    (out / FILES["md"]).write_text("\n".join(lines) + "\n")
    _plot(report, out / FILES["plot"])
    return report


def _plot(report: dict[str, Any], path: Path) -> None:
    """Normalised return per objective and the disconnection rate against the team size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = report["sizes"]
    values = np.asarray(report["normalised_returns"])  # [S, K]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for k, name in enumerate(report["objectives"]):
        left.plot(sizes, values[:, k], marker="o", label=name)
    left.axhline(0.0, color="grey", lw=0.8, ls="--")
    left.set(xlabel="agents per team", ylabel="normalised return (0 = random)", xticks=sizes)
    left.set_title(f"{report['algo']} trained at {report['trained_size']} per team")
    left.legend(fontsize=8)
    right.plot(sizes, report["disconnection"], marker="o", color="k")
    right.set(xlabel="agents per team", ylabel="share of steps", xticks=sizes, ylim=(0, 1))
    right.set_title("disconnection rate")
    fig.savefig(path, dpi=120)
    plt.close(fig)
