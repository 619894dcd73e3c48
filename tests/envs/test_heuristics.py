"""The scripted reference controllers: decentralised, and better than random where they should be."""

from __future__ import annotations

import pytest
import torch

from cimorl.envs import AttackDefendEnv, ResourceAssignmentEnv
from cimorl.envs.heuristics import AttackDefendHeuristic, ResourceHeuristic
from cimorl.training import MatchPolicy, play_match
from cimorl.training.rollouts import UniformRandomPolicy, evaluate_fixed_weights

STARTS = 16


def _returns(policy, make_env, k: int) -> torch.Tensor:
    """Team returns ``[K]`` over STARTS fixed starts (one weight: the scripts ignore it)."""
    out = evaluate_fixed_weights(
        make_env, policy, torch.full((1, k), 1.0 / k), 250, seed=0, episodes=STARTS
    )
    return out["returns"][0]


def test_the_resource_script_beats_random_on_every_objective_it_can(one_thread):
    make_env = lambda n: ResourceAssignmentEnv(num_envs=n, seed=0)  # noqa: E731
    env = make_env(STARTS)
    k = env.scenario.num_objectives
    script = _returns(ResourceHeuristic(), make_env, k)
    random = _returns(UniformRandomPolicy(env.full_action_spec, seed=0), make_env, k)
    deliveries = env.scenario.config.n_consumers
    assert (script[:deliveries] > random[:deliveries]).all(), (script, random)
    assert script[deliveries] > random[deliveries]  # collision: random agents crowd
    assert script[deliveries + 1] >= random[deliveries + 1] - 1e-6  # connectivity kept


def test_the_weight_aware_script_delivers_more_to_the_favoured_consumer(one_thread):
    """``preference > 0``: a weight favouring consumer k raises k's deliveries over the reference."""
    make_env = lambda n: ResourceAssignmentEnv(num_envs=n, seed=0)  # noqa: E731
    k = make_env(1).scenario.num_objectives
    favour = torch.full((2, k), 0.02)
    favour[0, 0] = favour[1, 1] = 1.0 - 0.02 * (k - 1)  # consumer 1, then consumer 2
    weights = torch.cat([torch.full((1, k), 1.0 / k), favour])  # [3, K]

    def returns(policy) -> torch.Tensor:
        return evaluate_fixed_weights(make_env, policy, weights, 250, seed=0, episodes=8)["returns"]

    blind, aware = returns(ResourceHeuristic()), returns(ResourceHeuristic(preference=1.0))
    torch.testing.assert_close(aware[0], blind[0])  # uniform delivery weights: nearest consumer
    assert aware[1, 0] > blind[1, 0] and aware[2, 1] > blind[2, 1], (aware, blind)
    with pytest.raises(ValueError, match=r"'weights'\) has shape"):
        ResourceHeuristic(preference=1.0)(
            make_env(2).reset().set(("agents", "weights"), torch.ones(2, 5, 2))
        )


def test_a_negative_preference_serves_the_consumer_of_least_weight_first(one_thread):
    """``preference < 0`` (the Tchebycheff reading): a near-zero ``w_k`` raises k's deliveries."""
    make_env = lambda n: ResourceAssignmentEnv(num_envs=n, seed=0)  # noqa: E731
    k = make_env(1).scenario.num_objectives
    slight = torch.full((2, k), 1.0 / (k - 1))
    slight[0, 0] = slight[1, 1] = 0.0  # consumer 1, then consumer 2, weigh nothing
    slight = slight / slight.sum(-1, keepdim=True)

    def returns(policy) -> torch.Tensor:
        return evaluate_fixed_weights(make_env, policy, slight, 250, seed=0, episodes=8)["returns"]

    blind = returns(ResourceHeuristic())
    tcheb = returns(ResourceHeuristic(preference=-0.5, ratio_floor=0.1))
    assert tcheb[0, 0] > blind[0, 0] and tcheb[1, 1] > blind[1, 1], (tcheb, blind)


@pytest.mark.parametrize("preference", [1.0, -1.0])
def test_the_ratio_floor_bounds_how_far_a_weight_moves_a_consumer(preference):
    """``ratio_floor`` f: the weighted distance is ``d / max(r, f)^p``, so a zero weight moves a
    consumer by at most ``f^-p``, and ``f = 1`` leaves consumers below the mean untouched."""
    env = ResourceAssignmentEnv(num_envs=4, seed=3)
    td = env.reset()
    k = env.scenario.config.n_consumers
    weights = torch.rand(
        4, 5, env.scenario.num_objectives, generator=torch.Generator().manual_seed(0)
    )
    weights[..., 0] = 0.0  # consumer 1 weighs nothing
    td.set(("agents", "weights"), weights)
    rel = td["agents", "observation", "consumers", "rel_pos"]
    dist = rel.norm(dim=-1)  # [4, 5, K]
    r = weights[..., :k] / weights[..., :k].mean(-1, keepdim=True)
    for floor in (0.2, 1.0):
        script = ResourceHeuristic(preference=preference, ratio_floor=floor)
        weighted = script._distance(td, rel)
        torch.testing.assert_close(weighted, dist / r.clamp_min(floor).pow(preference))
        torch.testing.assert_close(weighted[..., 0], dist[..., 0] / floor**preference)
    below = r < 1
    untouched = ResourceHeuristic(preference=preference, ratio_floor=1.0)._distance(td, rel)
    torch.testing.assert_close(untouched[below], dist[below])


def _poisoned(td, group: str, agent: int):
    """``td`` with every observation entry of agents other than ``agent`` replaced by noise."""
    out = td.clone()
    obs = out[group, "observation"]  # batch [E, N]
    noise = obs.apply(
        lambda v: torch.rand(v.shape) > 0.5 if v.dtype == torch.bool else torch.randn_like(v)
    )
    others = torch.arange(obs.batch_size[-1]) != agent
    obs[:, others] = noise[:, others]
    out.set((group, "observation"), obs)
    return out


@pytest.mark.parametrize(
    ("env", "script"),
    [
        (ResourceAssignmentEnv(num_envs=3, seed=1), ResourceHeuristic()),
        (AttackDefendEnv(num_envs=3, seed=1), AttackDefendHeuristic(rush=0.4)),
    ],
    ids=["resource", "attack_defend"],
)
def test_an_agent_acts_from_its_own_observation_only(env, script):
    td = env.rollout(20, script)[:, -1]  # some steps in, agents spread
    group = env.scenario.group_names[0]
    plain = td.exclude("state")  # no privileged state is needed
    action = script(plain.clone())[group, "action"][:, 0]
    other = script(_poisoned(plain, group, 0))[group, "action"][:, 0]
    torch.testing.assert_close(other, action, rtol=0, atol=0)
    assert (action.abs() <= 1).all()


def _swap_agents(td, group: str, i: int, j: int):
    """``td`` with the observations of agents ``i`` and ``j`` of ``group`` exchanged."""
    obs = td.get((group, "observation"))
    perm = list(range(obs.shape[-1]))
    perm[i], perm[j] = perm[j], perm[i]
    out = td.clone()
    out.set((group, "observation"), obs[..., perm].clone())
    return out, perm


@pytest.mark.parametrize("roles", ["index", "distance"])
def test_distance_roles_follow_the_agents_and_index_roles_do_not(roles, one_thread):
    # a shared policy sees observations, not indices: a script it can imitate gives an
    # observation the same action in whichever agent's slot it is (equivariance)
    env = AttackDefendEnv(num_envs=6, seed=3)
    script = AttackDefendHeuristic(env.scenario.group_names, rush=0.4, roles=roles)
    td = env.rollout(15, script)[:, -1].exclude("state")
    group = env.scenario.group_names[0]
    action = script(td.clone())[group, "action"]  # [E, n, d]
    swapped, perm = _swap_agents(td, group, 0, 4)
    moved = script(swapped)[group, "action"]
    same = torch.isclose(moved, action[:, perm]).all(-1).all(-1)  # [E]
    if roles == "distance":
        assert same.all()
    else:  # agent 0 rushes and agent 4 defends whatever they see: some env tells them apart
        assert not same.all()


def test_distance_roles_send_the_agents_farthest_from_home_and_keep_the_share(one_thread):
    env = AttackDefendEnv(num_envs=8, seed=4)
    group = env.scenario.group_names[0]
    script = AttackDefendHeuristic([group], rush=0.4, roles="distance")
    td = env.reset()
    obs = td[group, "observation"]
    home = obs["position"] - obs["safe_areas", "rel_pos"][..., -1, :]  # [E, n, d]
    rush = script._rushers(obs, home).squeeze(-1)  # [E, n]
    everyone = obs["teammates", "mask"].all(-1)  # [E, n]: the agent senses all its teammates
    dist = (obs["position"] - home).norm(dim=-1)  # [E, n]
    n = dist.shape[-1]
    for e in torch.nonzero(everyone.all(-1)).flatten().tolist():
        # with every teammate sensed, the round(0.4 * 5) = 2 farthest from home rush
        expected = torch.zeros(n, dtype=torch.bool)
        expected[dist[e].argsort(descending=True)[:2]] = True
        assert torch.equal(rush[e], expected), (e, dist[e], rush[e])
    assert everyone.all(-1).any(), "no env where every agent senses its whole team"
    alone = ~obs["teammates", "mask"].any(-1)  # alone: round(0.4 * 1) = 0 rushers, it defends
    assert not rush[alone].any()


def test_roles_name_what_each_agent_is_sent_to(one_thread):
    env = AttackDefendEnv(num_envs=16, seed=5, n_teams=2, n_agents=4)
    group = env.scenario.group_names[0]
    script = AttackDefendHeuristic(
        env.scenario.group_names, rush=0.5, roles="distance", avoid_radius=1e-6
    )
    td = env.rollout(60, script)  # the agents meet: chases, holds and rushes all occur
    obs = td[group, "observation"]
    roles = script.roles_of(obs)  # [E, S, n]
    action = td[group, "action"]
    position = obs["position"]
    areas = obs["safe_areas", "rel_pos"]
    rush_target = (position - areas[..., 0, :]).clamp(-1, 1)
    home = (position - areas[..., -1, :]).clamp(-1, 1)
    opponents = position[..., None, None, :] - obs["opponents", "rel_pos"]  # [E, S, n, T-1, m, d]
    at_opponent = (opponents.clamp(-1, 1) - action[..., None, None, :]).norm(dim=-1) < 1e-5
    sensed = at_opponent & obs["opponents", "mask"]
    close = (obs["teammates", "rel_pos"].norm(dim=-1) < 1e-6) & obs["teammates", "mask"]
    free = ~close.any(-1)  # no teammate within the (tiny) avoid radius: the target is the action
    for index, name in enumerate(AttackDefendHeuristic.ROLE_NAMES):
        chosen = (roles == index) & free
        assert chosen.any(), f"no agent-step in role {name!r}"
        target = {"rush": rush_target, "hold": home}.get(name)
        if target is None:  # a chaser flies at one of the opponents it senses
            assert sensed.flatten(-2).any(-1)[chosen].all()
        else:
            assert torch.allclose(action[chosen], target[chosen], atol=1e-5)


def test_the_attack_defend_script_beats_random_in_a_match(one_thread):
    make_env = lambda n: AttackDefendEnv(num_envs=n, seed=2, n_teams=2, n_agents=3)  # noqa: E731
    env = make_env(8)
    script = MatchPolicy("scripted", AttackDefendHeuristic(rush=0.5))
    random = MatchPolicy("random", UniformRandomPolicy(env.full_action_spec, seed=0))
    result = play_match(make_env, [script, random], episodes=8, seed=0, max_steps=250)
    totals = result.scores.sum(-1)  # the paper's score: home steps gained minus conceded
    assert totals[0] > 0 > totals[1], result.scores
    assert result.wins[0] > result.wins[1]


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: ResourceHeuristic(avoid_radius=0), "avoid_radius must be > 0, got 0"),
        (lambda: ResourceHeuristic(keep_range=-1.0), "keep_range must be > 0 or None, got -1.0"),
        (lambda: AttackDefendHeuristic(rush=1.5), r"rush must be in \[0, 1\], got 1.5"),
        (
            lambda: AttackDefendHeuristic(roles="random"),
            r"roles must be one of \('index', 'distance'\), got 'random'",
        ),
        (lambda: ResourceHeuristic(preference=float("nan")), "preference must be a finite"),
        (lambda: ResourceHeuristic(ratio_floor=0.0), r"ratio_floor must lie in \(0, 1\], got 0"),
        (lambda: ResourceHeuristic(ratio_floor=1.5), r"ratio_floor must lie in \(0, 1\], got 1"),
    ],
)
def test_bad_parameters_are_named(make, message):
    with pytest.raises(ValueError, match=message):
        make()
