"""CIMORL-MPPI: the expert annotates every collected frame and its term reaches the policy."""

from __future__ import annotations

import pytest
import torch
from _common import make_cfg
from test_ppo_family import build, collect

from cimorl.algorithms import CIMORLMPPI
from cimorl.errors import ConfigError


def test_prepare_writes_the_expert_gaussian_for_every_frame_and_the_update_uses_it():
    cfg, env, algo = build("algo=cimorl_mppi", "algo.expert.samples=4", "algo.expert.horizon=2")
    assert isinstance(algo, CIMORLMPPI)
    batch = collect(env, algo)  # [2 envs, 10 steps]
    with torch.no_grad():
        algo.prepare(batch)
    loc, scale = batch["agents", "expert_loc"], batch["agents", "expert_scale"]
    assert loc.shape == scale.shape == batch["agents", "action"].shape  # [2, 10, 5, 2]
    assert loc.abs().max() <= 1.0 and (scale >= cfg.algo.expert.std_floor).all()
    # the expert's mean is not the policy's: it re-weights samples by their deviation
    assert not torch.allclose(loc, batch["agents", "loc"].clamp(-1, 1), atol=1e-3)
    first = algo.update(collect(env, algo))  # alpha* = 1 at the first iteration: PPO alone
    second = algo.update(collect(env, algo))  # alpha* = 0.5 of 3 iterations
    assert first["loss_expert"] == 0.0 < second["loss_expert"]


def test_the_expert_plans_with_the_current_networks():
    """Changing the actor changes the expert's plan for the same state and weights."""
    _, env, algo = build("algo=cimorl_mppi", "algo.expert.samples=4", "algo.expert.horizon=1")
    batch = collect(env, algo)
    with torch.no_grad():
        algo.prepare(batch)
    state, weights = batch["state"][:, :2], {"agents": batch["agents", "weights"][:, :2]}
    torch.manual_seed(0)
    before = algo.expert(state, weights)["agents", "expert_loc"]
    with torch.no_grad():
        for p in algo.modules["agents"].actor.parameters():
            p.add_(0.5)
    torch.manual_seed(0)
    after = algo.expert(state, weights)["agents", "expert_loc"]
    assert not torch.allclose(before, after)


def test_an_env_without_pure_dynamics_is_refused():
    with pytest.raises(ConfigError, match="pure dynamics"):
        build("algo=cimorl_mppi", "env=pettingzoo", "env.num_envs=1")


def test_the_expert_cannot_be_switched_off():
    with pytest.raises(ConfigError, match="use_expert must be true"):
        build("algo=cimorl_mppi", "algo.use_expert=false")
    assert make_cfg("algo=cimorl_mppi").algo.expert.samples >= 1
