"""The face-generic env suite: every env class, TorchRL face or PettingZoo face, passes it.

A new env class joins by adding ONE line to ``FACES``: a factory ``(num_envs, seed) -> env``
returning a TorchRL ``EnvBase`` (batched or not) or a PettingZoo ``ParallelEnv`` (wrapped here by
``MOPettingZooWrapper(..., use_mask=True)``; ``parallel_api_test`` runs on it too). Capabilities
are read from the env: partial resets need a batch, branching needs a ``"state"`` observation,
bit-identical replays need ``deterministic`` (real-time vehicles have ``deterministic = False``).
Every env built here is closed after its test.
"""

from __future__ import annotations

import pytest
import torch
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test
from tensordict import TensorDict
from torchrl.envs import EnvBase
from torchrl.envs.utils import check_env_specs
from toy_scenario import BeaconEnv

from cimorl.envs import (
    AttackDefendEnv,
    AttackDefendParallelEnv,
    MOPettingZooWrapper,
    ResourceAssignmentEnv,
    ResourceAssignmentParallelEnv,
)
from cimorl.testing import assert_tensordicts_equal, seeded_actions

OPENED: list = []


@pytest.fixture(autouse=True)
def _close_envs():
    yield
    while OPENED:
        OPENED.pop().close()


def mavlink_face(seed: int) -> EnvBase:
    """The resource scenario flown by simulated MAVLink vehicles (real UDP, real time)."""
    pytest.importorskip("pymavlink")
    from cimorl.envs.mavlink import MAVLinkConfig, MAVLinkSwarmEnv

    config = MAVLinkConfig(start_tolerance=5.0)  # start where the vehicles are: no flight time
    return MAVLinkSwarmEnv.with_simulator(
        "resource", seed=seed, config=config, n_agents=3, n_consumers=2, max_steps=12
    )


SMALL_AD = dict(n_teams=3, n_agents=2, destroy_radius=0.3, home_distance=0.4, home_radius=0.1)

# fmt: off
FACES = [
    pytest.param(lambda n, seed: ResourceAssignmentEnv(num_envs=n, seed=seed, n_agents=3, n_consumers=2, max_steps=12), id="resource-2d"),
    pytest.param(lambda n, seed: ResourceAssignmentEnv(num_envs=n, seed=seed, n_agents=3, dim=3, max_steps=12), id="resource-3d"),
    pytest.param(lambda n, seed: AttackDefendEnv(num_envs=n, seed=seed, max_steps=12, **SMALL_AD), id="attack-defend-2d"),
    pytest.param(lambda n, seed: AttackDefendEnv(num_envs=n, seed=seed, n_teams=2, n_agents=2, dim=3, max_steps=12), id="attack-defend-3d"),
    pytest.param(lambda n, seed: ResourceAssignmentParallelEnv(n_agents=3, max_steps=12), id="resource-pettingzoo"),
    pytest.param(lambda n, seed: AttackDefendParallelEnv(max_steps=12, **SMALL_AD), id="attack-defend-pettingzoo"),
    pytest.param(lambda n, seed: AttackDefendParallelEnv(max_steps=12, keep_inactive=True, **SMALL_AD), id="attack-defend-pettingzoo-keep-inactive"),
    pytest.param(lambda n, seed: BeaconEnv(num_envs=n, seed=seed, max_steps=12), id="toy-beacons"),
    pytest.param(lambda n, seed: mavlink_face(seed), id="mavlink-resource"),
]
# fmt: on
NUM_ENVS = 4


def torchrl_env(factory, seed: int = 0, num_envs: int = NUM_ENVS) -> EnvBase:
    """The factory's env as a TorchRL env (PettingZoo envs wrapped with their seed)."""
    env = factory(num_envs, seed)
    if isinstance(env, ParallelEnv):
        env = MOPettingZooWrapper(env, use_mask=True, seed=seed)
    OPENED.append(env)
    return env


def require_determinism(env: EnvBase) -> None:
    if not getattr(env, "deterministic", True):
        pytest.skip(f"{type(env).__name__} runs in real time: rollouts are not bit-identical")


def rollout(env: EnvBase, steps: int, seed: int, td: TensorDict | None = None) -> list[TensorDict]:
    """The ``"next"`` data of ``steps`` steps with actions from a generator seeded ``seed``,
    starting from ``td`` (or a reset)."""
    gen = torch.Generator().manual_seed(seed)
    td = env.reset() if td is None else td
    out = []
    for _ in range(steps):
        td = env.step(td.update(seeded_actions(env, gen)))["next"]
        out.append(td.clone())
    return out


def check_against(spec, td: TensorDict, where: str) -> None:
    """Every leaf of ``spec`` is in ``td`` with the spec's shape and dtype, and in the spec."""
    for key in spec.keys(True, True):
        leaf = spec[key]
        value = td.get(key)
        assert value.shape == leaf.shape, f"{where}: {key} {value.shape} != {leaf.shape}"
        assert value.dtype == leaf.dtype, f"{where}: {key} {value.dtype} != {leaf.dtype}"
        assert leaf.is_in(value), f"{where}: {key} outside its spec"


@pytest.mark.parametrize("factory", FACES)
def test_check_env_specs(factory):
    check_env_specs(torchrl_env(factory), seed=0)


@pytest.mark.parametrize("factory", FACES)
def test_reset_and_step_outputs_match_the_specs(factory):
    env = torchrl_env(factory)
    td = env.reset()
    check_against(env.full_observation_spec, td, "reset")
    check_against(env.full_done_spec, td, "reset")
    for nxt in rollout(env, 3, seed=1, td=td):
        for spec in (env.full_observation_spec, env.full_reward_spec, env.full_done_spec):
            check_against(spec, nxt, "step")


@pytest.mark.parametrize("factory", FACES)
def test_same_seed_same_rollout_other_seed_other_rollout(factory):
    require_determinism(torchrl_env(factory))
    a, b, c = (rollout(torchrl_env(factory, seed), 4, seed=7) for seed in (3, 3, 4))
    for x, y in zip(a, b, strict=True):
        assert_tensordicts_equal(x, y, "same seed")
    obs = [key for key in a[0].keys(True, True) if "observation" in key]
    assert any(not torch.equal(a[0].get(k), c[0].get(k)) for k in obs)


@pytest.mark.parametrize("factory", FACES)
def test_partial_reset_leaves_the_other_envs_untouched(factory):
    env = torchrl_env(factory)
    if not env.batch_size:
        pytest.skip("an unbatched env has no partial reset")
    twin = torchrl_env(factory)
    gen_a, gen_b = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    td_a, td_b = env.reset(), twin.reset()
    for _ in range(3):
        td_a = env.step(td_a.update(seeded_actions(env, gen_a)))["next"]
        td_b = twin.step(td_b.update(seeded_actions(twin, gen_b)))["next"]
    flagged = torch.arange(env.batch_size[0]) % 2 == 0
    # TorchRL's convention: the last step's data with a "_reset" beside each "done"; a carried
    # "state" would be continued, so it is left out here
    reset = td_a.exclude("state").clone()
    for key in env.reset_keys:
        done_key = (*key[:-1], "done") if isinstance(key, tuple) else "done"
        shape = env.full_done_spec[done_key].shape
        reset.set(key, flagged.reshape(-1, *[1] * (len(shape) - 1)).expand(shape).clone())
    out = env.reset(reset)
    kept = ~flagged
    for key in td_a.exclude("state").keys(True, True):
        assert torch.equal(out.get(key)[kept], td_a.get(key)[kept]), key
    assert any(  # the flagged envs did start again
        not torch.equal(out.get(k)[flagged], td_a.get(k)[flagged])
        for k in td_a.keys(True, True)
        if "observation" in k
    )
    # the kept envs go on exactly as in an env that was not reset
    act = seeded_actions(env, torch.Generator().manual_seed(9))
    nxt_a = env.step(out.update(act.clone()))["next"]
    nxt_b = twin.step(td_b.update(act.clone()))["next"]
    assert_tensordicts_equal(nxt_a[kept], nxt_b[kept], "after a partial reset")


@pytest.mark.parametrize("factory", FACES)
def test_reset_from_a_state_reproduces_the_continuation(factory):
    env = torchrl_env(factory)
    require_determinism(env)
    if "state" not in env.full_observation_spec.keys():
        pytest.skip("no privileged state to branch from")
    first = rollout(env, 2, seed=1)
    saved = first[-1]["state"].clone()
    original = rollout(env, 4, seed=2, td=first[-1])
    other = torchrl_env(factory, seed=123)
    td = other.reset(TensorDict({"state": saved}, batch_size=other.batch_size))
    branched = rollout(other, 4, seed=2, td=td)
    for x, y in zip(original, branched, strict=True):
        assert_tensordicts_equal(x, y, "branch")


@pytest.mark.parametrize("factory", FACES)
def test_pettingzoo_api(factory):
    env = factory(NUM_ENVS, 0)
    if not isinstance(env, ParallelEnv):
        OPENED.append(env)
        pytest.skip("not a PettingZoo face")
    parallel_api_test(env, num_cycles=30)
