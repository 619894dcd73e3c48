"""A scenario written in the test suite trains through the app without any edit of ``cimorl/``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _common import make_cfg
from toy_scenario import BeaconEncoder, EncodedBeaconScenario

from cimorl.envs import ScenarioEnv
from cimorl.modules import FlatEncoder, encoder_class, make_modules
from cimorl.training import Experiment, load_policy, make_env_factory

SEARCHPATH = f"hydra.searchpath=[file://{Path(__file__).parent / 'conf'}]"


@pytest.mark.parametrize("algo", ["cimorl", "momappo"])
def test_a_scenario_from_outside_the_package_trains_and_evaluates(algo, tmp_path):
    cfg = make_cfg(SEARCHPATH, "env=toy", f"algo={algo}")
    assert cfg.env.name == "toy"
    experiment = Experiment(cfg, tmp_path)
    assert isinstance(experiment.algorithm.modules["agents"].networks.encoder, FlatEncoder)
    summary = experiment.run()
    assert summary["frames"] == 40 and np.isfinite(summary["final"]["hypervolume"])
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert len(data["evaluations"][-1]["returns"][0]) == 2  # K = 2 beacons
    assert experiment.names == ["beacon west", "beacon east"]
    # and the trained policy loads onto a larger team of the same scenario
    env = make_env_factory({**cfg.env, "options": {"n_agents": 5}})(1, 0)
    policy = load_policy(tmp_path / "checkpoint.pt", env)
    td = policy.eval_policy()(
        env.reset().set(("agents", "weights"), policy.archive.weights[:1].expand(1, 5, 2))
    )
    assert td["agents", "action"].shape == (1, 5, 2)


def test_a_scenario_brings_its_own_encoder_from_its_own_file():
    """``Scenario.encoder`` names a class in the scenario's file; the builders use it unasked."""
    env = ScenarioEnv(EncodedBeaconScenario(n_agents=2), num_envs=3, seed=0)
    assert encoder_class(env) is BeaconEncoder
    modules = make_modules(env)["agents"]
    encoder = modules.networks.encoder
    assert type(encoder) is BeaconEncoder
    assert encoder.observation_keys == (("beacons", "rel_pos"),)
    td = modules.policy(env.reset())
    assert td["agents", "action"].shape == (3, 2, 2)
    assert td["agents", "embedding"].shape == (3, 2, 2)
