"""(group, "local_state") and the partial worlds of Scenario.state_from_observation."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from cimorl.envs import AttackDefendEnv, ResourceAssignmentEnv
from cimorl.envs.attack_defend import AttackDefendParallelEnv
from cimorl.envs.resource import ResourceAssignmentParallelEnv

SMALL = {
    ResourceAssignmentEnv: {"n_agents": 3, "n_consumers": 2},
    AttackDefendEnv: {"n_teams": 3, "n_agents": 2},
}


@pytest.mark.parametrize("cls", list(SMALL), ids=lambda c: c.__name__)
def test_the_env_writes_local_states_only_when_asked_and_its_specs_hold(cls):
    env = cls(num_envs=3, seed=0, local_state=True, **SMALL[cls])
    check_env_specs(env)
    sc = env.scenario
    td = env.rollout(4)
    for g in sc.group_names:
        local = td[g, "local_state"]
        assert local.batch_size == (3, 4, sc.group_size)
        for name, leaf in sc.local_state_leaves.items():
            assert local.get(tuple(name.split("/"))).shape == (3, 4, sc.group_size, *leaf.shape)
    # the local state of every step is the scenario's, from the step's own state
    again = sc.local_state(td["next", "state"][:, -1])
    for g in sc.group_names:
        assert (again[g] == td["next", g, "local_state"][:, -1]).all()
    plain = cls(num_envs=3, seed=0, **SMALL[cls]).reset()
    assert (sc.group_names[0], "local_state") not in plain.keys(include_nested=True)


def test_resource_local_state_holds_what_the_vehicle_knows():
    env = ResourceAssignmentEnv(
        num_envs=1, seed=0, sensing_radius=0.3, **SMALL[ResourceAssignmentEnv]
    )
    sc = env.scenario
    state = env.reset()["state"]
    state["pos"] = torch.tensor([[[-0.5, -0.5], [-0.4, -0.5], [0.5, 0.5]]])
    state["consumer_pos"] = torch.tensor([[[-0.5, -0.3], [0.5, -0.5]]])
    local = sc.local_state(state)["agents"][0]
    assert local["teammates", "mask"].tolist() == [[True, False], [True, False], [False, False]]
    torch.testing.assert_close(local["teammates", "position"][0, 0], state["pos"][0, 1])
    assert (local["teammates", "position"][2] == 0).all()  # unsensed: zero
    assert local["consumers", "mask"].tolist() == [[True, False], [True, False], [False, False]]
    assert (local["consumers", "demand"][0, 0] == state["demand"][0, 0]).all()
    assert (local["consumers", "demand"][0, 1] == 0).all()
    assert (local["consumers", "position"] == state["consumer_pos"]).all()  # every consumer
    assert (local["supply"] == state["supply"][0]).all()


def test_resource_worlds_hold_oneself_and_the_sensed_without_their_supply():
    env = ResourceAssignmentEnv(
        num_envs=2, seed=0, sensing_radius=10.0, **SMALL[ResourceAssignmentEnv]
    )
    sc = env.scenario
    state = sc.step(env.reset()["state"], {"agents": torch.rand(2, 3, 2) * 2 - 1})
    worlds = sc.state_from_observation(sc.local_state(state))  # [2, 3]: world i
    assert worlds.batch_size == (2, 3) and worlds["present"].all()
    for key in ("pos", "vel", "demand", "consumer_pos", "step_count"):
        assert torch.equal(worlds[key], state[key].unsqueeze(1).expand_as(worlds[key])), key
    eye = torch.eye(3, dtype=torch.bool)
    want = state["supply"].unsqueeze(1) * eye.unsqueeze(-1)  # own supply only
    assert torch.equal(worlds["supply"], want)


def test_an_absent_agent_changes_nothing_wherever_it_is_parked():
    """Absent agents are nobody's teammate or neighbour, never collide and earn nothing: the
    present agents' rewards, adjacency and observations do not depend on where they are."""
    env = ResourceAssignmentEnv(
        num_envs=1, seed=0, sensing_radius=0.3, **SMALL[ResourceAssignmentEnv]
    )
    sc = env.scenario
    state = env.reset()["state"]
    state["pos"] = torch.tensor([[[-0.5, -0.5], [-0.3, -0.5], [0.5, 0.5]]])
    worlds = sc.state_from_observation(sc.local_state(state))[0]  # [3]
    assert worlds["present"][0].tolist() == [True, True, False]
    actions = {"agents": torch.zeros(3, 3, 2)}
    _, obs, adj, rew = sc.transition(worlds, actions)
    on_top = worlds.clone()
    on_top["pos"][0, 2] = on_top["pos"][0, 0]  # the absent agent parked on agent 0
    on_top["supply"][0, 2] = 1  # and carrying: an absent agent delivers nothing
    new2, obs2, adj2, rew2 = sc.transition(on_top, actions)
    torch.testing.assert_close(rew2["agents"], rew["agents"])
    assert torch.equal(adj2["agents"], adj["agents"])
    present = worlds["present"][0]
    assert (rew["agents"][0, ~present] == 0).all()  # absent: zero reward
    assert rew["agents"][0, present, -2].eq(0).all()  # no collision with a parked absentee
    assert torch.equal(new2["demand"], sc.step(worlds, actions)["demand"])
    for key in (("teammates", "mask"), ("teammates", "rel_pos")):
        assert torch.equal(obs2["agents"][0, :2][key], obs["agents"][0, :2][key])
    assert (
        sc.observation_from_state(worlds)["agents", "mask"].tolist() == worlds["present"].tolist()
    )


def test_attack_defend_worlds_keep_absent_agents_inert_and_the_episode_running():
    env = AttackDefendEnv(num_envs=1, seed=0, sensing_radius=0.3, **SMALL[AttackDefendEnv])
    sc = env.scenario
    state = env.reset()["state"]  # teams spawn around their homes, far apart
    local = sc.local_state(state)
    assert not local["team_0"]["opponents", "mask"].any()
    worlds = sc.state_from_observation(local)  # [1, 6]
    assert worlds.batch_size == (1, 6)
    # world 0 (team 0, agent 0): its own team only, yet not terminated
    assert worlds["alive"][0, 0].tolist() == [[True, True], [False, False], [False, False]]
    assert not sc.terminated(worlds).any()
    # an absent opponent parked on the agent destroys nothing
    w0 = worlds[:, 0].clone()
    w0["pos"][0, 1, 0] = w0["pos"][0, 0, 0]
    stepped = sc.step(w0, {g: torch.zeros(1, 2, 2) for g in sc.group_names})
    assert stepped["alive"][0, 0].all() and torch.equal(stepped["present"], w0["present"])
    # everything in range: every world is the true state
    wide = AttackDefendEnv(num_envs=2, seed=0, sensing_radius=10.0, **SMALL[AttackDefendEnv])
    sc = wide.scenario
    state = sc.step(wide.reset()["state"], {g: torch.rand(2, 2, 2) for g in sc.group_names})
    worlds = sc.state_from_observation(sc.local_state(state))
    for key in ("pos", "vel", "alive", "home", "step_count"):
        assert torch.equal(worlds[key], state[key].unsqueeze(1).expand_as(worlds[key])), key


@pytest.mark.parametrize(
    "cls", [ResourceAssignmentParallelEnv, AttackDefendParallelEnv], ids=lambda c: c.__name__
)
def test_the_pettingzoo_face_puts_the_local_state_in_infos(cls):
    env = cls(local_state=True)
    _, infos = env.reset(seed=0)
    sc = env.scenario
    g = sc.group_names[0]
    flat = [infos[f"{g}_{i}"]["local_state"] for i in range(sc.group_size)]
    back = env.local_state_from_info(flat)
    assert (back == sc.local_state(env.core_state)[g][0]).all()
    _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    size = max(sl.stop for sl in env.local_state_layout().values())
    assert infos[f"{g}_0"]["local_state"].shape == (size,)
    assert cls().reset(seed=0)[1][f"{g}_0"] == {}
    with pytest.raises(ValueError, match=r"expected vectors \[\.\.\., \d+\]"):
        env.local_state_from_info(flat[0][:-1])


def test_a_scenario_without_local_state_says_so():
    from toy_scenario import BeaconScenario

    sc = BeaconScenario(n_agents=2)
    assert sc.local_state_leaves == {} and sc.local_state(sc.reset((1,))) is None
    with pytest.raises(NotImplementedError, match="has no local state"):
        sc.state_from_observation({})
