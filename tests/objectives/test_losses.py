"""Tests of the losses of cimorl.objectives (value.py, ppo.py, cimorl.py, momappo.py, utils.py):
vector GAE, CIMORLLoss, MOMAPPOLoss (TorchRL conventions, gradient paths, the paper's equations as
implemented, the expert switch, saving without the archive, and a small PPO loop that learns)."""

from __future__ import annotations

import doctest

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import (
    Compose,
    ExplorationType,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value.functional import generalized_advantage_estimate

import cimorl.objectives.cimorl
import cimorl.objectives.momappo
import cimorl.objectives.ppo
import cimorl.objectives.ppo_keys
import cimorl.objectives.ppo_terms
import cimorl.objectives.utils
import cimorl.objectives.value
from cimorl.envs import ResourceAssignmentEnv
from cimorl.envs.attack_defend import AttackDefendEnv
from cimorl.modules import make_attack_defend_modules, make_resource_modules
from cimorl.objectives import (
    CIMORLLoss,
    MOMAPPOLoss,
    ParetoArchive,
    VectorGAE,
    archive_values,
    linear_scalarisation,
    tchebycheff_scalarisation,
    uniform_simplex,
    worst_objective,
)

N_ENVS, T = 2, 6
K = 6  # 4 consumers + collision + connectivity
N = 5


@pytest.fixture(autouse=True)
def one_thread():
    """Run every test on one intra-op thread: deterministic reductions, and tiny ops do not stall
    on thread hand-offs (on a busy 2-core machine they are 10-100x slower with 2 threads)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _modules(seed: int = 0, **kwargs):
    torch.manual_seed(seed)
    env = ResourceAssignmentEnv(num_envs=N_ENVS, seed=seed, max_steps=T)
    m = make_resource_modules(env, features=8, hidden=(16,), **kwargs)
    return TransformedEnv(env, m.env_transforms()), m


def _rollout(env, policy, steps: int = T) -> TensorDictBase:
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        return env.rollout(steps, policy, break_when_any_done=False)


@pytest.fixture
def setup():
    """Modules, a sampled [N_ENVS, T] rollout and a CIMORL loss whose archive has been filled."""
    env, m = _modules()
    td = _rollout(env, m.policy)
    loss = CIMORLLoss.from_modules(m)
    loss.compute_advantage(td)
    return m, td, loss


def _loss_entries(out: TensorDictBase) -> dict[str, torch.Tensor]:
    return {k: v for k, v in out.items() if k.startswith("loss_")}


def _grad_norms(value: torch.Tensor, parts: dict[str, list[nn.Parameter]]) -> dict[str, float]:
    """Total gradient norm of ``value`` per part (0 where no parameter of the part is reached)."""
    flat = [p for ps in parts.values() for p in ps]
    grads = torch.autograd.grad(value, flat, retain_graph=True, allow_unused=True)
    norms, i = {}, 0
    for name, ps in parts.items():
        total = 0.0
        for g in grads[i : i + len(ps)]:
            if g is not None:
                assert torch.isfinite(g).all()
                total += float(g.norm())
        norms[name] = total
        i += len(ps)
    return norms


def _expert(td: TensorDictBase, group: str = "agents") -> TensorDictBase:
    g = torch.Generator().manual_seed(3)
    td = td.clone(False)
    loc = td[group, "loc"]
    td[group, "expert_loc"] = torch.rand(loc.shape, generator=g) * 2 - 1
    td[group, "expert_scale"] = torch.rand(loc.shape, generator=g) * 0.3 + 0.05
    return td


# --------------------------------------------------------------------------- docs
@pytest.mark.parametrize(
    "module",
    [
        cimorl.objectives.value,
        cimorl.objectives.ppo,
        cimorl.objectives.ppo_keys,
        cimorl.objectives.ppo_terms,
        cimorl.objectives.cimorl,
        cimorl.objectives.momappo,
        cimorl.objectives.utils,
    ],
)
def test_doctests(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


# --------------------------------------------------------------------------- vector GAE
def _gae_data(done_shape: tuple[int, ...]) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    b, t, n, k = 3, 7, 2, 4
    done = torch.zeros(*done_shape, dtype=torch.bool)
    done[1, 3] = True  # an episode ends in env 1 at step 3
    return TensorDict(
        {
            "agents": TensorDict({"state_value": torch.randn(b, t, n, k, generator=g)}, [b, t, n]),
            "next": TensorDict(
                {
                    "agents": TensorDict(
                        {
                            "reward": torch.randn(b, t, n, k, generator=g),
                            "state_value": torch.randn(b, t, n, k, generator=g),
                        },
                        [b, t, n],
                    ),
                    "done": done,
                    "terminated": done.clone(),
                },
                [b, t],
            ),
        },
        [b, t],
    )


@pytest.mark.parametrize("done_shape", [(3, 7, 1), (3, 7, 2, 1)])
def test_vector_gae_equals_scalar_gae_per_objective(done_shape):
    td = _gae_data(done_shape)
    est = VectorGAE(gamma=0.9, lmbda=0.8, value_network=None)
    est.set_keys(value=("agents", "state_value"), reward=("agents", "reward"))
    est(td)
    adv, target = td["advantage"], td["value_target"]
    assert adv.shape == (3, 7, 2, 4)
    done = td["next", "done"]
    if done.ndim == 3:
        done = done.unsqueeze(-2)
    for j in range(2):
        for i in range(4):
            a, v_t = generalized_advantage_estimate(
                0.9,
                0.8,
                td["agents", "state_value"][:, :, j, i : i + 1],
                td["next", "agents", "state_value"][:, :, j, i : i + 1],
                td["next", "agents", "reward"][:, :, j, i : i + 1],
                done[:, :, min(j, done.shape[2] - 1)],
                done[:, :, min(j, done.shape[2] - 1)],
                time_dim=1,
            )
            torch.testing.assert_close(adv[:, :, j, i : i + 1], a)
            torch.testing.assert_close(target[:, :, j, i : i + 1], v_t)
    # the episode boundary cuts the recursion: step 3 of env 1 sees only its own TD error
    delta = td["next", "agents", "reward"][1, 3] - td["agents", "state_value"][1, 3]
    torch.testing.assert_close(adv[1, 3], delta)


def test_vector_gae_bad_done_shape_raises():
    td = _gae_data((3, 7, 1))
    td["next", "done"] = torch.zeros(3, 7, 1, 1, 3, dtype=torch.bool)
    est = VectorGAE(gamma=0.9, lmbda=0.8, value_network=None)
    est.set_keys(value=("agents", "state_value"), reward=("agents", "reward"))
    with pytest.raises(ValueError, match="done"):
        est(td)


def test_make_value_estimator_path(setup):
    _m, td, loss = setup
    td = td.exclude(("agents", "advantage"), ("agents", "value_target"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.0, lmbda=0.95)
    assert isinstance(loss.value_estimator, VectorGAE)
    loss.compute_advantage(td)
    # gamma = 0: A = r - V(z_t, w_t) for every agent and objective
    torch.testing.assert_close(
        td["agents", "advantage"], td["next", "agents", "reward"] - td["agents", "state_value"]
    )
    with pytest.raises(ValueError, match="GAE"):
        loss.make_value_estimator(ValueEstimators.TD0)


# --------------------------------------------------------------------------- TorchRL conventions
def test_compute_advantage_writes_the_documented_keys(setup):
    _m, td, loss = setup
    for key in ("advantage", "value_target", "state_value"):
        assert td["agents", key].shape == (N_ENVS, T, N, K)
    assert td["agents", "regret"].shape == (N_ENVS, T, N)
    assert (td["agents", "regret"] >= 0).all()
    assert torch.equal(td["next", "agents", "weights"], td["agents", "weights"])
    assert len(loss.archive) > 0 and torch.isfinite(loss.archive.utopia).all()


def test_losses_are_scalars_and_diagnostics_detached(setup):
    _m, td, loss = setup
    out = loss(_expert(td))
    assert set(_loss_entries(out)) == {
        "loss_policy",
        "loss_expert",
        "loss_entropy",
        "loss_weights",
        "loss_critic",
    }
    assert set(out.keys()) == set(loss.out_keys)
    assert ("next", "agents", "reward") in loss.in_keys and ("next", "done") in loss.in_keys
    assert ("agents", "weights_log_prob") in loss.in_keys
    for key, value in out.items():
        if key.startswith("loss_"):
            assert value.shape == () and torch.isfinite(value) and value.requires_grad, key
        else:
            assert not value.requires_grad, key
    assert out["j_max_hist"].shape == (K,)
    torch.testing.assert_close(out["j_max_hist"].sum(), torch.tensor(1.0))


def test_unknown_key_raises(setup):
    _, _, loss = setup
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(not_a_key="x")
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        MOMAPPOLoss(loss.actor_network, loss.critic_network).set_keys(weights_log_prob="w")


def test_renamed_keys_run_and_give_the_same_loss(setup):
    m, td, loss = setup
    torch.manual_seed(0)
    ref = loss(td)

    renamed = td.clone(False)
    moves = {
        "advantage": (("agents", "advantage"), ("agents", "vec_adv")),
        "value_target": (("agents", "value_target"), ("agents", "vt")),
        "regret": (("agents", "regret"), ("agents", "my_regret")),
        "done": ("done", "finished"),
        "terminated": ("terminated", "ended"),
    }
    for old, new in moves.values():
        renamed.rename_key_(old, new)
    for old, new in (("done", "finished"), ("terminated", "ended")):
        renamed.rename_key_(("next", old), ("next", new))
    loss2 = CIMORLLoss.from_modules(m, archive=loss.archive)
    loss2.set_keys(**{name: new for name, (_, new) in moves.items()})
    assert loss2.value_estimator.tensor_keys.done == "finished"
    torch.manual_seed(0)
    out = loss2(renamed)
    for key, value in _loss_entries(ref).items():
        torch.testing.assert_close(out[key], value)
    # and the advantage path follows the renamed reward / done keys
    fresh = renamed.exclude(("agents", "vec_adv"), ("agents", "vt"), ("agents", "my_regret"))
    loss2.compute_advantage(fresh, update_archive=False)
    torch.testing.assert_close(fresh["agents", "vec_adv"], td["agents", "advantage"])
    # None restores the group's default
    loss2.set_keys(advantage=None)
    assert loss2.tensor_keys.advantage == ("agents", "advantage")


def test_missing_key_is_named(setup):
    _, td, loss = setup
    with pytest.raises(ValueError, match="weights_log_prob"):
        loss(td.exclude(("agents", "weights_log_prob")))
    with pytest.raises(ValueError, match="expert_scale"):
        bad = _expert(td).exclude(("agents", "expert_scale"))
        loss(bad)


def test_bad_shape_is_named(setup):
    _, td, loss = setup
    bad = td.clone(False)
    bad["agents", "state_value"] = bad["agents", "state_value"][..., :3].contiguous()
    with pytest.raises(ValueError, match="state_value"):
        loss(bad)


def test_empty_archive_raises():
    env, m = _modules()
    td = _rollout(env, m.policy)
    loss = CIMORLLoss.from_modules(m)
    loss.compute_advantage(td, update_archive=False)
    assert ("agents", "regret") not in td.keys(True)
    with pytest.raises(ValueError, match="ParetoArchive is empty"):
        loss(td)


def test_forward_computes_the_advantage_without_touching_the_input():
    env, m = _modules()
    td = _rollout(env, m.policy)
    loss = CIMORLLoss.from_modules(m)
    keys = set(td.keys(True, True))
    out = loss(td)
    assert set(td.keys(True, True)) == keys
    assert len(loss.archive) > 0  # forward inserted the batch's values itself
    assert torch.isfinite(out["loss_weights"])


# --------------------------------------------------------------------------- gradient paths
@pytest.mark.parametrize(
    ("entry", "reached", "untouched"),
    [
        ("loss_weights", ("weights", "encoder"), ("actor", "critic")),
        ("loss_policy", ("actor", "encoder"), ("weights", "critic")),
        ("loss_expert", ("actor", "encoder"), ("weights", "critic")),
        ("loss_entropy", ("actor",), ("weights", "critic")),
        ("loss_critic", ("critic",), ("weights", "actor", "encoder")),
    ],
)
def test_gradients_reach_exactly_the_intended_parameters(setup, entry, reached, untouched):
    m, td, loss = setup
    loss.set_alpha(0.5)  # both terms of the blend active
    out = loss(_expert(td))
    norms = _grad_norms(out[entry], m.parameters())
    for part in reached:
        assert norms[part] > 0, (entry, part, norms)
    for part in untouched:
        assert norms[part] == 0, (entry, part, norms)


def test_weights_loss_reaches_the_dynamics_parameters(setup):
    m, td, loss = setup
    out = loss(td)
    params = dict(m.weights.named_parameters())
    grads = torch.autograd.grad(out["loss_weights"], list(params.values()), allow_unused=True)
    reached = {n for n, g in zip(params, grads, strict=True) if g is not None and g.abs().sum() > 0}
    # the concentration scale and the dynamics gains are on the path from Xi to p_w
    assert "concentration_scale_raw" in reached and "input_gain_raw" in reached, reached


# --------------------------------------------------------------------------- equations
def test_fresh_data_has_unit_ratios(setup):
    """Log-probs are recomputed on the stored weights and actions, not resampled."""
    _, td, loss = setup
    out = loss(td)
    for key in ("clip_fraction", "kl_approx", "weights_clip_fraction", "weights_kl_approx"):
        assert abs(float(out[key])) < 1e-5, key


def test_policy_loss_is_minus_the_team_advantage_at_unit_ratio(setup):
    m, td, _ = setup
    loss = CIMORLLoss.from_modules(m, normalize_advantage=False)
    loss.compute_advantage(td)
    out = loss(td)
    team = loss.team_advantage(td)  # [N_ENVS, T]
    torch.testing.assert_close(out["loss_policy"], -team.mean(), rtol=1e-4, atol=1e-5)


def test_cimorl_team_advantage_is_that_of_the_worst_weighted_objective(setup):
    _, td, loss = setup
    w, v, a = td["agents", "weights"], td["agents", "state_value"], td["agents", "advantage"]
    archive = loss.archive
    j_max = worst_objective(w, v, archive.utopia, nadir=archive.nadir)  # [N_ENVS, T]
    # each objective's advantage in the deviation's units: divided by its utopia-nadir range
    scale = archive.utopia - archive.nadir + archive.eps
    expected = torch.stack(
        [
            a[b, t, :, j_max[b, t]].sum() / scale[j_max[b, t]]
            for b in range(N_ENVS)
            for t in range(T)
        ]
    ).reshape(N_ENVS, T)
    torch.testing.assert_close(loss.team_advantage(td), expected)
    # and it is neither the linear nor a fixed-objective scalarisation in general
    assert not torch.allclose(loss.team_advantage(td), linear_scalarisation(w, a, agents=True))


def test_weighted_sum_signal_uses_every_objective_in_deviation_units(setup):
    """policy_signal="weighted_sum": sum_j sum_i w_ji A_ji / s_i (the ablation of j_max)."""
    m, td, paper = setup
    loss = CIMORLLoss.from_modules(m, archive=paper.archive, policy_signal="weighted_sum")
    w, a = td["agents", "weights"], td["agents", "advantage"]
    archive = paper.archive
    scale = archive.utopia - archive.nadir + archive.eps
    expected = (w * a / scale).sum((-1, -2))
    torch.testing.assert_close(loss.team_advantage(td), expected)
    assert not torch.allclose(expected, paper.team_advantage(td))
    assert "j_max_hist" in loss(td).keys()
    with pytest.raises(
        ValueError,
        match=r"policy_signal must be one of \['j_max', 'weighted_sum', 'utility'\], got 'mean'",
    ):
        CIMORLLoss.from_modules(m, policy_signal="mean")


def test_signal_mix_weighs_the_sum_toward_uniform_weights(setup):
    """signal_mix=l: sum_j sum_i ((1 - l) w_ji + l / K) A_ji / s_i; l = 1 ignores the weights."""
    m, td, paper = setup
    a, archive = td["agents", "advantage"], paper.archive
    scale = archive.utopia - archive.nadir + archive.eps

    def signal(mix: float) -> torch.Tensor:
        loss = CIMORLLoss.from_modules(
            m, archive=archive, policy_signal="weighted_sum", signal_mix=mix
        )
        return loss.team_advantage(td)

    w = td["agents", "weights"]
    unweighted = (a / scale).sum((-1, -2)) / K
    torch.testing.assert_close(signal(1.0), unweighted)
    torch.testing.assert_close(signal(0.3), 0.7 * (w * a / scale).sum((-1, -2)) + 0.3 * unweighted)
    # what the policy sees does not change: only its signal (the weights stay in the batch)
    torch.testing.assert_close(td["agents", "weights"], w)
    for mix, signal_name, message in (
        (1.5, "weighted_sum", r"signal_mix must lie in \[0, 1\], got 1\.5"),
        (0.2, "j_max", r"signal_mix=0\.2 mixes the weights of policy_signal='weighted_sum' only"),
    ):
        with pytest.raises(ValueError, match=message):
            CIMORLLoss.from_modules(m, policy_signal=signal_name, signal_mix=mix)


def test_signal_objectives_mix_only_the_named_objectives(setup):
    """signal_objectives=(-2, -1): those two get (1 - l) w + l / K, the others keep w."""
    m, td, paper = setup
    a, archive, w = td["agents", "advantage"], paper.archive, td["agents", "weights"]
    scale = archive.utopia - archive.nadir + archive.eps
    mix = 0.4
    loss = CIMORLLoss.from_modules(
        m,
        archive=archive,
        policy_signal="weighted_sum",
        signal_mix=mix,
        signal_objectives=(-2, -1),
    )
    assert loss.signal_objectives == (K - 2, K - 1)
    signal_w = w.clone()
    signal_w[..., -2:] = (1 - mix) * w[..., -2:] + mix / K
    torch.testing.assert_close(loss.team_advantage(td), (signal_w * a / scale).sum((-1, -2)))
    # every objective named is the plain signal_mix
    every = CIMORLLoss.from_modules(
        m,
        archive=archive,
        policy_signal="weighted_sum",
        signal_mix=mix,
        signal_objectives=list(range(K)),
    )
    plain = CIMORLLoss.from_modules(
        m, archive=archive, policy_signal="weighted_sum", signal_mix=mix
    )
    torch.testing.assert_close(every.team_advantage(td), plain.team_advantage(td))
    assert not torch.allclose(loss.team_advantage(td), plain.team_advantage(td))
    # checkpoints written without the options load: the loss's buffers are the same
    assert dict(loss.named_buffers()).keys() == dict(plain.named_buffers()).keys()
    assert loss.state_dict().keys() == plain.state_dict().keys()
    # signal_floor: max(w, f) on the chosen objectives only
    floored = CIMORLLoss.from_modules(
        m, archive=archive, policy_signal="weighted_sum", signal_floor=0.3, signal_objectives=[-1]
    )
    signal_w = w.clone()
    signal_w[..., -1] = w[..., -1].clamp_min(0.3)
    assert (w[..., -1] < 0.3).any() and (w[..., -1] > 0.3).any()  # both sides of the floor
    torch.testing.assert_close(floored.team_advantage(td), (signal_w * a / scale).sum((-1, -2)))
    for kwargs, message in (
        (dict(signal_floor=1.5), r"signal_floor must lie in \[0, 1\], got 1\.5"),
        (
            dict(signal_floor=0.1, policy_signal="j_max"),
            r"signal_floor=0\.1 floors the weights of policy_signal='weighted_sum' only",
        ),
    ):
        with pytest.raises(ValueError, match=message):
            CIMORLLoss.from_modules(m, **{"policy_signal": "weighted_sum", **kwargs})
    for objectives, message in (
        ((K,), rf"indices in \[-{K}, {K}\) \(K={K} objectives\), got \[{K}\]"),
        ((0, -K), r"at most once and at least one, got \[0, -" + str(K) + r"\]"),
        ((), r"at most once and at least one, got \[\]"),
        ("collision", r"a list of objective indices, got 'collision'"),
    ):
        with pytest.raises(ValueError, match=message):
            CIMORLLoss.from_modules(
                m, policy_signal="weighted_sum", signal_mix=mix, signal_objectives=objectives
            )


def test_utility_signal_is_the_gradient_direction_of_the_evaluated_utility(setup):
    """policy_signal="utility": sum_j w_jb A_jb / s_b + rho sum_ji A_ji / s_i, b the binding objective."""
    m, td, paper = setup
    rho = 0.05
    loss = CIMORLLoss.from_modules(m, archive=paper.archive, policy_signal="utility", rho=rho)
    w, v, a = td["agents", "weights"], td["agents", "state_value"], td["agents", "advantage"]
    archive = paper.archive
    scale = archive.utopia - archive.nadir + archive.eps
    gain = (v - archive.nadir) / scale  # [B, T, N, K]
    expected = torch.empty(N_ENVS, T)
    binding = torch.empty(N_ENVS, T, dtype=torch.long)
    for b in range(N_ENVS):
        for t in range(T):
            utility = (w[b, t] * gain[b, t]).sum(0)  # [K]: the team's weighted gain per objective
            i = int(utility.argmin())
            binding[b, t] = i
            expected[b, t] = (w[b, t, :, i] * a[b, t, :, i]).sum() / scale[i] + rho * (
                a[b, t] / scale
            ).sum()
    torch.testing.assert_close(loss.team_advantage(td), expected)
    out = loss(td)
    share = torch.bincount(binding.reshape(-1), minlength=K).float() / binding.numel()
    torch.testing.assert_close(out["binding_hist"], share)
    with pytest.raises(ValueError, match=r"rho must be >= 0, got -0\.1"):
        CIMORLLoss.from_modules(m, policy_signal="utility", rho=-0.1)


def test_utility_signal_reads_a_weight_the_other_way_from_j_max(setup):
    """At equal values the utility binds on the smallest weight, j_max on the largest."""
    m, td, paper = setup
    archive = paper.archive
    td = td.clone(False)
    middle = (archive.utopia + archive.nadir) / 2  # every objective halfway: equal gains
    td["agents", "state_value"] = middle.expand_as(td["agents", "state_value"]).clone()
    w = torch.tensor([0.4, 0.1, 0.2, 0.1, 0.15, 0.05]).expand_as(td["agents", "weights"])
    td["agents", "weights"] = w.clone()
    a = torch.zeros_like(td["agents", "advantage"])
    a[..., 5] = 1.0  # only the smallest-weight objective (index 5) gains
    td["agents", "advantage"] = a
    scale = archive.utopia - archive.nadir + archive.eps
    utility = CIMORLLoss.from_modules(m, archive=archive, policy_signal="utility", rho=0.0)
    # the binding objective is the last one: its whole weighted advantage is the signal
    expected = torch.full((N_ENVS, T), N * 0.05 / float(scale[5]))
    torch.testing.assert_close(utility.team_advantage(td), expected)
    # j_max reads the same weights as importance: it picks objective 0, whose advantage is 0
    assert torch.equal(paper.team_advantage(td), torch.zeros(N_ENVS, T))


def test_momappo_team_advantage_is_the_linear_scalarisation(setup):
    m, td, _ = setup
    fixed = uniform_simplex(N_ENVS, K, torch.Generator().manual_seed(1))
    td = td.clone(False)
    td["agents", "weights"] = fixed[:, None, None].expand(N_ENVS, T, N, K).clone()
    loss = MOMAPPOLoss.from_modules(m, normalize_advantage=False)
    loss.compute_advantage(td)
    expected = linear_scalarisation(td["agents", "weights"], td["agents", "advantage"], agents=True)
    torch.testing.assert_close(loss.team_advantage(td), expected)
    assert "loss_weights" not in loss(td).keys()


def test_alpha_blend_follows_eq_expert_loss(setup):
    _, td, loss = setup
    data = _expert(td)
    loss.set_alpha(1.0)
    full = loss(data)
    assert float(full["loss_expert"].detach()) == 0.0 and float(full["alpha"]) == 1.0
    loss.alpha = 0.25  # schedulable buffer: in-place assignment
    assert isinstance(loss.alpha, torch.Tensor) and float(loss.alpha) == 0.25
    quarter = loss(data)
    torch.testing.assert_close(quarter["loss_policy"], 0.25 * full["loss_policy"])
    loss.set_alpha(0.0)
    zero = loss(data)
    assert float(zero["loss_policy"].detach()) == 0.0
    torch.testing.assert_close(quarter["loss_expert"], 0.75 * zero["loss_expert"])
    # without an expert the PPO term is not scaled by alpha
    assert "loss_expert" not in loss(td).keys()
    torch.testing.assert_close(loss(td)["loss_policy"], full["loss_policy"])


def test_expert_loss_value(setup):
    m, td, _ = setup
    loss = CIMORLLoss.from_modules(m, alpha=0.0)
    loss.compute_advantage(td)
    data = _expert(td)
    out = loss(data)
    enc = m.encoder(data.clone(False))
    dist = m.actor.get_dist(enc)
    mu, sigma = dist.base_dist.loc, dist.base_dist.scale
    expected = ((data["agents", "expert_loc"] - mu) ** 2).sum(-1) + (
        (data["agents", "expert_scale"] - sigma) ** 2
    ).sum(-1)
    torch.testing.assert_close(out["loss_expert"], expected.mean())


def test_alpha_schedule_and_bounds(setup):
    _, _, loss = setup
    assert loss.anneal_alpha(0, 100) == 1.0
    assert loss.anneal_alpha(25, 100) == 0.75 and float(loss.alpha) == 0.75
    assert loss.anneal_alpha(150, 100) == 0.0
    with pytest.raises(ValueError, match="alpha"):
        loss.set_alpha(1.5)
    with pytest.raises(ValueError, match="total_steps"):
        loss.anneal_alpha(1, 0)


def test_critic_loss_is_the_squared_td_error_over_all_objectives(setup):
    m, td, loss = setup
    out = loss(td)
    pred = m.critic(td.clone(False))["agents", "state_value"]
    expected = ((pred - td["agents", "value_target"]) ** 2).sum(-1).mean()
    torch.testing.assert_close(out["loss_critic"], expected)


def test_regret_enters_the_weight_loss_with_a_minus_sign(setup):
    """At unit ratio the weight loss is -mean(A_team - c r), linear in the regret coefficient."""
    m, td, _ = setup
    loss = CIMORLLoss.from_modules(m, normalize_advantage=False, regret_coeff=0.0)
    loss.compute_advantage(td)
    base = loss(td)["loss_weights"]
    torch.testing.assert_close(base, -loss.team_advantage(td).mean(), rtol=1e-4, atol=1e-5)
    loss.regret_coeff = 2.0
    with_regret = loss(td)["loss_weights"]
    torch.testing.assert_close(
        with_regret - base, 2.0 * td["agents", "regret"].mean(), rtol=1e-4, atol=1e-5
    )


def test_masked_agents_do_not_count(setup):
    _, td, loss = setup
    td = td.clone(False)
    mask = torch.ones(N_ENVS, T, N, dtype=torch.bool)
    mask[..., 0] = False
    td["agents", "mask"] = mask
    ref = loss(td)
    perturbed = td.clone(False)
    perturbed["agents", "action_log_prob"] = td["agents", "action_log_prob"].clone()
    perturbed["agents", "action_log_prob"][..., 0] += 3.0
    perturbed["agents", "advantage"] = td["agents", "advantage"].clone()
    perturbed["agents", "advantage"][..., 0, :] += 100.0
    perturbed["agents", "value_target"] = td["agents", "value_target"].clone()
    perturbed["agents", "value_target"][..., 0, :] += 100.0
    out = loss(perturbed)
    for key, value in _loss_entries(ref).items():
        torch.testing.assert_close(out[key], value)


# --------------------------------------------------------------------------- the expert switch
def test_use_expert_none_uses_the_expert_when_the_batch_has_one(setup):
    _, td, loss = setup
    assert loss.use_expert is None
    loss.set_alpha(0.5)
    assert "loss_expert" not in loss(td).keys()
    assert "loss_expert" in loss(_expert(td)).keys()
    assert ("agents", "expert_loc") not in loss.in_keys


def test_use_expert_true_requires_the_expert_keys(setup):
    m, td, loss = setup
    loss.set_alpha(0.5)
    strict = CIMORLLoss.from_modules(m, archive=loss.archive, use_expert=True, alpha=0.5)
    assert ("agents", "expert_loc") in strict.in_keys and (
        "agents",
        "expert_scale",
    ) in strict.in_keys
    with pytest.raises(ValueError, match=r"use_expert=True.*'expert_loc'.*'expert_scale'"):
        strict(td)
    with pytest.raises(
        ValueError,
        match=r"use_expert=True but the batch has no \('agents', 'expert_scale'\) \(expert_scale\);",
    ):
        strict(_expert(td).exclude(("agents", "expert_scale")))
    data = _expert(td)
    torch.manual_seed(0)
    ref = loss(data)
    torch.manual_seed(0)
    out = strict(data)
    assert set(_loss_entries(out)) == set(_loss_entries(ref))
    for key, value in _loss_entries(ref).items():
        torch.testing.assert_close(out[key], value)
    momappo = MOMAPPOLoss.from_modules(m, use_expert=True)
    with pytest.raises(ValueError, match="use_expert=True"):
        momappo(td)


def test_use_expert_false_is_plain_ppo_even_with_expert_keys(setup):
    m, td, loss = setup
    loss.set_alpha(0.5)
    plain = CIMORLLoss.from_modules(m, archive=loss.archive, use_expert=False, alpha=0.5)
    torch.manual_seed(0)
    ref = loss(td)  # no expert in the batch: unscaled PPO term
    torch.manual_seed(0)
    out = plain(_expert(td))
    assert "loss_expert" not in out.keys()
    assert set(_loss_entries(out)) == set(_loss_entries(ref))
    for key, value in _loss_entries(ref).items():
        torch.testing.assert_close(out[key], value)
    with pytest.raises(ValueError, match="use_expert must be None, True or False"):
        CIMORLLoss.from_modules(m, use_expert="yes")


# --------------------------------------------------------------------------- keys the app reads
@pytest.mark.parametrize("group", ["team_1", ("teams", "red")])
def test_tensor_keys_are_the_group_keys_after_construction(setup, group):
    m, _, _ = setup
    prefix = group if isinstance(group, tuple) else (group,)
    losses = [
        CIMORLLoss(m.actor, m.critic, m.weights, m.sampler, num_objectives=K, group=group),
        MOMAPPOLoss(m.actor, m.critic, group=group),
    ]
    for loss in losses:
        tk = loss.tensor_keys
        assert tk.value == (*prefix, "state_value")
        assert tk.value_target == (*prefix, "value_target")
        assert tk.advantage == (*prefix, "advantage")
        assert tk.weights == (*prefix, "weights")
        assert tk.reward == (*prefix, "reward")
        assert tk.agent_mask == (*prefix, "mask")
        assert (tk.done, tk.terminated) == ("done", "terminated")
        for name, key in vars(tk).items():
            if name not in ("done", "terminated"):
                assert key[: len(prefix)] == prefix, (name, key)


def test_the_value_estimator_reads_the_loss_keys(setup):
    _, _, loss = setup
    tk, est = loss.tensor_keys, loss.value_estimator.tensor_keys
    assert est.value == tk.value == ("agents", "state_value")
    assert est.reward == tk.reward and est.advantage == tk.advantage
    assert est.value_target == tk.value_target and est.done == tk.done


# --------------------------------------------------------------------------- the shared archive
def test_update_archive_inserts_archive_points_vectors_through_archive_values(setup):
    m, td, _ = setup
    loss = CIMORLLoss.from_modules(m, archive_points=3)
    kept = loss.update_archive(td)
    assert kept.shape == (3,)
    archive = ParetoArchive(K)
    again = archive_values(td, archive, ("agents", "state_value"), 3, agent_mask=("agents", "mask"))
    assert torch.equal(kept, again)
    assert torch.equal(loss.archive.front, archive.front)
    assert torch.equal(loss.archive.utopia, archive.utopia)
    # archive_source="value_target" inserts the targets, and the agent mask is respected
    masked = td.clone(False)
    mask = torch.ones(N_ENVS, T, N, dtype=torch.bool)
    mask[..., 0] = False
    masked["agents", "mask"] = mask
    masked["agents", "value_target"] = td["agents", "value_target"].clone()
    masked["agents", "value_target"][..., 0, :] = 1e6  # would dominate everything
    loss = CIMORLLoss.from_modules(m, archive_source="value_target")
    loss.update_archive(masked)
    assert len(loss.archive) > 0 and (loss.archive.utopia < 1e6).all()


def test_state_dict_leaves_the_archive_to_its_owner(setup):
    _, _, loss = setup
    state = loss.state_dict()
    assert len(loss.archive) > 0
    assert not any(k.startswith("archive.") for k in state), list(state)
    assert any(k.startswith("actor_network.") for k in state)
    nested = nn.ModuleDict({"cimorl": loss}).state_dict()
    assert not any(".archive." in k for k in nested) and any(
        k.startswith("cimorl.") for k in nested
    )
    # loading restores the networks and leaves the (other) archive as it is, also from an old
    # state dict that still holds the archive
    _, m2 = _modules(seed=1)
    other = CIMORLLoss.from_modules(m2)
    assert len(other.archive) == 0
    legacy = {**state, **{f"archive.{k}": v for k, v in loss.archive.state_dict().items()}}
    for source in (state, legacy):
        other.load_state_dict(source)
        assert len(other.archive) == 0
        for key, value in other.state_dict().items():
            torch.testing.assert_close(value, state[key], rtol=0, atol=0)
    # the archive is still a submodule: .to() moves (here: casts) it with the loss
    loss.to(torch.float64)
    assert loss.archive.values.dtype == torch.float64 and loss.archive.utopia.dtype == torch.float64
    loss.to(torch.float32)


# --------------------------------------------------------------------------- several groups
def test_one_loss_per_group_on_the_attack_defend_teams():
    torch.manual_seed(0)
    env = AttackDefendEnv(num_envs=2, seed=0, n_teams=2, n_agents=3, max_steps=5)
    mods = make_attack_defend_modules(env, features=8, hidden=(16,))
    env = TransformedEnv(env, Compose(*[t for m in mods.values() for t in m.env_transforms()]))
    policy = TensorDictSequential(*[m.policy for m in mods.values()])
    td = _rollout(env, policy, steps=5)
    total = 0.0
    for group, m in mods.items():
        loss = CIMORLLoss.from_modules(m)
        assert loss.tensor_keys.weights == (group, "weights")
        assert loss.tensor_keys.done == "done"
        assert loss.tensor_keys.agent_mask == (group, "mask")
        loss.compute_advantage(td)
        assert td[group, "advantage"].shape == (2, 5, 3, 2)
        out = loss(td)
        for value in _loss_entries(out).values():
            assert value.shape == () and torch.isfinite(value)
        total = total + sum(_loss_entries(out).values())
    shared = mods["team_0"].parameters()
    norms = _grad_norms(total, shared)
    assert all(v > 0 for v in norms.values()), norms


# --------------------------------------------------------------------------- MOMAPPO
class _FixedWeights(nn.Module):
    """Writes one weight of a fixed set per env (constant over agents) — the MOMAPPO input."""

    def __init__(self, weight_set: torch.Tensor, n_agents: int) -> None:
        super().__init__()
        self.register_buffer("weight_set", weight_set)
        self.n_agents = n_agents

    def forward(self, position: torch.Tensor) -> torch.Tensor:  # [*B, N, d]
        w = self.weight_set[: position.shape[0]]  # one per env
        return w.reshape(w.shape[0], *([1] * (position.ndim - 2)), w.shape[-1]).expand(
            *position.shape[:-1], w.shape[-1]
        )


def _momappo_setup():
    env, m = _modules()
    fixed = uniform_simplex(N_ENVS, K, torch.Generator().manual_seed(2))
    writer = TensorDictModule(
        _FixedWeights(fixed, N),
        in_keys=[("agents", "observation", "position")],
        out_keys=[("agents", "weights")],
    )
    policy = TensorDictSequential(m.encoder, writer, m.actor)
    td = _rollout(env, policy)
    loss = MOMAPPOLoss.from_modules(m)
    loss.compute_advantage(td)
    return m, td, loss


def test_momappo_conventions_and_gradients():
    m, td, loss = _momappo_setup()
    loss.set_alpha(0.5)
    plain = loss(td)
    out = loss(_expert(td))
    assert float(out["loss_expert"].detach()) > 0
    assert set(_loss_entries(out)) == {"loss_policy", "loss_expert", "loss_entropy", "loss_critic"}
    for key, value in out.items():
        if key.startswith("loss_"):
            assert value.shape == () and torch.isfinite(value)
    assert abs(float(out["clip_fraction"])) < 1e-6  # stored actions under the stored weights
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(bogus="x")
    parts = {k: v for k, v in m.parameters().items() if k != "weights"}
    policy_norms = _grad_norms(out["loss_policy"] + out["loss_expert"], parts)
    assert policy_norms["actor"] > 0 and policy_norms["encoder"] > 0
    assert policy_norms["critic"] == 0
    critic_norms = _grad_norms(out["loss_critic"], parts)
    assert critic_norms["critic"] > 0 and critic_norms["actor"] == critic_norms["encoder"] == 0
    # renamed advantage keys run
    renamed = td.clone(False)
    renamed.rename_key_(("agents", "advantage"), ("agents", "a"))
    loss.set_keys(advantage=("agents", "a"))
    torch.testing.assert_close(loss(renamed)["loss_policy"], plain["loss_policy"])


# --------------------------------------------------------------------------- learning
def _evaluate(m, steps: int, n_envs: int = 64) -> torch.Tensor:
    """Per-env Tchebycheff utility of the mean agent return, uniform weights, fixed episodes."""
    env = TransformedEnv(
        ResourceAssignmentEnv(num_envs=n_envs, seed=123, max_steps=steps), m.env_transforms()
    )
    torch.manual_seed(1000)
    td = _rollout(env, m.policy, steps)
    returns = td["next", "agents", "reward"].sum(1).mean(1)  # [E, K]
    weights = torch.full((returns.shape[-1],), 1.0 / returns.shape[-1])
    return tchebycheff_scalarisation(weights, returns, rho=0.01)  # [E]


@pytest.mark.integration
def test_ppo_loop_improves_the_scalarised_return():
    """Collector + CIMORLLoss + Adam, 24 iterations of 200 frames, beat the random initial policy.

    Statistic: the paired difference of the per-episode utility (same 64 initial states, same
    sampling seed) before and after training; it must be positive with a t-value above 2.5 and
    exceed 20 % of the initial utility's magnitude.
    """
    steps, n_envs, iterations = 25, 8, 24
    torch.manual_seed(0)
    env = ResourceAssignmentEnv(num_envs=n_envs, seed=0, max_steps=steps)
    m = make_resource_modules(env, features=16, hidden=(32,))
    before = _evaluate(m, steps)
    env = TransformedEnv(env, m.env_transforms())
    # no entropy bonus: a wider Gaussian alone spreads the agents out and cuts collisions, so the
    # improvement must come from the PPO terms
    loss = CIMORLLoss.from_modules(m, entropy_coeff=0.0)
    optim = torch.optim.Adam(loss.parameters(), lr=2e-3)
    frames = n_envs * steps
    collector = Collector(env, m.policy, frames_per_batch=frames, total_frames=frames * iterations)
    g = torch.Generator().manual_seed(0)
    try:
        for batch in collector:
            loss.compute_advantage(batch)
            flat = batch.reshape(-1)
            for _ in range(4):  # epochs
                for index in torch.randperm(frames, generator=g).split(frames // 2):
                    out = loss(flat[index])
                    total = sum(_loss_entries(out).values())
                    optim.zero_grad()
                    total.backward()
                    nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
                    optim.step()
            collector.update_policy_weights_()
    finally:
        collector.shutdown()
    after = _evaluate(m, steps)
    diff = after - before
    t_value = diff.mean() / (diff.std() / diff.numel() ** 0.5)
    assert diff.mean() > 0.2 * before.mean().abs(), (before.mean(), after.mean())
    assert t_value > 2.5, (t_value, before.mean(), after.mean())
