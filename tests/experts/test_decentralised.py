"""DecentralisedPlanner: every agent plans in its own partial world, in one batched call."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from cimorl.envs import AttackDefendEnv, ResourceAssignmentEnv
from cimorl.experts import MOMPPI, MONTS, DecentralisedPlanner, ExpertPolicy
from cimorl.modules import make_modules
from cimorl.objectives import ParetoArchive

SIZES = {"n_agents": 3, "n_consumers": 2}
PLANNERS = {
    "mppi": lambda sc, pol, ar: MOMPPI(sc, pol, ar, samples=6, horizon=2),
    "monts": lambda sc, pol, ar: MONTS(sc, pol, ar, simulations=5, horizon=2, branching=2),
}


def build(kind: str, env):
    torch.manual_seed(0)
    modules = make_modules(env)
    policies = {g: ExpertPolicy.from_modules(m) for g, m in modules.items()}
    archive = ParetoArchive(env.scenario.num_objectives)
    archive.insert(torch.randn(16, env.scenario.num_objectives))
    return PLANNERS[kind](env.scenario, policies, archive)


def weights(sc, batch):
    k = sc.num_objectives
    w = torch.rand(*batch, sc.group_size, k, generator=torch.Generator().manual_seed(3))
    return {g: w / w.sum(-1, keepdim=True) for g in sc.group_names}


def own(x):
    """Agent i's entry of world i: ``[B, N(world), N, dim]`` -> ``[B, N, dim]``."""
    return x.diagonal(dim1=-3, dim2=-2).movedim(-1, -2)


def moved_state(env):
    """A state after one random step (non-zero velocities, some deliveries possible)."""
    sc = env.scenario
    state = env.reset()["state"]
    gen = torch.Generator().manual_seed(1)
    actions = {
        g: torch.rand(*state.batch_size, sc.group_size, sc.dim, generator=gen) * 2 - 1
        for g in sc.group_names
    }
    return sc.step(state, actions)


@pytest.mark.parametrize("kind", sorted(PLANNERS))
def test_shapes_in_keys_and_an_env_output_as_input(kind):
    env = ResourceAssignmentEnv(num_envs=2, seed=0, local_state=True, **SIZES)
    planner = build(kind, env)
    expert = DecentralisedPlanner(planner)
    assert planner.in_keys == ["state"] and expert.in_keys == [("agents", "local_state")]
    td = env.reset()
    out = expert(td, weights(env.scenario, (2,)))
    for key in ("expert_loc", "expert_scale"):
        assert out["agents", key].shape == (2, 3, 2)
    assert (out["agents", "expert_scale"] > 0).all()
    # the same from the mapping form (same draws), and a multi-dim batch
    torch.manual_seed(5)
    a = expert(td, weights(env.scenario, (2,)))
    torch.manual_seed(5)
    b = expert({"agents": td["agents", "local_state"]}, weights(env.scenario, (2,)))
    torch.testing.assert_close(b["agents", "expert_loc"], a["agents", "expert_loc"])
    two = td["agents", "local_state"].unsqueeze(0).expand(2, 2, 3).clone()
    c = expert({"agents": two}, weights(env.scenario, (2, 2)))
    assert c["agents", "expert_loc"].shape == (2, 2, 3, 2)


@pytest.mark.parametrize("kind", sorted(PLANNERS))
def test_a_plan_ignores_what_moves_outside_the_agents_sensing_range(kind):
    env = ResourceAssignmentEnv(
        num_envs=1, seed=0, sensing_radius=0.3, comm_range=0.3, local_state=True, **SIZES
    )
    sc = env.scenario
    expert = DecentralisedPlanner(build(kind, env))
    state = env.reset()["state"]
    state["pos"] = torch.tensor([[[-0.5, -0.5], [-0.4, -0.5], [0.5, 0.5]]])
    w = weights(sc, (1,))

    def plan(pos):
        s = state.clone()
        s["pos"] = torch.tensor([pos])
        torch.manual_seed(7)
        return expert(sc.local_state(s), w)["agents", "expert_loc"][0]  # [N, dim]

    before = plan([[-0.5, -0.5], [-0.4, -0.5], [0.5, 0.5]])
    far_moved = plan([[-0.5, -0.5], [-0.4, -0.5], [0.6, 0.2]])  # agent 2: unsensed by 0 and 1
    near_moved = plan([[-0.5, -0.5], [-0.35, -0.45], [0.5, 0.5]])  # agent 1: sensed by 0
    torch.testing.assert_close(far_moved[:2], before[:2], rtol=0, atol=0)
    assert not torch.equal(far_moved[2], before[2])  # agent 2's own world did change
    assert not torch.equal(near_moved[0], before[0])


@pytest.mark.parametrize("kind", sorted(PLANNERS))
def test_with_everything_in_range_the_plan_is_the_centralised_one(kind):
    """Resource: the centralised planner on the worlds the agents know (the true state with the
    teammates' supplies emptied, the documented assumption) on the same draws (the batch layout
    ``[B, N]`` is the same: world i is env i of the batch)."""
    env = ResourceAssignmentEnv(num_envs=2, seed=0, sensing_radius=10.0, local_state=True, **SIZES)
    sc = env.scenario
    planner = build(kind, env)
    state = moved_state(env)
    n, w = sc.group_size, weights(sc, (2,))
    torch.manual_seed(11)
    mine = DecentralisedPlanner(planner)(sc.local_state(state), w)["agents"]
    known = state.unsqueeze(1).expand(2, n).clone()  # [B, N]: world i
    eye = torch.eye(n, dtype=torch.bool)
    known["supply"] = known["supply"] * eye.unsqueeze(-1)  # only one's own supply is known
    known["delivered"] = torch.zeros_like(known["delivered"])
    torch.manual_seed(11)
    central = planner(known, {"agents": w["agents"].unsqueeze(1).expand(2, n, n, -1)})
    for key in ("expert_loc", "expert_scale"):
        torch.testing.assert_close(mine[key], own(central["agents", key]), rtol=0, atol=0)
    # and with only one carrier, its world is the true state itself
    assert known["supply"][:, 0].sum() > 0


@pytest.mark.parametrize("kind", sorted(PLANNERS))
def test_with_everything_in_range_attack_defend_plans_the_true_state(kind):
    env = AttackDefendEnv(
        num_envs=2, seed=0, n_teams=2, n_agents=2, sensing_radius=10.0, local_state=True
    )
    sc = env.scenario
    planner = build(kind, env)
    state = env.reset()["state"]
    groups, n, w = sc.group_names, sc.group_size, weights(sc, (2,))
    torch.manual_seed(13)
    mine = DecentralisedPlanner(planner)(sc.local_state(state), w)
    worlds = len(groups) * n
    copies = state.unsqueeze(1).expand(2, worlds).clone()  # [B, G n]
    torch.manual_seed(13)
    central = planner(copies, {g: x.unsqueeze(1).expand(2, worlds, n, -1) for g, x in w.items()})
    for index, g in enumerate(groups):
        ref = central[g, "expert_loc"][:, index * n : (index + 1) * n]
        torch.testing.assert_close(mine[g, "expert_loc"], own(ref), rtol=0, atol=0)


def test_missing_or_ill_shaped_local_states_are_named():
    env = ResourceAssignmentEnv(num_envs=2, seed=0, **SIZES)
    sc = env.scenario
    expert = DecentralisedPlanner(build("mppi", env))
    w = weights(sc, (2,))
    with pytest.raises(ValueError, match=r"missing \('agents', 'local_state'\).*local_state=True"):
        expert(env.reset(), w)  # the env writes none by default
    local = sc.local_state(env.reset()["state"])["agents"]
    with pytest.raises(ValueError, match=r"batch shape \(2, 2\), expected \(\*B, 3\)"):
        expert({"agents": local[:, :2]}, w)
    bad = local.clone()
    bad["teammates", "position"] = torch.zeros(2, 3, 1, 2)
    with pytest.raises(ValueError, match=r"teammates/position'\] has shape \(2, 3, 1, 2\)"):
        expert({"agents": bad}, w)
    no_demand = local.exclude(("consumers", "demand"))
    with pytest.raises(ValueError, match="missing key"):
        expert({"agents": no_demand}, w)
    with pytest.raises(ValueError, match=r"weights of group 'agents' have shape"):
        expert({"agents": local}, {"agents": w["agents"][:1]})
    with pytest.raises(ValueError, match="expected a Planner"):
        DecentralisedPlanner(TensorDict({}, []))
