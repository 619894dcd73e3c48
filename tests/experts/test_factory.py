"""make_planner: one constructor for training's and the flight's sampling experts."""

from __future__ import annotations

import pytest

from cimorl.envs import ResourceAssignmentEnv
from cimorl.experts import MOMPPI, MONTS, ExpertPolicy, make_planner
from cimorl.modules import make_resource_modules
from cimorl.objectives import ParetoArchive

OPTS = dict(
    samples=3,
    horizon=2,
    temperature=0.1,
    branching=2,
    c=[1.5, 0.5, 0.75],
    gamma=0.9,
    std_floor=0.05,
    max_states=4096,
    risk=0.5,
)


@pytest.fixture(scope="module")
def parts():
    env = ResourceAssignmentEnv(num_envs=1, seed=0)
    policies = {"agents": ExpertPolicy.from_modules(make_resource_modules(env))}
    return env.scenario, policies, ParetoArchive(env.scenario.num_objectives)


def test_each_kind_gets_its_planner_with_the_given_budget(parts):
    mppi = make_planner("mppi", *parts, **OPTS)
    monts = make_planner("monts", *parts, **OPTS)
    assert isinstance(mppi, MOMPPI) and (mppi.samples, mppi.horizon) == (3, 2)
    assert isinstance(monts, MONTS) and (monts.simulations, monts.horizon) == (3, 2)
    assert mppi.gamma == monts.gamma == pytest.approx(0.9)


def test_an_unknown_kind_is_named(parts):
    with pytest.raises(
        ValueError, match=r"planner kind must be one of \('mppi', 'monts'\), got 'x'"
    ):
        make_planner("x", *parts, **OPTS)
