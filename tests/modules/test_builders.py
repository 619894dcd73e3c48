"""Policy, critic and builders: the whole stack in a collector, equivariance, bounded means."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from cimorl.algorithms import ModelConfig
from cimorl.envs import AttackDefendEnv, ResourceAssignmentEnv
from cimorl.modules import (
    AttackDefendEncoder,
    LeanAttackDefendEncoder,
    LeanResourceEncoder,
    ResourceEncoder,
    VectorValueHead,
    WeightConditionedHead,
    make_attack_defend_modules,
    make_flat_modules,
    make_modules,
    make_resource_modules,
)


def test_stack_runs_in_a_collector_and_writes_every_key():
    torch.manual_seed(0)
    base = ResourceAssignmentEnv(num_envs=4, seed=0, max_steps=6)
    m = make_resource_modules(base)
    env = TransformedEnv(base, m.env_transforms())
    collector = Collector(env, m.policy, frames_per_batch=32, total_frames=32)
    batch = next(iter(collector))
    collector.shutdown()
    g = batch["agents"]
    assert g["weights"].shape == (4, 8, 5, 6)
    assert torch.allclose(g["weights"].sum(-1), torch.ones(4, 8, 5), atol=1e-5)
    assert (g["concentration"] > 0).all()
    assert g["action"].shape == (4, 8, 5, 2)
    assert (g["loc"].abs() <= 1).all() and (g["scale"] > 0).all()
    # states reset at episode start (step 6 of 8 is a new episode)
    assert batch["is_init"][:, 0].all() and batch["is_init"][:, 6].all()
    assert (g["x2"][:, 6] == 0).all() and (g["x2"][:, 5] != 0).any()
    values = m.critic(batch)["agents", "state_value"]
    assert values.shape == (4, 8, 5, 6)


def test_deterministic_policy_is_repeatable_and_random_is_not():
    torch.manual_seed(0)
    base = ResourceAssignmentEnv(num_envs=2, seed=0)
    m = make_resource_modules(base)
    env = TransformedEnv(base, m.env_transforms())
    td = env.reset()
    with set_interaction_type(InteractionType.DETERMINISTIC):
        a = m.policy(td.clone())["agents", "action"]
        b = m.policy(td.clone())["agents", "action"]
    assert torch.equal(a, b)
    with set_interaction_type(InteractionType.RANDOM):
        c = m.policy(td.clone())["agents", "action"]
    assert not torch.equal(a, c)


@pytest.mark.parametrize("kind", ["deepsets", "lean"])
def test_whole_stack_is_permutation_equivariant(kind):
    torch.manual_seed(0)
    base = ResourceAssignmentEnv(num_envs=3, seed=1)
    m = make_resource_modules(base, encoder_kind=kind)
    env = TransformedEnv(base, m.env_transforms())
    td = env.reset()
    for _ in range(2):
        td = env.rand_step(td)["next"]
    # states x1/x2 become non-trivial after a few predictor steps
    with set_interaction_type(InteractionType.DETERMINISTIC):
        for _ in range(3):
            td = m.policy(td)
            td["agents", "x1"] = td["next", "agents", "x1"]
            td["agents", "x2"] = td["next", "agents", "x2"]
        ref = m.policy(td.clone())["agents"]
        perm = torch.tensor([2, 4, 0, 1, 3])
        permuted = td.clone()
        # permute agents: per-agent entries along dim 1, adjacency rows and columns
        group = permuted["agents"][:, perm]
        group["adjacency"] = group["adjacency"][:, :, perm]
        # teammate slots of each agent list the others in index order: rebuild from the state
        permuted["agents"] = group
        permuted["state", "pos"] = permuted["state", "pos"][:, perm]
        obs = base.scenario.observe(
            permuted["state"]
            .clone()
            .update({"vel": td["state", "vel"][:, perm], "supply": td["state", "supply"][:, perm]})
        )
        permuted["agents", "observation"] = obs["agents"]
        out = m.policy(permuted)["agents"]
    for key in ("embedding", "concentration", "weights", "loc", "scale"):
        assert torch.allclose(out[key], ref[key][:, perm], atol=1e-5), key


def test_head_validates_shapes():
    head = WeightConditionedHead(num_objectives=3, features=4, action_dim=2)
    with pytest.raises(ValueError, match=r"features must be \[\*B, N, 3, 4\]"):
        head(torch.zeros(2, 5, 3, 5), torch.zeros(2, 5, 3))
    with pytest.raises(ValueError, match=r"weights must be \[\*B, N, 3\]"):
        head(torch.zeros(2, 5, 3, 4), torch.zeros(2, 5, 2))


def test_flat_modules_on_the_wrapped_pettingzoo_face():
    from cimorl.envs import MOPettingZooWrapper, ResourceAssignmentParallelEnv

    base = MOPettingZooWrapper(ResourceAssignmentParallelEnv(), seed=0)
    m = make_flat_modules(
        observation_size=36,
        n_agents=5,
        num_objectives=6,
        action_dim=2,
        action_spec=base.full_action_spec["agents", "action"],
    )
    assert m.num_objectives == 6
    td = m.encoder(base.reset())
    assert td["agents", "features"].shape == (5, 6, 32)


@pytest.mark.parametrize("head_class", [WeightConditionedHead, VectorValueHead])
@pytest.mark.parametrize("conditioning", ["concat", "scale"])
def test_conditioning_selects_what_the_networks_see(head_class, conditioning):
    """With ``scale`` a zero weight on an objective hides its features; with ``concat`` it does not."""
    torch.manual_seed(0)
    args = (3, 4, 2) if head_class is WeightConditionedHead else (3, 4)
    head = head_class(*args, conditioning=conditioning)
    features = torch.randn(5, 2, 3, 4)
    other = features.clone()
    other[..., 2, :] = torch.randn(5, 2, 4)  # change only objective 2's features
    w = torch.tensor([0.5, 0.5, 0.0]).expand(5, 2, 3)
    hidden = all(
        torch.allclose(a, b)
        for a, b in zip(_out(head, features, w), _out(head, other, w), strict=True)
    )
    assert hidden == (conditioning == "scale")
    # uniform weights leave the features as they are: both modes agree on the same MLP
    uniform = torch.full((5, 2, 3), 1 / 3)
    concat = head_class(*args, conditioning="concat")
    concat.load_state_dict(head.state_dict())
    for a, b in zip(_out(head, features, uniform), _out(concat, features, uniform), strict=True):
        torch.testing.assert_close(a, b)


def _out(head, features, weights) -> tuple[torch.Tensor, ...]:
    out = head(features, weights)
    return out if isinstance(out, tuple) else (out,)


def test_heads_reject_an_unknown_conditioning():
    with pytest.raises(ValueError, match="conditioning must be 'concat' or 'scale', got 'film'"):
        WeightConditionedHead(3, features=4, action_dim=2, conditioning="film")
    with pytest.raises(ValueError, match="got 'film'"):
        VectorValueHead(3, features=4, conditioning="film")


def test_relative_head_offsets_the_mean_from_the_agents_position():
    """``reference="relative"``: μ = position + reach tanh(·), so a zero output holds the place."""
    torch.manual_seed(0)
    head = WeightConditionedHead(3, features=4, action_dim=2, reference="relative", reach=0.3)
    features, w = torch.randn(6, 5, 3, 4), torch.full((6, 5, 3), 1 / 3)
    position = torch.rand(6, 5, 2) * 2 - 1
    loc, scale = head(features, w, position)
    offset = loc - position
    assert offset.abs().max() < 0.3 and offset.abs().max() > 0  # inside the reach, not zero
    absolute = WeightConditionedHead(3, features=4, action_dim=2, bound=0.3)
    absolute.load_state_dict(head.state_dict())
    ref_loc, ref_scale = absolute(features, w)
    torch.testing.assert_close(offset, ref_loc)  # the same network, shifted by the position
    torch.testing.assert_close(scale, ref_scale)
    with torch.no_grad():
        head.net[-1].weight.zero_()
        head.net[-1].bias[:2].zero_()
    torch.testing.assert_close(head(features, w, position)[0], position)
    with pytest.raises(
        ValueError, match=r"needs the agents' positions \[\*B, N, d\] = \[6, 5, 2\], got None"
    ):
        head(features, w)
    with pytest.raises(ValueError, match="reference must be 'absolute' or 'relative'"):
        WeightConditionedHead(3, features=4, action_dim=2, reference="delta")
    with pytest.raises(ValueError, match="reach must be > 0"):
        WeightConditionedHead(3, features=4, action_dim=2, reference="relative", reach=0.0)


def test_relative_actor_reads_the_observed_position():
    torch.manual_seed(0)
    env = ResourceAssignmentEnv(num_envs=3, seed=0, max_steps=4)
    m = make_resource_modules(env, head_kwargs={"reference": "relative", "reach": 0.2})
    assert ("agents", "observation", "position") in m.actor.in_keys
    env = TransformedEnv(env, m.env_transforms())
    td = env.rollout(3, m.policy)
    pos = td["agents", "observation", "position"]
    assert ((td["agents", "loc"] - pos).abs() < 0.2).all()


def test_relative_actions_refuse_an_env_without_positions():
    from cimorl.envs import MOPettingZooWrapper, ResourceAssignmentParallelEnv
    from cimorl.modules import make_modules

    env = MOPettingZooWrapper(ResourceAssignmentParallelEnv(), seed=0)  # one flat Box
    with pytest.raises(ValueError, match=r"needs a \('agents', 'observation', 'position'\) leaf"):
        make_modules(env, head_kwargs={"reference": "relative"})


@pytest.mark.parametrize(
    ("env", "group", "deep", "lean"),
    [
        (ResourceAssignmentEnv(num_envs=2, seed=0), "agents", ResourceEncoder, LeanResourceEncoder),
        (
            AttackDefendEnv(num_envs=2, seed=0),
            "team_1",
            AttackDefendEncoder,
            LeanAttackDefendEncoder,
        ),
    ],
)
def test_encoder_kind_picks_the_class_of_actor_and_critic(env, group, deep, lean):
    for kind, cls in (("deepsets", deep), ("lean", lean)):
        m = make_modules(env, encoder_kind=kind)[group]
        assert type(m.networks.encoder) is cls and type(m.networks.critic_encoder) is cls
        assert m.networks.encoder is not m.networks.critic_encoder
        out = m.policy(TransformedEnv(env, m.env_transforms()).reset())
        assert out[group, "action"].shape == env.full_action_spec[group, "action"].shape
    # sizes alone (no env) take the same choice
    teams = make_attack_defend_modules(n_teams=3, n_agents=2, dim=2, encoder_kind="lean")
    assert type(teams["team_2"].networks.encoder) is LeanAttackDefendEncoder
    with pytest.raises(ValueError, match=r"model\.encoder must be one of"):
        make_modules(env, encoder_kind="attention")


def test_model_config_checks_the_encoder_and_defaults_to_deepsets():
    sizes = {"features": 8, "hidden": [8], "normalisation": "minmax"}
    sizes |= {"share_parameters": True, "conditioning": "scale"}
    assert ModelConfig(**sizes).encoder == "deepsets"  # checkpoints from before the choice
    assert ModelConfig(**sizes, encoder="lean").encoder == "lean"
    with pytest.raises(ValueError, match=r"model.encoder must be one of \['deepsets', 'lean'\]"):
        ModelConfig(**sizes, encoder="set_transformer")


@pytest.mark.parametrize("algo", ["cimorl", "momappo", "momix"])
def test_the_config_key_reaches_every_algorithm_family(algo):
    """``model.encoder=lean`` from the composed ``cimorl-train`` config builds lean networks."""
    from _common import make_cfg

    from cimorl.algorithms import build_algorithm

    cfg = make_cfg(f"algo={algo}", "model.encoder=lean")
    env = ResourceAssignmentEnv(num_envs=2, seed=0)
    algorithm = build_algorithm(cfg.algo, env, cfg.model, seed=0)
    m = algorithm.modules["agents"]
    encoders = [m.encoder] if algo == "momix" else [m.networks.encoder, m.networks.critic_encoder]
    assert all(type(e) is LeanResourceEncoder for e in encoders)


def test_a_checkpoint_rebuilds_the_encoder_it_was_trained_with():
    """``load_policy`` (``cimorl-eval``) reads ``model.encoder`` from the checkpoint's config."""
    from _common import make_cfg
    from omegaconf import OmegaConf

    from cimorl.algorithms import build_algorithm
    from cimorl.errors import ConfigError
    from cimorl.training import load_policy

    cfg = make_cfg("model.encoder=lean")
    env = ResourceAssignmentEnv(num_envs=1, seed=0)
    trained = build_algorithm(cfg.algo, env, cfg.model, seed=0)
    state = {"config": OmegaConf.to_container(cfg), "algorithm": trained.state_dict()}
    loaded = load_policy(state, env)
    net, ref = loaded.modules["agents"].networks, trained.modules["agents"].networks
    assert type(net.encoder) is LeanResourceEncoder
    assert torch.equal(net.encoder.deliver.g[0].weight, ref.encoder.deliver.g[0].weight)
    del state["config"]["model"]["encoder"]  # written before the choice existed: deepsets
    with pytest.raises(ConfigError, match="critic_encoder"):
        load_policy(state, env)  # a deepsets model does not take the lean networks
    old = build_algorithm(cfg.algo, env, {**cfg.model, "encoder": "deepsets"}, seed=0)
    state["algorithm"] = old.state_dict()
    assert type(load_policy(state, env).modules["agents"].networks.encoder) is ResourceEncoder
