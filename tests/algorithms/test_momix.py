"""MO-MIX as an algorithm object: it learns a known best joint action per weight, targets, state."""

from __future__ import annotations

from collections.abc import Mapping

import pytest
import torch
from _common import make_cfg
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import Compose, TransformedEnv

from cimorl.algorithms import MOMIX, build_algorithm
from cimorl.envs import LeafSpec, Scenario, ScenarioEnv, compass_directions
from cimorl.errors import ConfigError

EAST, NORTH = 7, 5  # rows of compass_directions(2): (1, 0) and (0, 1)


class CoordinationScenario(Scenario):
    """A one-shot cooperative game: objective 0 pays every agent 1 iff *all* agents move east,
    objective 1 iff all move north; any other joint action pays 0. The best joint action at
    w = (1, 0) is (east, east), at w = (0, 1) it is (north, north)."""

    group_names = ("agents",)
    num_objectives = 2
    dim = 2
    objective_names = ("all east", "all north")

    def __init__(self, n_agents: int = 2) -> None:
        self.group_size, self.max_steps = n_agents, 1

    @property
    def state_leaves(self):
        return {
            "pos": LeafSpec((self.group_size, 2), low=-1.0, high=1.0),
            "move": LeafSpec((self.group_size, 2), low=-1.0, high=1.0),
            "step_count": LeafSpec((), torch.int64, low=0),
        }

    @property
    def observation_leaves(self):
        return {"position": LeafSpec((2,), low=-1.0, high=1.0)}

    def reset(self, batch_shape, generator=None, device=None):
        n = self.group_size
        pos = torch.rand(*batch_shape, n, 2, generator=generator, device=device) * 2 - 1
        return TensorDict(
            {
                "pos": pos,
                "move": torch.zeros_like(pos),
                "step_count": torch.zeros(batch_shape, dtype=torch.int64, device=device),
            },
            batch_size=batch_shape,
        )

    def dynamics(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]):
        move = actions["agents"]
        return TensorDict(
            {"pos": state["pos"], "move": move, "step_count": state["step_count"] + 1},
            batch_size=state.batch_size,
        )

    def events(self, state, moved):
        return moved.clone()

    def observe(self, state):
        obs = TensorDict(
            {"position": state["pos"]}, batch_size=(*state.batch_size, self.group_size)
        )
        return {"agents": obs}

    def adjacency(self, state):
        n = self.group_size
        eye = torch.eye(n, dtype=torch.bool)
        return {"agents": (~eye).expand(*state.batch_size, n, n)}

    def reward(self, prev, state):
        u = state["move"] / state["move"].norm(dim=-1, keepdim=True).clamp_min(1e-6)
        east = (u[..., 0] > 0.99).all(-1, keepdim=True)  # [*B, 1]
        north = (u[..., 1] > 0.99).all(-1, keepdim=True)
        pay = torch.stack([east, north], -1).float()  # [*B, 1, 2]
        return {"agents": pay.expand(*state.batch_size, self.group_size, 2)}

    def terminated(self, state):
        return state["step_count"] >= 1  # one-shot: the first step ends the episode

    def reward_bounds(self):
        return [0.0, 0.0], [1.0, 1.0]


def coordination_env(num_envs: int = 16, seed: int = 0) -> ScenarioEnv:
    return ScenarioEnv(CoordinationScenario(), num_envs, "cpu", seed)


def momix(env, *overrides: str, seed: int = 0, iterations: int = 1) -> MOMIX:
    cfg = make_cfg("algo=momix", *overrides)
    torch.manual_seed(seed)
    return build_algorithm(cfg.algo, env, cfg.model, seed=seed, total_iterations=iterations)


def collector(env, algo, frames: int, total: int) -> Collector:
    return Collector(
        TransformedEnv(env, Compose(*algo.transforms)),
        algo.policy,
        frames_per_batch=frames,
        total_frames=total,
        auto_register_policy_transforms=False,
        **algo.collector_kwargs(),
    )


def greedy_actions(algo: MOMIX, env, weights: torch.Tensor) -> torch.Tensor:
    """The greedy discrete actions ``[E, N]`` at ``weights`` [K] from the env's start states."""
    td = env.reset()
    n = td["agents", "observation", "position"].shape[-2]
    td.set("agents", td["agents"].clone())
    td["agents"].set("weights", weights.expand(*td.batch_size, n, -1).clone())
    return algo.modules["agents"].greedy(td)["agents", "action"]


#: the toy's training settings (seeds 0-7 all reach the best joint action at both extremes)
TOY = [
    "algo.position_key=null",
    "algo.frames_per_batch=16",
    "algo.buffer_size=5000",
    "algo.minibatch_size=64",
    "algo.learning_starts=64",
    "algo.updates_per_batch=2",
    "algo.eps_anneal_frames=1500",
    "algo.target_update=soft",
    "algo.tau=0.1",
    "algo.lr=1e-2",
    "algo.num_policy_weights=8",
    "algo.guide=true",
    "model.features=8",
    "model.hidden=[32]",
]


@pytest.mark.integration
def test_momix_learns_each_extreme_weights_best_joint_action():
    torch.manual_seed(0)
    env = coordination_env()
    algo = momix(env, *TOY)
    before = greedy_actions(algo, env, torch.tensor([1.0, 0.0]))
    for batch in collector(env, algo, 16, 3008):
        algo.update(batch)
    east = greedy_actions(algo, env, torch.tensor([1.0, 0.0]))
    north = greedy_actions(algo, env, torch.tensor([0.0, 1.0]))
    assert torch.allclose(compass_directions(2)[EAST], torch.tensor([1.0, 0.0]))
    assert torch.allclose(compass_directions(2)[NORTH], torch.tensor([0.0, 1.0]))
    assert (before == EAST).float().mean() < 0.5  # not what an untrained net picks
    assert (east == EAST).float().mean() >= 0.9, east
    assert (north == NORTH).float().mean() >= 0.9, north


def _batch(env, algo, frames: int = 16) -> TensorDictBase:
    c = collector(env, algo, frames, frames)
    batch = next(iter(c))
    c.shutdown()
    return batch


def _params(loss, target: bool) -> torch.Tensor:
    params = loss.target_q_network_params if target else loss.q_network_params
    mixer = loss.target_mixer_params if target else loss.mixer_params
    leaves = [*params.values(True, True), *mixer.values(True, True)]
    return torch.cat([p.detach().reshape(-1) for p in leaves])


def test_hard_target_update_copies_every_interval_and_only_then():
    env = coordination_env()
    algo = momix(env, *TOY, "algo.target_update=hard", "algo.target_update_interval=3")
    loss = algo.losses["agents"]
    algo.config.updates_per_batch = 1
    batch = _batch(env, algo, 64)
    start = _params(loss, target=True).clone()
    for step in range(1, 7):
        algo.update(batch)
        online, target = _params(loss, False), _params(loss, True)
        if step % 3 == 0:
            assert torch.equal(online, target), step
        else:
            assert not torch.equal(online, target), step
        if step < 3:
            assert torch.equal(target, start)  # untouched until the first copy


def test_soft_target_update_moves_tau_of_the_way():
    env = coordination_env()
    algo = momix(env, *TOY, "algo.tau=0.25")
    loss = algo.losses["agents"]
    algo.config.updates_per_batch = 1
    batch = _batch(env, algo, 64)
    before = _params(loss, True).clone()
    algo.update(batch)
    expected = 0.75 * before + 0.25 * _params(loss, False)
    assert torch.allclose(_params(loss, True), expected, atol=1e-6)


def test_the_guide_draws_sparse_regions_more_and_never_drops_a_candidate(monkeypatch):
    env = coordination_env()
    algo = momix(env, *TOY, "algo.num_policy_weights=5", "algo.guide_uniform=0.2")
    # predicted team values of the 5 candidates: 4 on a front (2 crowded) and 1 dominated
    values = torch.tensor([[0.0, 1.0], [0.5, 0.55], [0.52, 0.5], [1.0, 0.0], [0.1, 0.1]])
    monkeypatch.setattr(
        algo, "_team_values", lambda td, w: values.unsqueeze(1).expand(5, w.shape[1], 2)
    )
    p = algo.guide_probabilities(_batch(env, algo))
    assert torch.isclose(p.sum(), torch.tensor(1.0, dtype=p.dtype))
    assert p[4] == pytest.approx(0.2 / 5)  # dominated: the uniform share only
    assert p.min() > 0
    assert p[0] == p[3] == p.max()  # the extremes of the front
    assert p[1] > p[4] and p[2] > p[4]
    algo.episode_weights.set_probabilities(p)
    draws = algo.episode_weights._draw(torch.Size([4000]))
    share = (draws == algo.candidates[4]).all(-1).float().mean()
    assert share == pytest.approx(0.04, abs=0.015)


def test_state_dict_round_trip_restores_networks_replay_and_exploration():
    env = coordination_env()
    algo = momix(env, *TOY)
    for batch in collector(env, algo, 16, 160):
        algo.update(batch)
    state = algo.state_dict()
    other = momix(env, *TOY, seed=1)
    other.load_state_dict(state)
    assert len(other.buffer) == len(algo.buffer) == 160
    assert torch.equal(
        other.buffer.storage[:160]["agents", "action"],
        algo.buffer.storage[:160]["agents", "action"],
    )
    assert other.buffer.writer.state_dict() == algo.buffer.writer.state_dict()
    assert float(other.explore["agents"].eps) == float(algo.explore["agents"].eps) < 1.0
    for g in algo.losses:
        assert torch.equal(_params(other.losses[g], True), _params(algo.losses[g], True))
        assert torch.equal(_params(other.losses[g], False), _params(algo.losses[g], False))
    w = torch.tensor([0.3, 0.7])
    assert torch.equal(greedy_actions(other, env, w), greedy_actions(algo, env, w))
    # a checkpoint of 160 transitions holds 160 rows, not the buffer's capacity
    assert state["buffer"]["data"].shape == torch.Size([160])
    algo.config.checkpoint_replay = False  # smaller checkpoints: the buffer refills on resume
    light = algo.state_dict()
    assert light["buffer"]["data"] is None
    other.load_state_dict(light)
    assert len(other.buffer) == 0
    assert torch.equal(greedy_actions(other, env, w), greedy_actions(algo, env, w))


def test_eval_policy_acts_on_the_continuous_env():
    from cimorl.envs import FixedWeights, ResourceAssignmentEnv

    env = ResourceAssignmentEnv(num_envs=3, seed=0)
    algo = momix(env)
    fixed = TransformedEnv(env, FixedWeights(torch.full((3, 6), 1 / 6)))
    td = algo.eval_policy()(fixed.reset())
    action = td["agents", "action"]
    assert action.dtype == torch.float32 and action.shape == (3, 5, 2)
    move = (action - td["agents", "observation", "position"]).norm(dim=-1)
    inside = (action.abs() < 1).all(-1)  # references clipped at the arena's border move less
    assert inside.any()
    assert (((move - 0.5).abs() < 1e-5) | (move < 1e-6))[inside].all()  # a move of 0.5, or stay
    fixed.step(td)  # the continuous env takes it


def test_budget_refuses_batches_of_partial_episodes():
    with pytest.raises(ConfigError, match=r"frames_per_batch \(30\).*2 x 10 = 20"):
        MOMIX.check_budget(
            _config("algo.frames_per_batch=30"), num_envs=2, max_steps=10, total_frames=60
        )


def _config(*overrides: str):
    from cimorl.algorithms import MOMIXConfig, to_config

    return to_config(MOMIXConfig, make_cfg("algo=momix", *overrides).algo)


def test_multi_process_collectors_are_refused(tmp_path):
    from cimorl.training import train

    with pytest.raises(ConfigError, match=r"experiment\.collector=sync"):
        train(make_cfg("algo=momix", "experiment.collector=multi"), tmp_path)
