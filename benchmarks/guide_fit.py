"""How closely a guided attacker-defender policy follows its guide, split by the guide's role.

Loads a checkpoint trained with the scripted guide (``algo=cimorl_guided``, ``env=attack_defend``),
rolls its policy's mean action out in the checkpoint's own training env (its scripted opponents
and seats included) and asks the guide what it would have done in every visited state. Per role
of the guide (:meth:`~cimorl.envs.heuristics.AttackDefendHeuristic.roles_of`: rush the next home,
chase an intruder, hold the own home) it prints the share of alive agent-steps, the distance
between the policy's position reference and the guide's, and the angle between the two moves
(``reference - position``): a chase that points 45° away does not intercept at the scenario's
destroy radius, whatever the distance. (A holder at home is told to stay where it is, so its
angle says little: read its distance.)

``--states guide`` lets the guide fly the learned team instead (the policy still runs, so its
weights evolve as in a flight) and compares on the guide's own states: a fit that is good there
and poor on the policy's states is a shift of the visited states, not a network that cannot
express the guide.

Run ``python benchmarks/guide_fit.py --checkpoint outputs/.../checkpoint.pt [--envs 32]
[--states policy|guide]``.
"""

from __future__ import annotations

import argparse
from typing import Any

import torch


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--envs", type=int, default=32)
    parser.add_argument("--steps", type=int, default=None, help="default: the env's max_steps")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--states",
        choices=("policy", "guide"),
        default="policy",
        help="who flies the learned team in the rollout: its policy's mean, or the guide",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from omegaconf import OmegaConf
    from tensordict.nn import (
        InteractionType,
        TensorDictModule,
        TensorDictSequential,
        set_interaction_type,
    )
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    from cimorl.envs.heuristics import AttackDefendHeuristic
    from cimorl.training import load_checkpoint, load_policy
    from cimorl.training.envs import make_env_factory

    state = load_checkpoint(args.checkpoint)
    cfg = OmegaConf.create(state["config"])
    env = make_env_factory(cfg.env, "cpu")(args.envs, args.seed)
    algorithm = load_policy(state, env)
    guide = getattr(getattr(algorithm, "expert", None), "script", None)
    if not isinstance(guide, AttackDefendHeuristic):
        raise SystemExit(
            f"{args.checkpoint}: not guided by the attacker-defender script (algo "
            f"{cfg.algo.name!r}, env {cfg.env.name!r}); train with env=attack_defend "
            "algo=cimorl_guided"
        )
    steps = int(args.steps or cfg.env.max_steps)
    primers = [m.primer() for m in algorithm.modules.values()]  # the weight ODE's states
    policy = algorithm.policy
    if args.states == "guide":  # the policy runs (its weights evolve), then the guide acts
        policy = TensorDictSequential(
            policy,
            *(
                TensorDictModule(guide._act, [(g, "observation")], [(g, "action")])
                for g in algorithm.modules
            ),
        )
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        td = TransformedEnv(env, Compose(InitTracker(), *primers)).rollout(
            steps, policy, break_when_any_done=False
        )
        flat = td.reshape(-1)
        out: dict[str, dict[str, float]] = {}
        for group, modules in algorithm.modules.items():
            acted = modules.actor.get_dist_params(modules.encoder(flat.clone()))
            obs = flat[group, "observation"]
            loc, target = acted[group, "loc"], guide._act(obs)  # [S, n, d]
            alive = flat.get((group, "mask"), torch.ones(loc.shape[:-1], dtype=torch.bool))
            out.update(_by_role(group, guide.roles_of(obs), loc, target, obs["position"], alive))
    print(
        f"{cfg.algo.name} checkpoint at {state['run']['frames']} frames, {args.envs} envs x "
        f"{steps} steps (env seed {args.seed}), on the {args.states}'s states, policy's mean "
        "against its guide:"
    )
    print(
        "| group | role | share of alive agent-steps | distance, median | angle, median | > 45° |"
    )
    print("|---|---|---:|---:|---:|---:|")
    for key, r in out.items():
        group, role = key.split("/")
        print(
            f"| {group} | {role} | {r['share']:.3f} | {r['distance_median']:.3f} | "
            f"{r['angle_median_deg']:.0f}° | {r['off_45']:.2f} |"
        )
    return out


def _by_role(
    group: str,
    roles: torch.Tensor,
    loc: torch.Tensor,
    target: torch.Tensor,
    position: torch.Tensor,
    alive: torch.Tensor,
) -> dict[str, dict[str, Any]]:
    """Per role: share of the alive agent-steps, distance and move angle of ``loc`` to ``target``."""
    from cimorl.envs.heuristics import AttackDefendHeuristic

    alive = alive.reshape(roles.shape).bool()
    mine, theirs = loc - position, target - position
    cos = (mine * theirs).sum(-1) / (mine.norm(dim=-1) * theirs.norm(dim=-1)).clamp_min(1e-9)
    angle = torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))
    distance = (loc - target).norm(dim=-1)
    out = {}
    for index, name in enumerate(AttackDefendHeuristic.ROLE_NAMES):
        chosen = alive & (roles == index)
        if not chosen.any():
            continue
        out[f"{group}/{name}"] = {
            "share": float(chosen.sum() / alive.sum().clamp_min(1)),
            "distance_median": float(distance[chosen].median()),
            "angle_median_deg": float(angle[chosen].median()),
            "off_45": float((angle[chosen] > 45.0).float().mean()),
        }
    return out


if __name__ == "__main__":
    main()
