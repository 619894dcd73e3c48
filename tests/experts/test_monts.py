"""MONTS (Alg. 1): the optimum it finds, a slow reference tree, visit bookkeeping, the paper's c."""

from __future__ import annotations

import math

import pytest
import torch
from test_momppi import SIGMA, archive, noisy_policy, one_hot, states
from toy_scenario import BEACONS, BeaconScenario

from cimorl.experts import MONTS

ZERO = lambda pos, w: torch.zeros(*pos.shape[:-1], 2)  # noqa: E731 - no leaf value
EXPLOIT = (0.05, 0.5, 0.25)  # c3 < c2: the bonus shrinks as visits grow


def test_the_root_mean_approaches_the_known_optimum_as_simulations_grow():
    """One level, no leaf value: from (0.5, 0) the best move toward the west beacon is (-1, 0)."""
    sc = BeaconScenario(n_agents=1)
    best = torch.tensor([-1.0, 0.0])
    errors = {}
    for t in (16, 64, 512):
        torch.manual_seed(0)
        expert = MONTS(
            sc,
            {"agents": noisy_policy(ZERO)},
            archive(),
            simulations=t,
            horizon=1,
            branching=16,
            c=EXPLOIT,
        )
        out = expert(states(sc, 32), {"agents": one_hot(32, 1, 0)})
        errors[t] = float((out["agents", "expert_loc"] - best).norm(dim=-1).mean())
    # 16 simulations visit the 16 children once each: the plain mean of the policy's samples
    policy_mean = float((torch.tensor([0.25, 0.0]) - best).norm())
    assert abs(errors[16] - policy_mean) < 0.15, errors
    assert errors[512] < errors[64] < errors[16], errors


def test_the_papers_constants_keep_the_root_visits_nearly_uniform():
    """c = (1.5, 0.5, 0.75): at equilibrium the bonus is ~c1 b^c2 N^(c3 - c2), which grows with N
    while deviations stay in [0, 1], so the visits hardly follow the values (c3 < c2 they do)."""
    sc = BeaconScenario(n_agents=1)

    def top_share(t: int, c) -> float:
        torch.manual_seed(0)
        expert = MONTS(
            sc,
            {"agents": noisy_policy(ZERO)},
            archive(),
            simulations=t,
            horizon=1,
            branching=8,
            c=c,
        )
        expert(states(sc, 16), {"agents": one_hot(16, 1, 0)})
        v = expert.last_tree["visits"][:, 1:9]  # the root's 8 children
        return float((v.max(-1).values / v.sum(-1)).mean())  # share of the most visited

    paper = (1.5, 0.5, 0.75)
    assert top_share(40, paper) < 1.5 / 8 and top_share(400, paper) < 1.5 / 8
    assert top_share(400, EXPLOIT) > 3 / 8


def test_visits_add_up_through_the_tree():
    sc = BeaconScenario(n_agents=2)
    torch.manual_seed(2)
    t, d = 20, 3
    expert = MONTS(sc, {"agents": noisy_policy()}, archive(), simulations=t, horizon=d, branching=3)
    expert(sc.reset((4,), torch.Generator().manual_seed(0)), {"agents": torch.full((4, 2, 2), 0.5)})
    tree = expert.last_tree
    visits, kids, count = tree["visits"], tree["children"], tree["num_children"]
    assert (visits[:, 0] == t).all()
    for e in range(4):
        for node in range(visits.shape[1]):
            c = int(count[e, node])
            if c:  # every walk through an inner node goes on to one of its children
                assert visits[e, node] == visits[e, kids[e, node, :c]].sum()
    assert (count <= 3).all() and int((visits > 0).sum(-1).max()) <= 1 + t * d


def reference(sc, state, weights, utopia, nadir, *, sims, horizon, branching, gamma, c):
    """A plain tree per env, one single state at a time (replays the batched draws)."""
    envs, n = state.shape[0], sc.group_size
    c1, c2, c3 = c
    trees = [
        [{"state": state[e].clone(), "kids": [], "n": 0, "v": torch.zeros(n, 2)}]
        for e in range(envs)
    ]

    def vmax(e, q):
        return max(
            sum(
                float(weights[e, j, i])
                * max(utopia[i] - float(q[j, i]), 0.0)
                / (utopia[i] - nadir[i] + 1e-6)
                for j in range(n)
            )
            for i in range(2)
        )

    for _ in range(sims):
        paths = [[0] for _ in range(envs)]
        rewards = [[] for _ in range(envs)]
        for _ in range(horizon):
            noise = torch.randn(envs, n, 2)  # the policy's one draw per step for all envs
            for e in range(envs):
                tree, here = trees[e], trees[e][paths[e][-1]]
                if len(here["kids"]) < branching:
                    u = (0.5 * here["state"]["pos"] + SIGMA * noise[e]).clamp(-1, 1)
                    new = sc.step(here["state"], {"agents": u})
                    tree.append(
                        {
                            "state": new,
                            "kids": [],
                            "n": 0,
                            "v": torch.zeros(n, 2),
                            "r": sc.reward(here["state"], new)["agents"],
                            "u": u,
                        }
                    )
                    here["kids"].append(len(tree) - 1)
                    nxt = len(tree) - 1
                else:
                    scores = [
                        c1 * max(here["n"], 1) ** c3 / max(tree[k]["n"], 1) ** c2
                        - vmax(e, tree[k]["v"] / max(tree[k]["n"], 1))
                        for k in here["kids"]
                    ]
                    nxt = here["kids"][scores.index(max(scores))]
                paths[e].append(nxt)
                rewards[e].append(tree[nxt]["r"])
        for e in range(envs):
            tree = trees[e]
            pos = tree[paths[e][-1]]["state"]["pos"]
            ret = torch.stack(
                [-(pos - BEACONS[0]).norm(dim=-1), -(pos - BEACONS[1]).norm(dim=-1)], -1
            )
            for depth in reversed(range(horizon)):
                ret = rewards[e][depth] + gamma * ret
                tree[paths[e][depth + 1]]["v"] += ret
                tree[paths[e][depth + 1]]["n"] += 1
            tree[0]["n"] += 1
    locs, scales = [], []
    for e in range(envs):
        kids = trees[e][0]["kids"]
        counts = [trees[e][k]["n"] for k in kids]
        total = sum(counts)
        acts = [trees[e][k]["u"] for k in kids]
        loc = sum(cnt * a for cnt, a in zip(counts, acts, strict=True)) / total
        var = sum(cnt * (a - loc) ** 2 for cnt, a in zip(counts, acts, strict=True)) / total
        locs.append(loc)
        scales.append(var.sqrt())
    return torch.stack(locs), torch.stack(scales)


@pytest.mark.parametrize("c", [(1.5, 0.5, 0.75), EXPLOIT])
def test_the_batched_tree_equals_a_slow_reference(c):
    sc = BeaconScenario(n_agents=2)
    state = sc.reset((3,), torch.Generator().manual_seed(5))
    weights = torch.distributions.Dirichlet(torch.ones(2)).sample((3, 2))
    kw = dict(sims=12, horizon=3, branching=2, gamma=0.9, c=c)
    torch.manual_seed(9)
    want_loc, want_scale = reference(sc, state, weights, [0.2, 0.2], [-0.3, -0.3], **kw)
    expert = MONTS(
        sc,
        {"agents": noisy_policy()},
        archive(0.2, -0.3),
        simulations=12,
        horizon=3,
        branching=2,
        gamma=0.9,
        c=c,
        std_floor=0.0,
    )
    torch.manual_seed(9)
    out = expert(state, {"agents": weights})
    torch.testing.assert_close(out["agents", "expert_loc"], want_loc, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out["agents", "expert_scale"], want_scale, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("k", [0, 1])
def test_the_weighted_objective_pulls_the_root_mean(k):
    sc = BeaconScenario(n_agents=1)
    torch.manual_seed(4)
    expert = MONTS(
        sc,
        {"agents": noisy_policy(ZERO)},
        archive(),
        simulations=300,
        horizon=1,
        branching=12,
        c=EXPLOIT,
    )
    state = states(sc, 16, x=0.0)
    state["pos"][..., 1] = 0.3
    loc = expert(state, {"agents": one_hot(16, 1, k)})["agents", "expert_loc"]
    sign = -1.0 if k == 0 else 1.0
    assert (sign * loc[..., 0]).mean() > 0.3, loc


def test_bad_inputs_are_named():
    sc = BeaconScenario(n_agents=2)
    with pytest.raises(ValueError, match="c must be three numbers"):
        MONTS(sc, {"agents": noisy_policy()}, archive(), c=(1.0, 0.5))
    with pytest.raises(ValueError, match=r"max_states \(10\) must hold one tree of"):
        MONTS(sc, {"agents": noisy_policy()}, archive(), simulations=4, horizon=3, max_states=10)
    with pytest.raises(ValueError, match="branching must be an integer >= 1"):
        MONTS(sc, {"agents": noisy_policy()}, archive(), branching=0)
    expert = MONTS(sc, {"agents": noisy_policy()}, archive(), simulations=2, horizon=1)
    with pytest.raises(ValueError, match="weights of group 'agents' have shape"):
        expert(sc.reset((2,)), {"agents": torch.full((2, 2), 0.5)})
    assert math.isclose(expert.c1, 1.5)
