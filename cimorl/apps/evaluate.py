"""``cimorl-eval``: evaluate a ``cimorl-train`` checkpoint (``python -m cimorl.apps.evaluate``).

Run ``cimorl-eval checkpoint=outputs/.../checkpoint.pt``. Options: ``out=DIR`` (default
``outputs/eval/<date>/<time>``), ``eval_weights=N`` (the first N weights of w*), ``seed=S`` (env
seed of the evaluation), ``device=cpu`` and ``ref_point=[...]`` (hypervolume reference point, in
the normalised units: 0 is the random policy). The output dir gets ``metrics.json``,
``front.png``, ``critic_front.png``, ``normalised_returns.png``, ``trajectories.png`` and
``weights.png``
(``docs/evaluation.md``); ``team_sizes=[5,10,20]`` also runs the policy with those agents per team
(``team_sizes.{json,csv,md,png}``, ``docs/attack_defend.md``).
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
from cimorl.training import evaluate_checkpoint, evaluate_team_sizes

__all__ = ["main"]

log = logging.getLogger(__name__)


@hydra.main(version_base="1.3", config_path="pkg://cimorl.conf", config_name="eval")
def _app(cfg: DictConfig) -> None:
    out = Path(HydraConfig.get().runtime.output_dir)
    with one_paragraph_errors(log, "cimorl-eval"):
        overrides = {
            name: cfg[key]
            for key, name in (
                ("eval_weights", "eval_weights"),
                ("seed", "eval_seed"),
                ("actions", "eval_actions"),
            )
            if cfg[key] is not None
        }
        if cfg.device is not None:
            overrides["device"] = cfg.device
        ref = None if cfg.ref_point is None else OmegaConf.to_container(cfg.ref_point)
        r = evaluate_checkpoint(cfg.checkpoint, out, ref_point=ref, **overrides)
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
        f"{len(r['returns'])} weights, seed {r['eval_seed']}, {r['eval_actions']} actions)"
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
    """Console entry: ``cimorl-eval checkpoint=PATH [out=DIR] [eval_weights=N] [seed=S]``."""
    register_configs()
    problem = creatable_run_dir("eval", sys.argv[1:])
    if problem is not None:
        log.error("cimorl-eval: %s: choose another out=", problem)
        raise SystemExit(EXIT_CONFIG)
    _app()


if __name__ == "__main__":
    main()
