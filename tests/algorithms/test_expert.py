"""Expert-trained PPO (CIMORL-MPPI, CIMORL-TS, MOMAPPO-TS): the expert annotates every frame."""

from __future__ import annotations

import pytest
import torch
from _common import make_cfg, tiered
from test_ppo_family import build, collect

from cimorl._utils import scenario_of
from cimorl.algorithms import CIMORLExpert, MOMAPPOExpert
from cimorl.errors import ConfigError
from cimorl.experts import MOMPPI, MONTS, ScriptedExpert

KINDS = {
    "cimorl_mppi": (CIMORLExpert, MOMPPI),
    "cimorl_ts": (CIMORLExpert, MONTS),
    "momappo_ts": (MOMAPPOExpert, MONTS),
}


@pytest.mark.parametrize("name", sorted(KINDS))
def test_prepare_writes_the_expert_gaussian_for_every_frame_and_the_update_uses_it(name):
    cfg, env, algo = build(f"algo={name}", "algo.expert.samples=4", "algo.expert.horizon=2")
    cls, expert = KINDS[name]
    assert isinstance(algo, cls) and isinstance(algo.expert, expert)
    batch = collect(env, algo)  # [2 envs, 10 steps]
    with torch.no_grad():
        algo.prepare(batch)
    loc, scale = batch["agents", "expert_loc"], batch["agents", "expert_scale"]
    assert loc.shape == scale.shape == batch["agents", "action"].shape  # [2, 10, 5, 2]
    assert loc.abs().max() <= 1.0 and (scale >= cfg.algo.expert.std_floor).all()
    # the expert's mean is not the policy's: it re-weights samples by their deviation
    assert not torch.allclose(loc, batch["agents", "loc"].clamp(-1, 1), atol=1e-3)
    first = algo.update(collect(env, algo))  # alpha* = 1 at the first iteration: PPO alone
    second = algo.update(collect(env, algo))  # alpha* = 0.5 of 3 iterations
    assert first["loss_expert"] == 0.0 < second["loss_expert"]


@pytest.mark.parametrize("name", ["cimorl_mppi", "cimorl_ts"])
def test_the_expert_plans_with_the_current_networks(name):
    """Changing the actor changes the expert's plan for the same state and weights."""
    _, env, algo = build(f"algo={name}", "algo.expert.samples=4", "algo.expert.horizon=1")
    batch = collect(env, algo)
    with torch.no_grad():
        algo.prepare(batch)
    state, weights = batch["state"][:, :2], {"agents": batch["agents", "weights"][:, :2]}
    torch.manual_seed(0)
    before = algo.expert(state, weights)["agents", "expert_loc"]
    with torch.no_grad():
        for p in algo.modules["agents"].actor.parameters():
            p.add_(0.5)
    torch.manual_seed(0)
    after = algo.expert(state, weights)["agents", "expert_loc"]
    assert not torch.allclose(before, after)


def test_an_env_without_pure_dynamics_is_refused():
    with pytest.raises(ConfigError, match="pure dynamics"):
        build("algo=cimorl_mppi", "env=pettingzoo", "env.num_envs=1")


@pytest.mark.parametrize("name", tiered(sorted(KINDS), ("cimorl_mppi",)))
def test_the_expert_cannot_be_switched_off_or_misconfigured(name):
    with pytest.raises(ConfigError, match="use_expert must be true"):
        build(f"algo={name}", "algo.use_expert=false")
    with pytest.raises(
        ConfigError, match=r"algo.expert.kind must be one of \['mppi', 'monts', 'scripted'\]"
    ):
        build(f"algo={name}", "algo.expert.kind=cem")
    with pytest.raises(ConfigError, match=r"algo.expert.c must be \[c1, c2, c3\]"):
        build(f"algo={name}", "algo.expert.c=[1.0]")
    with pytest.raises(Exception, match="foo"):
        build(f"algo={name}", "+algo.expert.foo=1")
    assert make_cfg(f"algo={name}").algo.expert.samples >= 1


def test_privileged_state_never_reaches_the_policy():
    """The experts read "state" and ``(g, "local_state")``; the policy must not: poisoning both
    (the local state is absent from the clean batch) leaves the actions and values unchanged."""
    _, env, algo = build("algo=cimorl_mppi", "algo.expert.samples=4", "algo.expert.horizon=1")
    batch = collect(env, algo)
    with torch.no_grad():
        algo.prepare(batch)
    m = algo.modules["agents"]
    clean = batch.clone()
    poisoned = batch.clone()

    def poison(td):
        return td.apply(
            lambda x: torch.full_like(x, float("nan")) if x.is_floating_point() else x + 7
        )

    local = scenario_of(env).local_state(batch["state"])["agents"]
    poisoned["agents", "local_state"] = poison(local)
    poisoned["state"] = poison(poisoned["state"])
    with torch.no_grad():
        for td in (clean, poisoned):
            m.acting(td)
            m.critic(td)
    for key in (("agents", "loc"), ("agents", "scale"), ("agents", "state_value")):
        torch.testing.assert_close(poisoned[key], clean[key])


@pytest.mark.integration
def test_a_multi_process_collector_trains_with_the_expert(tmp_path):
    """Workers collect; the expert plans in the main process with its current networks."""
    from cimorl.training import Experiment

    cfg = make_cfg(
        "algo=cimorl_mppi",
        "algo.expert.samples=2",
        "algo.expert.horizon=1",
        "experiment.collector=multi",
        "experiment.collector_workers=2",
    )
    summary = Experiment(cfg, tmp_path).run()
    assert summary["frames"] == 40
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert "loss_expert" in header


def test_guided_training_starts_on_the_script_and_hands_over_to_ppo():
    """``algo=cimorl_guided``: expert_loc is the scripted action; alpha* goes 0 -> 1 (guide)."""
    cfg, env, algo = build(
        "algo=cimorl_guided",
        "algo.guide_fraction=0.5",
        "algo.expert.imitation_steps=0",
        "algo.expert.preference=0",  # the weight-blind reference script
    )
    assert isinstance(algo, CIMORLExpert) and isinstance(algo.expert, ScriptedExpert)
    batch = collect(env, algo)
    with torch.no_grad():
        algo.prepare(batch)
    script = scenario_of(env).scripted_policy()
    acted = script(batch.select(("agents", "observation")).clone())
    torch.testing.assert_close(batch["agents", "expert_loc"], acted["agents", "action"])
    assert (batch["agents", "expert_scale"] == cfg.algo.expert.std).all()
    alphas = []
    for _ in range(3):  # 3 iterations: alpha* = 0, then 1 from iteration 1 = 0.5 * 2 on
        out = algo.update(collect(env, algo))
        alphas.append(float(algo.losses["agents"].alpha))
        assert (out["loss_expert"] > 0) == (alphas[-1] < 1)
    assert alphas == [0.0, 1.0, 1.0]


def test_alpha_range_keeps_the_guide_and_its_dagger_steps_for_the_whole_run():
    """``algo.alpha_max < 1``: the guide's share never falls below ``1 - alpha_max``, so the
    expert term and the DAgger steps last the whole run; ``alpha_min`` bounds distil's decay."""
    _, env, algo = build(
        "algo=cimorl_guided",
        "algo.guide_fraction=0.5",
        "algo.alpha_max=0.75",
        "algo.expert.imitation_steps=1",
    )
    alphas, rows = [], []
    for _ in range(3):  # unbounded: 0, 1, 1 (test above)
        rows.append(algo.update(collect(env, algo)))
        alphas.append(float(algo.losses["agents"].alpha))
    assert alphas == [0.0, 0.75, 0.75]
    assert all(r["loss_expert"] > 0 and r["loss_imitation"] > 0 for r in rows)
    _, env, algo = build(
        "algo=cimorl_mppi", "algo.expert.samples=4", "algo.expert.horizon=1", "algo.alpha_min=0.25"
    )
    for _ in range(3):  # distil over 3 iterations, unbounded: 1, 0.5, 0
        algo.update(collect(env, algo))
    assert float(algo.losses["agents"].alpha) == 0.25
    with pytest.raises(ConfigError, match=r"algo\.alpha_max"):
        build("algo=cimorl_guided", "algo.alpha_max=1.5")
    with pytest.raises(ConfigError, match="must not exceed"):
        build("algo=cimorl_guided", "algo.alpha_min=0.8", "algo.alpha_max=0.5")


def test_a_weight_aware_guide_reads_each_agents_weights():
    """``algo.expert.preference > 0``: expert_loc is the weight-aware script on the batch's weights."""
    _, env, algo = build("algo=cimorl_guided", "algo.expert.preference=1.0")
    batch = collect(env, algo)
    with torch.no_grad():
        algo.prepare(batch)
    script = scenario_of(env).scripted_policy()
    blind = script(batch.select(("agents", "observation")).clone())["agents", "action"]
    script.preference = 1.0
    keys = [("agents", "observation"), ("agents", "weights")]
    aware = script(batch.select(*keys).clone())["agents", "action"]
    torch.testing.assert_close(batch["agents", "expert_loc"], aware)
    assert not torch.equal(aware, blind)  # the batch's weights do move the guide
    with pytest.raises(ConfigError, match=r"algo\.expert\.ratio_floor"):
        build("algo=cimorl_guided", "algo.expert.ratio_floor=0")


def test_a_negative_preference_and_its_floor_reach_the_guide():
    """``algo.expert.preference < 0`` (the Tchebycheff reading) and ``ratio_floor`` reach the script."""
    _, env, algo = build(
        "algo=cimorl_guided", "algo.expert.preference=-0.25", "algo.expert.ratio_floor=0.25"
    )
    assert (algo.expert.script.preference, algo.expert.script.ratio_floor) == (-0.25, 0.25)
    batch = collect(env, algo)
    with torch.no_grad():
        algo.prepare(batch)
    script = scenario_of(env).scripted_policy()
    script.preference, script.ratio_floor = -0.25, 0.25
    keys = [("agents", "observation"), ("agents", "weights")]
    torch.testing.assert_close(
        batch["agents", "expert_loc"], script(batch.select(*keys).clone())["agents", "action"]
    )


def test_distance_roles_reach_the_attack_defend_guide_and_are_refused_elsewhere():
    """``algo.expert.roles=distance``: the guide splits rushers from defenders by observation."""
    _, env, algo = build(
        "algo=cimorl_guided",
        "env=attack_defend",
        "env.options.scripted_teams=3",
        "env.num_envs=2",
        "algo.expert.preference=0",
        "algo.expert.roles=distance",
    )
    assert algo.expert.script.roles == "distance"
    # the run's scripted reference (bounds.json's row) stays the reference split
    assert scenario_of(env).scripted_policy().roles == "index"
    assert build("algo=cimorl_guided", "env=attack_defend", "env.num_envs=2",
                 "algo.expert.preference=0")[2].expert.script.roles == "index"  # fmt: skip
    with pytest.raises(ConfigError, match="ResourceHeuristic has no 'roles'"):
        build("algo=cimorl_guided", "algo.expert.roles=distance")
    with pytest.raises(ConfigError, match=r"algo.expert.roles must be one of"):
        build("algo=cimorl_guided", "algo.expert.roles=random")


def test_momappo_guided_imitates_the_weight_aware_script():
    """``algo=momappo_guided``: the guided recipe on MOMAPPO (the baselines table's row)."""
    _, env, algo = build("algo=momappo_guided", "algo.expert.imitation_steps=2")
    assert isinstance(algo, MOMAPPOExpert) and isinstance(algo.expert, ScriptedExpert)
    assert algo.expert.script.preference == 0.5
    row = algo.update(collect(env, algo))  # alpha* = 0 at the first iteration: it imitates
    assert row["loss_imitation"] > 0 and row["loss_expert"] > 0


def test_imitation_steps_fit_the_policy_to_the_expert_on_the_batch():
    """``algo.expert.imitation_steps``: expert-only steps that shrink ||mu* - mu|| on the batch."""
    _, env, algo = build("algo=cimorl_guided", "algo.expert.imitation_steps=2")
    batch = collect(env, algo)
    with torch.no_grad():
        algo.prepare(batch)

    def distance() -> float:
        with torch.no_grad():
            acted = algo.modules["agents"].acting(batch.clone())
        return float((acted["agents", "loc"] - batch["agents", "expert_loc"]).pow(2).mean())

    before = distance()
    loss = algo.imitate(batch, 40)
    assert loss > 0 and distance() < 0.7 * before
    row = algo.update(collect(env, algo))  # alpha* = 0 at the first iteration: it imitates
    assert row["loss_imitation"] > 0
    with pytest.raises(ConfigError, match=r"algo\.expert\.imitation_steps"):
        build("algo=cimorl_guided", "algo.expert.imitation_steps=-1")


def _last_linear(algo) -> torch.nn.Linear:
    """The actor head's output layer: its first half of rows is loc, its second scale."""
    head = algo.modules["agents"].networks.head.net
    return [m for m in head.modules() if isinstance(m, torch.nn.Linear)][-1]


def _scale_rows_grad(algo, batch) -> tuple[torch.Tensor, torch.Tensor]:
    """``|grad|`` of the head's last layer, its loc rows and its scale rows, from loss_expert."""
    last = _last_linear(algo)
    algo.optimiser.zero_grad(set_to_none=False)
    algo.losses["agents"](batch.reshape(-1))["loss_expert"].backward()
    loc_rows, scale_rows = last.weight.grad.chunk(2, 0)
    return loc_rows.abs().sum(), scale_rows.abs().sum()


def test_imitating_the_mean_only_leaves_the_policys_sigma_to_ppo():
    """``algo.expert.imitate=mean``: the expert term and the DAgger steps pull μ to μ* and never
    σ (its output rows get no gradient and do not move); ``both`` pulls both (Eq. (12))."""
    for imitate, pulls_sigma in (("both", True), ("mean", False)):
        _, env, algo = build(
            "algo=cimorl_guided", "algo.expert.imitation_steps=2", f"algo.expert.imitate={imitate}"
        )
        algo.losses["agents"].set_alpha(0.5)
        batch = collect(env, algo)
        with torch.no_grad():
            algo.prepare(batch)
        loc_grad, scale_grad = _scale_rows_grad(algo, batch)
        assert loc_grad > 0 and (scale_grad > 0) == pulls_sigma, imitate
        last = _last_linear(algo)
        before = last.weight.detach().clone()
        algo.imitate(batch, 2)
        moved = (last.weight.detach() - before).chunk(2, 0)
        assert moved[0].abs().sum() > 0 and (moved[1].abs().sum() > 0) == pulls_sigma, imitate
    with pytest.raises(ConfigError, match=r"algo\.expert\.imitate"):
        build("algo=cimorl_guided", "algo.expert.imitate=sigma")
