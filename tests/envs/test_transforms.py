"""FullAdjacency, EpisodeWeights and FixedWeights: TorchRL transforms that read their groups
from the parent env."""

from __future__ import annotations

import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from cimorl.envs import (
    AttackDefendEnv,
    AttackDefendParallelEnv,
    EpisodeWeights,
    FixedWeights,
    FullAdjacency,
    MOPettingZooWrapper,
    ResourceAssignmentEnv,
)
from cimorl.testing import ChaseParallelEnv, seeded_actions

CROWDED = dict(n_teams=3, n_agents=2, destroy_radius=0.5, home_distance=0.3, home_radius=0.1)
TEAMS = ("team_0", "team_1", "team_2")


def chase(**kw):
    return MOPettingZooWrapper(ChaseParallelEnv(**kw), seed=0)


# ---------------------------------------------------------------- FullAdjacency
def test_full_adjacency_reads_groups_from_the_parent():
    env = TransformedEnv(chase(), Compose(StepCounter(5), FullAdjacency()))
    check_env_specs(env, seed=0)
    td = env.rollout(3)
    assert torch.equal(td["chaser", "adjacency"][0], ~torch.eye(3, dtype=torch.bool))
    assert env.observation_spec["chaser", "adjacency"].shape == (3, 3)
    assert env.transform[1].out_keys == [("chaser", "adjacency")]


def test_full_adjacency_cuts_masked_agents():
    env = TransformedEnv(
        MOPettingZooWrapper(AttackDefendParallelEnv(**CROWDED), use_mask=True, seed=0),
        FullAdjacency(),
    )
    check_env_specs(env, seed=0)
    td = env.rollout(20, break_when_any_done=False)
    for g in TEAMS:
        mask, adj = td["next", g, "mask"], td["next", g, "adjacency"]
        assert torch.equal(adj, mask.unsqueeze(-1) & mask.unsqueeze(-2) & ~torch.eye(2, dtype=bool))
    assert not td["next", "team_0", "mask"].all()  # somebody was destroyed


def test_full_adjacency_explicit_keys_and_clone():
    t = FullAdjacency(out_keys=[("chaser", "graph")])
    env = TransformedEnv(chase(), t)
    check_env_specs(env, seed=0)
    assert env.reset()["chaser", "graph"].shape == (3, 3)
    # a clone has no parent, pickles, and re-reads the groups of its new env
    other = TransformedEnv(AttackDefendEnv(num_envs=2, n_teams=2, n_agents=2), FullAdjacency())
    copy = pickle.loads(pickle.dumps(other.transform.clone()))
    assert copy.parent is None
    env2 = TransformedEnv(chase(n_agents=4), copy)
    assert env2.reset()["chaser", "adjacency"].shape == (4, 4)
    with pytest.raises(ValueError, match="nested"):
        FullAdjacency(out_keys=["adjacency"])


# ---------------------------------------------------------------- EpisodeWeights
def reference_draws(weight_set: torch.Tensor, seed: int, batches: list[tuple[int, ...]]):
    gen = torch.Generator().manual_seed(seed)
    return [weight_set[torch.randint(weight_set.shape[0], b, generator=gen)] for b in batches]


def test_episode_weights_draws_per_env_and_copies_through_steps():
    weight_set = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.2, 0.3, 0.5]])
    transform = EpisodeWeights(weight_set, seed=3)
    env = TransformedEnv(AttackDefendEnv(num_envs=5, seed=0, **CROWDED), transform)
    check_env_specs(env, seed=0)
    transform.generator.manual_seed(3)  # check_env_specs drew from it
    first, second = reference_draws(weight_set, 3, [(5,), (5,)])
    td = env.reset()
    for g in TEAMS:
        assert torch.equal(td[g, "weights"], first.unsqueeze(-2).expand(5, 2, 3))
    td = env.rand_step(td)["next"]
    for g in TEAMS:
        assert torch.equal(td[g, "weights"], first.unsqueeze(-2).expand(5, 2, 3))
    # a partial reset redraws only the flagged envs (one draw for the whole batch, as before)
    flagged = torch.tensor([True, False, True, False, False])
    out = env.reset(td.exclude("state").set("_reset", flagged.unsqueeze(-1)))
    expected = torch.where(flagged.unsqueeze(-1), second, first)
    for g in TEAMS:
        assert torch.equal(out[g, "weights"], expected.unsqueeze(-2).expand(5, 2, 3))
    assert env.observation_spec["team_1", "weights"].shape == (5, 2, 3)


def test_episode_weights_on_an_unbatched_env_and_explicit_keys():
    transform = EpisodeWeights(torch.eye(2), seed=0, out_keys=[("chaser", "w")])
    env = TransformedEnv(chase(), transform)
    check_env_specs(env, seed=0)
    w = env.reset()["chaser", "w"]
    assert w.shape == (3, 2) and (w == w[0]).all()
    copy = pickle.loads(pickle.dumps(transform.clone()))
    assert torch.equal(copy.generator.get_state(), transform.generator.get_state())
    with pytest.raises(ValueError, match=r"weight_set must be \[M, K\]"):
        EpisodeWeights(torch.ones(3))
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        EpisodeWeights(torch.full((2, 2), float("nan")))


# ---------------------------------------------------------------- FixedWeights
def test_fixed_weights_at_reset_and_step_and_settable():
    weights = torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0, 0.0, 0.0]])
    fixed = FixedWeights(weights)
    env = TransformedEnv(ResourceAssignmentEnv(num_envs=2, seed=0), fixed)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert torch.equal(td["agents", "weights"], weights.unsqueeze(-2).expand(2, 5, 6))
    td.update(seeded_actions(env, torch.Generator().manual_seed(0)))
    assert torch.equal(env.step(td)["next", "agents", "weights"][:, 3], weights)
    fixed.set_weights(weights.flip(0))
    assert torch.equal(env.reset()["agents", "weights"][:, 0], weights.flip(0))
    with pytest.raises(ValueError, match=r"keep K = 6"):
        fixed.set_weights(torch.ones(2, 3) / 3)
    fixed.set_weights(torch.ones(3, 6) / 6)
    with pytest.raises(ValueError, match=r"weights have 3 rows, the env has 2 env"):
        env.reset()
    with pytest.raises(ValueError, match=r"\[E, K\]"):
        FixedWeights(torch.ones(6))


def test_fixed_weights_every_group_and_explicit_keys():
    env = TransformedEnv(
        AttackDefendEnv(num_envs=2, seed=0, n_teams=2, n_agents=3),
        FixedWeights(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), out_keys=[("team_1", "weights")]),
    )
    check_env_specs(env, seed=0)
    td = env.reset()
    assert ("team_0", "weights") not in td.keys(True)
    assert td["team_1", "weights"].shape == (2, 3, 2)
    both = TransformedEnv(
        AttackDefendEnv(num_envs=2, seed=0, n_teams=2, n_agents=3),
        FixedWeights(torch.tensor([[1.0, 0.0], [0.0, 1.0]])),
    )
    out = both.reset(TensorDict(batch_size=[2]))
    assert torch.equal(out["team_0", "weights"], out["team_1", "weights"])


def test_a_group_transform_without_an_entry_spec_is_refused_at_definition():
    from cimorl.envs.transforms import _GroupTransform

    with pytest.raises(TypeError, match="must define _entry_spec"):

        class Bare(_GroupTransform):
            _name = "bare"
