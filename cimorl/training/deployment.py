"""What ``cimorl-deploy`` runs: a trained policy flies a MAVLink swarm; log, score and plot.

:func:`deploy` loads a ``cimorl-train`` checkpoint onto a
:class:`~cimorl.envs.mavlink.MAVLinkSwarmEnv` (the checkpoint's scenario), flies one mission with
the decentralised policy (weight predictors with their own weights, the weight ODE limited to
``exchanges`` neighbour exchanges per control step; other algorithms from given ``weights``;
without a checkpoint, the scenario's scripted controller on a given ``env``),
and writes to ``out``: ``flight.jsonl`` (the flight log), ``score.json`` (per-objective team
returns of the flight; next to them the same policy closed loop in the simulated scenario from
the flight's measured start, and the simulated scenario stepped open loop with the setpoints the
vehicles were sent, with its position gap to the flight: how well the simulator models these
vehicles; failsafe counts and loop timing) and ``trajectories.png``. ``dry_run`` flies the
shipped vehicle simulator on free loopback ports instead of real vehicles. ``expert`` (``kind``
``mppi`` / ``monts``) plans each step's action with the checkpoint's policy, critic and archive
when its expected latency fits the control period, else the step keeps the policy's action
(:mod:`cimorl.training.flight_expert`); its fallbacks and overruns are flight-log events and in
the score. With ``expert.decentralised`` (the default) each vehicle's expert plans from its own
``(group, "local_state")``, which the MAVLink face and the twin then write (``local_state=True``).
"""

from __future__ import annotations

import importlib.util
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cimorl._utils import scenario_of
from cimorl.envs import FixedWeights
from cimorl.envs.flight_log import read_flight_log
from cimorl.envs.mavlink import ArenaBox, MAVLinkConfig, MAVLinkStartupError, MAVLinkSwarmEnv
from cimorl.errors import ConfigError
from cimorl.training.bounds import scripted_policy
from cimorl.training.checkpoint import load_checkpoint
from cimorl.training.envs import make_env_factory
from cimorl.training.flight_expert import (
    budgeted,
    check_expert_options,
    flight_planner,
    needs_local_state,
)
from cimorl.training.matches import policy_from_checkpoint
from cimorl.training.report import to_jsonable

__all__ = ["DEPLOY_FILES", "deploy", "set_exchanges"]

#: what :func:`deploy` writes into ``out``
DEPLOY_FILES = {
    "flight_log": "flight.jsonl",
    "score": "score.json",
    "trajectories": "trajectories.png",
}


def set_exchanges(policy: torch.nn.Module, exchanges: int | None) -> int:
    """Set ``exchanges`` on every weight ODE in ``policy``; returns how many were set."""
    from cimorl.modules.weights import OpinionDynamicsWeights

    found = 0
    for module in policy.modules():
        if isinstance(module, OpinionDynamicsWeights):
            module.exchanges = exchanges
            found += 1
    return found


def _acting(
    path: Path | None, env: Any, weights: Sequence[float] | None, exchanges: int | None
) -> tuple[Any, TransformedEnv, bool, int]:
    """``(module, env with its primers or fixed weights, predicts weights, ODEs limited)``.

    ``path`` ``None``: the scenario's scripted controller (no weights, nothing to transform).
    """
    if path is None:
        return scripted_policy(env), TransformedEnv(env, Compose()), False, 0
    policy = policy_from_checkpoint(path, env, weights=weights)
    if policy.primers is None:
        return policy.module, TransformedEnv(env, FixedWeights(policy.weights[None])), False, 0
    groups = scenario_of(env).group_names
    primers = Compose(*[t for g in groups for t in policy.primers(g)])
    limited = set_exchanges(policy.module, exchanges)
    return policy.module, TransformedEnv(env, primers), True, limited


def _rollout(module: Any, env: TransformedEnv, steps: int, start: TensorDict | None = None):
    """One deterministic episode (from ``start``, a ``"state"`` of the env's batch, if given)."""
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        if start is not None:  # a TransformedEnv passes only its state-spec keys on to reset
            # (its primers'), so the base env branches from ``start``; the primers stay
            td.update(env.base_env.reset(TensorDict({"state": start}, env.batch_size)))
        # warm-up: the first call's one-time costs fall before the clock starts (an expert
        # not warmed up yet seeds its expected latency here)
        warm_up = getattr(module, "warm_up", None)
        if warm_up is None:
            module(td.clone())
        else:
            warm_up(td.clone(), calls=0 if module.estimate is not None else 2)
        return env.rollout(steps, module, tensordict=td, auto_reset=False, break_when_any_done=True)


def _team_return(td: TensorDict, groups: Sequence[str]) -> torch.Tensor:
    """``[K]`` team-mean return of a rollout ``[..., T]``."""
    rewards = torch.cat([td["next", g, "reward"] for g in groups], -2)  # [..., T, N, K]
    return rewards.sum(-3).mean(-2).reshape(-1, rewards.shape[-1])[0]


def _simulated(env_cfg: Any, local_state: bool) -> Any:
    """One simulated env of ``env_cfg``, writing ``(group, "local_state")`` if asked."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(env_cfg, resolve=True)
    if local_state:
        cfg["options"] = {**(cfg.get("options") or {}), "local_state": True}
    return make_env_factory(cfg)(1, 0)


def _open_loop(
    env_cfg: Any, flown: TensorDict, log: Path, arena: ArenaBox, period: float
) -> tuple[dict[str, float], TensorDict]:
    """The simulated scenario stepped with the setpoints the vehicles were sent (holds included),
    from the measured start: the position gap (arena units) and that replay's rollout.

    A step off the grid (an overrun, or telemetry older than one ``period``: a busy or paused
    machine) is not scored, and the replay goes on from the state measured after it; a stale
    measurement is no anchor, so the replay restarts again at the next step."""
    sim = make_env_factory(env_cfg)(1, 0)
    sc = sim.scenario
    steps = read_flight_log(log)["episodes"][-1]["steps"][: flown.shape[0]]
    td = sim.reset(TensorDict({"state": flown[0]["state"].unsqueeze(0)}, [1]))
    out, gaps, anchored = [], [], True
    n, T = sc.group_size, flown.shape[0]
    ages = torch.cat([flown["next", g, "telemetry_age"].reshape(T, -1) for g in sc.group_names], -1)
    fresh = ages.amax(-1) <= period  # [T] (ages [T, V])
    on_grid = ~flown["next", "overrun"].reshape(T) & fresh
    for t, record in enumerate(steps):
        ned = torch.tensor(record["setpoint"], dtype=torch.float64)
        ref = arena.from_ned(ned, sc.dim).float().clamp(-1.0, 1.0)  # [V, dim]
        for i, g in enumerate(sc.group_names):
            td.set((g, "action"), ref[i * n : (i + 1) * n].unsqueeze(0))
        stepped = sim.step(td)
        out.append(stepped.select(*[("next", g, "reward") for g in sc.group_names]).clone())
        td = stepped["next"].exclude(*[(g, "reward") for g in sc.group_names])
        measured = flown[t]["next", "state"]
        if bool(on_grid[t]) and anchored:
            gaps.append((td["state", "pos"][0] - measured["pos"]).norm(dim=-1).max())
        else:  # go on from the measured state (an anchor only if it is this step's)
            td = sim.reset(TensorDict({"state": measured.unsqueeze(0).clone()}, [1]))
            anchored = bool(fresh[t])
    sim.close()
    gap = torch.stack(gaps) if gaps else torch.full((1,), math.nan)
    summary = {
        "position_error_max": float(gap.max()),
        "position_error_mean": float(gap.mean()),
        "scored_steps": len(gaps),
    }
    return summary, torch.stack(out, 1)[0]


def deploy(
    checkpoint: Path | str | None,
    out: Path | str,
    *,
    env: Mapping[str, Any] | None = None,
    dry_run: bool = False,
    connections: Sequence[str] | None = None,
    host: str = "127.0.0.1",
    base_port: int = 14550,
    steps: int | None = None,
    seed: int = 0,
    weights: Sequence[float] | None = None,
    exchanges: int | None = 1,
    arena: Mapping[str, Any] | None = None,
    mavlink: Mapping[str, Any] | None = None,
    expert: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Fly one mission of ``steps`` control steps with the checkpoint's policy; see the module.

    ``checkpoint`` ``None`` flies the scripted controller of ``env``'s scenario
    (:meth:`Scenario.scripted_policy`; ``env`` a ``cimorl-train`` env config), with no weights.
    ``expert`` is ``cimorl-deploy``'s ``expert.*`` (``kind``: ``none`` | ``mppi`` | ``monts``,
    ``samples``, ``horizon``, ``period_s``, ``margin_s``, ...; ``None``: the policy alone).

    Raises:
        ConfigError: not a checkpoint, a scenario without a MAVLink face or (no checkpoint)
            without a scripted controller, bad options, no pymavlink, or a vehicle that was not
            ready at start-up (nothing is left flying).
    """
    from omegaconf import OmegaConf

    path, out = (None if checkpoint is None else Path(checkpoint)), Path(out)
    expert_opts = check_expert_options(expert or {"kind": "none"})
    planned = expert_opts["kind"] != "none"
    if planned and path is None:
        raise ConfigError(
            f"expert={expert_opts['kind']} plans with a checkpoint's policy, critic and archive: "
            "give checkpoint=PATH (the scripted controller flies alone)"
        )
    if importlib.util.find_spec("pymavlink") is None:
        raise ConfigError(
            "cimorl-deploy needs pymavlink: pip install -c constraints.txt -e '.[mavlink]'"
        )
    if path is None:
        if env is None:
            raise ConfigError("deploy needs a checkpoint, or an env for the scripted controller")
        env_cfg = OmegaConf.create(dict(env))
        label, source = "scripted", f"env {env_cfg.get('name')!r}"
    else:
        saved = load_checkpoint(path)
        config = OmegaConf.create(saved["config"])
        env_cfg, label, source = config.env, config.algo.name, str(path)
    steps = int(env_cfg.max_steps) if steps is None else int(steps)
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    env_cfg.max_steps = steps  # the mission's length (the scenario truncates there)
    probe = make_env_factory(env_cfg)(1, 0)
    scenario = scenario_of(probe)
    if scenario is None:
        raise ConfigError(
            f"{source}: env {env_cfg.get('name')!r} is not a cimorl scenario; only scenarios "
            "(resource, attack_defend) can be flown over MAVLink"
        )
    if path is None and scripted_policy(probe) is None:
        raise ConfigError(
            f"{source}: the scenario has no scripted controller (Scenario.scripted_policy)"
        )
    try:
        box = ArenaBox(**{k: tuple(v) if k == "center" else v for k, v in (arena or {}).items()})
        options = dict(mavlink or {})
        if options.get("geofence") is not None:
            options["geofence"] = tuple(tuple(float(x) for x in b) for b in options["geofence"])
        link_config = MAVLinkConfig(**options)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"cimorl-deploy: {err}") from None
    out.mkdir(parents=True, exist_ok=True)
    log = out / DEPLOY_FILES["flight_log"]
    # the planner is built and warmed up before the swarm starts: a slow first call starves no link
    planner = flight_planner(saved, probe, expert_opts, source) if planned else None
    local = planner is not None and needs_local_state(planner)  # a decentralised expert's keys
    kwargs = dict(arena=box, config=link_config, log=log, local_state=local)
    sim = _simulated(env_cfg, local)
    twin_module, twin_env, _, _ = _acting(path, sim, weights, exchanges)
    if planned:
        # the twin: the same rule in simulation, the expert where it fits a fixed period
        period = expert_opts["period_s"] or 1.0 / link_config.rate_hz
        twin_module = budgeted(
            planner, twin_module, {**expert_opts, "period_s": period}, time_left=None
        )
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            twin_module.warm_up(twin_env.reset())
    if dry_run:
        env = MAVLinkSwarmEnv.with_simulator(scenario, seed=seed, **kwargs)
    else:
        env = MAVLinkSwarmEnv(
            scenario, connections, base_port=base_port, host=host, seed=seed, **kwargs
        )
    with env:
        module, acting, predicts, limited = _acting(path, env, weights, exchanges)
        if planner is not None:
            module = budgeted(
                planner,
                module,
                expert_opts,
                time_left=env.clock.time_left,
                on_event=lambda kind, **detail: env.recorder.event(kind, count=False, **detail),
            )
            module.estimate = twin_module.estimate  # seeded by the warm-up above
        try:
            td = _rollout(module, acting, steps)
        except MAVLinkStartupError as err:  # nothing is left flying: say it in one paragraph
            raise ConfigError(f"{err}; check the vehicles and the connections") from None
    groups = scenario.group_names
    twin = _rollout(twin_module, twin_env, td.shape[0], td[0]["state"].unsqueeze(0))
    twin_env.close()
    gap, replayed = _open_loop(env_cfg, td, log, box, env.period)
    periods = torch.tensor(env.periods) if env.periods else torch.zeros(1)
    status = env.status()
    score = {
        "checkpoint": None if path is None else str(path),
        "policy": "scripted" if path is None else "checkpoint",
        "algorithm": label,
        "dry_run": dry_run,
        "steps": td.shape[0],
        "objectives": list(scenario.objective_names),
        "flight_return": _team_return(td, groups),
        "simulated_return": _team_return(twin, groups),
        "replayed_return": _team_return(replayed, groups),
        "sim_to_real": gap,
        "exchanges_per_step": exchanges if predicts else None,
        "weight_odes_limited": limited,
        "failsafes": status["failsafes"],
        "ignored_messages": status["ignored"],
        "period_s": {
            "target": env.period,
            "p50": float(periods.median()),
            "p99": float(periods.quantile(0.99)),
        },
        "expert": _expert_summary(expert_opts, module if planned else None, twin_module),
        "files": {k: str(out / v) for k, v in DEPLOY_FILES.items()},
    }
    score = to_jsonable(score)
    (out / DEPLOY_FILES["score"]).write_text(json.dumps(score, indent=2))
    _plot(td, scenario, out / DEPLOY_FILES["trajectories"], label, dry_run)
    return score


def _expert_summary(options: Mapping[str, Any], actor: Any, twin: Any) -> dict[str, Any]:
    """The expert's budget and its counts (calls, fallbacks, overruns, latencies) in the flight,
    and in the simulated twin (``"simulated"``: the same rule on a fixed ``period_s``)."""
    if actor is None:
        return {"kind": "none"}
    keys = ("kind", "decentralised", "samples", "horizon", "period_s", "margin_s")
    return {**{k: options[k] for k in keys}, **actor.counts(), "simulated": twin.counts()}


def _plot(td, scenario, path: Path, algo: str, dry_run: bool) -> None:
    from cimorl.plots import plot_trajectories

    pos = torch.cat([td["state", "pos"], td["next", "state", "pos"][-1:]])  # [T + 1, (T,) n, d]
    teams = None
    if pos.ndim == 4:
        teams = torch.arange(pos.shape[1]).repeat_interleave(pos.shape[2])
    where = "simulated vehicles (dry run)" if dry_run else "MAVLink vehicles"
    plot_trajectories(
        pos.reshape(pos.shape[0], -1, pos.shape[-1]),
        path,
        scenario.regions(td[0]["state"]),
        groups=teams,
        title=f"{algo} flying {where}: {td.shape[0]} steps",
    )
