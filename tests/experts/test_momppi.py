"""MOMPPI (Alg. 2): the optimum it finds, the plain-mean limit, a slow reference, its objectives."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from toy_scenario import BEACONS, BeaconScenario

from cimorl.experts import MOMPPI, ExpertPolicy
from cimorl.objectives import ParetoArchive

OBS = ("agents", "observation", "position")
SIGMA = 0.5


def noisy_policy(critic=None) -> ExpertPolicy:
    """Acts ``0.5 pos + N(0, SIGMA)`` (one ``randn`` per call, so a reference can replay it)."""
    acting = TensorDictModule(
        lambda pos, w: 0.5 * pos + SIGMA * torch.randn_like(pos),
        in_keys=[OBS, ("agents", "weights")],
        out_keys=[("agents", "action")],
    )
    if critic is None:
        critic = lambda pos, w: torch.stack(  # noqa: E731 - a deterministic value per objective
            [-(pos - BEACONS[0]).norm(dim=-1), -(pos - BEACONS[1]).norm(dim=-1)], -1
        )
    value = TensorDictModule(
        critic, in_keys=[OBS, ("agents", "weights")], out_keys=[("agents", "state_value")]
    )
    return ExpertPolicy(acting, value, ("agents", "state_value"))


def archive(utopia=0.1, nadir=-0.1) -> ParetoArchive:
    a = ParetoArchive(2)
    a.insert(torch.tensor([[utopia, nadir], [nadir, utopia]]))  # utopia (u, u), nadir (n, n)
    return a


def states(sc: BeaconScenario, envs: int, x: float = 0.5) -> TensorDict:
    """``envs`` copies of every agent at ``(x, 0)``."""
    state = sc.reset((envs,), torch.Generator().manual_seed(0))
    state["pos"] = torch.tensor([x, 0.0]).expand(envs, sc.group_size, 2).clone()
    return state


def one_hot(envs: int, n: int, k: int) -> torch.Tensor:
    w = torch.zeros(envs, n, 2)
    w[..., k] = 1.0
    return w


def test_the_expert_mean_approaches_the_known_optimum_as_samples_grow():
    """One step, no leaf value: from (0.5, 0) the best move toward the west beacon is (-1, 0)."""
    sc = BeaconScenario(n_agents=1)
    zero = lambda pos, w: torch.zeros(*pos.shape[:-1], 2)  # noqa: E731
    best = torch.tensor([-1.0, 0.0])
    errors = {}
    for t in (4, 32, 512):
        torch.manual_seed(0)
        expert = MOMPPI(
            sc, {"agents": noisy_policy(zero)}, archive(), samples=t, horizon=1, temperature=0.02
        )
        out = expert(states(sc, 64), {"agents": one_hot(64, 1, 0)})
        errors[t] = float((out["agents", "expert_loc"] - best).norm(dim=-1).mean())
    policy_mean = float((torch.tensor([0.25, 0.0]) - best).norm())  # 0.5 * pos
    assert errors[512] < errors[32] < errors[4] < policy_mean, errors
    assert errors[512] < 0.25, errors


def test_an_infinite_temperature_gives_the_plain_sample_mean():
    sc = BeaconScenario(n_agents=2)
    expert = MOMPPI(
        sc,
        {"agents": noisy_policy()},
        archive(),
        samples=16,
        horizon=3,
        temperature=math.inf,
        std_floor=0.0,
    )
    state, w = states(sc, 3), torch.full((3, 2, 2), 0.5)
    torch.manual_seed(1)
    root = expert.rollout(
        state[torch.arange(3).repeat_interleave(16)], {"agents": w.repeat_interleave(16, 0)}
    )[0]["agents"]
    torch.manual_seed(1)
    out = expert(state, {"agents": w})
    root = root.view(3, 16, 2, 2)
    torch.testing.assert_close(out["agents", "expert_loc"], root.mean(1))
    torch.testing.assert_close(out["agents", "expert_scale"], root.std(1, unbiased=False))


def reference(sc, state, weights, utopia, nadir, *, samples, horizon, gamma, lam):
    """A plain loop over envs and samples, one single state at a time (the batched code's spec)."""
    n, envs = sc.group_size, state.shape[0]
    noise = [torch.randn(envs * samples, n, 2) for _ in range(horizon)]  # the policy's draws
    locs, scales = [], []
    for e in range(envs):
        roots, scores = [], []
        for t in range(samples):
            s = e * samples + t
            st = state[e].clone()
            ret = torch.zeros(n, 2)
            for d in range(horizon):
                u = (0.5 * st["pos"] + SIGMA * noise[d][s]).clamp(-1, 1)
                if d == 0:
                    roots.append(u)
                new = sc.step(st, {"agents": u})
                ret += gamma**d * sc.reward(st, new)["agents"]
                st = new
            pos = st["pos"]
            leaf = torch.stack(
                [-(pos - BEACONS[0]).norm(dim=-1), -(pos - BEACONS[1]).norm(dim=-1)], -1
            )
            ret += gamma**horizon * leaf
            per_objective = [
                sum(
                    weights[e, j, i]
                    * max(utopia[i] - ret[j, i], 0.0)
                    / (utopia[i] - nadir[i] + 1e-6)
                    for j in range(n)
                )
                for i in range(2)
            ]
            scores.append(max(per_objective))
        logits = [-float(v) / lam for v in scores]
        top = max(logits)
        z = sum(math.exp(x - top) for x in logits)
        omega = [math.exp(x - top) / z for x in logits]
        loc = sum(o * r for o, r in zip(omega, roots, strict=True))
        var = sum(o * (r - loc) ** 2 for o, r in zip(omega, roots, strict=True))
        locs.append(loc)
        scales.append(var.sqrt())
    return torch.stack(locs), torch.stack(scales)


def test_the_batched_expert_equals_a_slow_reference():
    sc = BeaconScenario(n_agents=2)
    state = sc.reset((3,), torch.Generator().manual_seed(3))
    weights = torch.distributions.Dirichlet(torch.ones(2)).sample((3, 2))
    expert = MOMPPI(
        sc,
        {"agents": noisy_policy()},
        archive(0.2, -0.3),
        samples=8,
        horizon=3,
        gamma=0.9,
        temperature=0.05,
        std_floor=0.0,
    )
    torch.manual_seed(7)
    want_loc, want_scale = reference(
        sc, state, weights, [0.2, 0.2], [-0.3, -0.3], samples=8, horizon=3, gamma=0.9, lam=0.05
    )
    torch.manual_seed(7)
    out = expert(state, {"agents": weights})
    torch.testing.assert_close(out["agents", "expert_loc"], want_loc, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out["agents", "expert_scale"], want_scale, atol=1e-5, rtol=1e-4)


def test_chunks_and_batch_dims_keep_every_env_in_place():
    """One env per chunk, a [2, 3] batch: a noiseless policy's loc is its own env's 0.5 pos."""
    sc = BeaconScenario(n_agents=2)
    state = sc.reset((2, 3), torch.Generator().manual_seed(0))
    still = noisy_policy()
    still.acting = TensorDictModule(
        lambda pos, w: 0.5 * pos,
        in_keys=[OBS, ("agents", "weights")],
        out_keys=[("agents", "action")],
    )
    expert = MOMPPI(
        sc, {"agents": still}, archive(), samples=4, horizon=2, max_states=4, std_floor=0.01
    )
    out = expert(state, {"agents": torch.full((2, 3, 2, 2), 0.5)})
    assert out.batch_size == (2, 3)
    torch.testing.assert_close(out["agents", "expert_loc"], 0.5 * state["pos"])
    torch.testing.assert_close(out["agents", "expert_scale"], torch.full((2, 3, 2, 2), 0.01))


@pytest.mark.parametrize("k", [0, 1])
def test_the_weighted_objective_improves_over_the_policy(k):
    """Weights on beacon k: the expert moves toward beacon k and earns more of objective k."""
    sc = BeaconScenario(n_agents=2)
    zero = lambda pos, w: torch.zeros(*pos.shape[:-1], 2)  # noqa: E731
    torch.manual_seed(11)
    expert = MOMPPI(
        sc, {"agents": noisy_policy(zero)}, archive(), samples=256, horizon=1, temperature=0.05
    )
    state = states(sc, 16, x=0.0)
    state["pos"][..., 1] = 0.3
    loc = expert(state, {"agents": one_hot(16, 2, k)})["agents", "expert_loc"]
    sign = -1.0 if k == 0 else 1.0  # beacon 0 is west, beacon 1 east
    # the team is scored as one (V_max sums over agents), so each agent's mean is noisier
    toward = sign * loc[..., 0]
    assert (toward > 0).all() and toward.mean() > 0.4, loc

    def gain(action):
        return sc.reward(state, sc.step(state, {"agents": action}))["agents"][..., k].mean()

    assert gain(loc) > gain(0.5 * state["pos"]) + 0.02


def test_bad_inputs_are_named():
    sc = BeaconScenario(n_agents=2)
    expert = MOMPPI(sc, {"agents": noisy_policy()}, archive(), samples=4, horizon=1)
    state = sc.reset((3,))
    with pytest.raises(
        ValueError, match=r"weights of group 'agents' have shape \(3, 2\), expected \(3, 2, 2\)"
    ):
        expert(state, {"agents": torch.full((3, 2), 0.5)})
    with pytest.raises(ValueError, match="missing the weights of group 'agents'"):
        expert(state, {})
    empty = MOMPPI(sc, {"agents": noisy_policy()}, ParetoArchive(2), samples=4, horizon=1)
    with pytest.raises(ValueError, match="no utopia yet"):
        empty(state, {"agents": torch.full((3, 2, 2), 0.5)})
    with pytest.raises(ValueError, match="policies for groups"):
        MOMPPI(sc, {"team": noisy_policy()}, archive())
    for bad in ({"samples": 0}, {"horizon": 1.5}, {"temperature": 0.0}, {"gamma": 1.5}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            MOMPPI(sc, {"agents": noisy_policy()}, archive(), **bad)


def test_the_risk_term_follows_the_appendix_with_several_groups():
    """score_a = V_max_a + p sum_{j in b} |sum_i w_hat_i (V_bji - v0_bji) / s_i|, and back."""
    from types import SimpleNamespace

    from cimorl.experts import Planner

    sc = SimpleNamespace(group_names=("a", "b"))
    a = archive(0.3, -0.5)
    gen = torch.Generator().manual_seed(0)
    w = {g: torch.distributions.Dirichlet(torch.ones(2)).sample((4, 3)) for g in "ab"}
    v = {g: torch.randn(4, 3, 2, generator=gen) for g in "ab"}
    v0 = {g: torch.randn(4, 3, 2, generator=gen) for g in "ab"}
    calm = Planner(sc, {"a": None, "b": None}, a, 0.9, risk=0.0).team_scores(w, v, v0)
    risky = Planner(sc, {"a": None, "b": None}, a, 0.9, risk=0.5).team_scores(w, v, v0)
    scale = a.scale()
    for g, h in (("a", "b"), ("b", "a")):
        plain = Planner(sc, {"a": None, "b": None}, a, 0.9).score(w[g], v[g])
        torch.testing.assert_close(calm[g], plain)
        w_hat = w[g].mean(-2)  # [4, K]
        penalty = torch.tensor(
            [
                sum(
                    abs(
                        sum(
                            float(w_hat[e, i] * (v[h][e, j, i] - v0[h][e, j, i]) / scale[i])
                            for i in range(2)
                        )
                    )
                    for j in range(3)
                )
                for e in range(4)
            ]
        )
        torch.testing.assert_close(risky[g], plain + 0.5 * penalty)
    # one group: the risk term never applies
    solo = Planner(SimpleNamespace(group_names=("a",)), {"a": None}, a, 0.9, risk=0.5)
    assert not solo.adversarial
    torch.testing.assert_close(solo.team_scores(w, v, v0)["a"], calm["a"])
