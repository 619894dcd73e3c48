"""The training speed-ups change nothing beyond float rounding: GAE's critic pass, scalar sets, compile."""

from __future__ import annotations

import warnings

import pytest
import torch
from _common import SMALL_TEAMS, make_cfg
from torchrl.collectors import Collector
from torchrl.envs import Compose, TransformedEnv

from cimorl.algorithms import MOMIX, Algorithm, build_algorithm
from cimorl.algorithms.ppo import CompiledLoss
from cimorl.errors import ConfigError
from cimorl.modules import DeepSet
from cimorl.objectives.ppo import MultiObjectivePPOLoss
from cimorl.objectives.value import shared_critic_values
from cimorl.training import make_env_factory

#: two episodes per env and batch, so that an episode ends (and the env resets) mid-batch
TWO_EPISODES = ["env.max_steps=5", "algo.frames_per_batch=20"]


def _assert_same_training(params: list, reference: list, initial: list) -> None:
    """Parameters agree with the reference run to float rounding as Adam amplifies it.

    Adam moves a parameter whose gradient is ~0 by up to lr (2e-3) either way, so rounding can
    show there at a few 1e-4 (a wrong episode-end value moves parameters by ~1e-2); over all
    parameters the gap stays below 1 % of how far training moved them.
    """
    gap = sum((p - r).abs().sum().item() for p, r in zip(params, reference, strict=True))
    moved = sum((r - i).abs().sum().item() for r, i in zip(reference, initial, strict=True))
    worst = max((p - r).abs().max().item() for p, r in zip(params, reference, strict=True))
    assert moved > 1e-2, "training did not move the parameters: nothing is compared"
    assert worst < 1e-3 and gap < 0.01 * moved, (worst, gap / moved)


def _build(*overrides: str):
    cfg = make_cfg(*TWO_EPISODES, *overrides)
    torch.manual_seed(0)
    env = make_env_factory(cfg.env)(cfg.env.num_envs, 0)
    algo = build_algorithm(cfg.algo, env, cfg.model, seed=0, total_iterations=2)
    collector = Collector(
        TransformedEnv(env, Compose(*algo.transforms)),
        algo.policy,
        frames_per_batch=cfg.algo.frames_per_batch,
        total_frames=2 * cfg.algo.frames_per_batch,
        auto_register_policy_transforms=False,
        **algo.collector_kwargs(),
    )
    return algo, collector


def _train(shared: bool, overrides: list[str], monkeypatch) -> tuple[list, list, list, list]:
    """Two seeded iterations: the rows, initial and final parameters, each batch's GAE outputs."""
    monkeypatch.setattr(MultiObjectivePPOLoss, "_shared_critic_pass", shared)
    algo, collector = _build(*overrides)
    initial = [p.detach().clone() for p in algo.params]
    rows, gae = [], []
    for batch in collector:
        rows.append(algo.update(batch))
        gae.append(
            {g: batch[g].select("advantage", "value_target", "state_value") for g in algo.groups}
        )
    collector.shutdown()
    return rows, initial, [p.detach().clone() for p in algo.params], gae


@pytest.mark.parametrize(
    "overrides",
    [
        ["algo=cimorl"],
        pytest.param(["algo=momappo", *SMALL_TEAMS], marks=pytest.mark.integration),
    ],
    ids=["cimorl-resource", "momappo-attack_defend"],
)
def test_two_iterations_match_the_critic_evaluated_on_every_next_observation(
    overrides, monkeypatch
):
    reference = _train(False, overrides, monkeypatch)
    _assert_same_runs(_train(True, overrides, monkeypatch), reference)


def test_two_iterations_match_the_resource_sets_encoded_entry_by_entry(monkeypatch):
    used = []
    distinct = DeepSet._distinct

    def counted(self, values, mask, project):
        out = distinct(self, values, mask, project)
        used.append(out is not None)
        return out

    monkeypatch.setattr(DeepSet, "_distinct", counted)
    deduplicated = _train(True, ["algo=cimorl"], monkeypatch)
    assert used and all(used)  # every resource-set call took the distinct-values path
    monkeypatch.setattr(DeepSet, "_distinct", lambda self, values, mask, project: None)
    _assert_same_runs(deduplicated, _train(True, ["algo=cimorl"], monkeypatch))


def test_two_iterations_with_the_fused_adam_match_torchs_default_adam(monkeypatch):
    """``make_adam`` fuses the step on CPU; two seeded iterations match the per-tensor Adam."""
    import cimorl.algorithms.ppo as ppo

    algo, collector = _build("algo=cimorl")
    collector.shutdown()
    # CPU float parameters: the fused kernel, in every group (a group's own key would win)
    assert [g["fused"] for g in algo.optimiser.param_groups] == [True] * 3
    fused = _train(True, ["algo=cimorl"], monkeypatch)
    monkeypatch.setattr(ppo, "make_adam", lambda params, lr: torch.optim.Adam(params, lr=lr))
    _assert_same_runs(fused, _train(True, ["algo=cimorl"], monkeypatch))


def test_make_adam_keeps_torchs_default_where_no_fused_kernel_runs():
    from cimorl.algorithms import make_adam

    cpu = torch.nn.Parameter(torch.zeros(3))
    assert make_adam([cpu], 1e-3).defaults["fused"] is True
    assert make_adam([{"params": [cpu], "name": "actor"}], 1e-3).defaults["fused"] is True
    meta = torch.nn.Parameter(torch.zeros(3, device="meta"))
    assert make_adam([cpu, meta], 1e-3).defaults["fused"] is None


def _assert_same_runs(run: tuple, reference: tuple) -> None:
    """Two seeded runs of :func:`_train` agree: logged rows, GAE outputs, parameters."""
    rows, _, params, gae = run
    ref_rows, initial, ref_params, ref_gae = reference
    assert len(rows) == len(ref_rows) == 2
    for row, ref in zip(rows, ref_rows, strict=True):
        assert row.keys() == ref.keys()
        for key in ref:
            assert row[key] == pytest.approx(ref[key], rel=1e-4, abs=1e-5), key
    for batch, ref in zip(gae, ref_gae, strict=True):
        for g in ref:
            for key in ("advantage", "value_target", "state_value"):
                torch.testing.assert_close(batch[g][key], ref[g][key], rtol=1e-5, atol=1e-5)
    _assert_same_training(params, ref_params, initial)


@pytest.fixture(scope="module")
def collected():
    """One CIMORL batch ``[2 envs, 10 steps]`` (two episodes per env) and its loss."""
    algo, collector = _build("algo=cimorl")
    batch = next(iter(collector))
    collector.shutdown()
    batch.set(("next", "agents", "weights"), batch["agents", "weights"])
    return batch, algo.losses["agents"]


def _reference_values(loss, batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The straightforward pass: the whole critic on the root and on the ``next`` entries."""
    critic = loss.critic_network
    with torch.no_grad():
        value = critic(batch.clone(False))["agents", "state_value"]
        next_value = critic(batch["next"].clone(False))["agents", "state_value"]
    return value, next_value


def test_the_encoder_runs_once_per_observation_plus_each_episode_end(collected):
    batch, loss = collected
    rows = []
    encoder = loss.critic_network.module[0]
    handle = encoder.register_forward_hook(lambda m, args, out: rows.append(out.numel()))
    try:
        value, next_value = shared_critic_values(loss.critic_network, batch, loss.tensor_keys.value)
    finally:
        handle.remove()
    envs, steps = batch.shape  # [2, 10]: two episodes of 5 steps per env
    assert rows == [envs * steps, envs * 2]  # root observations, then the two episode ends
    ref_value, ref_next = _reference_values(loss, batch)
    torch.testing.assert_close(value, ref_value)
    torch.testing.assert_close(next_value, ref_next)


def test_next_weights_and_a_next_observation_unlike_the_following_one_are_kept(collected):
    batch, loss = collected[0].clone(), collected[1]
    # the bootstrap value reads the next weights, not the following step's weights
    batch.set(("next", "agents", "weights"), batch["agents", "weights"].flip(-1))
    # a mid-episode next observation that is not the following root one is encoded on its own
    velocity = ("next", "agents", "observation", "velocity")
    batch.get(velocity)[0, 1] += 0.5
    ref_value, ref_next = _reference_values(loss, batch)
    value, next_value = shared_critic_values(loss.critic_network, batch, loss.tensor_keys.value)
    torch.testing.assert_close(value, ref_value)
    torch.testing.assert_close(next_value, ref_next)
    assert not torch.allclose(next_value[:, :-1], value[:, 1:])  # the weights matter


def test_a_critic_of_another_form_is_left_to_the_estimator(collected):
    batch, loss = collected
    head_only = loss.critic_network.module[1]
    assert shared_critic_values(head_only, batch, loss.tensor_keys.value) is None


def test_the_given_values_leave_the_estimator_and_the_state_dict_as_they_were(collected):
    batch, loss = collected[0].clone(), collected[1]
    keys, network = set(loss.state_dict()), loss.value_estimator.value_network
    loss.compute_advantage(batch)
    assert set(loss.state_dict()) == keys  # the critic is not saved a second time
    assert loss.value_estimator.value_network is network


def test_a_failing_compiler_warns_once_and_the_eager_loss_runs(collected):
    batch, loss = collected
    minibatch = batch.reshape(-1)[:4]

    def broken(_):
        raise RuntimeError("no C++ compiler found\nmore lines")

    compiled = CompiledLoss(loss, compiler=lambda module: broken)
    with pytest.warns(RuntimeWarning, match=r"experiment.compile: .*no C\+\+ compiler found"):
        out = compiled(minibatch)
    torch.testing.assert_close(out["loss_critic"], loss(minibatch)["loss_critic"])
    assert compiled.compiled is None  # later calls go straight to the eager loss
    compiled(minibatch)
    # torch.compile itself unavailable: the same
    with pytest.warns(RuntimeWarning, match=r"experiment.compile: .*no inductor"):
        unavailable = CompiledLoss(loss, compiler=lambda module: broken_import())
    assert unavailable.compiled is None
    torch.testing.assert_close(unavailable(minibatch)["loss_critic"], out["loss_critic"])


def broken_import():
    raise ImportError("no inductor")


def test_an_algorithm_without_a_compiled_update_refuses_the_flag():
    with pytest.raises(ConfigError, match=r"experiment\.compile=false"):
        Algorithm.compile_update(object.__new__(MOMIX))


@pytest.mark.integration
@pytest.mark.timeout(900)  # compiling the losses took 207-297 s on a loaded 2-core machine
def test_a_compiled_update_matches_the_eager_one():
    torch._dynamo.reset()
    rows, params = [], []
    with warnings.catch_warnings():
        # torch's own deprecations while it imports and traces are not errors of the update
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("error", RuntimeWarning)  # a fallback would not test compile
        for compiled in (False, True):
            algo, collector = _build("algo=cimorl")
            initial = [p.detach().clone() for p in algo.params]
            if compiled:
                algo.compile_update()
                assert all(isinstance(f, CompiledLoss) for f in algo.loss_fns.values())
            batch = next(iter(collector))
            collector.shutdown()
            rows.append(algo.update(batch))
            params.append([p.detach().clone() for p in algo.params])
    for key in rows[0]:
        assert rows[1][key] == pytest.approx(rows[0][key], rel=1e-4, abs=1e-5), key
    _assert_same_training(params[1], params[0], initial)
