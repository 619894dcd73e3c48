"""What does the expert itself earn? A checkpoint's policy against an expert acting on it.

Loads a ``cimorl-train`` checkpoint and rolls out, from the run's own evaluation starts and
weights (the first ``--weights`` points of w*, weights fixed per episode, deterministic actions):

* the checkpoint's policy (its Gaussian's mean), and
* an expert (``--kind mppi|monts``, ``--samples`` x ``--horizon``) planning with that policy, its
  critic and its archive at every step and acting with its own mean (``ExpertActor``).

It prints each objective's normalised return (mean over the weights; 0 is the random policy, 1
the best), the expected utility and the hypervolume of both, and their wall time. If the expert
does not beat the policy it learns from, its targets cannot lift the policy either: this is the
first check of "does the expert help".

Run ``python benchmarks/expert_control.py --checkpoint outputs/.../checkpoint.pt [--kind mppi]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--kind", choices=("mppi", "monts"), default="mppi")
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--weights", type=int, default=8, help="evaluation weights (of w*)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from cimorl.algorithms.expert import ExpertConfig, build_expert
    from cimorl.experts import ExpertActor
    from cimorl.training import load_checkpoint, load_policy
    from cimorl.training.bounds import ReturnBounds
    from cimorl.training.envs import make_env_factory
    from cimorl.training.evaluator import Evaluator
    from cimorl.training.report import objective_names

    state = load_checkpoint(args.checkpoint)
    cfg = OmegaConf.create(state["config"])
    x = cfg.experiment
    make_env = make_env_factory(cfg.env, "cpu")
    probe = make_env(1, x.eval_seed)
    algorithm = load_policy(state, probe)
    weights = algorithm.archive.weights[: args.weights].clone()
    evaluator = Evaluator(
        make_env,
        weights,
        ReturnBounds.from_dict(state["run"]["bounds"]),
        max_steps=cfg.env.max_steps,
        seed=x.eval_seed,
        episodes=1,
        rho=cfg.algo.rho,
        gamma=cfg.algo.gamma,
    )
    expert_cfg = ExpertConfig(
        kind=args.kind,
        samples=args.samples,
        horizon=args.horizon,
        temperature=0.1,
        branching=4,
        c=[1.5, 0.5, 0.75],
        std_floor=0.05,
        risk=0.5,
        max_states=1 << 16,
    )
    expert_cfg.check()
    expert = build_expert(
        expert_cfg, probe, algorithm.modules, algorithm.archive, cfg.algo.gamma, args.kind
    )
    actors = {"policy": algorithm.eval_policy(), f"expert ({args.kind})": ExpertActor(expert)}
    out: dict[str, Any] = {}
    for name, actor in actors.items():
        start = time.perf_counter()
        torch.manual_seed(0)
        with torch.no_grad():
            rollout = evaluator.rollout(actor, weights)
        returns = rollout["returns"].double().cpu().numpy()  # [W, K]
        metrics = evaluator.metrics(returns)
        out[name] = {
            "normalised_mean": evaluator.bounds.normalise(returns).mean(0).tolist(),
            "expected_utility": metrics["expected_utility"],
            "hypervolume": metrics["hypervolume"],
            "wall_s": time.perf_counter() - start,
        }
    names = objective_names(probe, len(next(iter(out.values()))["normalised_mean"]))
    print(f"{cfg.algo.name} checkpoint at {state['run']['frames']} frames, {args.weights} weights:")
    print("| acting | " + " | ".join(names) + " | EU | HV | wall s |")
    print("|---" * (len(names) + 4) + "|")
    for name, r in out.items():
        cells = [f"{v:.3f}" for v in r["normalised_mean"]]
        cells += [f"{r['expected_utility']:.4f}", f"{r['hypervolume']:.3g}", f"{r['wall_s']:.1f}"]
        print(f"| {name} | " + " | ".join(cells) + " |")
    gain = np.subtract(*(np.asarray(r["normalised_mean"]) for r in reversed(out.values())))
    print("expert minus policy, per objective:", np.round(gain, 3).tolist())
    return out


if __name__ == "__main__":
    main()
