"""ExpertActor: an expert in the acting loop, deterministic or sampled, with clear errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from test_momppi import archive, noisy_policy
from torchrl.envs.utils import ExplorationType, set_exploration_type
from toy_scenario import BeaconScenario

from cimorl.experts import MOMPPI, ExpertActor


def setup(envs: int = 4):
    sc = BeaconScenario(n_agents=2)
    expert = MOMPPI(sc, {"agents": noisy_policy()}, archive(), samples=8, horizon=2)
    state = sc.reset((envs,), torch.Generator().manual_seed(0))
    td = TensorDict(
        {"state": state, "agents": {"weights": torch.full((envs, 2, 2), 0.5)}}, batch_size=[envs]
    )
    return ExpertActor(expert), td


def test_the_deterministic_action_is_the_expert_mean_and_a_sample_spreads_around_it():
    actor, td = setup()
    torch.manual_seed(0)
    out = actor(td.clone())
    torch.testing.assert_close(out["agents", "action"], out["agents", "expert_loc"])
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = actor(td.clone())
    torch.testing.assert_close(sampled["agents", "expert_loc"], out["agents", "expert_loc"])
    assert not torch.allclose(sampled["agents", "action"], sampled["agents", "expert_loc"])
    assert sampled["agents", "action"].abs().max() <= 1.0


def test_missing_inputs_are_named():
    actor, td = setup()
    with pytest.raises(ValueError, match="no privileged 'state'"):
        actor(td.exclude("state"))
    with pytest.raises(ValueError, match=r"missing \('agents', 'weights'\)"):
        actor(td.exclude(("agents", "weights")))
    assert ("agents", "action") in actor.out_keys and "state" in actor.in_keys
