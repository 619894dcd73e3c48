"""``cimorl-deploy``: a trained policy flies MAVLink vehicles; flight log, score and plot in ``out``.

Run ``cimorl-deploy checkpoint=run/checkpoint.pt --dry-run`` to fly the shipped vehicle
simulator (no vehicles needed), or give ``connections=[...]`` / ``base_port=`` for real ones
(``docs/mavlink.md``); ``cimorl-deploy --dry-run policy=scripted env=resource`` flies the
scenario's scripted controller, no checkpoint needed; ``expert=mppi`` / ``expert=monts`` plans
each step's action where the planner fits the control period. Ctrl-C lands every vehicle before
exiting.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from cimorl.apps._errors import EXIT_CONFIG, creatable_run_dir, one_paragraph_errors
from cimorl.apps.config import register_configs
from cimorl.errors import ConfigError
from cimorl.training.deployment import deploy

__all__ = ["main"]

log = logging.getLogger(__name__)


@hydra.main(version_base="1.3", config_path="pkg://cimorl.conf", config_name="deploy")
def _app(cfg: DictConfig) -> None:
    out = Path(HydraConfig.get().runtime.output_dir)
    with one_paragraph_errors(log, "cimorl-deploy"):
        plain = OmegaConf.to_container(cfg, resolve=True)
        given_env = [
            o for o in HydraConfig.get().overrides.task if o.lstrip("+~").startswith("env")
        ]
        if cfg.policy not in ("checkpoint", "scripted"):
            raise ConfigError(f"policy must be checkpoint or scripted, got {cfg.policy!r}")
        if cfg.policy == "checkpoint" and cfg.checkpoint is None:
            raise ConfigError(
                "checkpoint is required (a cimorl-train checkpoint.pt: checkpoint=PATH), or "
                "policy=scripted env=... for the scenario's scripted controller"
            )
        if cfg.policy == "checkpoint" and given_env:
            raise ConfigError(
                f"{given_env[0]!r} is for policy=scripted: a checkpoint brings its own env"
            )
        if cfg.policy == "scripted" and cfg.checkpoint is not None:
            raise ConfigError("policy=scripted flies no checkpoint: leave checkpoint= out")
        score = deploy(
            cfg.checkpoint if cfg.policy == "checkpoint" else None,
            out,
            env=plain["env"],
            dry_run=cfg.dry_run,
            connections=plain["connections"],
            host=cfg.host,
            base_port=cfg.base_port,
            steps=cfg.steps,
            seed=cfg.seed,
            weights=plain["weights"],
            exchanges=cfg.exchanges,
            arena=plain["arena"],
            mavlink=plain["mavlink"],
            expert=plain["expert"],
        )
    names = score["objectives"]
    lines = [f"{'objective':<14} {'flight':>10} {'replayed':>10} {'simulated':>10}"]
    columns = (score["flight_return"], score["replayed_return"], score["simulated_return"])
    for name, a, b, c in zip(names, *columns, strict=True):
        lines.append(f"{name:<14} {a:>10.4g} {b:>10.4g} {c:>10.4g}")
    gap = score["sim_to_real"]
    lines.append(
        "replayed: the simulated scenario stepped with the setpoints sent (position gap max "
        f"{gap['position_error_max']:.3g}, mean {gap['position_error_mean']:.3g} arena units over "
        f"{gap['scored_steps']} steps on the grid); "
        "simulated: the policy closed loop in simulation from the same start"
    )
    fails = {k: v for k, v in score["failsafes"].items() if v}
    print(
        "\n".join(lines)
        + f"\n{score['steps']} steps, period p50 {score['period_s']['p50'] * 1e3:.1f} ms"
        + f" p99 {score['period_s']['p99'] * 1e3:.1f} ms, failsafes {fails or 'none'}"
        + _expert_line(score["expert"])
        + f"\noutputs in {out}"
    )


def _expert_line(expert: dict) -> str:
    """The expert's counts for the final log line ('' when the policy flew alone)."""
    if expert["kind"] == "none":
        return ""
    p50 = expert["latency_p50_s"]
    latency = "" if p50 is None else f", latency p50 {p50 * 1e3:.1f} ms"
    return (
        f"\nexpert {expert['kind']} {expert['samples']} x {expert['horizon']} "
        f"{'decentralised' if expert['decentralised'] else 'centralised'}: acted "
        f"{expert['calls']} steps, fallback {expert['fallbacks']}, overrun "
        f"{expert['overruns']}{latency} (expected {(expert['estimate_s'] or 0.0) * 1e3:.1f} ms)"
    )


def main() -> None:
    """Console entry: ``cimorl-deploy checkpoint=PATH | policy=scripted env=NAME [--dry-run] ...``."""
    register_configs()
    sys.argv = [("dry_run=true" if a == "--dry-run" else a) for a in sys.argv]
    problem = creatable_run_dir("deploy", sys.argv[1:])
    if problem is not None:
        log.error("cimorl-deploy: %s: choose another out=", problem)
        raise SystemExit(EXIT_CONFIG)
    _app()


if __name__ == "__main__":
    main()
