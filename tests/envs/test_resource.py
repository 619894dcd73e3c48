"""Multi-resource assignment: rewards by hand, bookkeeping, faces, API conformance, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from cimorl.envs import (
    MOPettingZooWrapper,
    ResourceAssignmentConfig,
    ResourceAssignmentEnv,
    ResourceAssignmentParallelEnv,
    ResourceAssignmentScenario,
)
from cimorl.testing import ChaseParallelEnv

K = 4  # default consumers


def make_state(pos, consumer_pos, supply, demand, vel=None, step_count=0) -> TensorDict:
    """A batch-[1] state from plain lists (agents x dim, consumers x dim, ...)."""
    pos = torch.tensor([pos], dtype=torch.float32)
    n, k = pos.shape[1], len(consumer_pos)
    return TensorDict(
        {
            "pos": pos,
            "vel": torch.zeros_like(pos) if vel is None else torch.tensor([vel]),
            "supply": torch.tensor([supply], dtype=torch.int64),
            "demand": torch.tensor([demand], dtype=torch.int64),
            "consumer_pos": torch.tensor([consumer_pos], dtype=torch.float32),
            "delivered": torch.zeros(1, n, k, dtype=torch.bool),
            "step_count": torch.tensor([step_count]),
        },
        batch_size=[1],
    )


def hold(state: TensorDict) -> dict[str, torch.Tensor]:
    """Actions that keep every agent where it is (reference = position, zero velocity)."""
    return {"agents": state["pos"].clone()}


def small_scenario(**kw) -> ResourceAssignmentScenario:
    cfg = {"n_agents": 3, "n_resources": 2, "n_consumers": 2, **kw}
    return ResourceAssignmentScenario(ResourceAssignmentConfig(**cfg))


# ---------------------------------------------------------------- rewards by hand
def test_delivery_pays_and_updates_supply_and_demand():
    sc = small_scenario()
    # agent 0 sits on consumer 0 carrying type 0 that consumer 0 demands; others far away
    s0 = make_state(
        pos=[[0.5, 0.5], [-0.5, -0.5], [-0.5, 0.5]],
        consumer_pos=[[0.5, 0.5], [0.9, -0.9]],
        supply=[[1, 0], [0, 1], [0, 0]],
        demand=[[2, 0], [0, 1]],
    )
    s1 = sc.step(s0, hold(s0))
    assert s1["delivered"][0].tolist() == [[True, False], [False, False], [False, False]]
    assert s1["supply"][0].tolist() == [[0, 0], [0, 1], [0, 0]]
    assert s1["demand"][0].tolist() == [[1, 0], [0, 1]]
    r = sc.reward(s0, s1)["agents"][0]
    assert r[0, 0] == 15.0  # RW_ik for the delivery
    assert r[0, 1] == 0.0  # agent 0 carries nothing consumer 1 demands
    assert r[2, :2].tolist() == [0.0, 0.0]  # agent 2 carries nothing


def test_shaping_reward_while_carrying_outside_radius():
    sc = small_scenario()
    s0 = make_state(
        pos=[[0.0, 0.0], [-0.9, -0.9], [-0.9, 0.9]],
        consumer_pos=[[0.8, 0.0], [0.0, 0.8]],
        supply=[[1, 0], [0, 0], [0, 0]],
        demand=[[1, 0], [0, 1]],
    )
    s1 = sc.step(s0, {"agents": torch.tensor([[[1.0, 0.0], [-0.9, -0.9], [-0.9, 0.9]]])})
    r = sc.reward(s0, s1)["agents"][0]
    d0 = (s0["pos"][0, 0] - s0["consumer_pos"][0, 0]).norm()
    d1 = (s1["pos"][0, 0] - s1["consumer_pos"][0, 0]).norm()
    assert torch.isclose(r[0, 0], 0.1 * (d0 - d1))
    assert r[0, 0] > 0  # it moved towards the consumer
    assert r[0, 1] == 0.0  # consumer 1 does not demand type 0
    assert not s1["delivered"].any()


def test_collision_and_near_miss_and_isolation():
    sc = small_scenario(comm_range=0.5)
    s0 = make_state(
        # agents 0 and 1 overlap (< R_cl); agent 2 is alone (> comm range from both)
        pos=[[0.0, 0.0], [0.03, 0.0], [0.9, 0.9]],
        consumer_pos=[[-0.8, -0.8], [-0.8, 0.8]],
        supply=[[0, 0]] * 3,
        demand=[[1, 0], [0, 1]],
    )
    s1 = sc.step(s0, hold(s0))
    r = sc.reward(s0, s1)["agents"][0]
    collision, connectivity = r[:, 2], r[:, 3]
    assert collision.tolist()[:2] == [-15.0, -15.0]
    assert collision[2] == 0.0
    assert connectivity.tolist() == [0.0, 0.0, pytest.approx(-0.4)]
    # near miss: between R_cl and 3 R_cl -> gamma_cl (d - 3 R_cl)
    s0 = make_state(
        pos=[[0.0, 0.0], [0.1, 0.0], [-0.3, 0.0]],
        consumer_pos=[[-0.8, -0.8], [-0.8, 0.8]],
        supply=[[0, 0]] * 3,
        demand=[[1, 0], [0, 1]],
    )
    s1 = sc.step(s0, hold(s0))
    r = sc.reward(s0, s1)["agents"][0]
    assert r[0, 2] == pytest.approx(0.1 * (0.1 - 0.15), abs=1e-6)
    assert r[2, 2] == 0.0
    assert r[:, 3].tolist() == [0.0, 0.0, 0.0]


def test_two_agents_share_a_demand_in_index_order():
    sc = small_scenario()
    s0 = make_state(
        pos=[[0.5, 0.5], [0.52, 0.5], [-0.5, 0.5]],
        consumer_pos=[[0.5, 0.5], [-0.9, -0.9]],
        supply=[[1, 0], [1, 0], [0, 0]],
        demand=[[1, 0], [0, 1]],
    )
    s1 = sc.step(s0, hold(s0))
    assert s1["delivered"][0, :, 0].tolist() == [True, False, False]
    assert s1["supply"][0].tolist() == [[0, 0], [1, 0], [0, 0]]
    assert s1["demand"][0, 0].tolist() == [0, 0]


def test_bookkeeping_never_negative_and_conserved():
    env = ResourceAssignmentEnv(num_envs=64, seed=3, max_supply=3, spawn_extent=0.9)
    td = env.reset()
    start = td["state"]
    total0 = start["supply"].sum((1, 2)) + 0
    demand0 = start["demand"].sum((1, 2))
    # greedy-ish actions: head to consumer 0 so that deliveries happen
    for _ in range(60):
        target = env.state["consumer_pos"][:, :1].expand(-1, 5, -1)
        td["agents", "action"] = target + 0.2 * torch.randn(64, 5, 2)
        td = env.step(td)["next"]
        st = td["state"]
        assert (st["supply"] >= 0).all() and (st["demand"] >= 0).all()
        # what left the agents arrived at the consumers
        delivered = total0 - st["supply"].sum((1, 2))
        assert torch.equal(delivered, demand0 - st["demand"].sum((1, 2)))
    assert (delivered > 0).any()


def test_generated_supply_never_exceeds_demand_per_type():
    sc = ResourceAssignmentScenario(ResourceAssignmentConfig(max_supply=4, extra_demand=0))
    s = sc.reset((256,), torch.Generator().manual_seed(0))
    assert (s["supply"].sum(-2) <= s["demand"].sum(-2)).all()
    assert (s["supply"].sum(-1) >= 1).all()


# ---------------------------------------------------------------- observations
def test_masks_hide_exactly_what_is_out_of_range():
    sc = ResourceAssignmentScenario(ResourceAssignmentConfig(n_agents=6, sensing_radius=0.7))
    s = sc.reset((32,), torch.Generator().manual_seed(1))
    s["pos"] = torch.rand(32, 6, 2) * 2 - 1
    obs = sc.observe(s)["agents"]
    pos = s["pos"]
    for i in range(6):
        others = [j for j in range(6) if j != i]
        dist = (pos[:, i : i + 1] - pos[:, others]).norm(dim=-1)
        mask = obs["teammates", "mask"][:, i]
        assert torch.equal(mask, dist < 0.7)
        rel = obs["teammates", "rel_pos"][:, i]
        assert torch.allclose(rel[mask], (pos[:, i : i + 1] - pos[:, others])[mask], atol=1e-6)
        assert (rel[~mask] == 0).all()
    # moving an invisible agent does not change what agent 0 sees
    far = s.clone()
    far["pos"][:, 1:] = torch.tensor([0.9, 0.9])
    far["pos"][:, 0] = torch.tensor([-0.9, -0.9])
    moved = far.clone()
    moved["pos"][:, 3] = torch.tensor([0.8, 0.95])
    a, b = sc.observe(far)["agents"][:, 0], sc.observe(moved)["agents"][:, 0]
    assert torch.equal(a["teammates", "rel_pos"], b["teammates", "rel_pos"])


def test_resource_features_follow_the_appendix():
    sc = small_scenario()
    s = make_state(
        pos=[[0.0, 0.0], [0.3, 0.0], [0.0, 0.3]],
        consumer_pos=[[0.5, 0.5], [-0.5, 0.5]],
        supply=[[2, 0], [0, 0], [1, 1]],
        demand=[[1, 0], [0, 3]],
    )
    res = sc.observe(s)["agents"]["consumers", "resources"][0]  # [N, K, r]
    sd = lambda so, de: np.dot(so, de) / (np.linalg.norm(so) * np.linalg.norm(de) + 1e-6)  # noqa: E731
    expect = sd([2, 0], [1, 0]) * np.array([3, 0])
    np.testing.assert_allclose(res[0, 0].numpy(), expect, rtol=1e-6)
    assert res[0, 1].abs().sum() == 0  # orthogonal supply and demand
    assert res[1].abs().sum() == 0  # empty agent
    np.testing.assert_allclose(res[2, 1].numpy(), sd([1, 1], [0, 3]) * np.array([1, 4]), rtol=1e-6)


def test_adjacency_has_no_self_loops_and_is_symmetric():
    env = ResourceAssignmentEnv(num_envs=16, seed=0, comm_range=0.5)
    adj = env.reset()["agents", "adjacency"]
    assert adj.shape == (16, 5, 5)
    assert not adj.diagonal(dim1=-2, dim2=-1).any()
    assert torch.equal(adj, adj.transpose(-1, -2))
    pos = env.state["pos"]
    dist = (pos.unsqueeze(-2) - pos.unsqueeze(-3)).norm(dim=-1)
    assert torch.equal(adj, (dist < 0.5) & ~torch.eye(5, dtype=torch.bool))


# ---------------------------------------------------------------- TorchRL face
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"n_agents": 2, "n_resources": 1, "n_consumers": 1},
        {"n_agents": 8, "n_consumers": 3, "dim": 3},
        {"max_supply": 3, "terminate_on_completion": True},
        {"keep_range": 0.9},
    ],
)
def test_check_env_specs(options):
    env = ResourceAssignmentEnv(num_envs=3, seed=0, **options)
    check_env_specs(env, seed=0)
    td = env.rollout(4)
    n = options.get("n_agents", 5)
    k = options.get("n_consumers", 4) + 2
    assert td["next", "agents", "reward"].shape == (3, 4, n, k)
    assert td["agents", "adjacency"].shape == (3, 4, n, n)


def test_seed_determinism():
    a = ResourceAssignmentEnv(num_envs=4, seed=7).rollout(20, break_when_any_done=False)
    b = ResourceAssignmentEnv(num_envs=4, seed=7)
    actions = a["agents", "action"]
    td = b.reset()
    for t in range(20):
        td["agents", "action"] = actions[:, t]
        td = b.step(td)
        assert torch.equal(td["next", "agents", "reward"], a["next", "agents", "reward"][:, t])
        td = td["next"]
    c = ResourceAssignmentEnv(num_envs=4, seed=8).reset()
    assert not torch.equal(c["state", "pos"], a["state", "pos"][:, 0])


def test_branching_from_a_saved_state_reproduces_the_trajectory():
    env = ResourceAssignmentEnv(num_envs=8, seed=0)
    td = env.reset()
    for _ in range(5):
        td = env.rand_step(td)["next"]
    saved = td["state"].clone()
    actions = torch.rand(10, 8, 5, 2) * 2 - 1
    first = []
    for a in actions:
        td["agents", "action"] = a
        td = env.step(td)["next"]
        first.append(td.clone())
    branch = ResourceAssignmentEnv(num_envs=8, seed=123)
    td = branch.reset(TensorDict({"state": saved}, batch_size=[8]))
    assert torch.equal(td["state", "pos"], saved["pos"])
    for a, ref in zip(actions, first, strict=True):
        td["agents", "action"] = a
        td = branch.step(td)["next"]
        assert (td == ref).all()


def test_partial_reset_only_touches_flagged_envs():
    env = ResourceAssignmentEnv(num_envs=4, seed=0)
    td = env.reset()
    for _ in range(3):
        td = env.rand_step(td)["next"]
    before = env.state.clone()
    mask = torch.tensor([[True], [False], [True], [False]])
    td["_reset"] = mask
    out = env.reset(td.exclude("state"))
    assert (out["state", "step_count"][[0, 2]] == 0).all()
    for st in (env.state,):
        assert torch.equal(st["pos"][1], before["pos"][1]) and torch.equal(
            st["pos"][3], before["pos"][3]
        )
        assert (st["step_count"][[0, 2]] == 0).all() and (st["step_count"][[1, 3]] == 3).all()


def test_truncation_at_episode_length():
    env = ResourceAssignmentEnv(num_envs=2, seed=0, max_steps=7)
    td = env.rollout(50)
    assert td.shape == (2, 7)
    assert td["next", "truncated"][:, -1].all() and not td["next", "truncated"][:, :-1].any()


def test_batched_and_single_env_agree():
    batched = ResourceAssignmentEnv(num_envs=3, seed=0)
    td = batched.reset()
    actions = torch.rand(6, 3, 5, 2) * 2 - 1
    singles = []
    for e in range(3):
        env = ResourceAssignmentEnv(num_envs=1, seed=99)
        singles.append(env.reset(TensorDict({"state": td["state"][e : e + 1]}, batch_size=[1])))
        singles[-1] = (env, singles[-1])
    for a in actions:
        td["agents", "action"] = a
        td = batched.step(td)["next"]
        for e, (env, s) in enumerate(singles):
            s["agents", "action"] = a[e : e + 1]
            s = env.step(s)["next"]
            singles[e] = (env, s)
            assert torch.allclose(s["agents", "reward"][0], td["agents", "reward"][e], atol=1e-6)
            assert torch.allclose(
                s["agents", "observation", "teammates", "rel_pos"][0],
                td["agents", "observation", "teammates", "rel_pos"][e],
                atol=1e-6,
            )


def test_actions_are_clipped_and_bad_actions_raise():
    env = ResourceAssignmentEnv(num_envs=2, seed=0)
    td = env.reset()
    td["agents", "action"] = torch.full((2, 5, 2), 5.0)
    big = env.step(td.clone())["next", "state", "pos"]
    env.reset(TensorDict({"state": td["state"]}, batch_size=[2]))
    td["agents", "action"] = torch.ones(2, 5, 2)
    one = env.step(td.clone())["next", "state", "pos"]
    assert torch.equal(big, one)
    td["agents", "action"] = torch.full((2, 5, 2), float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.clone())
    td = env.reset()
    td.set("agents", td["agents"].exclude("action"))
    td["agents"]["action"] = torch.zeros(2, 5, 2)
    bad = td.clone()
    bad_action = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match=r"shape \(2, 5, 3\), expected \(2, 5, 2\)"):
        env.scenario.validate_actions({"agents": bad_action}, env.batch_size)
    del bad


def test_keep_range_keeps_the_last_link_from_what_the_agent_senses():
    """keep_range: a reference that stretches the last sensed link is replaced by the teammate."""
    guarded, plain = small_scenario(keep_range=0.5), small_scenario()
    # agent 0 at 0.6 from agent 1 (its only sensed teammate), agent 2 at 0.95 from agent 1
    state = make_state(
        [[0.0, 0.0], [0.6, 0.0], [1.55, 0.0]], [[0.0, 0.8], [-0.8, 0.0]], [[1, 0]] * 3, [[1, 0]] * 2
    )
    away = {"agents": torch.tensor([[[-0.9, 0.0], [0.6, 0.3], [1.55, 0.0]]])}
    kept = guarded.guard(state, away)["agents"]
    # 0 flies away from 1 beyond 0.5: sent to 1; 1 (0.6 from 0, moving sideways, nearer to
    # nothing farther) would leave its nearest teammate 0: sent to 0; 2 holds (not leaving)
    torch.testing.assert_close(kept[0, 0], torch.tensor([0.6, 0.0]))
    torch.testing.assert_close(kept[0, 1], torch.tensor([0.0, 0.0]))
    torch.testing.assert_close(kept[0, 2], away["agents"][0, 2])
    toward = {"agents": torch.tensor([[[0.3, 0.0], [0.6, 0.0], [1.2, 0.0]]])}
    torch.testing.assert_close(guarded.guard(state, toward)["agents"], toward["agents"])
    # beyond sensing (1.0) nobody is kept: agent 0 alone with a far teammate flies where told
    alone = make_state(
        [[0.0, 0.0], [1.2, 0.0], [2.4, 0.0]], [[0.0, 0.8], [-0.8, 0.0]], [[1, 0]] * 3, [[1, 0]] * 2
    )
    torch.testing.assert_close(guarded.guard(alone, away)["agents"], away["agents"])
    # the guard is what the dynamics fly; off (the default) they fly the action itself
    assert plain.guard(state, away) is away and not plain.guarded and guarded.guarded
    torch.testing.assert_close(
        guarded.dynamics(state, away)["pos"], plain.dynamics(state, {"agents": kept})["pos"]
    )
    assert not torch.allclose(
        guarded.dynamics(state, away)["pos"], plain.dynamics(state, away)["pos"]
    )
    for bad in (0.0, 1.0, True, "0.5"):
        with pytest.raises(ValueError, match=r"keep_range must be None or a number in \(0, "):
            ResourceAssignmentConfig(keep_range=bad)


def test_bad_options_and_states_raise_clearly():
    with pytest.raises(ValueError, match=r"unknown option.*'n_agent'"):
        ResourceAssignmentEnv(n_agent=3)
    with pytest.raises(ValueError, match="total supply must not exceed total demand"):
        ResourceAssignmentConfig(
            n_agents=2, n_resources=1, n_consumers=1, supply=((1,), (1,)), demand=((1,),)
        )
    with pytest.raises(ValueError, match="supply has shape"):
        ResourceAssignmentConfig(
            n_agents=2, n_resources=1, n_consumers=1, supply=((1,),), demand=((1,),)
        )
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        ResourceAssignmentConfig(dim=4)
    env = ResourceAssignmentEnv(num_envs=2, seed=0)
    state = env.reset()["state"].exclude("demand")
    with pytest.raises(ValueError, match=r"missing key\(s\) \['demand'\]"):
        env.reset(TensorDict({"state": state}, batch_size=[2]))
    state = env.reset()["state"]
    state["pos"] = torch.zeros(2, 4, 2)
    with pytest.raises(
        ValueError, match=r"state\['pos'\] has shape \(2, 4, 2\), expected \(2, 5, 2\)"
    ):
        env.reset(TensorDict({"state": state}, batch_size=[2]))


def test_fixed_supply_and_demand_are_used():
    cfg = {
        "n_agents": 2,
        "n_resources": 1,
        "n_consumers": 1,
        "supply": ((1,), (2,)),
        "demand": ((4,),),
    }
    env = ResourceAssignmentEnv(num_envs=3, seed=0, **cfg)
    st = env.reset()["state"]
    assert st["supply"][:, :, 0].tolist() == [[1, 2]] * 3
    assert st["demand"][:, 0, 0].tolist() == [4] * 3


# ---------------------------------------------------------------- PettingZoo faces
@pytest.mark.parametrize("flatten", [True, False])
def test_parallel_api(flatten):
    env = ResourceAssignmentParallelEnv(flatten=flatten, n_agents=3, max_steps=40)
    parallel_api_test(env, num_cycles=60)


def test_momaland_style_reward_spaces():
    env = ResourceAssignmentParallelEnv()
    obs, _ = env.reset(seed=0)
    assert env.possible_agents == [f"agents_{i}" for i in range(5)]
    space = env.reward_space("agents_0")
    assert space.shape == (K + 2,) and env.reward_spaces["agents_4"] is space
    _, rew, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert isinstance(rew["agents_0"], np.ndarray) and rew["agents_0"].shape == (K + 2,)
    layout = env.observation_layout()
    assert (
        layout["velocity"] == slice(0, 2) and layout["teammates/mask"].stop == obs["agents_0"].size
    )


def test_pettingzoo_and_torchrl_faces_give_the_same_trajectory():
    pz = ResourceAssignmentParallelEnv(n_agents=4)
    trl = ResourceAssignmentEnv(num_envs=1, n_agents=4)
    obs, _ = pz.reset(seed=11)
    trl.set_seed(11)
    td = trl.reset()
    layout = pz.observation_layout()
    rng = np.random.default_rng(0)
    for _ in range(30):
        flat = torch.cat(
            [
                td["agents", "observation"].get(tuple(k.split("/")))[0].flatten(1).float()
                for k in layout
            ],
            -1,
        )
        for i in range(4):
            np.testing.assert_allclose(obs[f"agents_{i}"], flat[i].numpy(), rtol=0, atol=0)
        actions = rng.uniform(-1, 1, (4, 2)).astype(np.float32)
        obs, rew, *_ = pz.step({f"agents_{i}": actions[i] for i in range(4)})
        td["agents", "action"] = torch.from_numpy(actions).unsqueeze(0)
        td = trl.step(td)["next"]
        for i in range(4):
            np.testing.assert_array_equal(rew[f"agents_{i}"], td["agents", "reward"][0, i].numpy())


# ---------------------------------------------------------------- MOPettingZooWrapper
def test_wrapper_keeps_vector_rewards():
    env = MOPettingZooWrapper(ResourceAssignmentParallelEnv(), seed=0)
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    assert td["next", "agents", "reward"].shape == (5, 5, K + 2)
    env3 = MOPettingZooWrapper(
        ResourceAssignmentParallelEnv(n_agents=3, dim=3, flatten=False), seed=0
    )
    check_env_specs(env3, seed=0)
    assert env3.rollout(2)["next", "agents", "reward"].shape == (2, 3, K + 2)


def test_wrapper_on_third_party_envs_single_and_multi_objective():
    mo = MOPettingZooWrapper(ChaseParallelEnv(num_objectives=2), seed=0)
    check_env_specs(mo, seed=0)
    assert mo.rollout(3)["next", "chaser", "reward"].shape == (3, 3, 2)
    so = MOPettingZooWrapper(ChaseParallelEnv(num_objectives=None), seed=0)
    check_env_specs(so, seed=0)
    assert so.rollout(3)["next", "chaser", "reward"].shape == (3, 3, 1)


def test_collector_resets_finished_episodes():
    from torchrl.collectors import Collector

    env = ResourceAssignmentEnv(num_envs=2, seed=0, max_steps=5)
    collector = Collector(env, None, frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    steps = batch["next", "state", "step_count"]  # [2, 12]
    assert steps.max() == 5
    assert steps[:, :6].tolist() == [[1, 2, 3, 4, 5, 1]] * 2
    # the second episode starts from a fresh draw, not from the finished state
    assert not torch.equal(batch["state", "pos"][:, 5], batch["next", "state", "pos"][:, 4])


def test_given_unfinished_state_continues_finished_state_restarts():
    env = ResourceAssignmentEnv(num_envs=2, seed=0, max_steps=5)
    td = env.reset()
    state = td["state"].clone()
    state["step_count"] = torch.tensor([2, 5])
    out = env.reset(TensorDict({"state": state}, batch_size=[2]))
    assert out["state", "step_count"].tolist() == [2, 0]
    assert torch.equal(out["state", "pos"][0], state["pos"][0])


def test_building_a_seeded_env_leaves_torchs_global_rng_alone():
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    ResourceAssignmentEnv(num_envs=4, seed=1).reset()
    assert torch.equal(torch.rand(3), expected)
