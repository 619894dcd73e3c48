"""``cimorl-eval``: evaluate a ``cimorl-train`` checkpoint (``python -m cimorl.apps.evaluate``).

Run ``cimorl-eval checkpoint=outputs/.../checkpoint.pt``, or ``cimorl-eval policy=scripted
env=resource`` for the scenario's scripted controller (no checkpoint; ``env.options...`` as
``cimorl-train`` takes them; ``script={preference: 0.5}`` sets the controller's own
arguments). Options: ``out=DIR`` (default ``outputs/eval/<date>/<time>``),
``eval_weights=N`` (the first N weights of w*), ``episodes=E`` (starts per weight), ``seed=S``
(env seed of the evaluation), ``device=cpu`` and ``ref_point=[...]`` (hypervolume reference
point, in the normalised units: 0 is the random policy). The output dir gets ``metrics.json``,
``front.png``, ``critic_front.png``, ``normalised_returns.png``, ``trajectories.png`` and
``weights.png``
(``docs/evaluation.md``; ``plots=false``: ``metrics.json`` only); ``team_sizes=[5,10,20]`` also runs the policy with those agents per team
(``team_sizes.{json,csv,md,png}``, ``docs/attack_defend.md``).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from cimorl.apps._errors import EXIT_CONFIG, creatable_run_dir, one_paragraph_errors
from cimorl.apps.config import register_configs
from cimorl.errors import ConfigError
from cimorl.training import evaluate_checkpoint, evaluate_scripted, evaluate_team_sizes

__all__ = ["main"]

log = logging.getLogger(__name__)


@hydra.main(version_base="1.3", config_path="pkg://cimorl.conf", config_name="eval")
def _app(cfg: DictConfig) -> None:
    out = Path(HydraConfig.get().runtime.output_dir)
    with one_paragraph_errors(log, "cimorl-eval"):
        if cfg.policy == "scripted":
            r = _scripted(cfg, out)
            print(
                "\n".join(
                    [
                        f"cimorl-eval scripted controller ({_controller(r)}) on {r['env']} "
                        f"({len(r['returns'])} weights x {r['eval_episodes']} starts, seed "
                        f"{r['eval_seed']})",
                        f"  rollouts: {headline(r['rollouts'])}",
                        f"  {r['note']}",
                        f"  outputs in {out}",
                    ]
                )
            )
            return
        _check_checkpoint_options(cfg)
        overrides = {
            name: cfg[key]
            for key, name in (
                ("eval_weights", "eval_weights"),
                ("episodes", "eval_episodes"),
                ("seed", "eval_seed"),
                ("actions", "eval_actions"),
            )
            if cfg[key] is not None
        }
        if cfg.device is not None:
            overrides["device"] = cfg.device
        ref = None if cfg.ref_point is None else OmegaConf.to_container(cfg.ref_point)
        env_options = cfg.env_options  # checked by evaluate_checkpoint
        if isinstance(env_options, DictConfig):
            env_options = OmegaConf.to_container(env_options, resolve=True)
        r = evaluate_checkpoint(
            cfg.checkpoint,
            out,
            ref_point=ref,
            plots=cfg.plots,
            env_options=env_options,
            **overrides,
        )
        scaling = None
        if cfg.team_sizes is not None:
            scaling = evaluate_team_sizes(
                cfg.checkpoint,
                list(cfg.team_sizes),
                out,
                eval_weights=cfg.eval_weights,
                eval_seed=cfg.seed,
                eval_actions=cfg.actions,
            )
    lines = [
        f"cimorl-eval {r['algo']} on {r['env']} ({r['frames']} frames, "
        f"{len(r['returns'])} weights x {r['eval_episodes']} starts, seed {r['eval_seed']}, "
        f"{r['eval_actions']} actions; bounds {r['bounds_source']})"
    ]
    for part in ("rollouts", "critic"):
        if r[part] is not None:
            lines.append(f"  {part + ':':9} {headline(r[part])}")
    stability = r.get("stability") or {}
    if "margin" in stability:
        verdict = "contracting" if stability["verdict"] else "not certified"
        lines.append(
            f"  stability: small-gain margin {stability['margin']:.3g} ({verdict}; "
            "docs/stability.md)"
        )
    if scaling is not None:
        lines.append(f"  team sizes (trained at {scaling['trained_size']}):")
        for size, values, cut in zip(
            scaling["sizes"], scaling["normalised_returns"], scaling["disconnection"], strict=True
        ):
            returns = ", ".join(f"{v:+.3f}" for v in values)
            lines.append(f"    {size:3d} per team: returns [{returns}], disconnected {cut:.1%}")
    print("\n".join([*lines, f"  outputs in {out}"]))


#: what ``cimorl-eval policy=...`` accepts
POLICIES = ("checkpoint", "scripted")


def _check_checkpoint_options(cfg: DictConfig) -> None:
    """``policy=checkpoint`` needs a checkpoint and takes no env (the checkpoint brings its own)."""
    if cfg.policy not in POLICIES:
        raise ConfigError(f"policy must be one of {list(POLICIES)}, got {cfg.policy!r}")
    if cfg.checkpoint is None:
        raise ConfigError(
            "checkpoint is required (a cimorl-train checkpoint.pt: checkpoint=PATH), or "
            "policy=scripted env=... for the scenario's scripted controller"
        )
    given = [o for o in HydraConfig.get().overrides.task if o.split("=")[0].lstrip("+~") == "env"]
    given += [o for o in HydraConfig.get().overrides.task if o.startswith(("env.", "+env."))]
    if given or cfg.weights_seed is not None:
        raise ConfigError(
            f"{(given or ['weights_seed'])[0]!r} is for policy=scripted: a checkpoint brings its "
            "own env and weights"
        )
    if cfg.script:
        raise ConfigError(
            f"script={OmegaConf.to_container(cfg.script)} is for policy=scripted (the scripted "
            "controller's arguments): a checkpoint's policy has none"
        )


def _training_defaults() -> dict[str, Any]:
    """cimorl-train's defaults of what a scripted evaluation needs (``conf/experiment``, ``algo``)."""
    conf = resources.files("cimorl.conf")
    x = OmegaConf.load(conf.joinpath("experiment", "default.yaml"))
    a = OmegaConf.load(conf.joinpath("algo", "_base", "ppo.yaml"))
    return {
        "eval_weights": x.eval_weights,
        "episodes": x.final_eval_episodes,
        "seed": x.eval_seed,
        "weights_seed": x.weights_seed,
        "num_eval_weights": a.num_eval_weights,
        "gamma": a.gamma,
        "rho": a.rho,
        "device": x.device,
    }


def _scripted(cfg: DictConfig, out: Path) -> dict[str, Any]:
    """``policy=scripted``: the scripted controller of ``cfg.env`` (no checkpoint)."""
    if cfg.env_options is not None:
        raise ConfigError(
            "env_options= is for a checkpoint (options over its run's env); with "
            "policy=scripted set the env's own, e.g. +env.options.keep_range=0.9"
        )
    refused = [k for k in ("checkpoint", "team_sizes", "actions") if cfg[k] is not None]
    if refused:
        raise ConfigError(
            f"{refused[0]}= does not apply to policy=scripted (the scenario's scripted controller "
            "is deterministic and needs no checkpoint)"
        )
    if cfg.script is not None and not isinstance(cfg.script, Mapping):
        raise ConfigError(
            "script must be a mapping of the scripted controller's arguments (e.g. "
            f"script={{preference: 0.5}}) or null, got {cfg.script!r}"
        )
    d = _training_defaults()
    given = {k: cfg[k] for k in ("eval_weights", "episodes", "seed", "weights_seed", "device")}
    d.update({k: v for k, v in given.items() if v is not None})
    ref = None if cfg.ref_point is None else OmegaConf.to_container(cfg.ref_point)
    return evaluate_scripted(
        OmegaConf.to_container(cfg.env, resolve=True),
        out,
        eval_weights=int(d["eval_weights"]),
        episodes=int(d["episodes"]),
        seed=int(d["seed"]),
        weights_seed=int(d["weights_seed"]),
        num_eval_weights=int(d["num_eval_weights"]),
        gamma=float(d["gamma"]),
        rho=float(d["rho"]),
        ref_point=ref,
        device=str(d["device"]),
        plots=cfg.plots,
        script=None if cfg.script is None else OmegaConf.to_container(cfg.script, resolve=True),
    )


def _controller(r: dict[str, Any]) -> str:
    """The controller's class and the options it was given: ``ResourceHeuristic, preference=0.5``."""
    return ", ".join([r["controller"], *(f"{k}={v}" for k, v in r["script"].items())])


def headline(m: dict) -> str:
    """One front's metrics in words: a one-point front or a zero volume says what it means."""
    text = f"expected utility {m['expected_utility']:.4g}, "
    if "expected_utility_conditioned" in m:  # rollouts: what the policy does at each weight
        text += f"of the conditioned policy {m['expected_utility_conditioned']:.4g}, "
    if m["cardinality"] < 2:
        text += "one non-dominated point (a degenerate front: no trade-off across the weights)"
    else:
        text += f"{m['cardinality']} non-dominated points"
    if m["hypervolume"] > 0:
        return f"hypervolume {m['hypervolume']:.4g}, {text}"
    return f"hypervolume 0 (no point beats the reference point on every objective), {text}"


def main() -> None:
    """Console entry: ``cimorl-eval checkpoint=PATH | policy=scripted env=NAME [out=DIR] ...``."""
    register_configs()
    problem = creatable_run_dir("eval", sys.argv[1:])
    if problem is not None:
        log.error("cimorl-eval: %s: choose another out=", problem)
        raise SystemExit(EXIT_CONFIG)
    _app()


if __name__ == "__main__":
    main()
