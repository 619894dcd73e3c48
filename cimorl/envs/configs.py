"""Sizes and constants of the scenarios, validated upfront (types, ranges, memory estimates).

Each config is a frozen dataclass whose defaults are the paper's; ``__post_init__`` refuses a
field of the wrong type, NaN / inf, an inconsistent layout, or sizes whose tensors would be too
large (:func:`~cimorl.envs._common.check_sizes`), naming the field and the value.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import torch

from cimorl.envs._common import check_config_fields, check_sizes
from cimorl.envs._geometry import PairDifference

__all__ = ["AttackDefendConfig", "ResourceAssignmentConfig"]


@dataclass(frozen=True)
class ResourceAssignmentConfig:
    """Sizes and constants of the multi-resource assignment scenario (defaults: the paper's).

    Supplies and demands are either given (``supply`` [N][r], ``demand`` [K][r], fixed for every
    episode) or drawn at each reset: every agent carries ``randint(0, max_supply]`` units of one
    random type (at least one unit), every unit is owed to a random consumer, and each consumer
    demands ``randint(0, extra_demand)`` more units of each type, so total supply <= total demand
    per type by construction.

    Every field is type-checked (an ``int`` field refuses ``2.5`` or ``"8"``, a ``float`` field
    NaN and inf), and sizes whose tensors would exceed the limits of
    :func:`~cimorl.envs._common.check_sizes` are refused upfront (:meth:`estimated_bytes`).
    """

    n_agents: int = 5
    n_resources: int = 3
    n_consumers: int = 4
    dim: int = 2
    max_steps: int = 250
    sensing_radius: float = 1.0  # rho: who an agent sees
    comm_range: float = 1.0  # who an agent hears (the adjacency S)
    # a link guard in each vehicle's controller: beyond this distance from its nearest sensed
    # teammate, a reference that leads farther from it is replaced by that teammate's position
    # (the scripted controller's rule, applied to any policy's action); None: off (the paper)
    keep_range: float | None = None
    # reward constants (Appendix)
    rw_delivery: float = 15.0  # RW_ik
    consumer_radius: float = 0.2  # R_k
    beta: float = 0.1
    rw_collision: float = 15.0  # RW_cl
    collision_radius: float = 0.05  # R_cl
    gamma_collision: float = 0.1  # gamma_cl
    rw_connectivity: float = 0.4  # RW_co
    # episode generation
    supply: tuple[tuple[int, ...], ...] | None = None
    demand: tuple[tuple[int, ...], ...] | None = None
    max_supply: int = 1
    extra_demand: int = 1
    spawn_extent: float = 0.5  # agents start uniform in [-spawn_extent, spawn_extent]^dim
    consumer_extent: float = 0.8  # consumers sit uniform in [-consumer_extent, consumer_extent]^dim
    sd_eps: float = 1e-6  # epsilon of sd_ik
    terminate_on_completion: bool = False  # end the episode once nothing deliverable is left
    # dynamics (Appendix: 20 Hz, kp = 7, kd = 5)
    kp: float = 7.0
    kd: float = 5.0
    dt: float = 0.05

    def __post_init__(self) -> None:
        check_config_fields(self)
        for name in ("n_agents", "n_resources", "n_consumers", "max_steps", "max_supply"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_agents < 2:
            raise ValueError(
                f"n_agents must be >= 2 (collision and connectivity), got {self.n_agents}"
            )
        if self.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.dim}")
        if self.n_resources > 62:
            raise ValueError(
                f"n_resources must be <= 62 (resource types are packed as bits of one int64), "
                f"got {self.n_resources}"
            )
        if self.extra_demand < 0:
            raise ValueError(f"extra_demand must be >= 0, got {self.extra_demand}")
        for name in ("sensing_radius", "comm_range", "consumer_radius", "collision_radius"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        reach = min(self.sensing_radius, self.comm_range)
        if self.keep_range is not None and (
            isinstance(self.keep_range, bool)
            or not isinstance(self.keep_range, numbers.Real)
            or not 0 < self.keep_range < reach
        ):
            raise ValueError(
                f"keep_range must be None or a number in (0, min(sensing_radius, comm_range) = "
                f"{reach}) (a link is kept before it breaks), got {self.keep_range!r}"
            )
        if (self.supply is None) != (self.demand is None):
            raise ValueError("give both 'supply' and 'demand', or neither (then they are drawn)")
        check_sizes(type(self).__name__, *self.estimated_bytes(), "n_agents or n_consumers")
        if self.supply is not None:
            for name in ("supply", "demand"):
                _check_counts(name, getattr(self, name))
            so = torch.tensor(self.supply, dtype=torch.int64)
            de = torch.tensor(self.demand, dtype=torch.int64)
            if so.shape != (self.n_agents, self.n_resources):
                raise ValueError(
                    f"supply has shape {tuple(so.shape)}, expected (n_agents, n_resources) = "
                    f"({self.n_agents}, {self.n_resources})"
                )
            if de.shape != (self.n_consumers, self.n_resources):
                raise ValueError(
                    f"demand has shape {tuple(de.shape)}, expected (n_consumers, n_resources) = "
                    f"({self.n_consumers}, {self.n_resources})"
                )
            if (so < 0).any() or (de < 0).any():
                raise ValueError("supply and demand must be non-negative integers")
            total_so, total_de = so.sum(0), de.sum(0)
            if (total_so > total_de).any():
                raise ValueError(
                    "total supply must not exceed total demand for any resource type (the paper's "
                    f"assumption for a unique allocation): supply per type {total_so.tolist()} > "
                    f"demand per type {total_de.tolist()}"
                )

    def estimated_bytes(self) -> tuple[int, int]:
        """``(per env, fixed tables)``: estimated bytes of one env's state + observation + step
        intermediates, and of the exact pair tables (which grow as ``n_agents**4``)."""
        n, k, r, d = self.n_agents, self.n_consumers, self.n_resources, self.dim
        pairs = n * (n - 1)
        floats = 4 * n * d + k * d + 4 * pairs * d + pairs + 3 * n * k * d + 2 * n * k * r
        per_env = 4 * floats + 8 * (n * r + k * r + 3 * n * k * r) + 2 * pairs + n * k
        tables = (
            PairDifference.table_bytes(n, pairs, d)
            + PairDifference.table_bytes(n + k, n * k, d)
            + PairDifference.table_bytes(n + k, n * k, r)
        )
        return per_env, tables


def _check_counts(name: str, rows: Any) -> None:
    """``supply`` / ``demand`` must be rows of integers (their signs are checked by the caller)."""
    try:
        values = [v for row in rows for v in row]
    except TypeError as err:
        raise ValueError(f"{name} must be rows of integers, got {rows!r}") from err
    bad = [v for v in values if not isinstance(v, numbers.Integral) or isinstance(v, bool)]
    if bad:
        raise ValueError(f"{name} must hold integers, got {bad[0]!r} in {rows!r}")


@dataclass(frozen=True)
class AttackDefendConfig:
    """Sizes and constants of the multi-team attackers-defenders scenario (defaults: the paper's).

    The home regions must not overlap (``2 home_distance sin(pi / T) > 2 home_radius``) and must
    lie inside the box (``home_distance + home_radius <= 1``). Every field is type-checked (an
    ``int`` field refuses ``2.5`` or ``"8"``, a ``float`` field NaN and inf), and sizes whose
    tensors would exceed the limits of :func:`~cimorl.envs._common.check_sizes` (the pairwise
    ``[T n, T n]`` matrices) are refused upfront (:meth:`estimated_bytes`).
    """

    n_teams: int = 4  # T
    n_agents: int = 5  # n, agents per team
    dim: int = 2
    max_steps: int = 250
    sensing_radius: float = 1.0  # rho: who an agent sees
    comm_range: float = 1.0  # who an agent hears (the adjacency S)
    destroy_radius: float = 0.1  # R: opposing agents closer than this destroy each other
    # home regions: centres on a circle, at angles 2 pi t / T
    home_distance: float = 0.7
    home_radius: float = 0.25
    spawn_extent: float = 0.15  # agents start uniform in a cube of this half-side around home
    # every episode turns the teams round the circle by a random number of seats (team t owns
    # the home at angle 2 pi (t + k) / T, k uniform per env; the cyclic order is kept), so a
    # team trained in one seat against scripts meets every seat a rotated match gives it
    random_seats: bool = False
    # reward constants (Appendix)
    rw_attack: float = 1.0  # rw_ik
    rw_defence: float = 1.0  # -rw_is
    rw_collision: float = 20.0  # -rw_i
    collision_radius: float = 0.05
    # dynamics (Appendix: 20 Hz, kp = 7, kd = 5)
    kp: float = 7.0
    kd: float = 5.0
    dt: float = 0.05

    def __post_init__(self) -> None:
        check_config_fields(self)
        if self.n_teams < 2:
            raise ValueError(f"n_teams must be >= 2 (one opponent at least), got {self.n_teams}")
        for name in ("n_agents", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.dim}")
        check_sizes(type(self).__name__, *self.estimated_bytes(), "n_teams or n_agents")
        for name in (
            "sensing_radius",
            "comm_range",
            "destroy_radius",
            "home_distance",
            "home_radius",
            "spawn_extent",
            "collision_radius",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("rw_attack", "rw_defence", "rw_collision"):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"{name} must be >= 0 (the sign is fixed), got {getattr(self, name)}"
                )
        gap = 2.0 * self.home_distance * math.sin(math.pi / self.n_teams)
        if gap <= 2.0 * self.home_radius:
            raise ValueError(
                "home regions overlap: neighbouring centres are 2 * home_distance * sin(pi / "
                f"n_teams) = {gap:.4g} apart, which must exceed 2 * home_radius = "
                f"{2.0 * self.home_radius:.4g}; increase home_distance or decrease home_radius"
            )
        if self.home_distance + self.home_radius > 1.0:
            raise ValueError(
                "home regions must lie inside the box [-1, 1]^dim: home_distance + home_radius = "
                f"{self.home_distance + self.home_radius:.4g} > 1"
            )

    def estimated_bytes(self) -> tuple[int, int]:
        """``(per env, fixed tables)``: estimated bytes of one env's state + observation + step
        intermediates (dominated by the all-pairs ``[T n, T n, dim]`` differences), and of the
        fixed ``[T n, T n]`` enemy table."""
        t, n, d = self.n_teams, self.n_agents, self.dim
        agents = t * n
        per_agent_obs = 2 * d + t * d + (n - 1) * d + (t - 1) * n * d
        floats = 2 * agents * d + t * d + agents * per_agent_obs
        floats += 2 * agents * agents * (d + 1) + 2 * agents * t * (d + 1)
        per_env = 4 * floats + 4 * agents * agents + agents * (n - 1 + (t - 1) * n)
        return per_env, agents * agents
