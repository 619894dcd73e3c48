"""The expert of ``cimorl-deploy expert=mppi|monts``: a planner on a checkpoint's networks and archive.

:func:`flight_planner` builds MOMPPI or MONTS with the checkpoint's own acting chain, vector
critic and Pareto archive (its utopia and nadir score the plans); :func:`budgeted` puts it behind
the policy in a :class:`~cimorl.experts.BudgetedExpertActor`, so that it acts only on the steps
its expected latency fits (``docs/experts.md``, "The expert in the flight loop"). With
``expert.decentralised`` (the default) the planner is wrapped in a
:class:`~cimorl.experts.DecentralisedPlanner`: every vehicle plans in its own partial world from
its ``(group, "local_state")``, the privileged ``"state"`` unread; :func:`needs_local_state`
tells the caller to build its envs with ``local_state=True``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase

from cimorl._utils import scenario_of
from cimorl.errors import ConfigError
from cimorl.experts import (
    BudgetedExpertActor,
    DecentralisedPlanner,
    ExpertActor,
    ExpertPolicy,
)
from cimorl.experts.factory import PLANNER_KINDS, make_planner

__all__ = [
    "EXPERT_KINDS",
    "budgeted",
    "check_expert_options",
    "flight_planner",
    "needs_local_state",
]

#: the values of ``expert.kind`` (``none``: the policy flies alone)
EXPERT_KINDS = ("none", *PLANNER_KINDS)


def _budget_defaults() -> dict[str, Any]:
    """The shared ``expert.*`` defaults, from ``cimorl/conf/expert/_base/budget.yaml``."""
    from importlib import resources

    from omegaconf import OmegaConf

    text = resources.files("cimorl.conf").joinpath("expert/_base/budget.yaml").read_text()
    return OmegaConf.to_container(OmegaConf.create(text))


def check_expert_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` (``expert.*``) over the shared defaults, a ``ConfigError`` naming the first
    bad key."""
    opts = {**_budget_defaults(), **dict(options)}
    kind = opts.get("kind", "none")
    if kind not in EXPERT_KINDS:
        raise ConfigError(f"expert must be one of {list(EXPERT_KINDS)}, got {kind!r}")
    opts["kind"] = kind
    if kind == "none":
        return opts
    if not isinstance(opts["decentralised"], bool):
        raise ConfigError(
            f"expert.decentralised must be true or false, got {opts['decentralised']!r}"
        )
    for key in ("samples", "horizon"):
        value = opts.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(
                f"expert.{key} must be an integer >= 1 for expert={kind}, got {value!r}"
            )
    period = opts.get("period_s")
    if period is not None and not period > 0.0:
        raise ConfigError(f"expert.period_s must be > 0 s (or null: the loop's tick), got {period}")
    if not opts.get("margin_s", 0.0) >= 0.0:
        raise ConfigError(f"expert.margin_s must be >= 0 s, got {opts['margin_s']}")
    if not 0.0 < opts.get("smoothing", 0.25) <= 1.0:
        raise ConfigError(f"expert.smoothing must be in (0, 1], got {opts['smoothing']}")
    if not 0.0 < opts.get("forget", 0.99) <= 1.0:
        raise ConfigError(f"expert.forget must be in (0, 1], got {opts['forget']}")
    return opts


def flight_planner(
    state: Mapping[str, Any], env: EnvBase, options: Mapping[str, Any], source: Path | str
) -> ExpertActor:
    """The configured expert over ``env``'s scenario with a checkpoint's modules and archive.

    Args:
        state: the checkpoint, as :func:`~cimorl.training.checkpoint.load_checkpoint` read it.
        env: the env the policy flies (its scenario's pure functions are what the expert plans on).
        options: ``expert.*``, checked by :func:`check_expert_options`.
        source: the checkpoint's path, for the errors.

    Raises:
        ConfigError: the algorithm has no vector critic or acting chain to plan with, its archive
            holds no utopia, a planner option is out of range, or ``expert.decentralised`` on a
            scenario without a local state.
    """
    from cimorl.training.checkpoint import load_policy

    opts = check_expert_options(options)
    algorithm = load_policy(dict(state), env)
    name = state["config"]["algo"]["name"]
    modules = getattr(algorithm, "modules", {})
    if not modules or any(getattr(m, "critic", None) is None for m in modules.values()):
        raise ConfigError(
            f"{source}: expert={opts['kind']} plans with the policy's vector critic; algo "
            f"{name!r} has none (use a CIMORL or MOMAPPO checkpoint, or expert=none)"
        )
    archive = algorithm.archive
    if len(archive) == 0 or not bool(torch.isfinite(archive.utopia).all()):
        raise ConfigError(
            f"{source}: the checkpoint's Pareto archive holds no utopia (no values were ever "
            f"inserted): expert={opts['kind']} scores its plans by their deviation from it"
        )
    policies = {g: ExpertPolicy.from_modules(m) for g, m in modules.items()}
    gamma = float(state["config"]["algo"].get("gamma", 0.99))
    scenario = scenario_of(env)
    try:
        planner = make_planner(
            opts["kind"],
            scenario,
            policies,
            archive,
            **{k: opts[k] for k in ("samples", "horizon", "temperature", "branching", "c")},
            gamma=gamma,
            std_floor=opts["std_floor"],
            max_states=opts["max_states"],
            risk=opts["risk"],
        )
        if opts["decentralised"]:
            planner = DecentralisedPlanner(planner)
    except ValueError as err:
        raise ConfigError(f"expert={opts['kind']}: {err}") from None
    return ExpertActor(planner)


def needs_local_state(planner: ExpertActor) -> bool:
    """Whether ``planner`` reads a ``(group, "local_state")`` (its env needs ``local_state=True``)."""
    return any(isinstance(k, tuple) and k[-1] == "local_state" for k in planner.planner_keys)


def budgeted(
    planner: ExpertActor,
    policy: Any,
    options: Mapping[str, Any],
    *,
    time_left: Callable[[], float] | None,
    on_event: Callable[..., Any] | None = None,
) -> BudgetedExpertActor:
    """``policy`` then ``planner`` where it fits: ``expert.period_s`` per step, or (``null``)
    what ``time_left`` says is left of the loop's tick; ``time_left=None`` and no ``period_s``:
    no deadline (the expert acts on every step)."""
    period = options.get("period_s")
    if period is None and time_left is None:
        time_left = lambda: math.inf  # noqa: E731 - no clock: no deadline
    return BudgetedExpertActor(
        planner,
        policy,
        budget_s=period,
        time_left=None if period is not None else time_left,
        margin_s=options["margin_s"],
        smoothing=options["smoothing"],
        forget=options.get("forget", 0.99),
        on_event=on_event,
    )
