"""Checkpoints: atomic writes, clear errors, and trained policies loaded onto other envs."""

from __future__ import annotations

import pytest
import torch
from _common import make_cfg
from omegaconf import OmegaConf

from cimorl.envs import ResourceAssignmentEnv
from cimorl.errors import ConfigError
from cimorl.training import load_checkpoint, load_policy, save_checkpoint, train


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    train(make_cfg("env.options.n_agents=3", "experiment.total_frames=20"), run)
    return run / "checkpoint.pt"


def test_a_policy_loads_onto_another_team_size_without_touching_the_global_rng(checkpoint):
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    env = ResourceAssignmentEnv(num_envs=2, seed=0, n_agents=7)  # trained with 3 agents
    algo = load_policy(checkpoint, env)
    assert torch.equal(torch.rand(3), expected)  # building the networks drew nothing
    assert algo.groups == {"agents": 7}
    state = load_checkpoint(checkpoint)["algorithm"]
    for name, value in algo.modules["agents"].networks.head.state_dict().items():
        assert torch.equal(value, state["networks"]["agents"]["head"][name])
    weights = algo.archive.weights[:2]
    td = env.reset()
    td.set(("agents", "weights"), weights.unsqueeze(-2).expand(2, 7, -1))
    out = algo.eval_policy()(td)
    assert out["agents", "action"].shape == (2, 7, 2)
    assert algo.critic_values(env.reset(), weights).shape == (2, 6)


def test_a_checkpoint_from_before_policy_signal_still_loads(checkpoint):
    """Fields added to a config after checkpoints exist take their paper default."""
    state = load_checkpoint(checkpoint)
    del state["config"]["algo"]["policy_signal"]
    algo = load_policy(state)
    assert algo.config.policy_signal == "j_max"
    assert algo.losses["agents"].policy_signal == "j_max"


def test_a_policy_for_other_objectives_is_refused(checkpoint):
    env = ResourceAssignmentEnv(num_envs=1, seed=0, n_agents=3, n_consumers=2)  # K = 4, not 6
    with pytest.raises(ConfigError, match="do not fit this env"):
        load_policy(checkpoint, env)


def test_a_config_naming_another_algorithm_than_the_networks_is_refused(checkpoint):
    """Neither acts under the config's name with a network dropped, or one left untrained."""
    state = load_checkpoint(checkpoint)  # CIMORL: its networks include the weight predictor
    assert state["config"]["algo"]["algorithm"] == "cimorl"
    state["config"]["algo"] = OmegaConf.to_container(make_cfg("algo=momappo").algo)
    with pytest.raises(
        ConfigError,
        match=r"config says algo.algorithm='momappo' \(algo=momappo\), but its saved state is "
        r"another algorithm's .*: it holds networks.agents.weights, .* which momappo has no place",
    ):
        load_policy(state)
    state = load_checkpoint(checkpoint)
    del state["algorithm"]["networks"]["agents"]["weights"]  # as MOMAPPO's networks would be
    with pytest.raises(ConfigError, match=r"cimorl needs networks.agents.weights, which it lacks"):
        load_policy(state)


def test_corrupt_truncated_and_foreign_files_are_one_clear_error(checkpoint, tmp_path):
    data = checkpoint.read_bytes()
    flipped = bytearray(data)
    for i in range(len(data) // 3, len(data) // 3 + 64):
        flipped[i] ^= 0xFF
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    (tmp_path / "short.pt").write_bytes(data[: len(data) // 2])
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    for name, message in (
        ("flipped.pt", "not a readable cimorl-train checkpoint|not a torch file"),
        ("short.pt", "not a torch file|not a readable"),
        ("foreign.pt", "not a cimorl-train checkpoint"),
        ("missing.pt", "does not exist"),
    ):
        with pytest.raises(ConfigError, match=message):
            load_checkpoint(tmp_path / name)


def test_a_failed_write_keeps_the_previous_checkpoint_and_leaves_no_temporary(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"config": {}, "algorithm": {}, "run": {"x": 1}})
    before = path.read_bytes()

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("disk gone")

    with pytest.raises(RuntimeError, match="disk gone"):
        save_checkpoint(path, {"config": {}, "algorithm": Unpicklable(), "run": {}})
    assert path.read_bytes() == before and not list(tmp_path.glob("*.tmp"))


def test_the_stability_step_skips_a_relative_action_reference():
    """A model=relative policy (the guided recipes) is evaluated: its certificate is skipped."""
    from cimorl.algorithms import build_algorithm
    from cimorl.training import make_env_factory
    from cimorl.training.checkpoint_eval import _stability

    cfg = make_cfg("model=relative", "env.options.n_agents=3", "env.options.n_consumers=2")
    make_env = make_env_factory(cfg.env)
    algo = build_algorithm(cfg.algo, make_env(2, 0), cfg.model, seed=0)
    assert "action reference is 'relative'" in _stability(algo, make_env, cfg)["skipped"]
