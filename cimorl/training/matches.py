"""Attacker–defender matches between trained policies, rotated over the teams (paper Sec. VII-B).

One policy per team (any mix of algorithms: CIMORL, MOMAPPO, CIMORL-MPPI, MO-MIX, and the
scenario's scripted controller: an entry ``scripted`` or ``scripted:rush=0.7`` in place of a
checkpoint, :func:`policy_from_script`), N seeded episodes per match, and the paper's score per team and objective (Table "Multi-Objective
Scores with Alternating Policies"):

* attack objective m of team s (opponent ``o(s, m) = (s + 1 + m) % T``, the env's order):
  ``+1`` per step and per alive agent of s inside that opponent's home region;
* defence (the last objective): ``-1`` per step and per alive *enemy* agent inside s's home;

plus, per team, wins (the episode's highest total score; a tie wins for nobody), agents destroyed
and teammate collisions (agent-steps with an alive teammate closer than ``collision_radius``).
Scores are means over the episodes (one episode: the paper's totals). :func:`rotations` gives the
paper's scenarios a–c: every policy plays every team once.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
from torchrl.envs import Compose, EnvBase, InitTracker, Transform, TransformedEnv
from torchrl.envs.utils import step_mdp

from cimorl._utils import scenario_of
from cimorl.envs.opponents import configured_controller
from cimorl.errors import ConfigError

__all__ = [
    "MatchPolicy",
    "is_scripted",
    "match_scores",
    "parse_scripted",
    "play_match",
    "policy_from_checkpoint",
    "policy_from_script",
    "rotations",
    "run_tournament",
    "scripted_policy",
]


@dataclass(eq=False)  # identity: a policy playing two teams is one policy
class MatchPolicy:
    """A policy that plays one or more teams of a match.

    Attributes:
        name: its label in the score table.
        module: ``td -> td`` writing ``(team, "action")`` for (at least) the teams it plays.
        primers: per team, the env transforms its module needs there (the weight ODE's states);
            ``None``: none.
        weights: ``[K]`` preference written into ``(team, "weights")`` before each step, for
            policies that act from given weights (MOMAPPO, MO-MIX); ``None``: the policy predicts
            its own (CIMORL) or needs none (scripted).
    """

    name: str
    module: Callable[[TensorDictBase], TensorDictBase]
    primers: Callable[[str], list[Transform]] | None = None
    weights: torch.Tensor | None = None


def policy_from_checkpoint(
    path: Path | str,
    env: EnvBase,
    *,
    weights: Sequence[float] | None = None,
    name: str | None = None,
) -> MatchPolicy:
    """A :class:`MatchPolicy` from a ``cimorl-train`` checkpoint, rebuilt onto ``env``.

    Algorithms with a weight predictor act with their own weights (their primers go on the teams
    they play); the others act from ``weights`` (default: uniform over the objectives).
    """
    from cimorl.training.checkpoint import load_checkpoint, load_policy

    state = load_checkpoint(path)
    algorithm = load_policy(state, env)
    label = name or f"{state['config']['algo']['name']} ({Path(path).parent.name})"
    modules = algorithm.modules
    predicts = all(getattr(m, "weights", None) is not None for m in modules.values())
    if predicts:
        return MatchPolicy(label, algorithm.policy, primers=lambda g: [modules[g].primer()])
    k = algorithm.num_objectives
    w = torch.full((k,), 1.0 / k) if weights is None else torch.as_tensor(weights).float()
    if w.shape != (k,) or (w < 0).any() or not torch.isclose(w.sum(), torch.tensor(1.0)):
        raise ConfigError(f"weights must be {k} values >= 0 summing to 1, got {w.tolist()}")
    return MatchPolicy(label, algorithm.eval_policy(), weights=w)


#: the entry of ``run_tournament``'s ``checkpoints`` that plays the scenario's scripted controller
SCRIPTED = "scripted"


def is_scripted(entry: Path | str) -> bool:
    """``entry`` names the scripted controller (``scripted`` or ``scripted:key=value,...``)."""
    text = str(entry)
    return text == SCRIPTED or text.startswith(SCRIPTED + ":")


def parse_scripted(entry: str) -> dict[str, Any]:
    """The options of a ``scripted:key=value[;key=value]`` entry (values read as YAML scalars).

    ``scripted`` alone has none; ``scripted:rush=0.7`` sets the controller's ``rush``. Options
    are separated by ``;`` (a ``,`` would split the entry in a Hydra list).
    """
    import yaml

    if not is_scripted(entry):
        raise ConfigError(f"{entry!r} is not a scripted entry ('scripted' or 'scripted:k=v')")
    _, _, spec = str(entry).partition(":")
    options: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in spec.split(";"))):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(
                f"scripted entry {entry!r}: option {item!r} is not key=value "
                "(e.g. scripted:rush=0.7)"
            )
        options[key.strip()] = yaml.safe_load(value)
    return options


def policy_from_script(
    env: EnvBase, options: Mapping[str, Any] | None = None, *, name: str | None = None
) -> MatchPolicy:
    """A :class:`MatchPolicy` of ``env``'s scripted controller (:meth:`Scenario.scripted_policy`).

    ``options`` override the controller's constructor arguments (``AttackDefendHeuristic``'s
    ``rush``, ``guard_radius``, ...); the others keep the scenario's values. The controller acts
    for every team; the match keeps its actions for the teams it plays.
    """
    scenario = scenario_of(env)
    base = None if scenario is None else scenario.scripted_policy()
    if base is None:
        raise ConfigError(
            "the match env's scenario has no scripted controller (Scenario.scripted_policy)"
        )
    options = dict(options or {})
    try:
        module = configured_controller(base, options)
    except ValueError as err:
        raise ConfigError(f"scripted {err}") from None
    label = name or (
        SCRIPTED
        + (" (" + ", ".join(f"{k}={v}" for k, v in options.items()) + ")" if options else "")
    )
    return MatchPolicy(label, module)


def rotations(n: int) -> list[list[int]]:
    """The paper's rotations: in match r team t plays policy ``(t + r) % n`` (each pair once)."""
    if n < 1:
        raise ValueError(f"a rotation needs at least one policy, got {n}")
    return [[(t + r) % n for t in range(n)] for r in range(n)]


def match_scores(
    pos: torch.Tensor,
    alive: torch.Tensor,
    home: torch.Tensor,
    live: torch.Tensor,
    *,
    home_radius: float,
    collision_radius: float,
) -> dict[str, torch.Tensor]:
    """The score of every recorded step, summed over steps: per env, team and objective.

    Args:
        pos: ``[S, E, T, n, d]`` positions after each step; ``alive`` ``[S, E, T, n]``;
            ``home`` ``[E, T, d]`` home centres; ``live`` ``[S, E]`` steps that count (the
            env's episode had not ended before them).

    Returns:
        ``scores`` ``[E, T, T]`` (objective order of the env: attacks on o(s, 0..T-2), then
        defence), ``collisions`` ``[E, T]`` and ``destroyed`` ``[E, T]`` (at the last live step).
    """
    s, e, t, n, _ = pos.shape
    live = live.to(pos.dtype)[..., None, None]  # [S, E, 1, 1]
    # inside[s, e, team, i, k]: alive agent i of team inside home k
    dist = (pos.unsqueeze(-2) - home[None, :, None, None]).norm(dim=-1)  # [S, E, T, n, T]
    inside = ((dist < home_radius) & alive.unsqueeze(-1)).to(pos.dtype)
    per_home = inside.sum(3)  # [S, E, T(team), T(home)]: agents of team in home k
    opp = torch.tensor(
        [[(a + 1 + m) % t for m in range(t - 1)] for a in range(t)], device=pos.device
    )
    attack = (per_home.gather(-1, opp.expand(s, e, t, t - 1)) * live).sum(0)  # [E, T, T-1]
    intruders = per_home.sum(2) - per_home.diagonal(dim1=-2, dim2=-1)  # [S, E, T(home)]
    defence = -(intruders * live[..., 0]).sum(0)  # [E, T]
    scores = torch.cat([attack, defence.unsqueeze(-1)], -1)
    gap = (pos.unsqueeze(-2) - pos.unsqueeze(-3)).norm(dim=-1)  # [S, E, T, n, n]
    eye = torch.eye(n, dtype=torch.bool, device=pos.device)
    both = alive.unsqueeze(-1) & alive.unsqueeze(-2) & ~eye
    hit = ((gap < collision_radius) & both).any(-1).to(pos.dtype)  # [S, E, T, n]
    collisions = (hit.sum(-1) * live[..., 0]).sum(0)  # [E, T]
    last = (live[..., 0, 0] > 0).long().sum(0).clamp_min(1) - 1  # [E] last live step
    alive_end = alive[last, torch.arange(e, device=pos.device)]  # [E, T, n]
    destroyed = (~alive_end).sum(-1).to(pos.dtype)
    return {"scores": scores, "collisions": collisions, "destroyed": destroyed}


@dataclass
class MatchResult:
    """One match: per team (env order) its policy, scores and counts, means over episodes."""

    policies: list[str]
    scores: torch.Tensor  # [T, K]
    wins: torch.Tensor  # [T]: episodes won
    destroyed: torch.Tensor  # [T]
    collisions: torch.Tensor  # [T]
    episodes: int
    positions: torch.Tensor  # [S, T * n, d] of the first episode (trajectory plot)
    extra: dict[str, Any] = field(default_factory=dict)


@torch.no_grad()
def play_match(
    make_env: Callable[[int], EnvBase],
    assignment: Sequence[MatchPolicy],
    *,
    episodes: int = 1,
    seed: int = 0,
    max_steps: int = 250,
    actions: str = "mean",
) -> MatchResult:
    """Play ``episodes`` seeded episodes (one batched env each) with ``assignment[t]`` on team t.

    Every policy acts on a copy of the step's tensordict and only its teams' entries are kept,
    so policies of any algorithm (and scripted ones) play side by side. ``actions``: ``"mean"``
    (deterministic) or ``"sample"`` (seeded draws).
    """
    base = make_env(episodes)
    teams = list(base.full_action_spec.keys())
    if len(assignment) != len(teams):
        raise ConfigError(
            f"a match needs one policy per team: the env has {len(teams)} teams {teams}, got "
            f"{len(assignment)} policies"
        )
    scenario = scenario_of(base)
    config = getattr(scenario, "config", None)
    if config is None or not hasattr(config, "home_radius"):
        raise ConfigError(
            "matches are played on the attacker-defender scenario (env=attack_defend)"
        )
    base.set_seed(seed)
    transforms: list[Transform] = [InitTracker()]
    for team, policy in zip(teams, assignment, strict=True):
        if policy.primers is not None:
            transforms += policy.primers(team)
    env = TransformedEnv(base, Compose(*transforms))
    interaction = {"mean": InteractionType.DETERMINISTIC, "sample": InteractionType.RANDOM}[actions]
    td = env.reset()
    running = torch.ones(episodes, dtype=torch.bool)
    pos, alive, live = [], [], []
    with torch.random.fork_rng(devices=[]), set_interaction_type(interaction):
        torch.manual_seed(seed)
        for _ in range(max_steps):
            for policy in dict.fromkeys(assignment):  # each distinct policy once
                mine = [g for g, p in zip(teams, assignment, strict=True) if p is policy]
                view = td.clone()
                if policy.weights is not None:  # it acts for every team; only its own count
                    for g in teams:
                        n = view[g].batch_size[-1]
                        view.set((g, "weights"), policy.weights.expand(episodes, n, -1).clone())
                out = policy.module(view)
                for g in mine:
                    td.set(g, out.get(g))
                    if ("next", g) in out.keys(include_nested=True):
                        td.set(("next", g), out.get(("next", g)))
            stepped = env.step(td)
            state = stepped["next", "state"]
            pos.append(state["pos"].clone())
            alive.append(state["alive"].clone())
            live.append(running.clone())
            running = running & ~stepped["next", "done"].reshape(-1).cpu()
            if not running.any():
                break
            td = step_mdp(stepped, keep_other=True)
    home = stepped["next", "state", "home"]
    counts = match_scores(
        torch.stack(pos),
        torch.stack(alive),
        home,
        torch.stack(live),
        home_radius=float(config.home_radius),
        collision_radius=float(config.collision_radius),
    )
    totals = counts["scores"].sum(-1)  # [E, T]
    best = totals.max(-1, keepdim=True).values
    winners = (totals == best) & ((totals == best).sum(-1, keepdim=True) == 1)
    first = torch.stack(pos)[:, 0]  # [S, T, n, d]
    return MatchResult(
        policies=[p.name for p in assignment],
        scores=counts["scores"].mean(0),
        wins=winners.sum(0).float(),
        destroyed=counts["destroyed"].mean(0),
        collisions=counts["collisions"].mean(0),
        episodes=episodes,
        positions=first.reshape(first.shape[0], -1, first.shape[-1]),
    )


def _objective_labels(t: int) -> list[str]:
    return [f"attack +{m + 1}" for m in range(t - 1)] + ["defence"]


def run_tournament(
    checkpoints: Sequence[Path | str],
    out: Path | str,
    *,
    episodes: int = 1,
    seed: int = 0,
    max_steps: int | None = None,
    team_size: int | None = None,
    weights: Sequence[float] | None = None,
    actions: str = "mean",
    plots: bool = True,
    env: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Rotate the checkpoints' policies over the teams, play every match, write the score table.

    An entry ``scripted`` (or ``scripted:rush=0.7``, :func:`parse_scripted`) plays the scenario's
    scripted controller instead of a checkpoint's policy. Writes ``matches.csv``, ``matches.md``,
    ``matches.json`` and ``match_<r>.png`` (one episode's trajectories per match) into ``out``;
    returns the table's rows (one per match and team). The env is the first checkpoint's, or
    ``env`` (a ``cimorl-train`` env config) when every entry is scripted; ``team_size`` agents
    per team if given.
    """
    from omegaconf import OmegaConf

    from cimorl.training.checkpoint import load_checkpoint
    from cimorl.training.envs import make_env_factory

    if len(checkpoints) < 2:
        raise ConfigError(f"a tournament needs at least two checkpoints, got {len(checkpoints)}")
    entries = [str(p) for p in checkpoints]
    paths = [p for p in entries if not is_scripted(p)]
    configs = {p: OmegaConf.create(load_checkpoint(p)["config"]) for p in paths}
    if paths:
        env_cfg = configs[paths[0]].env.copy()
        source = f"env.options.n_teams of {paths[0]}"
    elif env is not None:  # every team scripted: the env given
        env_cfg = OmegaConf.create(dict(env))
        source = "env.options.n_teams"
    else:
        raise ConfigError(
            "every entry is scripted: give the env to play on (cimorl-match env=attack_defend)"
        )
    for path, cfg in configs.items():
        if cfg.env._target_ != env_cfg._target_:
            raise ConfigError(
                f"{path} was trained on env {cfg.env.name!r}, {paths[0]} on "
                f"{env_cfg.name!r}: every policy of a match must come from the same scenario"
            )
    if "options" in env_cfg:  # training-only: a match plays every team, in the fixed seats
        for key in ("scripted_teams", "script", "random_seats"):  # training-only options
            env_cfg.options.pop(key, None)
    options = dict(env_cfg.get("options", {}) or {})
    teams = int(options.get("n_teams", len(entries)))
    if teams != len(entries):
        raise ConfigError(
            f"the env has {teams} teams ({source}), got {len(entries)} checkpoints: give one "
            "checkpoint per team (or a scripted entry)"
        )
    if team_size is not None:
        env_cfg.options.n_agents = int(team_size)
    steps = int(max_steps or env_cfg.max_steps)
    env_cfg.max_steps = steps
    make_env = make_env_factory(env_cfg)
    template = make_env(1, 0)
    if not hasattr(getattr(scenario_of(template), "config", None), "home_radius"):
        raise ConfigError(
            "matches are played on the attacker-defender scenario (env=attack_defend)"
        )
    k = template.full_reward_spec[next(iter(template.full_action_spec.keys())), "reward"].shape[-1]
    policies = []
    for entry in entries:
        if is_scripted(entry):
            policies.append(policy_from_script(template, parse_scripted(entry)))
            continue
        trained_k = int(configs[entry].env.get("options", {}).get("n_teams", k))
        if trained_k != k:
            raise ConfigError(f"{entry} has {trained_k} objectives, the match env {k}")
        policies.append(policy_from_checkpoint(entry, make_env(episodes, 0), weights=weights))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    labels = _objective_labels(teams)
    for r, order in enumerate(rotations(teams)):
        result = play_match(
            lambda e: make_env(e, seed),
            [policies[i] for i in order],
            episodes=episodes,
            seed=seed,
            max_steps=steps,
            actions=actions,
        )
        for t in range(teams):
            row = {"match": r, "team": t, "policy": result.policies[t]}
            row.update(
                {lab: round(float(v), 3) for lab, v in zip(labels, result.scores[t], strict=True)}
            )
            row["total"] = round(float(result.scores[t].sum()), 3)
            row["wins"] = int(result.wins[t])
            row["destroyed"] = round(float(result.destroyed[t]), 3)
            row["collisions"] = round(float(result.collisions[t]), 3)
            rows.append(row)
        if plots:
            _plot_match(result, template, out / f"match_{r}.png", r)
    _write_table(rows, out, episodes=episodes, seed=seed)
    return rows


def _plot_match(result: MatchResult, env: EnvBase, path: Path, r: int) -> None:
    from cimorl.plots import plot_trajectories

    scenario = scenario_of(env)
    state = env.reset()["state"][0]
    teams, n = state["pos"].shape[-3], state["pos"].shape[-2]
    groups = torch.arange(teams).repeat_interleave(n)
    title = f"match {r}: " + ", ".join(f"team {t} {p}" for t, p in enumerate(result.policies))
    plot_trajectories(result.positions, path, scenario.regions(state), groups=groups, title=title)


def _write_table(rows: list[dict[str, Any]], out: Path, *, episodes: int, seed: int) -> None:
    keys = list(rows[0])
    with (out / "matches.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        f"Scores per team (means over {episodes} episode(s), env seed {seed}): +1 per agent-step "
        "inside an opponent's home on that attack objective (opponents counted "
        "counter-clockwise), -1 per enemy agent-step inside the team's own home.",
        "",
        "| " + " | ".join(keys) + " |",
        "|" + "|".join("---" for _ in keys) + "|",
    ]
    lines += ["| " + " | ".join(str(row[k]) for k in keys) + " |" for row in rows]
    (out / "matches.md").write_text("\n".join(lines) + "\n")
    (out / "matches.json").write_text(
        json.dumps({"episodes": episodes, "seed": seed, "rows": rows}, indent=2)
    )


def scripted_policy(
    name: str, actions: Mapping[str, Callable[[TensorDictBase], torch.Tensor]]
) -> MatchPolicy:
    """A :class:`MatchPolicy` from per-team action functions ``td -> [E, n, d]`` (tests, baselines)."""

    class _Scripted(TensorDictModuleBase):
        in_keys: list = []
        out_keys = [(g, "action") for g in actions]

        def forward(self, td: TensorDictBase) -> TensorDictBase:
            for g, fn in actions.items():
                td.set((g, "action"), fn(td).float())
            return td

    return MatchPolicy(name, _Scripted())
