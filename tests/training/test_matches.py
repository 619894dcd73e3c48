"""Attacker-defender matches: the paper's score from its definition, rotations, bad input."""

from __future__ import annotations

import sys

import pytest
import torch

from cimorl.envs import AttackDefendEnv
from cimorl.errors import ConfigError
from cimorl.training import (
    make_env_factory,
    play_match,
    policy_from_script,
    rotations,
    run_tournament,
    scripted_policy,
)
from cimorl.training.matches import is_scripted, parse_scripted

OPTIONS = {"n_teams": 2, "n_agents": 3, "destroy_radius": 1e-3}  # nobody is destroyed


def make_env(num_envs: int) -> AttackDefendEnv:
    return AttackDefendEnv(num_envs=num_envs, seed=3, max_steps=60, **OPTIONS)


def home(td, team: int) -> torch.Tensor:
    return td["state", "home"][:, team]  # [E, d]


def toward(target: int):
    """Every agent of the team heads for the centre of team ``target``'s home."""
    return lambda td: home(td, target).unsqueeze(1).expand(-1, OPTIONS["n_agents"], -1)


def expected_scores(positions, alive, homes, radius) -> list[list[float]]:
    """The paper's definition, counted one agent-step at a time (independent of the code)."""
    steps, teams, n = positions.shape[0], homes.shape[0], OPTIONS["n_agents"]
    scores = [[0.0] * teams for _ in range(teams)]
    for s in range(steps):
        for team in range(teams):
            for i in range(n):
                if not alive[s, team, i]:
                    continue
                for other in range(teams):
                    if other == team:
                        continue
                    if float((positions[s, team * n + i] - homes[other]).norm()) < radius:
                        m = (other - team - 1) % teams  # attack slot of that opponent
                        scores[team][m] += 1.0  # attacker: +1 on that objective
                        scores[other][teams - 1] -= 1.0  # defender: -1 on defence
    return scores


def test_a_rusher_against_a_team_that_stays_home_scores_exactly_the_definition():
    rusher = scripted_policy("rusher", {"team_0": toward(1)})
    keeper = scripted_policy("keeper", {"team_1": toward(1)})
    result = play_match(make_env, [rusher, keeper], episodes=1, seed=3, max_steps=60)
    assert result.policies == ["rusher", "keeper"]
    env = make_env(1)
    env.set_seed(3)
    homes = env.reset()["state", "home"][0]
    radius = env.scenario.config.home_radius
    alive = torch.ones(result.positions.shape[0], 2, OPTIONS["n_agents"], dtype=torch.bool)
    expected = expected_scores(result.positions, alive, homes, radius)
    assert result.scores.tolist() == expected
    assert expected[0][0] > 0 and expected[1][1] == -expected[0][0]  # the rush paid off
    assert expected[1][0] == 0 and expected[0][1] == 0  # nobody entered team 0's home
    assert result.wins.tolist() == [1.0, 0.0]
    assert result.destroyed.tolist() == [0.0, 0.0]


def test_scores_are_means_over_episodes_and_matches_are_seeded():
    rusher = scripted_policy("rusher", {"team_0": toward(1)})
    keeper = scripted_policy("keeper", {"team_1": toward(1)})
    a = play_match(make_env, [rusher, keeper], episodes=3, seed=3, max_steps=30)
    b = play_match(make_env, [rusher, keeper], episodes=3, seed=3, max_steps=30)
    assert torch.equal(a.scores, b.scores) and a.episodes == 3
    assert a.wins.sum() <= 3


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_rotations_give_every_policy_every_team_once(n):
    matches = rotations(n)
    assert len(matches) == n
    assert all(sorted(m) == list(range(n)) for m in matches)  # each match: one policy per team
    pairs = {(team, policy) for m in matches for team, policy in enumerate(m)}
    assert len(pairs) == n * n  # every (team, policy) once


def test_a_match_needs_one_policy_per_team_and_the_attack_defend_scenario():
    rusher = scripted_policy("rusher", {"team_0": toward(1)})
    with pytest.raises(ConfigError, match=r"one policy per team: the env has 2 teams"):
        play_match(make_env, [rusher], episodes=1)
    from cimorl.envs import ResourceAssignmentEnv

    with pytest.raises(ConfigError, match="attacker-defender"):
        play_match(lambda e: ResourceAssignmentEnv(num_envs=e), [rusher], episodes=1)


#: a cimorl-train env config of the attacker-defender scenario at its smallest
SMALL = {
    "name": "attack_defend",
    "_target_": "cimorl.envs:AttackDefendEnv",
    "max_steps": 40,
    "options": {"n_teams": 2, "n_agents": 2},
}


def test_scripted_entries_parse_their_options_and_refuse_unknown_ones():
    assert [is_scripted(e) for e in ("scripted", "scripted:rush=0.7", "a/scripted.pt")] == [
        True,
        True,
        False,
    ]
    assert parse_scripted("scripted") == {}
    assert parse_scripted("scripted:rush=0.7;guard_radius=0.4") == {
        "rush": 0.7,
        "guard_radius": 0.4,
    }
    env = make_env_factory(SMALL)(1, 0)
    policy = policy_from_script(env, {"rush": 1.0})
    assert policy.name == "scripted (rush=1.0)" and policy.module.rush == 1.0
    # the options not given keep the scenario's values
    assert policy.module.avoid_radius == env.scenario.scripted_policy().avoid_radius
    with pytest.raises(ConfigError, match=r"not arguments of AttackDefendHeuristic; it takes"):
        policy_from_script(env, {"speed": 2})
    with pytest.raises(ConfigError, match="rush must be in"):
        policy_from_script(env, {"rush": 2.0})
    with pytest.raises(ConfigError, match="not key=value"):
        parse_scripted("scripted:rush")


def test_scripted_against_scripted_is_symmetric_in_expectation():
    make = make_env_factory(SMALL)
    script = policy_from_script(make(1, 0))
    r = play_match(lambda e: make(e, 0), [script, script], episodes=256, seed=0, max_steps=40)
    attack, defence = r.scores[:, 0], r.scores[:, 1]  # [T]
    assert attack.min() > 0  # both teams reach the other's home
    assert abs(attack[0] - attack[1]) <= 0.15 * attack.mean()
    # zero-sum between two teams: one team's attack is the other's lost defence
    assert torch.allclose(defence.flip(0), -attack)
    assert abs(r.wins[0] - r.wins[1]) <= 16  # of 256 episodes (ties win for nobody)


def test_a_team_that_rushes_outscores_one_that_stays_home(tmp_path):
    rows = run_tournament(
        ["scripted:rush=1.0", "scripted:rush=0.0"],
        tmp_path,
        episodes=8,
        seed=0,
        max_steps=40,
        plots=False,
        env=SMALL,
    )
    for row in rows:  # whichever team it plays, in both rotations
        rushing = row["policy"] == "scripted (rush=1.0)"
        assert (row["attack +1"] > 0) == rushing and (row["defence"] < 0) != rushing
    assert [r["wins"] for r in rows if r["policy"] == "scripted (rush=0.0)"] == [0, 0]


def test_a_scripted_team_plays_a_checkpoint_in_the_rotation(tiny_checkpoints, tmp_path):
    checkpoint = tiny_checkpoints["momappo"]  # attack-defend, 2 teams of 2
    rows = run_tournament(["scripted", checkpoint], tmp_path, episodes=2, seed=1, max_steps=8)
    assert [(r["match"], r["team"]) for r in rows] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for team in (0, 1):  # the scripted controller plays every team once
        assert {r["policy"].split()[0] for r in rows if r["team"] == team} == {
            "scripted",
            "momappo",
        }
    assert "| scripted |" in (tmp_path / "matches.md").read_text()
    assert all(isinstance(r["wins"], int) for r in rows)
    with pytest.raises(ConfigError, match="every entry is scripted: give the env"):
        run_tournament(["scripted", "scripted"], tmp_path / "x")
    with pytest.raises(ConfigError, match="attacker-defender"):
        env = {**SMALL, "_target_": "cimorl.envs:ResourceAssignmentEnv", "options": {}}
        run_tournament(["scripted", "scripted"], tmp_path / "y", env=env)


@pytest.mark.integration  # trains a TINY run of its own (~10 s)
def test_a_policy_trained_against_scripted_teams_plays_the_full_game(tiny_checkpoints, tmp_path):
    checkpoint = tiny_checkpoints["vs_scripted"]  # 3 teams of 2, teams 1 and 2 scripted
    rows = run_tournament([checkpoint, "scripted", "scripted"], tmp_path, episodes=2, max_steps=8)
    assert len(rows) == 9  # three matches of three teams: the scripted teams are back in play
    for team in range(3):
        assert sum(r["policy"].startswith("cimorl_guided") for r in rows if r["team"] == team) == 1


def test_matches_play_the_fixed_seats_whatever_the_training_env(
    tiny_checkpoints, tmp_path, monkeypatch
):
    import cimorl.training.envs as envs
    from cimorl.training.checkpoint import load_checkpoint

    checkpoint = tiny_checkpoints["vs_scripted"]
    assert load_checkpoint(checkpoint)["config"]["env"]["options"]["random_seats"] is True
    seen, real = [], envs.make_env_factory
    monkeypatch.setattr(envs, "make_env_factory", lambda cfg: seen.append(cfg) or real(cfg))
    run_tournament(
        [checkpoint, "scripted", "scripted"], tmp_path, episodes=1, max_steps=4, plots=False
    )
    assert seen and not any(c.options.get("random_seats", False) for c in seen)


def test_cimorl_match_takes_scripted_entries_as_written(tmp_path, monkeypatch, capsys):
    from cimorl.apps.match import main, quote_options

    assert quote_options("checkpoints=[scripted:rush=0.7,a.pt]") == (
        "checkpoints=['scripted:rush=0.7',a.pt]"
    )
    assert quote_options("episodes=3") == "episodes=3"
    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    argv = [
        "checkpoints=[scripted,scripted:rush=0.7]",  # every team scripted: env=, two teams
        *("env.options.n_agents=2", "episodes=1", "max_steps=5", f"out={tmp_path / 'm'}"),
    ]
    monkeypatch.setattr(sys, "argv", ["cimorl-match", *argv, *quiet])
    main()
    text = capsys.readouterr().out
    assert "| scripted (rush=0.7) |" in text and "| scripted |" in text
