"""A scenario written in the test suite trains through the app without any edit of ``cimorl/``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _common import make_cfg

from cimorl.modules import FlatEncoder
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
