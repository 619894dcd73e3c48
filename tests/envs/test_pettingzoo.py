"""MOPettingZooWrapper (reward-shape check, done_on_any default) and keep_inactive."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
import torch
from pettingzoo import ParallelEnv
from tensordict import TensorDict

from cimorl.envs import (
    AttackDefendEnv,
    AttackDefendParallelEnv,
    MOPettingZooWrapper,
    make_pettingzoo_env,
)
from cimorl.errors import ConfigError
from cimorl.testing import ChaseParallelEnv, seeded_actions

# destructions happen along the way, the episode ends by termination within ~25 steps
SMALL_AD = dict(n_teams=3, n_agents=2, destroy_radius=0.3, home_distance=0.4, home_radius=0.1)


class ScalarRewards(ChaseParallelEnv):
    """A wrapper-like env in front of a 2-objective env that sums the rewards into a scalar."""

    def step(self, actions):
        obs, rew, term, trunc, infos = super().step(actions)
        return obs, {a: float(r.sum()) for a, r in rew.items()}, term, trunc, infos


class IndexEveryAgent:
    """A third-party-style wrapper that reads every possible agent at every step (as MOMAland's
    NormalizeReward does): a KeyError as soon as an agent leaves the dicts."""

    def __init__(self, env: ParallelEnv) -> None:
        self.env = env
        self.returns = {a: 0.0 for a in env.possible_agents}

    def reset(self, **kw):
        obs, infos = self.env.reset(**kw)
        return {a: obs[a] for a in self.env.possible_agents}, infos

    def step(self, actions):
        obs, rew, term, trunc, infos = self.env.step(actions)
        for a in self.env.possible_agents:
            self.returns[a] += float(np.sum(rew[a]))
            _ = obs[a], term[a], trunc[a]
        return obs, rew, term, trunc, infos


# ---------------------------------------------------------------- reward shapes
def test_a_reward_of_the_wrong_shape_raises():
    env = MOPettingZooWrapper(ScalarRewards(num_objectives=2), seed=0)
    td = env.reset()
    td.update(seeded_actions(env, torch.Generator().manual_seed(0)))
    with pytest.raises(
        ValueError, match=r"reward of agent 'chaser_0' has shape \(\), expected \(2,\)"
    ):
        env.step(td)


class SixRewardsForThree(ChaseParallelEnv):
    """An env whose ``reward_space`` says 3 objectives while it returns 6."""

    def __init__(self) -> None:
        super().__init__(num_objectives=6)
        box = gymnasium.spaces.Box(-np.inf, 0.0, (3,), np.float32)
        self.reward_spaces = {a: box for a in self.possible_agents}
        self.reward_space = self.reward_spaces.__getitem__


def test_rewards_that_break_the_reward_space_are_a_config_error():
    env = MOPettingZooWrapper(SixRewardsForThree(), seed=0)
    assert env.reward_spec["chaser", "reward"].shape == (3, 3)
    td = env.reset()
    td.update(seeded_actions(env, torch.Generator().manual_seed(0)))
    match = (
        r"reward of agent 'chaser_0' has shape \(6,\), expected \(3,\) "
        r"\(SixRewardsForThree.reward_space\('chaser_0'\).shape\)"
    )
    with pytest.raises(ConfigError, match=match):  # one paragraph in the entry points
        env.step(td)


def _own_warnings(**kwargs) -> list[str]:
    """The messages of make_pettingzoo_env's own warnings (not TorchRL's version notice)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        make_pettingzoo_env(**kwargs)
    return [str(w.message) for w in caught if "env.max_steps=" in str(w.message)]


def test_a_longer_max_steps_than_the_env_ends_at_warns_with_both_numbers():
    (text,) = _own_warnings(max_steps=300, import_path="cimorl.envs:ResourceAssignmentParallelEnv")
    assert text.startswith("env.max_steps=300, but cimorl.envs:ResourceAssignmentParallelEnv")
    assert "after 250 steps (ResourceAssignmentParallelEnv.scenario.max_steps=250)" in text
    (text,) = _own_warnings(max_steps=21, import_path="cimorl.testing:ChaseParallelEnv")
    assert "(ChaseParallelEnv.max_steps=20): episodes will last at most 20 steps" in text
    # a limit at or beyond ours is silent
    assert not _own_warnings(max_steps=250, import_path="cimorl.envs:ResourceAssignmentParallelEnv")
    assert not _own_warnings(max_steps=5, import_path="cimorl.testing:ChaseParallelEnv")
    assert not _own_warnings(
        max_steps=40, import_path="cimorl.testing:ChaseParallelEnv", kwargs={"max_steps": 40}
    )


def test_single_objective_envs_may_return_scalars():
    env = MOPettingZooWrapper(ChaseParallelEnv(num_objectives=None), seed=0)
    assert env.rollout(3)["next", "chaser", "reward"].shape == (3, 3, 1)


# ---------------------------------------------------------------- done_on_any
def test_done_on_any_defaults():
    assert (
        MOPettingZooWrapper(AttackDefendParallelEnv(**SMALL_AD), use_mask=True).done_on_any is False
    )
    assert MOPettingZooWrapper(AttackDefendParallelEnv(**SMALL_AD)).done_on_any is True
    explicit = MOPettingZooWrapper(
        AttackDefendParallelEnv(**SMALL_AD), use_mask=True, done_on_any=True
    )
    assert explicit.done_on_any is True


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_wrapped_pettingzoo_face_ends_with_the_torchrl_face(seed):
    pz = AttackDefendParallelEnv(**SMALL_AD)
    wrapped = MOPettingZooWrapper(pz, use_mask=True, seed=seed)
    native = AttackDefendEnv(num_envs=1, seed=seed, **SMALL_AD)  # the same start: same seed path
    td_w, td_n = wrapped.reset(seed=seed), native.reset()
    assert (pz.core_state == native.state).all()
    gen = torch.Generator().manual_seed(seed)
    destroyed_before_end = False
    for t in range(1, 100):
        act = seeded_actions(wrapped, gen)
        td_w = wrapped.step(td_w.update(act))["next"]
        td_n = native.step(td_n.update(act.unsqueeze(0)))["next"]
        assert bool(td_w["done"]) == bool(td_n["done"]), t
        if bool(td_n["done"]):
            break  # (the PettingZoo face empties `agents` at the end: all masked)
        for g in native.scenario.group_names:
            assert torch.equal(td_w[g, "mask"], td_n[g, "mask"][0]), (t, g)
        destroyed_before_end |= not native.state["alive"].all()
    assert destroyed_before_end and bool(td_n["terminated"]) and t < 100


# ---------------------------------------------------------------- keep_inactive
def test_keep_inactive_serves_a_wrapper_that_indexes_every_agent():
    env = AttackDefendParallelEnv(keep_inactive=True, **SMALL_AD)
    plain = AttackDefendParallelEnv(**SMALL_AD)
    wrapper = IndexEveryAgent(env)
    wrapper.reset(seed=1)
    plain.reset(seed=1)
    rng = np.random.default_rng(0)
    dead: set[str] = set()
    steps = 0
    while env.agents:
        assert env.agents == env.possible_agents
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
        inactive = {a: np.full(2, np.nan, np.float32) for a in dead}  # ignored, not checked
        obs, rew, term, trunc, _ = wrapper.step({**actions, **inactive})
        plain.step({a: actions[a] for a in plain.agents})
        assert (env.core_state == plain.core_state).all()  # the same episode as without it
        for a in dead:
            assert term[a] and not obs[a].any() and not rew[a].any()
        dead |= {a for a in env.possible_agents if term[a] and not trunc[a]}
        steps += 1
    assert 0 < len(dead) and steps < SMALL_AD.get("max_steps", 250)
    # without keep_inactive the same wrapper fails once an agent is removed
    failing = IndexEveryAgent(AttackDefendParallelEnv(**SMALL_AD))
    failing.reset(seed=1)
    rng = np.random.default_rng(0)
    with pytest.raises(KeyError):
        for _ in range(steps):
            failing.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in failing.env.agents})


def test_pettingzoo_face_branches_from_a_given_state():
    pz = AttackDefendParallelEnv(**SMALL_AD)
    pz.reset(seed=0)
    rng = np.random.default_rng(0)
    pz.step({a: rng.uniform(-1, 1, 2) for a in pz.agents})
    saved = pz.core_state.clone()
    actions = [{a: rng.uniform(-1, 1, 2) for a in pz.possible_agents} for _ in range(4)]
    first = [pz.step({a: act[a] for a in pz.agents}) for act in actions if pz.agents]
    other = AttackDefendParallelEnv(**SMALL_AD)
    other.reset(seed=99, options={"state": saved})
    again = [other.step({a: act[a] for a in other.agents}) for act in actions if other.agents]
    for (o1, r1, *_), (o2, r2, *_) in zip(first, again, strict=True):
        assert o1.keys() == o2.keys() and all(np.array_equal(o1[a], o2[a]) for a in o1)
        assert all(np.array_equal(r1[a], r2[a]) for a in r1)
    assert isinstance(saved, TensorDict)
