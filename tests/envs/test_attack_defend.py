"""Tests of the multi-team attackers-defenders scenario and its TorchRL / PettingZoo faces."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from cimorl.envs import MOPettingZooWrapper
from cimorl.envs.attack_defend import (
    AttackDefendConfig,
    AttackDefendEnv,
    AttackDefendParallelEnv,
    AttackDefendScenario,
)

# homes of the default 4-team layout: (0.7, 0), (0, 0.7), (-0.7, 0), (0, -0.7)
HOME = [(0.7, 0.0), (0.0, 0.7), (-0.7, 0.0), (0.0, -0.7)]
# parking spots far from every home region and from each other (team-major, 2 agents each)
PARK = [
    (0.95, 0.95),
    (-0.95, 0.95),
    (-0.95, -0.95),
    (0.95, -0.95),
    (0.95, 0.6),
    (0.6, 0.95),
    (-0.95, -0.6),
    (-0.6, -0.95),
]
# a config where destruction happens quickly under random actions
CROWDED = dict(n_teams=3, n_agents=2, destroy_radius=0.5, home_distance=0.3, home_radius=0.1)


def make_state(scenario: AttackDefendScenario, pos, alive=None, vel=None) -> TensorDict:
    """A batch-[1] state with the given positions [T, n, dim] (and the default homes)."""
    pos = torch.tensor(pos, dtype=torch.float32).unsqueeze(0)
    state = scenario.reset((1,), torch.Generator().manual_seed(0))
    state["pos"] = pos
    if alive is not None:
        state["alive"] = torch.tensor(alive, dtype=torch.bool).unsqueeze(0)
    state["vel"] = torch.zeros_like(pos) if vel is None else torch.tensor(vel).unsqueeze(0)
    return state


def parked(overrides: dict | None = None) -> list[list[tuple[float, float]]]:
    """Positions [4, 2, 2] with every agent parked, except ``overrides[(team, agent)] = xy``."""
    pos = [[PARK[2 * t + i] for i in range(2)] for t in range(4)]
    for (t, i), xy in (overrides or {}).items():
        pos[t][i] = xy
    return pos


def hold(state: TensorDict, scenario: AttackDefendScenario) -> dict[str, torch.Tensor]:
    """Actions that keep agents at rest where they are (the PD reference = the position)."""
    return {g: state["pos"][:, t].clone() for t, g in enumerate(scenario.group_names)}


def stacked_rewards(scenario, prev, state) -> torch.Tensor:
    """All groups' rewards ``[*B, T, n, K + 1]``."""
    rew = scenario.reward(prev, state)
    return torch.stack([rew[g] for g in scenario.group_names], -3)


def assert_td_close(a: TensorDict, b: TensorDict) -> None:
    """Leaf-by-leaf: floats close (1e-6), everything else equal."""
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        if x.is_floating_point():
            torch.testing.assert_close(x, y, rtol=0, atol=1e-6, msg=str(key))
        else:
            assert torch.equal(x, y), key


def random_actions(env_or_scenario, batch, generator):
    sc = getattr(env_or_scenario, "scenario", env_or_scenario)
    return {
        g: torch.rand(*batch, sc.group_size, sc.dim, generator=generator) * 2.4 - 1.2
        for g in sc.group_names
    }


# ---------------------------------------------------------------------- specs and APIs
@pytest.mark.parametrize(
    "options",
    [dict(n_teams=2, n_agents=1), dict(n_teams=3, n_agents=2), {}, dict(dim=3, n_agents=3)],
)
def test_check_env_specs(options):
    env = AttackDefendEnv(num_envs=3, seed=0, **options)
    check_env_specs(env, seed=0)
    sc = env.scenario
    td = env.rollout(4)
    for g in sc.group_names:
        assert td["next", g, "reward"].shape == (3, 4, sc.group_size, sc.config.n_teams)
        assert td["next", g, "mask"].shape == (3, 4, sc.group_size)
        assert td["next", g, "adjacency"].shape == (3, 4, sc.group_size, sc.group_size)
    assert sc.group_names == tuple(f"team_{t}" for t in range(sc.config.n_teams))


@pytest.mark.parametrize("flatten", [True, False])
@pytest.mark.parametrize("options", [dict(n_teams=3, n_agents=2), CROWDED])
def test_parallel_api(flatten, options):
    parallel_api_test(AttackDefendParallelEnv(flatten=flatten, **options), num_cycles=60)


def test_parallel_env_drops_destroyed_agents():
    env = AttackDefendParallelEnv(**CROWDED)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    seen_termination = False
    while env.agents:
        acting = list(env.agents)
        _, rew, term, _, _ = env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in acting})
        for a in acting:
            assert rew[a].shape == (3,)
            assert env.reward_space(a).contains(rew[a])
            if term[a] and env.agents:
                assert a not in env.agents
                seen_termination = True
    assert seen_termination


def test_mo_wrapper_check_env_specs():
    env = MOPettingZooWrapper(AttackDefendParallelEnv(**CROWDED), use_mask=True, seed=0)
    check_env_specs(env, seed=0)
    for g in ("team_0", "team_1", "team_2"):
        assert env.reward_spec[g, "reward"].shape == (2, 3)
    td = env.rollout(5, break_when_any_done=False)
    assert td["next", "team_0", "reward"].shape == (5, 2, 3)


def test_flat_layout_and_reward_space():
    env = AttackDefendParallelEnv(n_teams=3, n_agents=2, dim=3)
    layout = env.observation_layout()
    assert list(layout) == [
        "velocity",
        "position",
        "safe_areas/rel_pos",
        "teammates/rel_pos",
        "teammates/mask",
        "opponents/rel_pos",
        "opponents/mask",
    ]
    sizes = [s.stop - s.start for s in layout.values()]
    assert sizes == [3, 3, 3 * 3, 1 * 3, 1, 2 * 2 * 3, 2 * 2]
    assert env.observation_space("team_0_0").shape == (sum(sizes),)
    space = env.reward_space("team_2_1")
    # attack in [-rw_collision, rw_attack], defence in [-rw_defence - rw_collision, 0]
    np.testing.assert_array_equal(space.low, [-20.0, -20.0, -21.0])
    np.testing.assert_array_equal(space.high, [1.0, 1.0, 0.0])


# ---------------------------------------------------------------------- reset and layout
def test_reset_layout():
    sc = AttackDefendScenario(AttackDefendConfig(dim=3))
    state = sc.reset((50,), torch.Generator().manual_seed(0))
    home = torch.tensor([[*xy, 0.0] for xy in HOME])
    torch.testing.assert_close(state["home"], home.expand(50, 4, 3), atol=1e-6, rtol=0)
    offset = state["pos"] - state["home"].unsqueeze(-2)
    assert offset.abs().max() <= 0.15 + 1e-6
    assert offset.abs().max() > 0.1  # spread over the cube, not a point
    assert state["alive"].all() and (state["vel"] == 0).all() and (state["step_count"] == 0).all()


def test_random_seats_turn_the_teams_round_the_homes_in_their_cyclic_order():
    sc = AttackDefendScenario(AttackDefendConfig(random_seats=True))
    state = sc.reset((64,), torch.Generator().manual_seed(0))
    home = torch.tensor(HOME)
    shifts = []
    for e in range(64):  # team t sits in seat (t + k) % 4, one k per env
        k = [s for s in range(4) if torch.allclose(state["home"][e], home.roll(-s, 0), atol=1e-6)]
        assert len(k) == 1, state["home"][e]
        shifts.append(k[0])
    assert set(shifts) == {0, 1, 2, 3}
    offset = state["pos"] - state["home"].unsqueeze(-2)  # agents spawn at their own new home
    assert offset.abs().max() <= 0.15 + 1e-6
    fixed = AttackDefendScenario(AttackDefendConfig()).reset((64,), torch.Generator())
    torch.testing.assert_close(fixed["home"], home.expand(64, 4, 2), atol=1e-6, rtol=0)
    env = AttackDefendEnv(num_envs=3, seed=0, random_seats=True)
    check_env_specs(env, seed=0)
    with pytest.raises(ValueError, match="random_seats=True moves the homes"):
        env.scenario.state_from_observation(env.scenario.local_state(state[:2]))


# ---------------------------------------------------------------------- rewards, hand-built
def test_infiltration_rewards_the_right_attack_objective():
    sc = AttackDefendScenario(AttackDefendConfig(n_agents=2, sensing_radius=0.5))
    # team 0 agent 0 in team 2's home: o(0, m) = (1 + m) % 4 = 2 -> m = 1
    # team 1 agent 0 in team 0's home: o(1, m) = (2 + m) % 4 = 0 -> m = 2
    state = make_state(sc, parked({(0, 0): HOME[2], (1, 0): HOME[0]}))
    nxt = sc.step(state, hold(state, sc))
    torch.testing.assert_close(nxt["pos"], state["pos"])  # at rest
    rew = stacked_rewards(sc, state, nxt)[0]  # [T, n, K + 1]
    expected = torch.zeros(4, 2, 4)
    expected[0, 0, 1] = 1.0
    expected[1, 0, 2] = 1.0
    torch.testing.assert_close(rew, expected, rtol=0, atol=0)


def test_defence_penalty_once_and_only_within_sensing():
    sc = AttackDefendScenario(AttackDefendConfig(n_agents=2, sensing_radius=0.5))
    # two intruders (teams 1 and 2) in team 0's home; team 0 agent 0 sees them, agent 1 does not
    intruder_a, intruder_b = (0.7, 0.05), (0.7, -0.1)
    defender_near, defender_far = (0.7, 0.4), (0.95, 0.95)
    state = make_state(
        sc,
        parked(
            {(1, 0): intruder_a, (2, 0): intruder_b, (0, 0): defender_near, (0, 1): defender_far}
        ),
    )
    rew = stacked_rewards(sc, state, state)[0]
    assert rew[0, 0].tolist() == [0.0, 0.0, 0.0, -1.0]  # once per step, not per intruder
    assert rew[0, 1].tolist() == [0.0, 0.0, 0.0, 0.0]  # out of sensing
    # the intruders get their attack reward: o(1, 2) = 0, o(2, 1) = 0
    assert rew[1, 0].tolist() == [0.0, 0.0, 1.0, 0.0]
    assert rew[2, 0].tolist() == [0.0, 1.0, 0.0, 0.0]
    # a dead intruder is no intrusion
    alive = [[True, True], [False, True], [False, True], [True, True]]
    dead = make_state(sc, state["pos"][0].tolist(), alive=alive)
    assert stacked_rewards(sc, dead, dead)[0, 0, 0].tolist() == [0.0, 0.0, 0.0, 0.0]


def test_teammate_collision_penalises_every_objective():
    sc = AttackDefendScenario(AttackDefendConfig(n_agents=2))
    # team 3's agents 0.03 apart (< collision_radius 0.05), parked far from any home
    state = make_state(sc, parked({(3, 0): (-0.6, -0.95), (3, 1): (-0.6, -0.92)}))
    rew = stacked_rewards(sc, state, state)[0]
    expected = torch.zeros(4, 2, 4)
    expected[3] = -20.0
    torch.testing.assert_close(rew, expected, rtol=0, atol=0)
    # with an attack on top: team 3 agent 0 in team 0's home (o(3, 0) = 0)
    state = make_state(sc, parked({(3, 0): (0.7, 0.0), (3, 1): (0.7, 0.03)}))
    rew = stacked_rewards(sc, state, state)[0]
    assert rew[3, 0].tolist() == [1.0 - 20.0, -20.0, -20.0, -20.0]
    assert rew[3, 1].tolist() == [1.0 - 20.0, -20.0, -20.0, -20.0]
    assert rew[0, 0].tolist() == [0.0, 0.0, 0.0, -1.0]  # (0.95, 0.95) sees the intruders
    # a dead teammate does not collide
    alive = [[True, True]] * 3 + [[True, False]]
    state = make_state(sc, state["pos"][0].tolist(), alive=alive)
    assert stacked_rewards(sc, state, state)[0, 3, 0].tolist() == [1.0, 0.0, 0.0, 0.0]


def test_mutual_destruction():
    sc = AttackDefendScenario(AttackDefendConfig(n_agents=2))
    # team 0 agent 0 and team 1 agent 0 0.05 apart in team 2's home (both would attack it);
    # team 2 agent 1 defends nearby, team 0 agent 1 is their teammate within comm range
    pos = parked(
        {
            (0, 0): (-0.725, 0.0),
            (1, 0): (-0.675, 0.0),
            (2, 1): (-0.7, 0.5),
            (0, 1): (-0.7, -0.5),
        }
    )
    state = make_state(sc, pos)
    before = stacked_rewards(sc, state, state)[0]
    assert before[0, 0, 1] == 1.0 and before[1, 0, 0] == 1.0 and before[2, 1, 3] == -1.0
    assert sc.adjacency(state)["team_0"][0].tolist() == [[False, True], [True, False]]

    nxt = sc.step(state, hold(state, sc))
    alive = nxt["alive"][0]
    assert alive.tolist() == [[False, True], [False, True], [True, True], [True, True]]
    assert not sc.terminated(nxt).item()
    # no reward for the dead, and nobody is penalised by the dead intruders
    rew = stacked_rewards(sc, state, nxt)[0]
    assert (rew == 0).all()
    # masked, not visible, not adjacent
    assert sc.agent_mask(nxt)["team_0"][0].tolist() == [False, True]
    assert sc.agent_mask(nxt)["team_1"][0].tolist() == [False, True]
    assert sc.adjacency(nxt)["team_0"][0].tolist() == [[False, False], [False, False]]
    obs = sc.observe(nxt)
    # team 2 agent 1: opponent slot 0 is o(2, 0) = team 3, slot 1 is team 0, slot 2 is team 1
    mask = obs["team_2"]["opponents", "mask"][0, 1]
    assert not mask[1, 0] and not mask[2, 0]
    assert (obs["team_2"]["opponents", "rel_pos"][0, 1, 1, 0] == 0).all()
    assert not obs["team_0"]["teammates", "mask"][0, 1].any()
    # a dead agent's own observation is all zeros / False
    for key, value in obs["team_0"][0, 0].items(include_nested=True, leaves_only=True):
        assert not value.any(), key
    # frozen: a dead agent ignores its action, stays put with zero velocity
    push = {g: torch.ones(1, 2, 2) for g in sc.group_names}
    later = sc.step(nxt, push)
    torch.testing.assert_close(later["pos"][0, 0, 0], nxt["pos"][0, 0, 0], rtol=0, atol=0)
    assert (later["vel"][0, 0, 0] == 0).all() and (later["vel"][0, 0, 1] != 0).all()
    assert later["alive"][0].tolist() == alive.tolist()

    # the TorchRL face writes the mask
    env = AttackDefendEnv(num_envs=1, n_agents=2, seed=0)
    td = env.reset(TensorDict({"state": state}, batch_size=[1]))
    for t, g in enumerate(sc.group_names):
        td[g, "action"] = state["pos"][:, t].clone()
    out = env.step(td)["next"]
    assert out["team_0", "mask"][0].tolist() == [False, True]
    assert out["team_1", "mask"][0].tolist() == [False, True]
    assert out["team_2", "mask"][0].all()


def test_destruction_is_simultaneous():
    sc = AttackDefendScenario(AttackDefendConfig(n_agents=2))
    # a chain A (team 0) - B (team 1) - C (team 2), 0.08 apart each, A and C 0.16 apart
    pos = parked({(0, 0): (0.0, 0.0), (1, 0): (0.08, 0.0), (2, 0): (0.16, 0.0)})
    nxt = sc.step(make_state(sc, pos), hold(make_state(sc, pos), sc))
    assert nxt["alive"][0, :, 0].tolist() == [False, False, False, True]
    # a destroyed agent destroys nobody
    pos = parked({(0, 0): (0.0, 0.0), (1, 0): (0.05, 0.0)})
    alive = [[False, True], [True, True], [True, True], [True, True]]
    state = make_state(sc, pos, alive=alive)
    assert sc.step(state, hold(state, sc))["alive"][0].tolist() == alive
    # teammates never destroy each other
    pos = parked({(0, 0): (0.0, 0.0), (0, 1): (0.08, 0.0)})
    nxt = sc.step(make_state(sc, pos), hold(make_state(sc, pos), sc))
    assert nxt["alive"].all()


def test_terminated_when_fewer_than_two_teams_remain():
    sc = AttackDefendScenario(AttackDefendConfig(n_teams=3, n_agents=2))
    state = sc.reset((3,), torch.Generator().manual_seed(0))
    alive = torch.ones(3, 3, 2, dtype=torch.bool)
    alive[1, 1:] = False  # only team 0 left
    alive[2, 1] = False  # teams 0 and 2 left
    alive[2, 2, 0] = False
    state["alive"] = alive
    assert sc.terminated(state).tolist() == [False, True, False]


# ---------------------------------------------------------------------- reference check
def reference(sc: AttackDefendScenario, state: TensorDict):
    """Loop-per-agent reference of observation, adjacency and reward of a batch-[1] state."""
    c = sc.config
    t_, n, d = c.n_teams, c.n_agents, c.dim
    pos, vel, alive, home = (state[k][0] for k in ("pos", "vel", "alive", "home"))
    obs = {
        "velocity": torch.zeros(t_, n, d),
        "position": torch.zeros(t_, n, d),
        "safe_areas/rel_pos": torch.zeros(t_, n, t_, d),
        "teammates/rel_pos": torch.zeros(t_, n, n - 1, d),
        "teammates/mask": torch.zeros(t_, n, n - 1, dtype=torch.bool),
        "opponents/rel_pos": torch.zeros(t_, n, t_ - 1, n, d),
        "opponents/mask": torch.zeros(t_, n, t_ - 1, n, dtype=torch.bool),
    }
    adj = torch.zeros(t_, n, n, dtype=torch.bool)
    rew = torch.zeros(t_, n, t_)

    def dist(a, b):
        return float((a - b).norm())

    for s in range(t_):
        order = [(s + 1 + m) % t_ for m in range(t_ - 1)]
        for i in range(n):
            if not alive[s, i]:
                continue
            p = pos[s, i]
            obs["velocity"][s, i] = vel[s, i]
            obs["position"][s, i] = p
            for k, h in enumerate([*order, s]):
                obs["safe_areas/rel_pos"][s, i, k] = p - home[h]
            slot = 0
            for j in range(n):
                if j == i:
                    continue
                if alive[s, j] and dist(p, pos[s, j]) < c.sensing_radius:
                    obs["teammates/mask"][s, i, slot] = True
                    obs["teammates/rel_pos"][s, i, slot] = p - pos[s, j]
                if alive[s, j] and dist(p, pos[s, j]) < c.comm_range:
                    adj[s, i, j] = True
                slot += 1
            for m, o in enumerate(order):
                for j in range(n):
                    if alive[o, j] and dist(p, pos[o, j]) < c.sensing_radius:
                        obs["opponents/mask"][s, i, m, j] = True
                        obs["opponents/rel_pos"][s, i, m, j] = p - pos[o, j]
            for m, o in enumerate(order):
                if dist(p, home[o]) < c.home_radius:
                    rew[s, i, m] += c.rw_attack
            if any(
                alive[o, j]
                and dist(pos[o, j], home[s]) < c.home_radius
                and dist(p, pos[o, j]) < c.sensing_radius
                for o in order
                for j in range(n)
            ):
                rew[s, i, t_ - 1] -= c.rw_defence
            if any(
                j != i and alive[s, j] and dist(p, pos[s, j]) < c.collision_radius for j in range(n)
            ):
                rew[s, i] -= c.rw_collision
    return obs, adj, rew


@pytest.mark.parametrize("dim", [2, 3])
def test_matches_loop_reference_on_random_states(dim):
    # radii chosen so that every term (visibility, intrusions, collisions) happens often
    cfg = AttackDefendConfig(
        n_teams=3,
        n_agents=3,
        dim=dim,
        sensing_radius=0.6,
        comm_range=0.8,
        home_distance=0.5,
        home_radius=0.4,
        collision_radius=0.3,
        spawn_extent=0.6,
    )
    sc = AttackDefendScenario(cfg)
    gen = torch.Generator().manual_seed(0)
    batch = 40
    state = sc.reset((batch,), gen)
    state["vel"] = torch.randn(state["vel"].shape, generator=gen)
    state["alive"] = torch.rand(state["alive"].shape, generator=gen) < 0.8
    obs, adj, rew = sc.outputs(state, state)
    low, high = sc.reward_bounds()
    counts = {"seen": 0, "hidden": 0, "defence": 0, "collision": 0, "attack": 0}
    for b in range(batch):
        ref_obs, ref_adj, ref_rew = reference(sc, state[b : b + 1])
        for t, g in enumerate(sc.group_names):
            for key, want in ref_obs.items():
                got = obs[g][b].get(tuple(key.split("/")))
                torch.testing.assert_close(got, want[t], msg=f"{g} {key} env {b}")
            assert torch.equal(adj[g][b], ref_adj[t])
            torch.testing.assert_close(rew[g][b], ref_rew[t], rtol=0, atol=1e-6)
            assert (rew[g][b] >= torch.tensor(low)).all() and (
                rew[g][b] <= torch.tensor(high)
            ).all()
        m = ref_obs["opponents/mask"]
        counts["seen"] += int(m.sum())
        counts["hidden"] += int((~m).sum())
        # the defence entry falls below attack 0 exactly when the defence penalty applies
        counts["defence"] += int((ref_rew[..., -1] < ref_rew[..., 0]).sum())
        counts["collision"] += int((ref_rew[..., 0] <= -19).sum())
        counts["attack"] += int((ref_rew[..., :-1] > 0).sum())
    assert all(v > 0 for v in counts.values()), counts
    # observe / adjacency / reward agree with outputs
    for g in sc.group_names:
        assert (sc.observe(state)[g] == obs[g]).all()
        assert torch.equal(sc.adjacency(state)[g], adj[g])
        assert torch.equal(sc.reward(state, state)[g], rew[g])


# ---------------------------------------------------------------------- trajectories
def rollout_states(env: AttackDefendEnv, actions: list[dict[str, torch.Tensor]]):
    """Step ``env`` (already reset) through ``actions``; the stacked outputs."""
    outs = []
    for act in actions:
        td = TensorDict({g: {"action": a} for g, a in act.items()}, batch_size=env.batch_size)
        outs.append(env.step(td)["next"].clone())
    return torch.stack(outs)


def test_determinism_with_a_seed():
    gen = torch.Generator().manual_seed(5)
    actions = [random_actions(AttackDefendScenario(), (4,), gen) for _ in range(8)]
    a, b, c = (AttackDefendEnv(num_envs=4, seed=s) for s in (3, 3, 4))
    ra, rb, rc = a.reset(), b.reset(), c.reset()
    assert torch.equal(ra["state", "pos"], rb["state", "pos"])
    assert not torch.equal(ra["state", "pos"], rc["state", "pos"])
    assert (rollout_states(a, actions) == rollout_states(b, actions)).all()
    # set_seed restarts the generator
    a.set_seed(3)
    assert torch.equal(a.reset()["state", "pos"], ra["state", "pos"])


def test_reset_from_state_continues_exactly():
    options = dict(n_teams=3, n_agents=3)
    env = AttackDefendEnv(num_envs=3, seed=0, **options)
    start = env.scenario.reset((3,), torch.Generator().manual_seed(0))
    start["alive"][:, 1, 0] = False  # branch through states with a destroyed agent
    env.reset(TensorDict({"state": start}, batch_size=[3]))
    gen = torch.Generator().manual_seed(1)
    rollout_states(env, [random_actions(env, (3,), gen) for _ in range(3)])
    saved = env.state.clone()
    assert saved["step_count"].eq(3).all() and (saved["vel"] != 0).any()
    actions = [random_actions(env, (3,), gen) for _ in range(6)]
    original = rollout_states(env, actions)
    other = AttackDefendEnv(num_envs=3, seed=123, **options)
    other.reset(TensorDict({"state": saved}, batch_size=[3]))
    branched = rollout_states(other, actions)
    assert (original == branched).all()
    assert not original["state", "alive"][:, :, 1, 0].any()


def test_batched_matches_single_env():
    sc = AttackDefendScenario(AttackDefendConfig(n_teams=3, n_agents=2))
    singles = [sc.reset((1,), torch.Generator().manual_seed(s)) for s in range(3)]
    batched_env = AttackDefendEnv(num_envs=3, n_teams=3, n_agents=2)
    batched_env.reset(TensorDict({"state": torch.cat(singles)}, batch_size=[3]))
    gen = torch.Generator().manual_seed(2)
    actions = [random_actions(sc, (3,), gen) for _ in range(10)]
    batched = rollout_states(batched_env, actions)
    for b, state in enumerate(singles):
        env = AttackDefendEnv(num_envs=1, n_teams=3, n_agents=2)
        env.reset(TensorDict({"state": state}, batch_size=[1]))
        single = rollout_states(env, [{g: a[b : b + 1] for g, a in act.items()} for act in actions])
        assert_td_close(batched[:, b : b + 1], single)


def test_pettingzoo_and_torchrl_faces_agree():
    options = dict(n_teams=3, n_agents=2, destroy_radius=0.3, home_distance=0.3, home_radius=0.1)
    pz = AttackDefendParallelEnv(**options)
    trl = AttackDefendEnv(num_envs=1, seed=7, **options)
    pz_obs, _ = pz.reset(seed=7)
    td = trl.reset()
    sc = trl.scenario
    layout = pz.observation_layout()
    rng = np.random.default_rng(0)
    steps = 0
    while pz.agents:
        for agent in pz.agents:
            g, i = agent.rsplit("_", 1)
            flat = torch.cat(
                [
                    td[g, "observation"].get(tuple(k.split("/")))[0, int(i)].flatten().float()
                    for k in layout
                ]
            )
            np.testing.assert_allclose(pz_obs[agent], flat.numpy(), rtol=0, atol=1e-6)
            assert td[g, "mask"][0, int(i)]
        masked = sum(int((~td[g, "mask"]).sum()) for g in sc.group_names)
        assert len(pz.agents) == 6 - masked
        act = {g: torch.zeros(1, 2, 2) for g in sc.group_names}
        pz_act = {}
        for agent in pz.agents:
            g, i = agent.rsplit("_", 1)
            a = rng.uniform(-1, 1, 2).astype(np.float32)
            pz_act[agent] = a
            act[g][0, int(i)] = torch.from_numpy(a)
        pz_obs, pz_rew, pz_term, _, _ = pz.step(pz_act)
        step_in = TensorDict({g: {"action": a} for g, a in act.items()}, batch_size=[1])
        out = trl.step(step_in)["next"]
        assert (out["state"] == pz.core_state).all()
        for agent, r in pz_rew.items():
            g, i = agent.rsplit("_", 1)
            np.testing.assert_allclose(r, out[g, "reward"][0, int(i)].numpy(), rtol=0, atol=1e-6)
            assert pz_term[agent] == (not out[g, "mask"][0, int(i)] or bool(out["terminated"]))
        td = out
        steps += 1
    assert 1 < steps < 250  # the episode ended by destruction, with destroyed agents on the way


# ---------------------------------------------------------------------- bad input
def test_bad_input_raises_clear_errors():
    env = AttackDefendEnv(num_envs=2, n_teams=2, n_agents=2, seed=0)
    env.reset()

    def step(a0, a1):
        return env.step(TensorDict({"team_0": {"action": a0}, "team_1": {"action": a1}}, [2]))

    with pytest.raises(ValueError, match=r"team_1.*shape \(2, 3, 2\).*expected \(2, 2, 2\)"):
        step(torch.zeros(2, 2, 2), torch.zeros(2, 3, 2))
    with pytest.raises(ValueError, match=r"team_1.*NaN"):
        step(torch.zeros(2, 2, 2), torch.full((2, 2, 2), float("nan")))
    with pytest.raises(ValueError, match=r"unknown option.*n_team"):
        AttackDefendEnv(n_team=3)
    with pytest.raises(ValueError, match=r"unknown option.*speed"):
        AttackDefendParallelEnv(speed=3)
    state = env.state.clone().exclude("alive")
    with pytest.raises(ValueError, match="alive"):
        env.reset(TensorDict({"state": state}, batch_size=[2]))
    pz = AttackDefendParallelEnv(n_teams=2, n_agents=2)
    pz.reset(seed=0)
    with pytest.raises(ValueError, match="alive"):
        pz.reset(options={"state": pz.core_state.exclude("alive")})
    with pytest.raises(ValueError, match=r"team_0_1.*shape"):
        pz.step({"team_0_1": np.zeros(3, np.float32)})


@pytest.mark.parametrize(
    ("options", "match"),
    [
        (dict(n_teams=1), "n_teams"),
        (dict(n_agents=0), "n_agents"),
        (dict(dim=4), "dim"),
        (dict(destroy_radius=0.0), "destroy_radius"),
        (dict(sensing_radius=-1.0), "sensing_radius"),
        (dict(n_teams=8, home_radius=0.3), "overlap"),
        (dict(home_distance=0.9, home_radius=0.2), "inside the box"),
        (dict(rw_collision=-1.0), "rw_collision"),
    ],
)
def test_config_validation(options, match):
    with pytest.raises(ValueError, match=match):
        AttackDefendConfig(**options)


def test_actions_outside_the_box_are_clipped():
    sc = AttackDefendScenario(AttackDefendConfig(n_teams=2, n_agents=2))
    state = sc.reset((2,), torch.Generator().manual_seed(0))
    big = {g: torch.full((2, 2, 2), 5.0) for g in sc.group_names}
    one = {g: torch.full((2, 2, 2), 1.0) for g in sc.group_names}
    assert (sc.step(state, big) == sc.step(state, one)).all()
    env = AttackDefendEnv(num_envs=2, n_teams=2, n_agents=2, seed=0)
    env.reset(TensorDict({"state": state}, batch_size=[2]))
    out = env.step(TensorDict({g: {"action": -a} for g, a in big.items()}, batch_size=[2]))
    assert torch.equal(
        out["next", "state", "pos"], sc.step(state, {g: -a for g, a in one.items()})["pos"]
    )


def test_cyclic_order_gives_every_team_the_same_relative_layout():
    # with a symmetric layout (agents at their home centres), every team's observation of the
    # safe areas is the same after rotating by its home angle
    sc = AttackDefendScenario(AttackDefendConfig(n_teams=4, n_agents=1, sensing_radius=2.0))
    state = make_state(sc, [[xy] for xy in HOME])
    rel = sc.observe(state)
    for t, g in enumerate(sc.group_names):
        angle = -2 * math.pi * t / 4
        rot = torch.tensor(
            [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
        )
        base = rel["team_0"]["safe_areas", "rel_pos"][0, 0]
        got = rel[g]["safe_areas", "rel_pos"][0, 0] @ rot.T
        torch.testing.assert_close(got, base, atol=1e-5, rtol=0)
        torch.testing.assert_close(
            rel[g]["opponents", "rel_pos"][0, 0, :, 0] @ rot.T,
            rel["team_0"]["opponents", "rel_pos"][0, 0, :, 0],
            atol=1e-5,
            rtol=0,
        )
