"""The loop and its hooks, with an on-policy algorithm and a toy off-policy one (the replay seam)."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from cimorl.algorithms import Algorithm
from cimorl.envs import ResourceAssignmentEnv
from cimorl.training import STOP, LoopState, Trainer, training_returns


class UniformActions(nn.Module):
    """Uniform random position references in [-1, 1] (an exploration policy with no parameters)."""

    def forward(self, position: torch.Tensor) -> torch.Tensor:
        return torch.rand_like(position) * 2 - 1


class ReplayRegression(Algorithm):
    """A toy off-policy learner: random actions; a replay buffer; regress the next position.

    ``update`` extends its buffer with the batch and takes ``updates`` sampled minibatch steps,
    which is all an off-policy algorithm (MO-MIX) needs from the loop.
    """

    on_policy = False

    def __init__(self, env: ResourceAssignmentEnv, updates: int = 8) -> None:
        super().__init__(None, seed=0, total_iterations=10)
        self.policy = TensorDictModule(
            UniformActions(), [("agents", "observation", "position")], [("agents", "action")]
        )
        self.transforms = []
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=64)
        d = env.scenario.dim
        self.model = nn.Linear(3 * d, d)
        self.optimiser = torch.optim.Adam(self.model.parameters(), lr=1e-2)
        self.updates, self.steps = updates, 0

    def loss(self, data: TensorDictBase) -> torch.Tensor:
        g = data["agents"]
        x = torch.cat([g["observation", "position"], g["observation", "velocity"], g["action"]], -1)
        return (self.model(x) - data["next", "agents", "observation", "position"]).pow(2).mean()

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        self.buffer.extend(batch.reshape(-1))
        for _ in range(self.updates):
            loss = self.loss(self.buffer.sample())
            self.optimiser.zero_grad()
            loss.backward()
            self.optimiser.step()
            self.steps += 1
        self.iteration += 1
        return {"loss": loss.item(), "buffer": len(self.buffer)}

    def eval_policy(self) -> TensorDictModule:
        return self.policy

    def critic_values(self, td: TensorDictBase, weights: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(weights)

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict()}

    def load_state_dict(self, state, *, networks_only: bool = False) -> None:
        self.model.load_state_dict(state["model"])


def test_an_off_policy_algorithm_trains_through_the_same_loop():
    torch.manual_seed(0)
    env = ResourceAssignmentEnv(num_envs=4, seed=0, max_steps=20)
    algo = ReplayRegression(env)
    probe = Collector(
        env,
        algo.policy,
        frames_per_batch=200,
        total_frames=200,
        auto_register_policy_transforms=False,
    )
    held_out = next(iter(probe)).reshape(-1)
    probe.shutdown()
    with torch.no_grad():
        before = float(algo.loss(held_out))
    # small batches, many updates each, no reset between batches: off-policy collection
    collector = Collector(
        env,
        algo.policy,
        frames_per_batch=16,
        total_frames=16 * 12,
        auto_register_policy_transforms=False,
    )
    seen = []
    trainer = Trainer(algo, collector)
    trainer.register_op("batch", lambda batch, state: seen.append(batch.numel()))
    state = trainer.train()
    assert state.iteration == 12 and state.frames == 16 * 12 and seen == [16] * 12
    assert len(algo.buffer) == 16 * 12 and algo.steps == 12 * algo.updates
    assert [r["buffer"] for r in state.history] == [16 * (i + 1) for i in range(12)]
    with torch.no_grad():
        after = float(algo.loss(held_out))
    assert after < 0.5 * before  # it learnt from replayed samples


def test_hooks_run_in_order_add_to_the_row_and_stop_the_run():
    torch.manual_seed(0)
    env = ResourceAssignmentEnv(num_envs=2, seed=0, max_steps=5)
    algo = ReplayRegression(env, updates=1)
    collector = Collector(
        env,
        algo.policy,
        frames_per_batch=10,
        total_frames=100,
        auto_register_policy_transforms=False,
    )
    calls: list[str] = []
    trainer = Trainer(algo, collector, LoopState(iteration=7, frames=70))
    trainer.register_op("update", lambda row, batch, state: row.update(marker=state.iteration))
    trainer.register_op("iteration", lambda state: calls.append("first"))
    trainer.register_op(
        "iteration", lambda state: STOP if state.iteration == 9 else calls.append("second")
    )
    state = trainer.train()
    assert state.iteration == 9 and state.frames == 90  # a resumed state continues its counters
    assert calls == ["first", "second", "first"]
    assert [r["marker"] for r in state.history] == [8, 9]
    assert all("time_s" in r for r in state.history)
    with pytest.raises(ValueError, match="unknown stage 'after'"):
        trainer.register_op("after", print)


def _batch(rewards: torch.Tensor, done: torch.Tensor) -> TensorDict:
    e, t = rewards.shape[:2]
    nxt = TensorDict(
        {"agents": TensorDict({"reward": rewards}, [e, t, rewards.shape[2]]), "done": done},
        [e, t],
    )
    return TensorDict({"next": nxt}, [e, t])


def test_training_returns_are_the_team_mean_episode_returns():
    rewards = torch.arange(2 * 4 * 3 * 2, dtype=torch.float32).reshape(2, 4, 3, 2)  # [E, T, N, K]
    done = torch.zeros(2, 4, 1, dtype=torch.bool)
    done[:, -1] = True  # whole episodes, one per env
    out = training_returns(_batch(rewards, done), ["agents"], max_steps=4)
    expected = rewards.mean(-2).sum(1).mean(0)  # team mean, episode sum, mean over envs
    assert out == {"return_obj0": float(expected[0]), "return_obj1": float(expected[1])}
    # episodes that end early (a crash): each completed episode counts, the unfinished one not
    done = torch.zeros(2, 4, 1, dtype=torch.bool)
    done[0, 1], done[0, 3], done[1, 2] = True, True, True  # env 1's second episode is cut off
    team = rewards.mean(-2)  # [E, T, K]
    episodes = torch.stack([team[0, :2].sum(0), team[0, 2:].sum(0), team[1, :3].sum(0)])
    out = training_returns(_batch(rewards, done), ["agents"], max_steps=4)
    torch.testing.assert_close(
        torch.tensor([out["return_obj0"], out["return_obj1"]]), episodes.mean(0)
    )
