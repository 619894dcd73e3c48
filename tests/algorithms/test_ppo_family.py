"""The PPO family (CIMORL, its ablations, MOMAPPO) as algorithm objects: build, update, state."""

from __future__ import annotations

import pytest
import torch
from _common import SMALL_TEAMS, make_cfg
from torchrl.collectors import Collector
from torchrl.envs import Compose, TransformedEnv

from cimorl._utils import scenario_of
from cimorl.algorithms import (
    CIMORL,
    MOMAPPO,
    CIMORLConfig,
    build_algorithm,
    get_algorithm,
    registered,
    to_config,
)
from cimorl.envs import EpisodeWeights
from cimorl.errors import ConfigError
from cimorl.training import make_env_factory


def build(*overrides: str, seed: int = 0, iterations: int = 3):
    cfg = make_cfg(*overrides)
    torch.manual_seed(seed)
    env = make_env_factory(cfg.env)(cfg.env.num_envs, seed)
    algo = build_algorithm(cfg.algo, env, cfg.model, seed=seed, total_iterations=iterations)
    return cfg, env, algo


def collect(env, algo, frames: int = 20):
    env = TransformedEnv(env, Compose(*[t.clone() for t in algo.transforms]))
    collector = Collector(
        env,
        algo.policy,
        frames_per_batch=frames,
        total_frames=frames,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    return batch


def test_registry_lists_the_algorithms_and_refuses_unknown_names():
    assert {"cimorl", "momappo"} <= set(registered())
    assert get_algorithm("cimorl").cls is CIMORL and get_algorithm("momappo").cls is MOMAPPO
    with pytest.raises(ConfigError, match=r"unknown algo.algorithm='ppo'.*'cimorl'"):
        get_algorithm("ppo")


def test_to_config_names_a_missing_or_unknown_field():
    algo = make_cfg().algo
    assert isinstance(to_config(CIMORLConfig, algo), CIMORLConfig)
    data = dict(algo)
    del data["clip_epsilon"]
    with pytest.raises(ConfigError, match="clip_epsilon"):
        to_config(CIMORLConfig, data)
    with pytest.raises(ConfigError, match="learning_rate"):
        to_config(CIMORLConfig, {**algo, "learning_rate": 0.1})


def test_signal_mix_reaches_the_loss_and_needs_the_weighted_sum():
    _, _, algo = build("algo.signal_mix=0.25")
    (loss,) = algo.losses.values()
    assert loss.signal_mix == 0.25 and loss.policy_signal == "weighted_sum"
    data = dict(make_cfg().algo)
    with pytest.raises(ConfigError, match=r"algo\.signal_mix=0\.5 mixes the weights of"):
        to_config(CIMORLConfig, {**data, "signal_mix": 0.5, "policy_signal": "j_max"})
    with pytest.raises(ConfigError, match=r"algo\.signal_mix"):
        to_config(CIMORLConfig, {**data, "signal_mix": 2.0})


def test_signal_objectives_take_the_scenario_names_or_indices():
    _, env, algo = build("algo.signal_mix=0.3", "algo.signal_objectives=[collision,-1]")
    (loss,) = algo.losses.values()
    names = scenario_of(env).objective_names
    assert loss.signal_objectives == (names.index("collision"), len(names) - 1)
    with pytest.raises(ConfigError, match=r"names 'crash', not an objective of this scenario"):
        build("algo.signal_mix=0.3", "algo.signal_objectives=[crash]")
    data = dict(make_cfg().algo)
    with pytest.raises(ConfigError, match=r"algo\.signal_objectives must be null or a non"):
        to_config(CIMORLConfig, {**data, "signal_objectives": "collision"})
    _, _, algo = build("algo.signal_floor=0.1", "algo.signal_objectives=[connectivity]")
    (loss,) = algo.losses.values()
    assert loss.signal_floor == 0.1 and loss.signal_objectives == (len(names) - 1,)
    with pytest.raises(ConfigError, match=r"algo\.signal_floor=0\.1 floors the weights of"):
        to_config(CIMORLConfig, {**data, "signal_floor": 0.1, "policy_signal": "j_max"})


@pytest.mark.parametrize("algo", ["cimorl", "cimorl_no_sync", "momappo"])
def test_update_learns_from_a_batch_and_advances_the_schedules(algo):
    _, env, a = build(f"algo={algo}")
    nets = a.modules["agents"].networks
    learning = [nets.head, nets.value_head, nets.encoder]  # every part that must move
    if algo == "cimorl":
        learning.append(nets.weights)  # no_sync only uses its concentration scale

    def moving(m):  # without a weight predictor nobody reads the encoder's scores (Ξ)
        return [p for n, p in m.named_parameters() if algo != "momappo" or "score" not in n]

    before = [p.detach().clone() for m in learning for p in moving(m)]
    row = a.update(collect(env, a))
    assert a.iteration == 1
    for key in ("loss_policy", "loss_critic", "loss_entropy", "lr", "archive_size"):
        assert key in row, key
    networks = ("actor", "critic", "weights") if algo.startswith("cimorl") else ("actor", "critic")
    assert sorted(k for k in row if k.startswith("grad_norm")) == sorted(
        f"grad_norm_{n}" for n in networks
    )
    assert 1 <= row["archive_selected"] <= row["archive_size"]
    assert ("loss_weights" in row) == algo.startswith("cimorl")
    assert row["lr"] < a.config.lr  # the linear decay stepped
    assert row["archive_size"] > 0
    after = [p for m in learning for p in moving(m)]
    assert all(not torch.equal(b, p) for b, p in zip(before, after, strict=True))


def test_momappo_acts_from_given_weights_and_builds_no_weight_predictor():
    _, env, a = build("algo=momappo")
    assert all(m.weights is None and m.sampler is None for m in a.modules.values())
    assert any(isinstance(t, EpisodeWeights) for t in a.transforms)
    with pytest.raises(ValueError, match="no weight predictor"):
        _ = a.modules["agents"].policy
    batch = collect(env, a)
    w = batch["agents", "weights"]  # one weight of the fixed set per env and episode
    assert torch.equal(w, w[:, :1, :1].expand_as(w))
    assert any(torch.allclose(w[0, 0, 0], s) for s in a.weight_set)
    # trained on its own weights, a stream of the training seed: never on the evaluation's w*
    assert not (a.weight_set[:, None] == a.archive.weights[None]).all(-1).any()


def test_shared_networks_and_the_archive_are_saved_once_and_restore_exactly():
    _, env, a = build("algo=cimorl", *SMALL_TEAMS)
    assert list(a.modules) == ["team_0", "team_1"]
    assert a.modules["team_0"].networks is a.modules["team_1"].networks
    a.update(collect(env, a))
    state = a.state_dict()
    assert list(state["networks"]) == ["team_0"]  # one set for both teams
    assert not any("archive" in k for g in state["loss_buffers"].values() for k in g)
    _, _, b = build("algo=cimorl", *SMALL_TEAMS, seed=1)
    b.load_state_dict(state)
    assert b.iteration == a.iteration and torch.equal(b.archive.front, a.archive.front)
    for p, q in zip(a.params, b.params, strict=True):
        assert torch.equal(p, q)
    td = env.reset()
    weights = a.archive.weights[:2]
    torch.testing.assert_close(a.critic_values(td, weights), b.critic_values(td, weights))


def test_a_checkpoint_of_another_scenario_is_refused():
    _, _, a = build("algo=cimorl", *SMALL_TEAMS)
    _, _, b = build("algo=cimorl")
    with pytest.raises(ConfigError, match=r"groups \['team_0'\].*\['agents'\]"):
        b.load_state_dict(a.state_dict())


def test_an_algorithm_configured_for_an_expert_refuses_batches_without_one():
    _, env, a = build("algo=cimorl", "algo.use_expert=true")
    with pytest.raises(ValueError, match="expert_loc"):
        a.update(collect(env, a))


def test_budgets_that_do_not_fit_whole_episodes_are_refused():
    cfg = make_cfg("algo.frames_per_batch=30")
    entry = get_algorithm("cimorl")
    config = to_config(entry.config_cls, cfg.algo)
    with pytest.raises(ConfigError, match=r"multiple of env.num_envs x env.max_steps"):
        entry.cls.check_budget(config, num_envs=2, max_steps=10, total_frames=60)
    with pytest.raises(ConfigError, match=r"env\.num_envs must be >= 1"):
        entry.cls.check_budget(config, num_envs=0, max_steps=10, total_frames=60)


def test_each_network_is_clipped_on_its_own(monkeypatch):
    """A huge critic gradient must not shrink the actor's step (one clip over all would)."""
    _, env, a = build("algo=cimorl", "algo.max_grad_norm=0.5", "algo.critic_coeff=1e4")
    raw, clipped = [], []
    clip = torch.nn.utils.clip_grad_norm_

    def recording_clip(params, max_norm):
        params = list(params)
        raw.append(float(clip(params, max_norm)))  # the norm before clipping
        grads = [p.grad.norm() for p in params if p.grad is not None]
        clipped.append(float(torch.linalg.vector_norm(torch.stack(grads))))
        return torch.tensor(raw[-1])

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", recording_clip)
    row = a.update(collect(env, a))
    assert row["grad_norm_critic"] > 100 * 0.5  # the critic's raw gradient is huge
    names = [n for n, ps in a.param_groups.items() if ps] * (len(raw) // 3)
    for name, before, after in zip(names, raw, clipped, strict=True):
        # each network's norm is its own, capped at max_grad_norm: never scaled by another's
        assert after == pytest.approx(min(0.5, before), rel=1e-4), name


def test_each_teams_weights_come_from_its_own_graph_only():
    """Self-play: the shared weight predictor runs per team; another team's observations and
    graph never reach a team's weights (no opinion exchange across teams)."""
    _, env, a = build("algo=cimorl", *SMALL_TEAMS)
    from torchrl.envs.utils import step_mdp

    env = TransformedEnv(env, Compose(*[t.clone() for t in a.transforms]))
    td = env.reset()
    for _ in range(3):  # past the first step (which starts the weight states from their init)
        td = step_mdp(env.step(a.policy(td)))
    nxt = ("next", "team_0", "x2")  # the weight state the ODE step reaches
    base = a.policy(td.clone())
    other = td.clone()
    other["team_1", "observation"] = other["team_1", "observation"].apply(
        lambda x: torch.rand_like(x) if x.dtype.is_floating_point else ~x
    )
    other["team_1", "adjacency"] = ~other["team_1", "adjacency"]
    out = a.policy(other)
    for key in (nxt, ("next", "team_0", "x1"), ("team_0", "loc")):
        assert torch.equal(out[key], base[key]), key
    mine = ("team_1", "features")
    assert not torch.equal(out[mine], base[mine])  # the perturbation does reach team 1


def test_one_set_of_networks_per_team_when_not_shared():
    _, _, a = build("algo=cimorl", *SMALL_TEAMS, "model.share_parameters=false")
    assert a.modules["team_0"].networks is not a.modules["team_1"].networks
    assert list(a.state_dict()["networks"]) == ["team_0", "team_1"]


def _mean_weight(a, batch, k: int = 0) -> float:
    """The Dirichlet mean of objective ``k`` over the batch's states."""
    m = a.modules["agents"]
    with torch.no_grad():
        td = m.weights(m.encoder(batch.clone()))
        return float(m.sampler.get_dist(td).mean[..., k].mean())


def test_the_preference_prior_pulls_the_dirichlet_mean_toward_it():
    pref = "[0.75,0.05,0.05,0.05,0.05,0.05]"
    moved = {}
    for coeff in (0.0, 20.0):  # without the prior (the control), with it
        _, env, a = build(
            "algo=cimorl",
            f"algo.preference={pref}",
            f"algo.preference_coeff={coeff}",
            "algo.lr=0.02",
            "algo.minibatch_size=5",
        )
        batch = collect(env, a)
        before = _mean_weight(a, batch)
        for _ in range(6):
            a.update(batch.clone())
        moved[coeff] = _mean_weight(a, batch) - before
    # measured: +0.014 with the prior, -0.007 without (6 updates of 4 minibatch steps)
    assert moved[20.0] > 0 and moved[20.0] > moved[0.0] + 0.01, moved
    with pytest.raises(ConfigError, match="sum to 1"):
        build("algo=cimorl", "algo.preference=[0.5,0.6,0,0,0,0]")
    with pytest.raises(ConfigError, match="but not 'agents'"):
        build("algo=cimorl", "algo.preference={team_0:[1,0,0,0,0,0]}")


def test_spectral_regularisation_grows_the_stability_margin():
    from cimorl.stability import Region, certify

    region = Region(span_floor=0.5, x1_spread=0.1)  # fixed: only the parameters change
    margins = {}
    for coeff in (0.0, 1.0):  # the control, and the regularised run
        _, env, a = build("algo=cimorl", f"algo.spectral_coeff={coeff}", "algo.lr=0.01")
        start = certify(a.modules["agents"], env, region=region).margin
        batch = collect(env, a)
        for _ in range(4):
            row = a.update(batch.clone())
        margins[coeff] = (start, certify(a.modules["agents"], env, region=region).margin)
        assert ("loss_spectral" in row) == (coeff > 0)
    (start, plain), (_, regularised) = margins[0.0], margins[1.0]
    assert regularised > start and regularised > plain, margins
