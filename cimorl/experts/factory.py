"""One place that builds a sampling planner by name: training's and the flight's experts agree."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from cimorl.experts._base import ExpertPolicy, Planner
from cimorl.experts.momppi import MOMPPI
from cimorl.experts.monts import MONTS
from cimorl.objectives.pareto import ParetoArchive

__all__ = ["PLANNER_KINDS", "make_planner"]

#: the planners :func:`make_planner` builds (``samples`` is MPPI's T, MONTS's simulations)
PLANNER_KINDS = ("mppi", "monts")


def make_planner(
    kind: str,
    scenario,
    policies: Mapping[str, ExpertPolicy],
    archive: ParetoArchive,
    *,
    samples: int,
    horizon: int,
    temperature: float,
    branching: int,
    c: Sequence[float],
    gamma: float,
    std_floor: float,
    max_states: int,
    risk: float,
) -> Planner:
    """:class:`MOMPPI` (``kind="mppi"``) or :class:`MONTS` (``"monts"``) on ``scenario``.

    Raises:
        ValueError: an unknown ``kind``, or a value the planner refuses (it names it).
    """
    common = dict(gamma=gamma, std_floor=std_floor, max_states=max_states, risk=risk)
    if kind == "mppi":
        return MOMPPI(
            scenario,
            policies,
            archive,
            samples=samples,
            horizon=horizon,
            temperature=temperature,
            **common,
        )
    if kind == "monts":
        return MONTS(
            scenario,
            policies,
            archive,
            simulations=samples,
            horizon=horizon,
            branching=branching,
            c=tuple(c),
            **common,
        )
    raise ValueError(f"planner kind must be one of {PLANNER_KINDS}, got {kind!r}")
