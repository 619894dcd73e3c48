"""MOPettingZooWrapper (reward-shape check, done_on_any default), make_pettingzoo_env and
keep_inactive (with MOMAland's wrappers where MOMAland is installed)."""

from __future__ import annotations

import importlib
import sys
import types
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test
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
def _random_actions(env, rng) -> dict:
    return {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}


@pytest.mark.parametrize("flatten", [True, False])
def test_keep_inactive_keeps_destroyed_agents_in_play_frozen_with_zero_rewards(flatten):
    env = AttackDefendParallelEnv(keep_inactive=True, flatten=flatten, **SMALL_AD)
    plain = AttackDefendParallelEnv(flatten=flatten, **SMALL_AD)
    wrapper = IndexEveryAgent(env)
    obs, _ = wrapper.reset(seed=1)
    plain.reset(seed=1)
    rng = np.random.default_rng(0)
    frozen: dict = {}  # destroyed agent -> the observation it had last in play
    steps = 0
    while env.agents:
        assert env.agents == env.possible_agents
        last = {a: obs[a] for a in env.possible_agents}
        actions = _random_actions(env, rng)
        inactive = {a: np.full(2, np.nan, np.float32) for a in frozen}  # ignored, not checked
        obs, rew, term, trunc, _ = wrapper.step({**actions, **inactive})
        p_obs, p_rew, p_term, _, _ = plain.step({a: actions[a] for a in plain.agents})
        assert (env.core_state == plain.core_state).all()  # the same episode as without it
        frozen.update({a: last[a] for a in env.possible_agents if a not in env.active_agents})
        assert set(env.active_agents) | set(frozen) == set(env.possible_agents)
        for a in env.possible_agents:
            if a in frozen:  # in play for PettingZoo: not terminated before the episode ends
                assert not any(_leaves(rew[a])) and term[a] == (not env.agents)
                assert _equal(obs[a], frozen[a])
            else:  # an agent in play gets what it gets without the option
                assert _equal(obs[a], p_obs[a]) and np.array_equal(rew[a], p_rew[a])
                assert term[a] == p_term[a]
        steps += 1
    assert frozen and set(frozen) != set(env.possible_agents) and steps < 250
    assert all(term.values()) or all(trunc.values())  # the episode's end, for every agent
    # without keep_inactive the same wrapper fails once an agent is removed
    failing = IndexEveryAgent(AttackDefendParallelEnv(flatten=flatten, **SMALL_AD))
    failing.reset(seed=1)
    rng = np.random.default_rng(0)
    with pytest.raises(KeyError):
        for _ in range(steps):
            failing.step(_random_actions(failing.env, rng))


def _leaves(obs) -> list:
    if isinstance(obs, dict):
        return [x for v in obs.values() for x in _leaves(v)]
    return list(np.ravel(obs))


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return np.array_equal(a, b)


def test_a_frozen_observation_is_a_copy_that_wrappers_may_write_into():
    env = AttackDefendParallelEnv(keep_inactive=True, **SMALL_AD)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    while env.agents and env.active_agents == env.possible_agents:
        obs, *_ = env.step(_random_actions(env, rng))
    (dead, *_) = sorted(set(env.possible_agents) - set(env.active_agents))
    before = obs[dead].copy()
    obs[dead][:] = 123.0  # e.g. an observation-normalising wrapper working in place
    assert env.agents  # (seed 1: the episode goes on after the first destruction)
    obs, *_ = env.step(_random_actions(env, rng))
    assert np.array_equal(obs[dead], before) and before.any()


@pytest.mark.parametrize("flatten", [True, False])
def test_keep_inactive_passes_the_pettingzoo_api_test(flatten):
    parallel_api_test(AttackDefendParallelEnv(keep_inactive=True, flatten=flatten, **SMALL_AD))


def test_momaland_parallel_wrappers_run_on_keep_inactive():
    """MOMAland's parallel wrappers over episodes with destroyed agents (skipped without it).

    ``NormalizeReward`` and ``RecordEpisodeStatistics`` index every possible agent at every step,
    ``CentraliseAgent`` concatenates every possible agent's observation: all three fail with a
    KeyError on the default face once an agent is destroyed.
    """
    wrappers = pytest.importorskip("momaland.utils.parallel_wrappers")

    def make(**kw):
        return AttackDefendParallelEnv(keep_inactive=True, **SMALL_AD, **kw)

    env = make()
    for agent in env.possible_agents:
        for idx in range(env.reward_space(agent).shape[0]):
            env = wrappers.NormalizeReward(env, agent, idx)
    env = wrappers.RecordEpisodeStatistics(env)
    for seed in (1, 2):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        episode = None
        while env.agents:
            *_, infos = env.step(_random_actions(env, rng))
            episode = infos.get("episode", episode)
        assert episode is not None and set(episode["l"]) == set(env.possible_agents)
        assert env.unwrapped.active_agents != env.possible_agents  # someone was destroyed
    central = wrappers.CentraliseAgent(make())
    obs, _ = central.reset(seed=1)
    assert obs.shape == central.observation_space.shape
    rng = np.random.default_rng(1)
    done, steps = False, 0
    while not done:
        obs, reward, terminated, truncated, _ = central.step(
            rng.uniform(-1, 1, central.action_space.shape).astype(np.float32)
        )
        assert obs.shape == central.observation_space.shape and reward.shape == (3,)
        done, steps = bool(terminated or truncated), steps + 1
    assert steps > 1 and central.unwrapped.active_agents != central.possible_agents


def test_momalands_own_parallel_wrapper_tests_run_on_keep_inactive(monkeypatch):
    """MOMAland's own ``wrapper_test`` parallel suite and central-agent test (skipped without it).

    Its AEC wrappers import ``gymnasium.wrappers.normalize``, gone in gymnasium 1.x, so the
    module imports only with that half stubbed out; the parallel half runs unchanged.
    """
    pytest.importorskip("momaland.utils.parallel_wrappers")
    try:
        import momaland.utils.aec_wrappers  # noqa: F401
    except ImportError:  # gymnasium >= 1.0: only the AEC half is missing
        monkeypatch.setitem(sys.modules, "momaland.utils.aec_wrappers", types.ModuleType("aec"))
        monkeypatch.delitem(sys.modules, "momaland.test.wrapper_test", raising=False)
    suite = importlib.import_module("momaland.test.wrapper_test")
    module = types.SimpleNamespace(
        parallel_env=lambda: AttackDefendParallelEnv(keep_inactive=True, **SMALL_AD)
    )
    suite.parallel_test(module)  # NormalizeReward and LinearizeReward over whole episodes
    suite.central_agent_test(module)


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
