"""Bad input at the env boundary: actions, given states and configs raise a ValueError that
names the key, the rule and the value received."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from cimorl.envs import (
    AttackDefendConfig,
    AttackDefendEnv,
    AttackDefendParallelEnv,
    PDDynamics,
    ResourceAssignmentConfig,
    ResourceAssignmentEnv,
)

# ---------------------------------------------------------------- actions


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.int64, torch.int32])
@pytest.mark.parametrize("cls", [ResourceAssignmentEnv, AttackDefendEnv])
def test_actions_of_another_dtype_raise(cls, dtype):
    env = cls(num_envs=2, seed=0, n_agents=2)
    td = env.reset()
    for g in env.scenario.group_names:
        td[g, "action"] = torch.zeros(2, 2, env.scenario.dim, dtype=dtype)
    group = env.scenario.group_names[0]
    with pytest.raises(
        ValueError, match=rf"\('{group}', 'action'\) has dtype {dtype}, expected torch.float32"
    ):
        env.step(td)


def test_float32_actions_keep_everything_float32():
    env = ResourceAssignmentEnv(num_envs=2, seed=0)
    td = env.reset()
    td["agents", "action"] = torch.zeros(2, 5, 2)
    out = env.step(td)["next"]
    assert out["state", "pos"].dtype == out["agents", "reward"].dtype == torch.float32


# ---------------------------------------------------------------- given states
def resource_state():
    return ResourceAssignmentEnv(num_envs=2, seed=0, n_agents=2).reset()["state"].clone()


def attack_state():
    return AttackDefendEnv(num_envs=2, seed=0, n_teams=2, n_agents=2).reset()["state"].clone()


def put(state, key, index, value):
    state[key][index] = value
    return state


BAD_STATES = [
    ("pos", lambda s: put(s, "pos", (0, 0, 0), float("nan")), r"'pos'\] must be finite.*nan"),
    ("vel", lambda s: put(s, "vel", (1, 0, 1), float("inf")), r"'vel'\] must be finite.*inf"),
    ("pos", lambda s: put(s, "pos", (0, 1, 0), 1.5), r"'pos'\] must be <= 1.0, got 1.5"),
    ("pos", lambda s: put(s, "pos", (0, 1, 0), -1.25), r"'pos'\] must be >= -1.0, got -1.25"),
    ("supply", lambda s: put(s, "supply", (0, 0, 0), -1), r"'supply'\] must be >= 0, got -1"),
    ("demand", lambda s: put(s, "demand", (1, 0, 0), -3), r"'demand'\] must be >= 0, got -3"),
    (
        "supply",
        lambda s: s.set("supply", s["supply"].float() + 0.5),
        r"'supply'\] must have dtype torch.int64, got torch.float32",
    ),
    ("step", lambda s: s.set("step_count", -s["step_count"] - 2), r"'step_count'\] must be >= 0"),
    (
        "consumers",
        lambda s: put(s, "consumer_pos", (0, 0, 1), 3.0),
        r"'consumer_pos'\] must be <= 1.0, got 3.0",
    ),
    (
        "delivered",
        lambda s: s.set("delivered", s["delivered"].float()),
        r"'delivered'\] must have dtype torch.bool",
    ),
    ("pos64", lambda s: s.set("pos", s["pos"].double()), r"'pos'\] must have dtype torch.float32"),
]


@pytest.mark.parametrize(("name", "spoil", "match"), BAD_STATES, ids=[b[0] for b in BAD_STATES])
def test_bad_resource_states_raise(name, spoil, match):
    env = ResourceAssignmentEnv(num_envs=2, seed=0, n_agents=2)
    with pytest.raises(ValueError, match=match):
        env.reset(TensorDict({"state": spoil(resource_state())}, batch_size=[2]))


@pytest.mark.parametrize(
    ("spoil", "match"),
    [
        (lambda s: s.set("alive", s["alive"].float()), r"'alive'\] must have dtype torch.bool"),
        (lambda s: put(s, "pos", (0, 1, 0, 0), float("nan")), r"'pos'\] must be finite"),
        (lambda s: put(s, "home", (0, 0, 0), 2.0), r"'home'\] must be <= 1.0, got 2.0"),
        (lambda s: s.set("step_count", s["step_count"] - 1), r"'step_count'\] must be >= 0"),
    ],
)
def test_bad_attack_defend_states_raise_in_both_faces(spoil, match):
    env = AttackDefendEnv(num_envs=2, seed=0, n_teams=2, n_agents=2)
    with pytest.raises(ValueError, match=match):
        env.reset(TensorDict({"state": spoil(attack_state())}, batch_size=[2]))
    pz = AttackDefendParallelEnv(n_teams=2, n_agents=2)
    with pytest.raises(ValueError, match=match):
        pz.reset(options={"state": spoil(attack_state())[:1].clone()})


def test_an_unknown_key_in_a_given_state_is_refused_in_both_faces():
    state = attack_state().set("alvie", torch.ones(2, 2, 2, dtype=torch.bool))
    env = AttackDefendEnv(num_envs=2, seed=0, n_teams=2, n_agents=2)
    match = r"state has unknown key\(s\) \['alvie'\]; .* holds exactly \['alive', 'home'"
    with pytest.raises(ValueError, match=match):
        env.reset(TensorDict({"state": state}, batch_size=[2]))
    pz = AttackDefendParallelEnv(n_teams=2, n_agents=2)
    with pytest.raises(ValueError, match=match):
        pz.reset(options={"state": state[:1].clone()})


def test_a_valid_given_state_is_accepted_unchanged():
    state = resource_state()
    env = ResourceAssignmentEnv(num_envs=2, seed=1, n_agents=2)
    out = env.reset(TensorDict({"state": state}, batch_size=[2]))
    assert torch.equal(out["state", "pos"], state["pos"])


# ---------------------------------------------------------------- configs
@pytest.mark.parametrize(
    ("cls", "options", "match"),
    [
        (
            ResourceAssignmentConfig,
            {"dt": math.nan},
            r"ResourceAssignmentConfig.dt must be a finite number, got nan",
        ),
        (ResourceAssignmentConfig, {"beta": math.inf}, r"beta must be a finite number, got inf"),
        (ResourceAssignmentConfig, {"n_agents": "8"}, r"n_agents must be an integer, got '8'"),
        (ResourceAssignmentConfig, {"n_agents": 2.5}, r"n_agents must be an integer, got 2.5"),
        (ResourceAssignmentConfig, {"dim": True}, r"dim must be an integer, got True"),
        (ResourceAssignmentConfig, {"comm_range": "far"}, r"comm_range must be a finite number"),
        (ResourceAssignmentConfig, {"terminate_on_completion": "yes"}, r"must be a bool"),
        (ResourceAssignmentConfig, {"n_resources": 63}, r"n_resources must be <= 62"),
        (ResourceAssignmentConfig, {"n_agents": 1000}, r"fixed pair tables would take about"),
        (AttackDefendConfig, {"n_agents": 10000}, r"one env's state.*above the limit of 50 MB"),
        (AttackDefendConfig, {"kp": math.nan}, r"AttackDefendConfig.kp must be a finite number"),
        (AttackDefendConfig, {"n_teams": 3.0}, r"n_teams must be an integer, got 3.0"),
        (AttackDefendConfig, {"max_steps": None}, r"max_steps must be an integer, got None"),
    ],
)
def test_bad_config_fields_raise(cls, options, match):
    with pytest.raises(ValueError, match=match):
        cls(**options)


def test_bad_supply_entries_and_options_through_the_env():
    with pytest.raises(ValueError, match=r"supply must hold integers, got 1.5"):
        ResourceAssignmentConfig(
            n_agents=2, n_resources=1, n_consumers=1, supply=((1.5,), (1,)), demand=((4,),)
        )
    with pytest.raises(ValueError, match=r"n_agents must be an integer"):
        AttackDefendEnv(n_agents=np.float64(2.0))
    # numpy integers are integers
    assert AttackDefendConfig(n_agents=np.int64(3)).n_agents == 3
    with pytest.raises(ValueError, match="finite kp, kd, dt and bound > 0"):
        PDDynamics(dt=math.nan)


@pytest.mark.parametrize(
    ("options", "name", "value"),
    [
        ({"num_envs": "8"}, "num_envs", "'8'"),
        ({"num_envs": 2.5}, "num_envs", "2.5"),
        ({"num_envs": 0}, "num_envs", "0"),
        ({"num_envs": True}, "num_envs", "True"),
        ({"seed": 2**70}, "seed", str(2**70)),
        ({"seed": -1}, "seed", "-1"),
        ({"seed": 1.5}, "seed", "1.5"),
    ],
)
@pytest.mark.parametrize("cls", [ResourceAssignmentEnv, AttackDefendEnv])
def test_bad_env_sizes_and_seeds_name_the_argument(cls, options, name, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}: {name} must be .*, got {value}$"):
        cls(n_agents=2, **options)


def test_integer_sizes_and_seeds_of_any_integer_type_are_taken():
    env = ResourceAssignmentEnv(num_envs=np.int64(2), seed=np.uint64(2**64 - 1), n_agents=2)
    assert env.batch_size == (2,) and env.num_envs == 2 and type(env.num_envs) is int
    with pytest.raises(ValueError, match=r"set_seed: seed must be .*, got 1180591620717411303424"):
        env.set_seed(2**70)
    with pytest.raises(ValueError, match=r"AttackDefendParallelEnv.reset: seed must be"):
        AttackDefendParallelEnv(n_teams=2, n_agents=2).reset(seed=2**70)


def test_the_size_estimate_admits_the_papers_sizes():
    for n in (5, 10, 20):
        ResourceAssignmentConfig(n_agents=n, dim=3)
        AttackDefendConfig(n_agents=n, dim=3)
