"""BudgetedExpertActor: the expert acts only when its expected latency fits the time left.

A fake clock that only the fake planner advances makes every latency exact, so no test depends
on how busy the machine is.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from cimorl.experts import BudgetedExpertActor, ExpertActor

N, DIM, K = 2, 2, 2


class Clock:
    """A timer that moves only when told to."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class SlowPlanner:
    """Plans ``expert_loc = 1`` and advances ``clock`` by the next of ``latencies`` per call."""

    groups = ("agents",)

    def __init__(self, clock: Clock, latencies, in_keys=("state",)) -> None:
        self.clock, self.latencies, self.seen = clock, list(latencies), []
        self.in_keys = list(in_keys)

    def __call__(self, state, weights):
        self.seen.append(state)
        self.clock.now += self.latencies.pop(0)
        loc = torch.ones(*weights["agents"].shape[:-1], DIM)
        return TensorDict(
            {"agents": {"expert_loc": loc, "expert_scale": 0.1 * loc}}, batch_size=loc.shape[:-2]
        )


def policy(clock: Clock, cost: float = 0.0) -> TensorDictModule:
    """The fallback: action 0, fixed weights; advances the clock by ``cost`` (its own time)."""

    def act(pos):
        clock.now += cost
        return torch.zeros_like(pos), torch.full((*pos.shape[:-1], K), 1 / K)

    return TensorDictModule(
        act, in_keys=[("agents", "pos")], out_keys=[("agents", "action"), ("agents", "weights")]
    )


def step_td() -> TensorDict:
    state = TensorDict({"pos": torch.zeros(N, DIM)}, [])
    return TensorDict({"state": state, "agents": {"pos": torch.zeros(N, DIM)}}, [])


def actor(latencies, clock=None, events=None, **kwargs):
    clock = clock or Clock()
    planner = SlowPlanner(clock, latencies)
    on_event = None if events is None else (lambda kind, **d: events.append((kind, d)))
    kwargs.setdefault("budget_s", 0.05)
    budgeted = BudgetedExpertActor(
        ExpertActor(planner), policy(clock), timer=clock, on_event=on_event, **kwargs
    )
    return budgeted, planner, clock


def test_the_expert_acts_when_its_warm_up_latency_fits_and_falls_back_when_not():
    fast, _, _ = actor([0.03, 0.01, 0.01])
    fast.warm_up(step_td())  # the second call seeds: 0.01 s
    assert fast.estimate == pytest.approx(0.01) and fast.calls == 0
    out = fast(step_td())
    assert out["agents", "action"].eq(1).all() and out["expert_acted"].item()
    assert (fast.calls, fast.fallbacks, fast.overruns) == (1, 0, 0)

    slow, planner, _ = actor([0.2, 0.2])
    slow.warm_up(step_td())
    out = slow(step_td())  # 0.2 s expected, 0.05 s budget: the policy's action, no expert call
    assert out["agents", "action"].eq(0).all() and not out["expert_acted"].item()
    assert (slow.calls, slow.fallbacks, slow.overruns) == (0, 1, 0)
    assert planner.latencies == []  # the expert was not called on the fallback step


def test_a_call_that_runs_past_the_time_left_is_an_overrun_and_raises_the_estimate():
    events = []
    budgeted, _, _ = actor([0.01, 0.01, 0.09, 0.01], events=events, smoothing=0.5)
    budgeted.warm_up(step_td())
    budgeted(step_td())  # expected 0.01, took 0.09 > 0.05: the expert acted, late
    assert (budgeted.calls, budgeted.overruns, budgeted.fallbacks) == (1, 1, 0)
    assert budgeted.estimate == pytest.approx(0.05)  # 0.5 · 0.01 + 0.5 · 0.09
    assert events == [("expert_overrun", {"latency": 0.09, "left": 0.05})]
    budgeted(step_td())  # 0.05 expected fits 0.05 exactly: acts (on time: 0.01)
    assert (budgeted.calls, budgeted.overruns) == (2, 1)
    assert budgeted.counts()["latency_max_s"] == pytest.approx(0.09)


def test_a_slow_spell_is_retried_once_the_forgotten_estimate_fits():
    """Each fallback shrinks the estimate by ``forget``: after one slow call the expert is tried
    again after ``ceil(ln(x) / -ln(forget))`` fallbacks; ``forget=1`` never tries again."""
    budgeted, planner, _ = actor([0.2, 0.01], smoothing=1.0, forget=0.5)
    budgeted(step_td())  # no estimate yet: it acts, and takes 0.2 s (an overrun)
    assert budgeted.estimate == pytest.approx(0.2) and budgeted.overruns == 1
    acted = [bool(budgeted(step_td())["expert_acted"].item()) for _ in range(3)]
    # 0.2 -> 0.1 -> 0.05 (fits 0.05): two fallbacks, then the retry, on time at 0.01 s
    assert acted == [False, False, True]
    assert (budgeted.fallbacks, budgeted.calls, budgeted.estimate) == (2, 2, pytest.approx(0.01))
    assert planner.latencies == []

    stuck, _, _ = actor([0.2], smoothing=1.0, forget=1.0)
    stuck(step_td())
    assert not any(stuck(step_td())["expert_acted"].item() for _ in range(50))
    assert stuck.estimate == pytest.approx(0.2)


def test_the_policys_time_and_the_margin_come_off_the_budget():
    clock = Clock()
    planner = SlowPlanner(clock, [0.03, 0.03])
    events = []
    budgeted = BudgetedExpertActor(
        ExpertActor(planner),
        policy(clock, cost=0.015),  # the policy takes 15 ms of the 50
        budget_s=0.05,
        margin_s=0.01,
        timer=clock,
        on_event=lambda kind, **d: events.append((kind, d)),
    )
    budgeted.warm_up(step_td(), calls=1)
    budgeted(step_td())  # 0.05 − 0.015 − 0.01 = 0.025 left < 0.03 expected
    assert budgeted.fallbacks == 1 and budgeted.calls == 0
    assert events[0][0] == "expert_fallback"
    assert events[0][1] == {"expected": 0.03, "left": pytest.approx(0.025)}


def test_the_loops_own_clock_gives_the_time_left():
    left = [0.04, 0.005]
    budgeted, _, _ = actor([0.01, 0.01, 0.01], budget_s=None, time_left=lambda: left.pop(0))
    budgeted.warm_up(step_td())
    assert budgeted(step_td())["expert_acted"].item()  # 40 ms left
    assert not budgeted(step_td())["expert_acted"].item()  # 5 ms left
    assert budgeted.counts()["fallbacks"] == 1 and budgeted.counts()["calls"] == 1


def test_without_a_warm_up_the_first_call_seeds_the_estimate_and_counts():
    budgeted, _, _ = actor([0.2, 0.2])
    budgeted(step_td())  # nothing known yet: the expert runs (and is late)
    assert (budgeted.calls, budgeted.overruns) == (1, 1) and budgeted.estimate == 0.2
    budgeted(step_td())
    assert budgeted.fallbacks == 1 and budgeted.estimate == pytest.approx(0.2 * 0.99)  # forget
    budgeted.reset_counts()
    assert budgeted.counts()["calls"] == 0 and budgeted.estimate == pytest.approx(0.198)


def test_every_step_carries_the_same_keys_whichever_acted():
    budgeted, _, _ = actor([0.01, 0.01, 0.01, 0.2, 0.2], smoothing=1.0)
    budgeted.warm_up(step_td())
    steps = [budgeted(step_td()) for _ in range(3)]  # acts, acts late (0.2), falls back
    assert [bool(s["expert_acted"]) for s in steps] == [True, True, False]
    assert all(set(s.keys(True, True)) == set(steps[0].keys(True, True)) for s in steps)
    torch.stack(steps)  # a rollout can stack them


def test_a_planner_reads_its_own_in_keys_and_a_missing_one_is_named():
    clock = Clock()
    local = SlowPlanner(clock, [0.0, 0.0], in_keys=[("agents", "local_state")])
    acting = ExpertActor(local)
    td = step_td().exclude("state")
    td.set(("agents", "local_state"), torch.zeros(N, 3))
    acting(td.set(("agents", "weights"), torch.full((N, K), 0.5)))
    assert ("agents", "local_state") in local.seen[0].keys(True) and "state" not in local.seen[0]
    with pytest.raises(ValueError, match=r"no \('agents', 'local_state'\), which the planner"):
        acting(td.exclude(("agents", "local_state")))
    with pytest.raises(ValueError, match="no privileged 'state'"):
        ExpertActor(SlowPlanner(clock, [0.0]))(td)


def test_bad_options_are_named():
    clock = Clock()
    expert, fallback = ExpertActor(SlowPlanner(clock, [])), policy(clock)
    with pytest.raises(ValueError, match="exactly one of budget_s"):
        BudgetedExpertActor(expert, fallback)
    with pytest.raises(ValueError, match="exactly one of budget_s"):
        BudgetedExpertActor(expert, fallback, budget_s=0.05, time_left=lambda: 0.05)
    with pytest.raises(ValueError, match="budget_s must be > 0"):
        BudgetedExpertActor(expert, fallback, budget_s=0.0)
    with pytest.raises(ValueError, match="margin_s must be >= 0"):
        BudgetedExpertActor(expert, fallback, budget_s=0.05, margin_s=-1)
    with pytest.raises(ValueError, match="smoothing must be in"):
        BudgetedExpertActor(expert, fallback, budget_s=0.05, smoothing=0.0)
    with pytest.raises(ValueError, match=r"forget must be in \(0, 1\], got 0"):
        BudgetedExpertActor(expert, fallback, budget_s=0.05, forget=0.0)


def test_a_warm_up_without_calls_keeps_a_seeded_estimate():
    budgeted, planner, _ = actor([0.01])
    budgeted.estimate = 0.02  # seeded elsewhere (e.g. by a twin sharing the planner)
    out = budgeted.warm_up(step_td(), calls=0)
    assert budgeted.estimate == 0.02 and planner.latencies == [0.01]  # the expert did not run
    assert out["agents", "action"].eq(0).all()
    with pytest.raises(ValueError, match="calls must be >= 0"):
        budgeted.warm_up(step_td(), calls=-1)
