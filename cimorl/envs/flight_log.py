"""A flight's log: one JSON line per reset, step and event, enough to replay it offline.

The MAVLink face writes it (:class:`~cimorl.envs.mavlink.MAVLinkSwarmEnv`, ``log=``);
:func:`read_flight_log` reads it back and :func:`replay_rewards` recomputes the rewards from the
logged start state and measured motion with the scenario's own code, so a flight can be scored
again (or with another scenario setting) without the vehicles.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from cimorl.envs.scenario import Scenario

__all__ = ["FlightLog", "read_flight_log", "replay_rewards"]


def _plain(value: Any) -> Any:
    """JSON-ready: tensors become (nested) lists, TensorDicts dicts of lists with their dtypes."""
    if isinstance(value, TensorDictBase):
        return {
            "__tensordict__": {
                "/".join(k if isinstance(k, tuple) else (k,)): {
                    "dtype": str(v.dtype).removeprefix("torch."),
                    "value": v.tolist(),
                }
                for k, v in value.items(include_nested=True, leaves_only=True)
            },
            "batch_size": list(value.batch_size),
        }
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _tensordict(blob: dict[str, Any]) -> TensorDict:
    """The TensorDict :func:`_plain` wrote."""
    leaves = {
        tuple(name.split("/")): torch.tensor(leaf["value"], dtype=getattr(torch, leaf["dtype"]))
        for name, leaf in blob["__tensordict__"].items()
    }
    out = TensorDict({}, batch_size=blob["batch_size"])
    for key, value in leaves.items():
        out.set(key, value)
    return out


class FlightLog:
    """Appends JSON lines to ``path`` (flushed per line: a crash loses at most the last one)."""

    def __init__(self, path: Path | str, meta: dict[str, Any]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w", encoding="utf-8")
        self.write("meta", **meta)

    def write(self, kind: str, **record: Any) -> None:
        """One line ``{"kind": kind, **record}``."""
        if self._file.closed:
            return
        self._file.write(json.dumps({"kind": kind, **_plain(record)}) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def read_flight_log(path: Path | str) -> dict[str, Any]:
    """``{"meta": {...}, "episodes": [{"reset": {...}, "steps": [...]}], "events": [...]}``.

    Each reset's ``"state"`` is a TensorDict again; steps and events stay plain dicts.
    """
    out: dict[str, Any] = {"meta": {}, "episodes": [], "events": []}
    with Path(path).open(encoding="utf-8") as file:
        for number, line in enumerate(file, 1):
            try:
                record = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}: line {number} is not JSON ({err})") from None
            kind = record.pop("kind", None)
            if kind == "meta":
                out["meta"] = record
            elif kind == "reset":
                record["state"] = _tensordict(record["state"])
                out["episodes"].append({"reset": record, "steps": []})
            elif kind == "step":
                if not out["episodes"]:
                    raise ValueError(f"{path}: line {number}: a step before any reset")
                out["episodes"][-1]["steps"].append(record)
            elif kind == "event":
                out["events"].append(record)
            else:
                raise ValueError(f"{path}: line {number} has an unknown kind {kind!r}")
    return out


def replay_rewards(log: dict[str, Any], scenario: Scenario) -> list[dict[str, torch.Tensor]]:
    """Per episode, each group's rewards ``[T, n, K]`` recomputed from the logged motion.

    The scenario's :meth:`~cimorl.envs.scenario.Scenario.events` and
    :meth:`~cimorl.envs.scenario.Scenario.reward` run on the logged start state and, step by step,
    on the measured arena positions and velocities: what the flight was scored with.
    """
    episodes = []
    for episode in log["episodes"]:
        state = episode["reset"]["state"]
        rewards: dict[str, list[torch.Tensor]] = {g: [] for g in scenario.group_names}
        for step in episode["steps"]:
            pos = torch.tensor(step["pos"], dtype=state["pos"].dtype)
            moved = TensorDict(
                {
                    "pos": pos,
                    "vel": torch.tensor(step["vel"], dtype=state["vel"].dtype),
                    "step_count": torch.tensor(step["step"], dtype=state["step_count"].dtype),
                },
                batch_size=[],
            )
            new = scenario.events(state, moved)
            for g, r in scenario.reward(state, new).items():
                rewards[g].append(r)
            state = new
        episodes.append({g: torch.stack(r) if r else torch.empty(0) for g, r in rewards.items()})
    return episodes
