"""``flight_planner``: the expert of ``cimorl-deploy`` on a checkpoint, decentralised or not."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from cimorl.errors import ConfigError
from cimorl.experts import DecentralisedPlanner
from cimorl.training.checkpoint import load_checkpoint
from cimorl.training.envs import make_env_factory
from cimorl.training.flight_expert import check_expert_options, flight_planner, needs_local_state

MPPI = {"kind": "mppi", "samples": 3, "horizon": 1}


@pytest.fixture(scope="module")
def saved(tiny_checkpoints):
    """The tiny CIMORL checkpoint (3 agents) and its env config."""
    path = tiny_checkpoints["cimorl"]
    state = load_checkpoint(path)
    return state, OmegaConf.create(state["config"]).env, path


def _env(env_cfg, **options):
    cfg = OmegaConf.to_container(env_cfg, resolve=True)
    cfg["options"] = {**(cfg.get("options") or {}), **options}
    return make_env_factory(cfg)(1, 0)


def test_decentralised_is_the_default_and_reads_only_local_states(saved):
    state, env_cfg, path = saved
    env = _env(env_cfg, local_state=True)
    planner = flight_planner(state, env, MPPI, path)
    assert check_expert_options(MPPI)["decentralised"] is True
    assert isinstance(planner.expert, DecentralisedPlanner) and needs_local_state(planner)
    assert planner.planner_keys == [("agents", "local_state")]
    assert "state" not in planner.in_keys and ("agents", "weights") in planner.in_keys
    td = env.reset()
    td["agents", "weights"] = torch.full((1, 3, 4), 0.25)
    acted = planner(td.exclude("state"))  # no privileged state needed
    assert acted["agents", "action"].shape == (1, 3, 2)
    assert torch.isfinite(acted["agents", "action"]).all()


def test_centralised_stays_reachable(saved):
    state, env_cfg, path = saved
    planner = flight_planner(state, _env(env_cfg), {**MPPI, "decentralised": False}, path)
    assert planner.planner_keys == ["state"] and not needs_local_state(planner)


def test_a_missing_local_state_is_named(saved):
    state, env_cfg, path = saved
    env = _env(env_cfg)  # local_state off
    planner = flight_planner(state, env, MPPI, path)
    td = env.reset()
    td["agents", "weights"] = torch.full((1, 3, 4), 0.25)
    with pytest.raises(ValueError, match=r"\('agents', 'local_state'\).*local_state=True"):
        planner(td)


def test_a_bad_decentralised_flag_is_named():
    with pytest.raises(ConfigError, match=r"expert\.decentralised must be true or false"):
        check_expert_options({**MPPI, "decentralised": "yes"})
