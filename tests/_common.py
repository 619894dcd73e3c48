"""Helpers shared by the tests: the tiny ``cimorl-train`` config, composed in-process."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_module

from cimorl.apps.config import register_configs

register_configs()
#: the smallest config that runs every part: 2 envs x 10 steps, one batch per iteration
TINY = [
    "env.num_envs=2",
    "env.max_steps=10",
    "algo.frames_per_batch=20",
    "algo.minibatch_size=10",
    "algo.epochs=1",
    "algo.num_eval_weights=16",
    "experiment.total_frames=40",
    "experiment.eval_weights=4",
    # the final evaluation on the intermediate ones' starts: one evaluator, one set of bounds
    "experiment.final_eval_episodes=2",
    "experiment.kmeans_clusters=4",
    "experiment.progress=false",
    "experiment.checkpoint_every=1",
    # matplotlib is most of a tiny run's time: the tests that look at the figures turn them on
    "experiment.plots=false",
    # a fork costs more than a tiny evaluation, and pytest -n 2 fills both cores: the tests of
    # background evaluations turn it on (tests/apps/test_train.py)
    "experiment.eval_background=false",
]
#: attacker-defender at its smallest: 2 teams of 2
SMALL_TEAMS = ["env=attack_defend", "env.options.n_teams=2", "env.options.n_agents=2"]


#: an off-policy algorithm on TINY's budget: a small replay buffer, updates from the first batch
TINY_REPLAY = ["algo.buffer_size=200", "algo.learning_starts=20", "algo.updates_per_batch=2"]


def make_cfg(*overrides: str, config_name: str = "config"):
    """The ``cimorl-train`` config composed through Hydra's compose API, TINY first.

    TINY's ``algo.*`` entries apply to the algorithms that have those fields (MO-MIX has no
    ``epochs``), and TINY_REPLAY's to those with a replay buffer.
    """
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        algo = compose(config_name, overrides=list(overrides)).algo
        tiny = [
            o
            for o in [*TINY, *TINY_REPLAY]
            if not o.startswith("algo.") or o.split("=")[0].removeprefix("algo.") in algo
        ]
        return compose(config_name, overrides=[*tiny, *overrides])


#: tiny cimorl-train runs shared by the test modules that need a trained checkpoint
TINY_RUNS = {
    "default": [],  # the default scenario (5 agents, 6 objectives) at TINY's sizes
    "cimorl": ["algo=cimorl", "env.options.n_agents=3", "env.options.n_consumers=2"],
    "momappo": [
        "algo=momappo",
        "env=attack_defend",
        "env.options.n_teams=2",
        "env.options.n_agents=2",
    ],
    # the guided recipe against two scripted teams (env.options.scripted_teams)
    "vs_scripted": [
        "algo=cimorl_guided",
        "algo.expert.preference=0",
        "env=attack_defend",
        "env.options.n_teams=3",
        "env.options.n_agents=2",
        "env.options.scripted_teams=2",
        "env.options.random_seats=true",  # the learned team changes seats every episode
        "algo.expert.roles=distance",
    ],
    # off-policy, discrete moves, one mixer per team
    "momix": ["algo=momix", "env=attack_defend", "env.options.n_teams=2", "env.options.n_agents=2"],
}


def tiered(values, default) -> list:
    """``values`` as parameters: those in ``default`` in the default tier, the rest marked
    ``integration`` (they run in CI's second tier, ``pytest -m integration``)."""
    return [v if v in default else pytest.param(v, marks=pytest.mark.integration) for v in values]
