"""Checkpoints: written atomically, read with clear errors, and loaded onto any env.

A checkpoint holds the run's config, the algorithm's :meth:`~cimorl.algorithms.Algorithm.state_dict`
(networks once, loss buffers, the archive once, optimisers, schedules), the loop's counters and
history, and the RNG states that make a resumed run exact. :func:`load_policy` rebuilds a trained
algorithm from it onto another env (another team size, a real-vehicle env) without a logger, a
collector or touching torch's global RNG.
"""

from __future__ import annotations

import errno
import os
import zipfile
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from torchrl.envs import EnvBase

from cimorl.algorithms import Algorithm, build_algorithm
from cimorl.errors import ConfigError
from cimorl.training.envs import make_env_factory

__all__ = ["CHECKPOINT_FORMAT", "load_checkpoint", "load_policy", "save_checkpoint"]

#: the layout version written into every checkpoint
CHECKPOINT_FORMAT = 2
_REQUIRED = ("format", "config", "algorithm", "run")


def save_checkpoint(path: Path | str, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` through a temporary file and a rename (never half-written)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as err:  # a full disk, a folder made read-only
        tmp.unlink(missing_ok=True)
        if isinstance(err, RuntimeError):
            # torch's zip writer reports a full disk as "unexpected pos N vs M"
            if "unexpected pos" not in str(err) and "write" not in str(err).lower():
                raise
            err = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        reason = os.strerror(err.errno) if err.errno else str(err)
        raise OSError(
            err.errno,
            f"cannot write the checkpoint {str(path)!r}: {reason} (the partial file was "
            "removed; the previous checkpoint, if any, is intact)",
        ) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Read a ``cimorl-train`` checkpoint; a ``ConfigError`` says why a file is not one."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"checkpoint {str(path)!r} does not exist (or is not a file)")
    if not zipfile.is_zipfile(path):  # what torch.save writes
        raise ConfigError(
            f"{str(path)!r} is not a cimorl-train checkpoint (not a torch file, or truncated)"
        )
    try:  # torch.load does not check the archive's checksums: a flipped byte loads as garbage
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (OSError, zipfile.BadZipFile) as err:
        bad = f"({err})"
    if bad is not None:
        raise ConfigError(
            f"{str(path)!r} is not a readable cimorl-train checkpoint (corrupt: member {bad} "
            "fails its checksum)"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a corrupt archive fails in many ways inside torch.load
        raise ConfigError(
            f"{str(path)!r} is not a readable cimorl-train checkpoint (corrupt or truncated: "
            f"{type(err).__name__}: {err})"
        ) from None
    if not isinstance(state, dict) or any(k not in state for k in _REQUIRED):
        raise ConfigError(f"{str(path)!r} is not a cimorl-train checkpoint (no config or models)")
    if state["format"] != CHECKPOINT_FORMAT:
        raise ConfigError(
            f"{str(path)!r} has checkpoint format {state['format']}, this cimorl reads "
            f"{CHECKPOINT_FORMAT}"
        )
    return state


def load_policy(
    path: Path | str | dict[str, Any],
    env: EnvBase | None = None,
    *,
    device: torch.device | str = "cpu",
) -> Algorithm:
    """The trained algorithm of a checkpoint, rebuilt onto ``env``, ready to act and evaluate.

    The returned algorithm has ``.policy`` (acting, with ``.transforms`` to append to ``env``),
    ``.eval_policy()`` (acting from given weights), ``.critic_values`` and ``.archive``
    (utopia, ``w*``). Networks are set-based, so ``env`` may have other team sizes than the
    training env, as long as the objectives and the per-agent observation leaves match.

    Args:
        path: a checkpoint path, or a checkpoint already read by :func:`load_checkpoint`.
        env: the untransformed env to act in; default one env of the checkpoint's own config.
        device: where the networks go.

    Raises:
        ConfigError: not a checkpoint, ``env`` does not fit the trained networks, or the
            checkpoint's config names another algorithm than the one its networks belong to.
    """
    state = path if isinstance(path, dict) else load_checkpoint(path)
    config = OmegaConf.create(state["config"])
    with torch.random.fork_rng(devices=[]):  # building initialises networks: keep the user's RNG
        if env is None:
            env = make_env_factory(config.env, device)(1, 0)
        try:
            algorithm = build_algorithm(
                config.algo,
                env,
                config.model,
                seed=config.seed,
                total_iterations=max(
                    1, config.experiment.total_frames // config.algo.frames_per_batch
                ),
                device=device,
            )
        except (KeyError, ValueError, RuntimeError) as err:
            raise ConfigError(
                f"the checkpoint's algorithm cannot be built on this env: {err}"
            ) from None
    try:
        algorithm.load_state_dict(state["algorithm"], networks_only=True)
    except (KeyError, RuntimeError) as err:
        _check_same_algorithm(algorithm, state, config)
        raise ConfigError(
            f"the checkpoint's networks do not fit this env ({type(err).__name__}: "
            f"{str(err).splitlines()[0]})"
        ) from None
    _check_same_algorithm(algorithm, state, config)  # loading may skip what it has no place for
    return algorithm


def _check_same_algorithm(algorithm: Algorithm, state: dict[str, Any], config: Any) -> None:
    """Refuse a checkpoint whose saved state is not laid out as its config's algorithm's.

    A config that says one algorithm over the networks of another (a config edited or copied
    after training) would otherwise act under the config's name and drop, or lack, a network.
    The layout is the nested keys of :meth:`~cimorl.algorithms.Algorithm.state_dict`; parts a
    fresh algorithm has not filled yet (an optimiser's moments, an empty replay buffer) are
    skipped.
    """
    fresh, saved = algorithm.state_dict(), state["algorithm"]
    # loss buffers are kept per group: a policy trained against scripted teams has fewer groups
    # than the match it plays in (its shared networks fit every team); compare the common ones
    mine, theirs = fresh.get("loss_buffers"), saved.get("loss_buffers")
    if isinstance(mine, dict) and isinstance(theirs, dict):
        common = set(mine) & set(theirs)
        fresh = {**fresh, "loss_buffers": {g: v for g, v in mine.items() if g in common}}
        saved = {**saved, "loss_buffers": {g: v for g, v in theirs.items() if g in common}}
    extra, missing = _layout_difference(fresh, saved)
    if not (extra or missing):
        return
    name = config.algo.get("algorithm")
    label = config.algo.get("name", name)
    parts = []
    if extra:
        parts.append(f"it holds {_listed(extra)}, which {name} has no place for")
    if missing:
        parts.append(f"{name} needs {_listed(missing)}, which it lacks")
    raise ConfigError(
        f"the checkpoint's config says algo.algorithm={name!r} (algo={label}), but its saved "
        f"state is another algorithm's (or variant's): {'; '.join(parts)}; evaluate it with the "
        "config it was trained with"
    )


def _listed(keys: list[str], shown: int = 3) -> str:
    """The first ``shown`` keys, and how many more."""
    text = ", ".join(keys[:shown])
    return text + (f" (and {len(keys) - shown} more)" if len(keys) > shown else "")


def _layout_difference(fresh: Any, saved: Any, prefix: str = "") -> tuple[list[str], list[str]]:
    """Dotted keys only in ``saved`` and only in ``fresh`` (nested dicts and lists).

    Whole sections (a network's state dict, a replay buffer) come before single tensors, then
    the shallowest first: what is told first is the network dropped or lacking.
    """
    extra: list[tuple[str, Any]] = []
    missing: list[tuple[str, Any]] = []

    def walk(a: Any, b: Any, where: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict) and a:
            for key in sorted(set(a) | set(b), key=str):
                at = f"{where}.{key}" if where else str(key)
                if key not in a:
                    extra.append((at, b[key]))
                elif key not in b:
                    missing.append((at, a[key]))
                else:
                    walk(a[key], b[key], at)
        elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                walk(x, y, f"{where}.{i}")

    def order(found: list[tuple[str, Any]]) -> list[str]:
        ranked = sorted(found, key=lambda kv: (not isinstance(kv[1], dict), kv[0].count(".")))
        return [key for key, _ in ranked]

    walk(fresh, saved, prefix)
    return order(extra), order(missing)
