"""``cimorl-match``: trained policies play attacker-defender matches, rotated over the teams.

Run ``cimorl-match checkpoints=[a/checkpoint.pt,b/checkpoint.pt,c/checkpoint.pt]`` (one per
team; any mix of algorithms; an entry ``scripted`` or ``scripted:rush=0.7`` plays the scenario's
scripted controller, and with every entry scripted the env is ``env=``, by default
``attack_defend`` with as many teams as entries). Every policy plays every team once (the
paper's scenarios a-c);
``out`` gets ``matches.md``, ``matches.csv``, ``matches.json`` and one trajectory plot per match
(``docs/attack_defend.md``).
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
from cimorl.training import run_tournament
from cimorl.training.matches import is_scripted

__all__ = ["main"]

log = logging.getLogger(__name__)


@hydra.main(version_base="1.3", config_path="pkg://cimorl.conf", config_name="match")
def _app(cfg: DictConfig) -> None:
    out = Path(HydraConfig.get().runtime.output_dir)
    with one_paragraph_errors(log, "cimorl-match"):
        weights = None if cfg.weights is None else OmegaConf.to_container(cfg.weights)
        entries = [str(c) for c in cfg.checkpoints]
        env = OmegaConf.to_container(cfg.env, resolve=True)
        given_env = [k for k in _task_keys() if k == "env" or k.startswith("env.")]
        if given_env and not all(is_scripted(c) for c in entries):
            raise ConfigError(
                "env= is used only when every entry is scripted: a checkpoint brings its own env "
                "(team_size= and max_steps= change it)"
            )
        if all(is_scripted(c) for c in entries) and not _given("env.options.n_teams"):
            env.setdefault("options", {})["n_teams"] = len(entries)  # one team per entry
        run_tournament(
            entries,
            out,
            episodes=cfg.episodes,
            seed=cfg.seed,
            max_steps=cfg.max_steps,
            team_size=cfg.team_size,
            weights=weights,
            actions=cfg.actions,
            env=env,
        )
    print((out / "matches.md").read_text() + f"outputs in {out}")


def _task_keys() -> list[str]:
    """The keys set on the command line."""
    return [o.lstrip("+~").split("=")[0] for o in HydraConfig.get().overrides.task]


def _given(key: str) -> bool:
    """``key`` was set on the command line."""
    return key in _task_keys()


def quote_options(arg: str) -> str:
    """``checkpoints=[scripted:rush=0.7,...]`` with each ``=``-holding entry quoted for Hydra.

    Hydra's list grammar takes no ``=`` in an unquoted element; the quotes let
    ``scripted:rush=0.7`` be written as is.
    """
    key, eq, value = arg.partition("=")
    if key.lstrip("+") != "checkpoints" or not eq or not (value[:1], value[-1:]) == ("[", "]"):
        return arg
    items = [v.strip() for v in value[1:-1].split(",")]
    quoted = [f"'{v}'" if "=" in v and v[:1] not in "'\"" else v for v in items]
    return f"{key}=[{','.join(quoted)}]"


def main() -> None:
    """Console entry: ``cimorl-match checkpoints=[...] [episodes=N] [seed=S] [out=DIR]``."""
    register_configs()
    sys.argv = [sys.argv[0], *(quote_options(a) for a in sys.argv[1:])]
    problem = creatable_run_dir("match", sys.argv[1:])
    if problem is not None:
        log.error("cimorl-match: %s: choose another out=", problem)
        raise SystemExit(EXIT_CONFIG)
    _app()


if __name__ == "__main__":
    main()
