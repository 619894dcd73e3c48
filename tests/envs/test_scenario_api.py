"""The Scenario seams and metadata: objective names, regions, encoder, dynamics + events, and
``observation_from_state`` as the one source of every face's outputs."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from cimorl._utils import locate
from cimorl.envs import (
    AttackDefendConfig,
    AttackDefendEnv,
    AttackDefendParallelEnv,
    AttackDefendScenario,
    ResourceAssignmentConfig,
    ResourceAssignmentEnv,
    ResourceAssignmentParallelEnv,
    ResourceAssignmentScenario,
    Scenario,
)
from cimorl.testing import assert_tensordicts_equal

SCENARIOS = [
    pytest.param(
        lambda: ResourceAssignmentScenario(ResourceAssignmentConfig(n_agents=4)), id="res"
    ),
    pytest.param(lambda: ResourceAssignmentScenario(ResourceAssignmentConfig(dim=3)), id="res-3d"),
    pytest.param(
        lambda: AttackDefendScenario(
            AttackDefendConfig(n_teams=3, n_agents=2, destroy_radius=0.3, home_distance=0.4)
        ),
        id="ad",
    ),
    pytest.param(lambda: AttackDefendScenario(AttackDefendConfig(n_agents=2, dim=3)), id="ad-3d"),
]


def random_actions(sc: Scenario, batch, gen: torch.Generator) -> dict[str, torch.Tensor]:
    return {
        g: torch.rand(*batch, sc.group_size, sc.dim, generator=gen) * 2.4 - 1.2
        for g in sc.group_names
    }


def visited_states(sc: Scenario, batch=(6,), steps: int = 15, seed: int = 0):
    """States along a random rollout of the pure functions, with the actions taken."""
    gen = torch.Generator().manual_seed(seed)
    state = sc.reset(batch, gen)
    out = []
    for _ in range(steps):
        actions = random_actions(sc, batch, gen)
        out.append((state, actions))
        state = sc.step(state, actions)
    return out


# ---------------------------------------------------------------- metadata
def test_objective_names():
    res = ResourceAssignmentScenario(ResourceAssignmentConfig(n_consumers=3))
    assert res.objective_names == (
        "consumer 1",
        "consumer 2",
        "consumer 3",
        "collision",
        "connectivity",
    )
    ad = AttackDefendScenario(AttackDefendConfig(n_teams=4))
    assert ad.objective_names == ("attack team 1", "attack team 2", "attack team 3", "defence")
    for sc in (res, ad):
        assert len(sc.objective_names) == sc.num_objectives
    # the generic default of the base class
    assert Scenario.objective_names.fget(SimpleNamespace(num_objectives=2)) == (
        "objective 1",
        "objective 2",
    )


def test_attack_objective_m_of_team_0_is_team_m():
    # team 0's agent 0 in team t's home earns on the objective named "attack team t"
    sc = AttackDefendScenario(AttackDefendConfig(n_teams=4, n_agents=1, sensing_radius=0.1))
    for t in range(1, 4):
        state = sc.reset((1,), torch.Generator().manual_seed(0))
        state["pos"] = torch.tensor(
            [[[[0.95, 0.95]], [[-0.95, 0.95]], [[-0.95, -0.95]], [[0.95, -0.95]]]]
        )
        state["pos"][0, 0, 0] = state["home"][0, t]
        reward = sc.reward(state, state)["team_0"][0, 0]
        assert sc.objective_names[int(reward.argmax())] == f"attack team {t}"


def test_regions():
    res = ResourceAssignmentScenario(ResourceAssignmentConfig(n_consumers=3))
    state = res.reset((2,), torch.Generator().manual_seed(0))
    regions = res.regions(state[1])
    assert [r["label"] for r in regions] == ["consumer 1", "consumer 2", "consumer 3"]
    assert {r["kind"] for r in regions} == {"consumer"}
    for k, r in enumerate(regions):
        assert torch.equal(r["center"], state["consumer_pos"][1, k]) and r["center"].shape == (2,)
        assert r["radius"] == pytest.approx(0.2) and isinstance(r["radius"], float)
    ad = AttackDefendScenario(AttackDefendConfig(n_teams=3, dim=3))
    state = ad.reset((2,), torch.Generator().manual_seed(0))
    regions = ad.regions(state[0])
    assert [r["label"] for r in regions] == ["home of team 0", "home of team 1", "home of team 2"]
    assert {r["kind"] for r in regions} == {"home"}
    assert all(r["center"].shape == (3,) and r["radius"] == 0.25 for r in regions)
    with pytest.raises(ValueError, match=r"ONE state.*batch shape \(2,\)"):
        ad.regions(state)
    # the base default draws nothing
    assert Scenario.regions(ad, state[0]) == []


def test_encoder_paths_name_the_modules_encoders():
    from cimorl.modules.encoders import AttackDefendEncoder, ResourceEncoder

    assert ResourceAssignmentScenario.encoder == "cimorl.modules.encoders:ResourceEncoder"
    assert AttackDefendScenario.encoder == "cimorl.modules.encoders:AttackDefendEncoder"
    assert locate(ResourceAssignmentScenario.encoder) is ResourceEncoder
    assert locate(AttackDefendScenario.encoder) is AttackDefendEncoder
    assert Scenario.encoder is None


def test_generator_is_public():
    env = ResourceAssignmentEnv(num_envs=2, seed=5)
    assert isinstance(env.generator, torch.Generator) and env.generator.initial_seed() == 5
    env.set_seed(8)
    assert env.generator.initial_seed() == 8
    pz = ResourceAssignmentParallelEnv()
    pz.reset(seed=4)
    assert pz.generator.initial_seed() == 4


# ---------------------------------------------------------------- dynamics and events
@pytest.mark.parametrize("make", SCENARIOS)
def test_step_is_events_of_dynamics(make):
    sc = make()
    for state, actions in visited_states(sc):
        moved = sc.dynamics(state, actions)
        assert set(moved.keys()) == {"pos", "vel", "step_count"}
        assert moved.batch_size == state.batch_size
        assert_tensordicts_equal(sc.events(state, moved), sc.step(state, actions), "step")
        new, obs, adj, rew = sc.transition(state, actions)
        assert_tensordicts_equal(new, sc.step(state, actions), "transition")
        ref_obs, ref_adj, ref_rew = sc.outputs(state, new)
        for g in sc.group_names:
            assert_tensordicts_equal(obs[g], ref_obs[g], "observation")
            assert torch.equal(adj[g], ref_adj[g]) and torch.equal(rew[g], ref_rew[g])


@pytest.mark.parametrize("make", SCENARIOS)
def test_events_on_measured_motion_need_no_actions(make):
    sc = make()
    state = sc.reset((3,), torch.Generator().manual_seed(1))
    measured = TensorDict(
        {
            "pos": (torch.rand(state["pos"].shape) * 2 - 1),
            "vel": torch.zeros_like(state["vel"]),
            "step_count": state["step_count"] + 1,
        },
        batch_size=[3],
    )
    new = sc.events(state, measured)
    assert torch.equal(new["pos"], measured["pos"]) and new["step_count"].eq(1).all()
    sc.validate_state(new)
    with pytest.raises(ValueError, match="missing key 'vel'"):
        sc.events(state, measured.exclude("vel"))


def test_dynamics_freezes_the_dead_and_events_stops_the_destroyed():
    sc = AttackDefendScenario(AttackDefendConfig(n_teams=2, n_agents=2))
    state = sc.reset((1,), torch.Generator().manual_seed(0))
    state["vel"] = torch.ones_like(state["vel"]) * 0.1
    state["alive"][0, 0, 0] = False
    moved = sc.dynamics(state, {g: torch.zeros(1, 2, 2) for g in sc.group_names})
    assert torch.equal(moved["pos"][0, 0, 0], state["pos"][0, 0, 0])
    assert (moved["vel"][0, 0, 0] == 0).all() and (moved["vel"][0, 1] != 0).all()
    # two enemies measured on top of each other are destroyed and stopped
    moved["pos"][0, 1, 0] = moved["pos"][0, 0, 1]
    new = sc.events(state, moved)
    assert not new["alive"][0, 1, 0] and not new["alive"][0, 0, 1]
    assert (new["vel"][0, 1, 0] == 0).all() and (new["vel"][0, 0, 1] == 0).all()


# ---------------------------------------------------------------- observation_from_state
@pytest.mark.parametrize("cls", [ResourceAssignmentEnv, AttackDefendEnv])
def test_observation_from_state_is_what_the_torchrl_face_writes(cls):
    env = cls(num_envs=3, seed=0, n_agents=2)
    sc = env.scenario
    td = env.reset()
    assert_tensordicts_equal(td, sc.observation_from_state(env.state), "reset")
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):
        for g, a in random_actions(sc, (3,), gen).items():
            td[g, "action"] = a
        nxt = env.step(td)["next"]
        rewards = [(g, "reward") for g in sc.group_names]
        assert_tensordicts_equal(
            nxt.exclude(*rewards), sc.observation_from_state(env.state), "step"
        )
        td = nxt


@pytest.mark.parametrize("make", SCENARIOS)
def test_observation_from_state_on_any_batch_shape(make):
    sc = make()
    state = sc.reset((2, 3), torch.Generator().manual_seed(0))
    view = sc.observation_from_state(state)
    assert view.batch_size == (2, 3)
    n = sc.group_size
    for g in sc.group_names:
        assert view[g, "adjacency"].shape == (2, 3, n, n)
        assert view[g, "observation"].batch_size == (2, 3, n)
        assert ((g, "mask") in view.keys(True)) == (sc.agent_mask(state) is not None)
    assert view["done"].shape == (2, 3, 1) and view["state"] is not None
    single = sc.observation_from_state(state[1, 2])
    assert single.batch_size == () and single[sc.group_names[0], "adjacency"].shape == (n, n)


@pytest.mark.parametrize("cls", [ResourceAssignmentParallelEnv, AttackDefendParallelEnv])
def test_pettingzoo_observations_come_from_observation_from_state(cls):
    pz = cls(n_agents=2)
    obs, _ = pz.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        view = pz.scenario.observation_from_state(pz.core_state)
        for agent in pz.agents:
            g, i = agent.rsplit("_", 1)
            flat = torch.cat(
                [
                    view[g, "observation"].get(tuple(k.split("/")))[0, int(i)].flatten().float()
                    for k in pz.observation_layout()
                ]
            )
            np.testing.assert_array_equal(obs[agent], flat.numpy())
        obs, *_ = pz.step({a: rng.uniform(-1, 1, pz.scenario.dim) for a in pz.agents})
