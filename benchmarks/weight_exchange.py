"""What does a slow link cost? A trained CIMORL policy with fewer neighbour exchanges per env step.

``OpinionDynamicsWeights`` reads its neighbours' ``(Xi, x1, x2)`` at every vector-field
evaluation (``exchanges=None``, the training setting: 4 rounds per env step with one RK4 substep).
Over a radio link that carries one message per control step, agents integrate between exchanges
with their neighbours' last received values (``exchanges=E``, docs/weight_exchange.md). This
loads a ``cimorl-train`` checkpoint, sets ``exchanges`` on every weight predictor of its acting
policy and rolls the same seeded episodes out with the policy's *own* predicted weights (the
Dirichlet mean, deterministic actions), once per setting. It prints per setting, each with its
ratio to the training setting's row:

* each objective's team-mean episode return, normalised by the run's bounds (0 = random, 1 = best);
* the expected utility of that mean return over the run's evaluation weights ``w*`` (the
  metrics' EU of a one-point front: ``mean_w U(w, J)``, augmented Tchebycheff);
* the weight disagreement: mean L1 distance between the predicted weights of linked agents
  (the env's adjacency), at the last step of each episode and over all its steps.

``--substeps S`` adds rows with the same ODE time per env step in ``S`` substeps (``dt / S``), so
that ``exchanges`` can take every divisor of ``S``: a departure from the trained integration,
with its own ``None`` row. Without ``--checkpoint`` it first trains a run in-process with the
trailing ``cimorl-train`` overrides (the smoke test's tiny run).

Run ``python benchmarks/weight_exchange.py --checkpoint outputs/.../checkpoint.pt --episodes 16``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf


def train_run(out: Path, overrides: list[str]) -> Path:
    """``cimorl-train`` in this process (compose API); returns its checkpoint."""
    from hydra import compose, initialize_config_module

    from cimorl.apps.config import register_configs
    from cimorl.training import train

    register_configs()
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose("config", overrides=["experiment.progress=false", *overrides])
    train(cfg, out)
    return out / "checkpoint.pt"


class _Recorder:
    """The acting policy, keeping each step's predicted weights and adjacency per group."""

    def __init__(self, policy: Any, groups: list[str]) -> None:
        self.policy, self.groups, self.steps = policy, groups, []

    def __call__(self, td: Any) -> Any:
        td = self.policy(td)
        self.steps.append({g: (td[g, "weights"].clone(), td[g, "adjacency"]) for g in self.groups})
        return td


def disagreement(steps: list[dict], lengths: torch.Tensor) -> tuple[float, float]:
    """Mean L1 distance of linked agents' weights: at each episode's last step; over its steps."""
    sums = np.zeros((2, 2))  # (last step, every step) x (total distance, pairs)
    t = torch.arange(len(steps))[:, None]  # [T, 1]
    for g in steps[0]:
        w = torch.stack([s[g][0] for s in steps])  # [T, E, n, K]
        adjacency = torch.stack([s[g][1] for s in steps])  # [T, E, n, n]
        links = torch.triu(adjacency | adjacency.transpose(-1, -2), diagonal=1)
        dist = (w.unsqueeze(-2) - w.unsqueeze(-3)).abs().sum(-1)  # [T, E, n, n]
        for i, steps_in in enumerate((t == lengths - 1, t < lengths)):  # [T, E]
            pairs = links & steps_in[..., None, None]
            sums[i] += float(dist[pairs].sum()), float(pairs.sum())
    with np.errstate(invalid="ignore"):
        return tuple((sums[:, 0] / sums[:, 1]).tolist())


def _ratio(value: float, base: float) -> str:
    return "n/a" if abs(base) < 1e-12 or not np.isfinite(base) else f"{value / base:.2f}"


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--substeps", type=int, nargs="*", default=[], help="extra row groups")
    parser.add_argument("--checkpoint", type=Path, help="default: train one (overrides)")
    parser.add_argument("--out", type=Path, default=Path("outputs/weight_exchange"))
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--max-steps", type=int, help="default: the run's env.max_steps")
    parser.add_argument("--seed", type=int, help="default: the run's experiment.eval_seed")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="2 episodes of 20 steps")
    parser.add_argument("overrides", nargs="*", help="cimorl-train overrides (no --checkpoint)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from torchrl import set_auto_unwrap_transformed_env
    from torchrl.envs import Compose, TransformedEnv

    from cimorl.modules import OpinionDynamicsWeights
    from cimorl.training import Evaluator, ReturnBounds, load_checkpoint, load_policy
    from cimorl.training.envs import make_env_factory
    from cimorl.training.report import objective_names

    checkpoint = args.checkpoint or train_run(args.out, args.overrides)
    state = load_checkpoint(checkpoint)
    cfg = OmegaConf.create(state["config"])
    x = cfg.experiment
    seed = x.eval_seed if args.seed is None else args.seed
    episodes = 2 if args.quick else args.episodes
    max_steps = 20 if args.quick else (args.max_steps or cfg.env.max_steps)
    factory = make_env_factory(cfg.env, "cpu")
    probe = factory(1, seed)
    algorithm = load_policy(state, probe)
    predictors = [m for m in algorithm.policy.modules() if isinstance(m, OpinionDynamicsWeights)]
    if not predictors or predictors[0].mode == "no_sync":
        raise SystemExit(f"{checkpoint}: no weight dynamics to exchange (algo {cfg.algo.name})")
    trained = predictors[0]
    substeps0, dt0, integrator = trained.substeps, trained.dt, trained.integrator
    groups = list(algorithm.modules)

    def make_env(n: int, env_seed: int) -> TransformedEnv:
        return TransformedEnv(
            factory(n, env_seed), Compose(*[t.clone() for t in algorithm.transforms])
        )

    weights = algorithm.archive.weights[: x.eval_weights].clone()
    bounds = ReturnBounds.from_dict(state["run"]["bounds"])
    evaluator = Evaluator(
        make_env,
        weights,
        bounds,
        max_steps=max_steps,
        seed=seed,
        episodes=episodes,
        rho=cfg.algo.rho,
        gamma=cfg.algo.gamma,
    )
    k = weights.shape[-1]
    dummy = torch.full((1, k), 1.0 / k)  # FixedWeights' entry: the policy overwrites it
    rows: list[dict[str, Any]] = []
    for substeps in dict.fromkeys([substeps0, *args.substeps]):
        divisors = [e for e in range(substeps, 0, -1) if substeps % e == 0]
        for exchanges in [None, *divisors]:
            for m in predictors:
                m.exchanges = None
                m.substeps, m.dt = substeps, dt0 * substeps0 / substeps
                m.exchanges = exchanges
            recorder = _Recorder(algorithm.policy, groups)
            start = time.perf_counter()
            with set_auto_unwrap_transformed_env(False):  # FixedWeights over the primers' env
                out = evaluator.rollout(recorder, dummy)  # one "weight", `episodes` starts
            returns = out["returns"].double().cpu().numpy()  # [1, K]
            rounds = (
                substeps * (4 if integrator == "rk4" else 1) if exchanges is None else exchanges
            )
            rows.append(
                {
                    "substeps": substeps,
                    "exchanges": exchanges,
                    "rounds": rounds,
                    "normalised": bounds.normalise(returns)[0],
                    "episodes": bounds.normalise(
                        out["per_agent"][0].mean(-2).double().cpu().numpy()
                    ),
                    "eu": evaluator.metrics(returns)["expected_utility"],
                    "disagreement": disagreement(recorder.steps, out["lengths"][0].cpu()),
                    "wall_s": time.perf_counter() - start,
                }
            )
    for m in predictors:  # back to the trained setting
        m.exchanges, m.substeps, m.dt = None, substeps0, dt0

    names = objective_names(probe, k)
    base = rows[0]
    print(
        f"{cfg.algo.name} checkpoint {checkpoint} ({state['run']['frames']} frames), "
        f"{episodes} episodes x {max_steps} steps from seed {seed}, {integrator} dt={dt0} "
        f"substeps={substeps0} trained, threads={torch.get_num_threads()}; cells: value (ratio "
        "to the first row); returns normalised by the run's bounds (0 random, 1 best)"
    )
    header = ["substeps", "exchanges", "rounds/step", *names, "EU"]
    header += ["disagreement (end)", "disagreement (episode)", "wall s"]
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---:" for _ in header) + "|")
    for r in rows:
        cells = [str(r["substeps"]), str(r["exchanges"]), str(r["rounds"])]
        cells += [
            f"{v:.3f} ({_ratio(v, b)})"
            for v, b in zip(r["normalised"], base["normalised"], strict=True)
        ]
        cells += [f"{r['eu']:.4f} ({_ratio(r['eu'], base['eu'])})"]
        cells += [
            f"{v:.4f} ({_ratio(v, b)})"
            for v, b in zip(r["disagreement"], base["disagreement"], strict=True)
        ]
        cells += [f"{r['wall_s']:.1f}"]
        print("| " + " | ".join(cells) + " |")
    print("normalised return minus the first row's, paired by episode: mean +- standard error")
    for r in rows[1:]:
        diff = r["episodes"] - base["episodes"]  # [episodes, K]
        se = diff.std(0, ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else np.full(k, np.nan)
        cells = [f"{m:+.3f}+-{e:.3f}" for m, e in zip(diff.mean(0), se, strict=True)]
        print(f"  substeps {r['substeps']}, exchanges {r['exchanges']}: " + ", ".join(cells))
    return rows


if __name__ == "__main__":
    main()
