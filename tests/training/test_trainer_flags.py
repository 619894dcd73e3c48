"""``experiment.threads`` (one thread for small minibatches, a count) and ``experiment.compile``."""

from __future__ import annotations

import pytest
import torch
from _common import make_cfg

from cimorl.algorithms.ppo import CompiledLoss
from cimorl.errors import ConfigError
from cimorl.training import Experiment
from cimorl.training.threads import AUTO_SINGLE_THREAD_BELOW, pick_threads, set_threads


def test_auto_gives_small_minibatches_one_thread_and_large_ones_torchs_default():
    assert pick_threads("auto", 200) == 1  # the paper preset
    assert pick_threads("auto", AUTO_SINGLE_THREAD_BELOW) is None  # the throughput preset's 2000
    assert pick_threads("auto", None) is None  # no minibatches (MO-MIX)
    assert pick_threads(2, 200) == 2 and pick_threads("3", 200) == 3


@pytest.mark.parametrize("bad", ["0", "-1", "many", 0])
def test_a_bad_thread_setting_is_refused_naming_the_key(bad):
    with pytest.raises(ConfigError, match=r"experiment.threads must be 'auto' or a count"):
        pick_threads(bad, 200)


def test_set_threads_applies_the_count_and_auto_keeps_the_default_for_large_minibatches():
    before = torch.get_num_threads()
    try:
        assert set_threads("2", 200) == 2 == torch.get_num_threads()
        assert set_threads("auto", 5000) == 2  # kept
        assert set_threads("auto", 10) == 1
    finally:
        torch.set_num_threads(before)


def test_the_experiment_applies_the_threads_and_compiles_the_update_when_asked(
    tmp_path, monkeypatch
):
    compiled = []
    monkeypatch.setattr(torch, "compile", lambda module: compiled.append(module) or module)
    before = torch.get_num_threads()
    try:
        experiment = Experiment(
            make_cfg("experiment.compile=true", "experiment.threads=2"), tmp_path / "on"
        )
        assert torch.get_num_threads() == 2
        fns = experiment.algorithm.loss_fns
        assert all(isinstance(f, CompiledLoss) for f in fns.values())
        assert compiled == list(experiment.algorithm.losses.values())
        plain = Experiment(make_cfg(), tmp_path / "off")  # the defaults: eager, auto threads
        assert torch.get_num_threads() == 1  # TINY's minibatches of 10
        assert plain.algorithm.loss_fns == plain.algorithm.losses
        with pytest.raises(ConfigError, match=r"experiment\.threads"):
            Experiment(make_cfg("experiment.threads=0"), tmp_path / "bad")
    finally:
        torch.set_num_threads(before)
