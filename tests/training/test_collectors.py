"""The collectors of ``experiment.collector``: when workers get weights, and their seeds."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from cimorl.errors import ConfigError
from cimorl.training import Trainer
from cimorl.training.collectors import EnvMaker, make_collector
from cimorl.training.envs import make_env_factory

_ENV = {"_target_": "cimorl.envs:ResourceAssignmentEnv", "max_steps": 5, "options": {}}


class _Counter:
    """An algorithm that only counts its updates into the policy's bias (the policy's version)."""

    def __init__(self, layer: nn.Linear) -> None:
        self.layer, self.versions = layer, []

    def update(self, batch: TensorDict) -> dict[str, float]:
        actions = batch["agents", "action"]
        self.versions.append(actions.unique().tolist())  # the versions that acted in the batch
        with torch.no_grad():
            self.layer.bias += 1.0
        return {}


class _FakeCollector:
    """Three empty batches; counts the weight updates the loop asks for."""

    def __init__(self, update_at_each_batch: bool) -> None:
        self.update_at_each_batch, self.updates, self.closed = update_at_each_batch, 0, False

    def __iter__(self):
        return iter([TensorDict({}, [2])] * 3)

    def update_policy_weights_(self) -> None:
        self.updates += 1

    def shutdown(self) -> None:
        self.closed = True


class _Noop:
    def update(self, batch: TensorDict) -> dict[str, float]:
        return {}


@pytest.mark.parametrize("itself", [False, True])
def test_the_loop_leaves_weight_updates_to_a_collector_that_makes_them_itself(itself):
    collector = _FakeCollector(update_at_each_batch=itself)
    Trainer(_Noop(), collector).train()
    assert collector.updates == (0 if itself else 3) and collector.closed


def test_an_unknown_collector_is_refused_with_the_choices():
    layer = nn.Linear(2, 2)
    policy = TensorDictModule(
        layer, [("agents", "observation", "position")], [("agents", "action")]
    )
    with pytest.raises(ConfigError, match=r"experiment.collector='pipelined'.*'async'"):
        make_collector(
            "pipelined", None, policy, frames_per_batch=10, total_frames=10, device="cpu"
        )


@pytest.mark.integration
def test_an_async_worker_acts_one_update_behind_and_never_changes_weights_in_a_rollout():
    torch.manual_seed(0)
    layer = nn.Linear(2, 2)
    with torch.no_grad():  # the action is the bias: the number of updates the weights have seen
        layer.weight.zero_()
        layer.bias.zero_()
    policy = TensorDictModule(
        layer, [("agents", "observation", "position")], [("agents", "action")]
    )
    maker = EnvMaker(make_env_factory(_ENV), 2, [], seed=0)
    collector = make_collector(
        "async",
        None,
        policy,
        frames_per_batch=20,
        total_frames=100,
        device="cpu",
        workers=1,
        worker_envs=[maker],
    )
    algo = _Counter(layer)
    state = Trainer(algo, collector).train()
    assert state.iteration == 5
    # batch k was collected by the weights after k - 2 updates (the first two by the initial
    # ones), one version per batch: the worker got new weights only between its batches
    assert algo.versions == [[0.0], [0.0], [1.0], [2.0], [3.0]]


def test_a_worker_seeds_its_global_rng_from_its_own_seed():
    def first_draw(seed):
        torch.manual_seed(123)
        EnvMaker(make_env_factory(_ENV), 2, [], seed=seed)()  # as a worker process does
        return torch.rand(3)

    torch.manual_seed(999)
    assert torch.equal(first_draw(5), first_draw(5))
    assert not torch.equal(first_draw(5), first_draw(6))

    # without a seed the process's stream is not replaced: what came before still shows
    def unseeded(before):
        torch.manual_seed(before)
        EnvMaker(make_env_factory(_ENV), 2, [], seed=None)()
        return torch.rand(3)

    assert not torch.equal(unseeded(1), unseeded(2))
