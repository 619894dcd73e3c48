"""Imitation probe: can the policy network represent the scripted controller at all?

Run: ``python benchmarks/imitation_probe.py [--steps 1500] [--reference absolute|relative]
[--encoder deepsets|lean] [--threads 1]``.

Before asking whether PPO can find a policy better than the resource scenario's scripted
controller, ask whether the actor (encoder + weight-conditioned head, as ``cimorl-train`` builds
it) can even *express* that controller. The probe:

1. rolls the script out on ``--envs`` envs (the data: every agent's observation and the script's
   action, clipped to the action box);
2. fits encoder + actor by supervised regression of the mean on the script's action (Adam, the
   training lr, minibatches of ``--batch`` frames, uniform weights), ``--steps`` steps;
3. rolls out, on ``--eval-envs`` fresh starts, the script, the imitation (mean actions) and
   "hold" (every agent's reference is its own position), and prints each objective normalised
   with :func:`~cimorl.training.compute_bounds` on the same starts (0 = uniform random, 1 = the
   upper bound), with the fit's loss curve.

An imitation far below the script means the network, not PPO, is the first limit.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDictBase

from cimorl._utils import scenario_of
from cimorl.envs import ResourceAssignmentEnv
from cimorl.modules import make_resource_modules
from cimorl.training import compute_bounds


def rollout_returns(num_envs: int, seed: int, policy, max_steps: int) -> torch.Tensor:
    """Per-objective return of ``policy`` averaged over envs and agents ``[K]``."""
    env = ResourceAssignmentEnv(num_envs=num_envs, seed=seed, max_steps=max_steps)
    with torch.no_grad():
        td = env.rollout(max_steps, policy, break_when_any_done=False)
    return td["next", "agents", "reward"].sum(1).mean((0, 1))


def fit(args: argparse.Namespace) -> dict:
    """Steps 1 and 2: the script's data, and the actor regressed on it; returns what step 3 needs."""
    torch.manual_seed(args.seed)
    env = ResourceAssignmentEnv(num_envs=args.envs, seed=args.seed, max_steps=args.max_steps)
    script = scenario_of(env).scripted_policy()
    head = {"reference": args.reference, "reach": args.reach}
    modules = make_resource_modules(env, head_kwargs=head, encoder_kind=args.encoder)
    with torch.no_grad():
        data = env.rollout(args.max_steps, script, break_when_any_done=False)
    data = data.select(("agents", "observation"), ("agents", "action")).reshape(-1)
    k = modules.num_objectives
    params = [*modules.encoder.parameters(), *modules.actor.parameters()]
    optimiser = torch.optim.Adam(params, lr=args.lr)
    losses: list[tuple[int, float]] = []
    start = time.perf_counter()
    for step in range(args.steps):
        idx = torch.randint(data.shape[0], (args.batch,))
        td = data[idx].clone()
        target = td["agents", "action"].clamp(-1.0, 1.0)
        td["agents", "weights"] = torch.full((*td["agents"].batch_size, k), 1.0 / k)
        loc = modules.actor(modules.encoder(td))["agents", "loc"]
        loss = (loc - target).pow(2).sum(-1).mean()  # squared error per agent
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        if step % max(1, args.steps // 10) == 0 or step == args.steps - 1:
            losses.append((step, float(loss.detach())))
    return {
        "modules": modules,
        "script": script,
        "losses": losses,
        "fit_s": time.perf_counter() - start,
        "names": scenario_of(env).objective_names,
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=1500, help="regression steps")
    p.add_argument("--batch", type=int, default=256, help="frames per regression step")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument(
        "--envs", type=int, default=32, help="envs of scripted data (x max-steps frames)"
    )
    p.add_argument("--eval-envs", type=int, default=16, help="evaluation starts")
    p.add_argument("--max-steps", type=int, default=250)
    p.add_argument("--reference", choices=("absolute", "relative"), default="absolute")
    p.add_argument("--reach", type=float, default=1.0, help="offset half-width (relative)")
    p.add_argument("--encoder", choices=("deepsets", "lean"), default="deepsets")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-seed", type=int, default=12345)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = fit(args)
    modules, k = out["modules"], out["modules"].num_objectives

    def imitation(td: TensorDictBase) -> TensorDictBase:
        td["agents", "weights"] = torch.full((*td["agents"].batch_size, k), 1.0 / k)
        td["agents", "action"] = modules.actor(modules.encoder(td))["agents", "loc"]
        return td

    def hold(td: TensorDictBase) -> TensorDictBase:
        return td.set(("agents", "action"), td["agents", "observation", "position"].clone())

    bounds = compute_bounds(
        lambda n, s: ResourceAssignmentEnv(num_envs=n, seed=s, max_steps=args.max_steps),
        max_steps=args.max_steps,
        seed=args.eval_seed,
        episodes=args.eval_envs,
        gamma=0.99,
        scripted=False,
    )
    rows = {}
    for name, policy in (("script", out["script"]), ("imitation", imitation), ("hold", hold)):
        raw = rollout_returns(args.eval_envs, args.eval_seed, policy, args.max_steps)
        rows[name] = bounds.normalise(raw.numpy())
    print(
        f"imitation probe: encoder={args.encoder}, reference={args.reference}, "
        f"{args.steps} steps x {args.batch} frames in {out['fit_s']:.0f} s, {args.threads} thread(s)"
    )
    print("squared error per agent: " + ", ".join(f"{s}: {v:.4f}" for s, v in out["losses"]))
    names = out["names"]
    print(f"{'':10s}" + "".join(f"{n:>14s}" for n in names))
    for name, values in rows.items():
        print(f"{name:10s}" + "".join(f"{float(v):14.3f}" for v in values))
    return {
        "losses": out["losses"],
        "normalised": {n: list(map(float, v)) for n, v in rows.items()},
    }


if __name__ == "__main__":
    main()
