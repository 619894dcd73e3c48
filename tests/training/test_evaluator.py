"""Normalisation bounds and the evaluator: honest metrics that move when what users care about moves."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cimorl.apps.env_demo import greedy_action
from cimorl.envs import ResourceAssignmentEnv
from cimorl.metrics import pareto_metrics
from cimorl.training import ReturnBounds, compute_bounds, evaluate_fixed_weights, make_env_factory

ENV = {"_target_": "cimorl.envs:ResourceAssignmentEnv", "max_steps": 40, "options": {"n_agents": 4}}


@pytest.fixture(scope="module")
def bounds() -> ReturnBounds:
    return compute_bounds(make_env_factory(ENV), max_steps=40, seed=3, episodes=3, gamma=0.99)


def test_bounds_are_reproducible_and_leave_the_global_rng_alone(bounds):
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    again = compute_bounds(make_env_factory(ENV), max_steps=40, seed=3, episodes=3, gamma=0.99)
    assert torch.equal(torch.rand(3), expected)
    assert again.to_dict() == bounds.to_dict()
    assert ReturnBounds.from_dict(bounds.to_dict()).to_dict() == bounds.to_dict()
    other = compute_bounds(make_env_factory(ENV), max_steps=40, seed=4, episodes=3, gamma=0.99)
    assert not np.array_equal(other.low, bounds.low)  # other starts, other random returns


def test_low_is_the_random_policy_high_the_analytic_best_and_a_heuristic_lies_between(bounds):
    assert bounds.sources[:4] == ["analytic"] * 4  # deliveries
    np.testing.assert_array_equal(bounds.high[-2:-1], [0.0])  # collision: at best no penalty
    normalised = bounds.normalise(np.stack([bounds.low, bounds.high]))
    np.testing.assert_allclose(normalised, [[0.0] * 6, [1.0] * 6], atol=1e-12)
    # random agents never break connectivity here: keeping it scores 1 (not 0, which would zero
    # every hypervolume), and each raw unit lost below the best costs one normalised unit
    assert bounds.sources[-1].endswith("reached at random: low = high - 1")
    np.testing.assert_array_equal([bounds.low[-1], bounds.high[-1]], [-1.0, 0.0])
    assert bounds.normalise(np.array([0.0] * 5 + [-2.5]))[-1] == -1.5

    class Greedy(torch.nn.Module):  # the env demo's heuristic: fly to what you can deliver
        def forward(self, td):
            state = td["state"]
            td["agents", "action"] = greedy_action(state, state["pos"] * 0)
            return td

    make = make_env_factory(ENV)
    greedy = (
        evaluate_fixed_weights(
            lambda n: make(n, 3), Greedy(), torch.full((1, 6), 1 / 6), 40, 3, episodes=3, gamma=0.99
        )["returns"][0]
        .double()
        .numpy()
    )
    # the heuristic delivers: above the random policy, below the analytic bound, on every delivery
    assert (greedy[:4] <= bounds.high[:4] + 1e-6).all()
    assert greedy[:4].sum() > bounds.low[:4].sum()


def test_the_scripted_level_is_the_scenarios_script_from_the_same_starts(bounds):
    make = make_env_factory(ENV)
    script = make(3, 3).scenario.scripted_policy()
    own = evaluate_fixed_weights(
        lambda n: make(n, 3), script, torch.full((1, 6), 1 / 6), 40, 3, episodes=3, gamma=0.99
    )
    np.testing.assert_allclose(bounds.scripted, own["returns"][0].double().numpy())
    np.testing.assert_allclose(bounds.scripted_discounted, own["returns_discounted"][0].numpy())
    level = bounds.to_dict()["scripted_normalised"]
    np.testing.assert_allclose(level, bounds.normalise(bounds.scripted))
    assert np.all(np.asarray(level[:4]) <= 1.0 + 1e-9)  # never above the upper bound
    assert ReturnBounds.from_dict(bounds.to_dict()).to_dict() == bounds.to_dict()
    skipped = compute_bounds(
        make_env_factory(ENV), max_steps=40, seed=3, episodes=3, gamma=0.99, scripted=False
    )
    assert skipped.scripted is None and "scripted" not in skipped.to_dict()
    np.testing.assert_array_equal(skipped.low, bounds.low)  # the random level is unchanged


def test_metrics_see_five_times_fewer_collisions_and_not_noise():
    """The sensitivity the worst-case reference point lacked (HV moved 1 % for 5x fewer collisions)."""
    low = np.array([0.0, 0.0, 0.0, 0.0, -200.0, -40.0])  # a random policy's returns
    high = np.array([10.0, 10.0, 10.0, 10.0, 0.0, 0.0])
    bounds = ReturnBounds(low, high, low, high, 0.99, ["analytic"] * 6)
    rng = np.random.default_rng(0)
    weights = rng.dirichlet(np.ones(6), size=16)
    # deliveries well above random; collisions barely better than random: the lagging objective
    front = np.column_stack(
        [rng.uniform(4, 8, (8, 4)), np.full((8, 1), -170.0), rng.uniform(-10, -2, (8, 1))]
    )
    fewer = front.copy()
    fewer[:, 4] /= 5  # 5x fewer collision losses
    noisy = front + rng.normal(0, 0.01, front.shape) * (high - low)  # evaluation noise, 1 %

    def metrics(points):
        return pareto_metrics(points, weights, 0.0, bounds.pair(), reference=0.0)

    base, better, jitter = metrics(front), metrics(fewer), metrics(noisy)
    noise = abs(jitter["hypervolume"] / base["hypervolume"] - 1)
    assert better["hypervolume"] / base["hypervolume"] - 1 > 1.0 > 5 * noise
    gain = better["expected_utility"] - base["expected_utility"]
    assert gain > 2 * abs(jitter["expected_utility"] - base["expected_utility"]) and gain > 0.01


def test_the_random_policy_is_uniform_in_the_action_box_and_seeded():
    from cimorl.training import UniformRandomPolicy

    env = ResourceAssignmentEnv(num_envs=64, seed=0)
    a = UniformRandomPolicy(env.full_action_spec, seed=1)(env.reset())["agents", "action"]
    b = UniformRandomPolicy(env.full_action_spec, seed=1)(env.reset())["agents", "action"]
    assert torch.equal(a, b) and a.abs().max() <= 1.0
    assert abs(float(a.mean())) < 0.05 and float(a.std()) == pytest.approx(3**-0.5, abs=0.03)


def test_sampled_evaluation_is_seeded_differs_from_the_mean_and_leaves_the_rng_alone():
    from cimorl.modules import make_modules

    make = make_env_factory(ENV)
    env = make(1, 3)
    torch.manual_seed(0)
    policy = make_modules(env, mode=None)["agents"].acting  # weights given, as in evaluation
    weights = torch.full((2, 6), 1 / 6)

    def run(actions: str) -> torch.Tensor:
        return evaluate_fixed_weights(
            lambda n: make(n, 3), policy, weights, 20, 3, episodes=2, actions=actions
        )["returns"]

    before = torch.get_rng_state()
    sampled, again, mean = run("sample"), run("sample"), run("mean")
    assert torch.equal(torch.get_rng_state(), before)  # training's RNG stream is untouched
    assert torch.equal(sampled, again)  # seeded: every evaluation draws the same actions
    assert not torch.allclose(sampled, mean)  # the draws are not the mean action
    with pytest.raises(
        ValueError, match="actions must be one of \\['mean', 'sample'\\], got 'mode'"
    ):
        run("mode")
