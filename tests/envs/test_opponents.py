"""Scripted opponents: the learned groups see the full game, played by the script on the others."""

from __future__ import annotations

import pytest
import torch
from pettingzoo.test import parallel_api_test
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from cimorl.envs import (
    AttackDefendEnv,
    AttackDefendHeuristic,
    AttackDefendParallelEnv,
    AttackDefendScenario,
    ScriptedOpponents,
)
from cimorl.envs.configs import AttackDefendConfig

SMALL = {"n_teams": 3, "n_agents": 2}


def scenario() -> AttackDefendScenario:
    return AttackDefendScenario(AttackDefendConfig(**SMALL, max_steps=40))


def observed(sc, state) -> TensorDict:
    obs = sc.observe(state)
    return TensorDict(
        {g: TensorDict({"observation": o}, batch_size=o.batch_size) for g, o in obs.items()},
        batch_size=state.batch_size,
    )


def test_a_step_is_the_full_scenario_stepped_with_the_scripts_actions():
    full = scenario()
    script = AttackDefendHeuristic(full.group_names, rush=1.0)
    sc = ScriptedOpponents(full, ["team_1", "team_2"], script)
    assert sc.group_names == ("team_0",) and sc.num_objectives == 3
    g = torch.Generator().manual_seed(0)
    state = sc.reset((6,), g)
    for _ in range(30):
        mine = {"team_0": torch.rand(6, 2, 2, generator=g) * 2 - 1}
        played = script(observed(full, state))
        actions = {
            **mine,
            "team_1": played["team_1", "action"],
            "team_2": played["team_2", "action"],
        }
        want, obs, adj, rew = full.transition(state, actions)
        got, g_obs, g_adj, g_rew = sc.transition(state, mine)
        assert (got == want).all()
        assert set(g_obs) == set(g_adj) == set(g_rew) == {"team_0"}
        assert torch.equal(g_rew["team_0"], rew["team_0"])
        assert torch.equal(g_adj["team_0"], adj["team_0"])
        assert (g_obs["team_0"] == obs["team_0"]).all()
        assert (sc.step(state, mine) == want).all()  # step = events(dynamics) with the script
        state = got
    out = sc.observation_from_state(state)
    assert {k for k in out.keys() if k.startswith("team")} == {"team_0"}
    assert set(sc.agent_mask(state)) == {"team_0"}


def test_the_opponents_move_as_the_script_says():
    """With every opponent rushing, team 0 (holding still) loses defence it does not lose alone."""
    options = {**SMALL, "destroy_radius": 1e-3, "max_steps": 60}
    hold = {"team_0": None}

    def defence(env) -> float:
        td = env.reset()
        total = 0.0
        for _ in range(60):
            here = td["team_0", "observation", "position"]
            hold["team_0"] = here.clone()
            td.set(("team_0", "action"), hold["team_0"])
            td = env.step(td)
            total += float(td["next", "team_0", "reward"][..., -1].sum())
            td = td["next"]
        return total

    rushing = AttackDefendEnv(num_envs=4, seed=0, scripted_teams=2, script={"rush": 1.0}, **options)
    staying = AttackDefendEnv(num_envs=4, seed=0, scripted_teams=2, script={"rush": 0.0}, **options)
    assert defence(staying) == 0.0
    assert defence(rushing) < 0.0  # team 2's rushers (team 0 is its first opponent) came in


def test_the_torchrl_and_pettingzoo_faces_expose_only_the_learned_teams():
    env = AttackDefendEnv(num_envs=3, seed=0, scripted_teams=2, **SMALL)
    assert list(env.full_action_spec.keys()) == ["team_0"]
    assert env.full_reward_spec["team_0", "reward"].shape[-1] == 3  # every objective kept
    check_env_specs(env)
    pz = AttackDefendParallelEnv(scripted_teams=1, **SMALL)
    assert {a.rsplit("_", 1)[0] for a in pz.possible_agents} == {"team_0", "team_1"}
    parallel_api_test(pz, num_cycles=30)


def test_the_reference_script_plays_the_learned_teams_only():
    env = AttackDefendEnv(num_envs=2, seed=0, scripted_teams=2, **SMALL)
    td = env.rollout(3, env.scenario.scripted_policy())
    assert ("team_0", "action") in td.keys(True) and "team_1" not in td.keys()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"scripted_teams": 3}, r"scripted_teams must be in \[0, n_teams - 1\] = \[0, 2\]"),
        ({"scripted_teams": -1}, "scripted_teams must be in"),
        ({"scripted_teams": 1.5}, "scripted_teams must be an integer"),
        ({"script": {"rush": 0.5}}, "need scripted_teams >= 1"),
        ({"scripted_teams": 1, "script": {"speed": 2}}, r"\['speed'\] are not arguments of"),
        ({"scripted_teams": 1, "script": {"rush": 2.0}}, "rush must be in"),
    ],
)
def test_bad_opponent_options_are_refused_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AttackDefendEnv(num_envs=1, **SMALL, **kwargs)


def test_the_wrapper_refuses_unknown_or_all_groups():
    with pytest.raises(ValueError, match="distinct groups of the scenario"):
        ScriptedOpponents(scenario(), ["team_7"])
    with pytest.raises(ValueError, match="leave no group to learn"):
        ScriptedOpponents(scenario(), ["team_0", "team_1", "team_2"])
    assert ScriptedOpponents(scenario(), ["team_2"]).config.n_teams == 3  # the rest delegated
