"""``cimorl-deploy`` (``deploy``): a tiny trained policy flies the shipped simulator."""

from __future__ import annotations

import json
import sys

import pytest
import torch

pytest.importorskip("pymavlink")

from cimorl.apps.deploy import main
from cimorl.envs.flight_log import read_flight_log
from cimorl.errors import ConfigError
from cimorl.modules.weights import OpinionDynamicsWeights
from cimorl.training.deployment import DEPLOY_FILES, deploy, set_exchanges


@pytest.fixture(scope="module")
def checkpoints(tiny_checkpoints):
    """cimorl on 3 agents; momappo on two teams of two (four vehicles, given weights)."""
    return tiny_checkpoints


@pytest.mark.integration
def test_a_dry_run_flies_the_policy_and_writes_log_score_and_plot(
    checkpoints, tmp_path, one_thread
):
    """A tiny trained policy, 200 steps (the mission outlasts the 10-step training episodes)."""
    score = deploy(checkpoints["cimorl"], tmp_path, dry_run=True, exchanges=1, steps=200)
    for name in DEPLOY_FILES.values():
        assert (tmp_path / name).is_file(), name
    assert score["steps"] == 200
    log = read_flight_log(tmp_path / "flight.jsonl")
    steps = log["episodes"][0]["steps"]
    assert len(steps) == 200
    # overruns of the 20 Hz period are counted step by step (their number is the machine's: a
    # timing belongs in benchmarks/mavlink_loop.py, not in a pass/fail test)
    overruns = score["failsafes"]["overrun"]
    assert overruns == sum(bool(s["overrun"]) for s in steps)
    if overruns <= 5:  # the loop kept its rate: consistent with the simulated scenario stepped
        # with the same setpoints from the same start, within the tolerance docs/mavlink.md states
        # (steps off the grid are not scored: the replay restarts from the measured state)
        gap = score["sim_to_real"]
        assert gap["position_error_max"] < 0.15 and gap["position_error_mean"] < 0.05, gap
        assert 200 - 2 * overruns - 10 <= gap["scored_steps"] <= 200, gap
    flight, replayed = (torch.tensor(score[k]) for k in ("flight_return", "replayed_return"))
    assert torch.allclose(flight, replayed, rtol=0.1, atol=0.05), (flight, replayed)
    assert score["weight_odes_limited"] == 1 and score["exchanges_per_step"] == 1
    assert len(score["flight_return"]) == len(score["objectives"]) == 4
    assert json.loads((tmp_path / "score.json").read_text())["steps"] == 200
    # the score is the flight's own rewards: team mean of the logged rewards, summed over steps
    logged = torch.tensor([s["reward"]["agents"] for s in steps]).sum(0).mean(0)
    assert torch.allclose(logged, torch.tensor(score["flight_return"]), atol=1e-5)
    assert len(score["simulated_return"]) == 4  # closed loop: no tolerance (it may diverge)


@pytest.mark.integration
def test_several_teams_fly_with_given_weights(checkpoints, tmp_path):
    score = deploy(checkpoints["momappo"], tmp_path, dry_run=True, steps=5, weights=[0.5, 0.5])
    assert score["steps"] == 5 and score["exchanges_per_step"] is None
    assert len(score["flight_return"]) == 2


def test_the_open_loop_replay_restarts_after_a_missed_tick_and_a_stale_measurement(tmp_path):
    """The simulated scenario as the vehicles: a setpoint flown for two steps (an overrun) and a
    stale measurement are not scored and the replay restarts from the measured state, so the
    other steps match exactly; scored without the restart, the overrun's lag stays in the gap."""
    from tensordict import TensorDict

    from cimorl.envs import ResourceAssignmentEnv
    from cimorl.envs.flight_log import FlightLog
    from cimorl.envs.mavlink import ArenaBox
    from cimorl.training.deployment import _open_loop

    options = {"n_agents": 3, "n_consumers": 2}
    cfg = {"_target_": "cimorl.envs:ResourceAssignmentEnv", "max_steps": 50, "options": options}
    vehicles = ResourceAssignmentEnv(num_envs=1, max_steps=50, **options)
    arena, gen = ArenaBox(), torch.Generator().manual_seed(0)
    log = FlightLog(tmp_path / "flight.jsonl", {})
    td = vehicles.reset()
    log.write("reset", state=td["state"][0])
    rows = []
    for t in range(20):
        action = torch.rand(1, 3, 2, generator=gen) * 1.6 - 0.8
        nxt = vehicles.step(td.set(("agents", "action"), action))["next"]
        if t == 8:  # a missed tick: the vehicles flew this setpoint for two steps
            nxt = vehicles.step(nxt.clone().set(("agents", "action"), action))["next"]
        measured = rows[-1]["next", "state"] if t == 14 else nxt["state"][0]  # stale at 14
        age = torch.full((3,), 0.3 if t == 14 else 0.01, dtype=torch.float64)
        row = {
            "state": td["state"][0],
            "next": {"state": measured, "overrun": torch.tensor([t == 8])},
        }
        row["next"]["agents"] = {"telemetry_age": age}
        rows.append(TensorDict(row, []))
        log.write("step", setpoint=arena.to_ned(action[0]))
        td = nxt
    log.close()
    flown = torch.stack(rows)
    gap, replayed = _open_loop(cfg, flown, tmp_path / "flight.jsonl", arena, 0.05)
    assert gap["scored_steps"] == 17 and gap["position_error_max"] < 1e-5, gap  # 8, 14, 15 left
    assert replayed.shape == (20,)
    flown["next", "overrun"][8] = False
    assert (
        _open_loop(cfg, flown, tmp_path / "flight.jsonl", arena, 0.05)[0]["position_error_max"]
        > 0.01
    )


def test_exchanges_reach_every_weight_ode():
    module = OpinionDynamicsWeights(num_objectives=3, substeps=2)
    container = torch.nn.Sequential(torch.nn.Identity(), module)
    assert set_exchanges(container, 2) == 1 and module.exchanges == 2
    assert set_exchanges(torch.nn.Linear(2, 2), 1) == 0


def test_bad_options_are_named(checkpoints, tmp_path):
    with pytest.raises(ConfigError, match="steps must be >= 1"):
        deploy(checkpoints["cimorl"], tmp_path, dry_run=True, steps=0)
    with pytest.raises(ConfigError, match="stale_after"):
        deploy(checkpoints["cimorl"], tmp_path, dry_run=True, mavlink={"stale_after": -1})
    with pytest.raises(ConfigError, match="scale"):
        deploy(checkpoints["cimorl"], tmp_path, dry_run=True, arena={"scale": 0})


@pytest.mark.integration
def test_the_console_form_takes_dry_run_as_a_flag(checkpoints, tmp_path, monkeypatch, capsys):
    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    argv = [f"checkpoint={checkpoints['cimorl']}", f"out={tmp_path}", "steps=4", "--dry-run"]
    monkeypatch.setattr(sys, "argv", ["cimorl-deploy", *argv, *quiet])
    main()
    printed = capsys.readouterr().out
    assert "consumer 1" in printed and "4 steps" in printed and str(tmp_path) in printed
    assert json.loads((tmp_path / "score.json").read_text())["dry_run"] is True


def test_a_swarm_that_never_answers_is_one_paragraph_and_exit_code_2(
    checkpoints, tmp_path, monkeypatch, caplog
):
    import logging

    from cimorl.sim.mavlink_vehicle import free_ports

    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    argv = [
        f"checkpoint={checkpoints['cimorl']}",
        f"out={tmp_path}",
        f"base_port={free_ports(3)}",  # nobody there
        "mavlink.heartbeat_timeout=0.3",
    ]
    monkeypatch.setattr(sys, "argv", ["cimorl-deploy", *argv, *quiet])
    with (
        caplog.at_level(logging.ERROR, logger="cimorl.apps.deploy"),
        pytest.raises(SystemExit) as e,
    ):
        main()
    assert e.value.code == 2
    assert "no HEARTBEAT within 0.3 s from vehicle 0" in caplog.text


#: the resource scenario on three vehicles, as cimorl-train takes it
RESOURCE = {
    "name": "resource",
    "_target_": "cimorl.envs:ResourceAssignmentEnv",
    "max_steps": 250,
    "options": {"n_agents": 3, "n_consumers": 2},
}


@pytest.mark.integration
def test_the_scripted_controller_flies_without_a_checkpoint(tmp_path, monkeypatch, capsys):
    score = deploy(None, tmp_path / "a", env=RESOURCE, dry_run=True, steps=6)
    assert (score["policy"], score["algorithm"], score["checkpoint"]) == (
        "scripted",
        "scripted",
        None,
    )
    assert score["steps"] == 6 and len(score["flight_return"]) == 4
    assert score["exchanges_per_step"] is None and score["weight_odes_limited"] == 0
    assert len(read_flight_log(tmp_path / "a" / "flight.jsonl")["episodes"][0]["steps"]) == 6
    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    argv = ["--dry-run", "policy=scripted", "env.options.n_agents=2", "steps=3"]
    monkeypatch.setattr(sys, "argv", ["cimorl-deploy", *argv, f"out={tmp_path / 'b'}", *quiet])
    main()
    assert "3 steps" in capsys.readouterr().out
    assert json.loads((tmp_path / "b" / "score.json").read_text())["policy"] == "scripted"


def test_policy_options_of_the_console_form_are_checked(tmp_path, monkeypatch, caplog):
    import logging

    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    for args, message in (
        ([], "checkpoint is required"),
        (["checkpoint=x.pt", "env=attack_defend"], "is for policy=scripted"),
        (["policy=scripted", "checkpoint=x.pt"], "flies no checkpoint"),
        (["policy=scripted", "env=pettingzoo"], "is not a cimorl scenario"),
    ):
        caplog.clear()
        argv = ["cimorl-deploy", "--dry-run", *args, f"out={tmp_path / 'x'}", *quiet]
        monkeypatch.setattr(sys, "argv", argv)
        with (
            caplog.at_level(logging.ERROR, logger="cimorl.apps.deploy"),
            pytest.raises(SystemExit) as e,
        ):
            main()
        assert e.value.code == 2 and message in caplog.text, args


@pytest.mark.integration
def test_a_dry_run_with_the_expert_counts_its_fallbacks_and_overruns(
    checkpoints, tmp_path, monkeypatch, capsys, one_thread
):
    """MPPI at a tiny budget flies the tiny policy; every step is the expert's or a fallback.
    MPPI is decentralised (the default: each vehicle plans from its local state), MONTS of the
    console form centralised (``expert.decentralised=false``)."""
    expert = {"kind": "mppi", "samples": 4, "horizon": 2, "period_s": None, "margin_s": 0.005}
    score = deploy(checkpoints["cimorl"], tmp_path / "a", dry_run=True, steps=12, expert=expert)
    summary = score["expert"]
    assert summary["kind"] == "mppi" and (summary["samples"], summary["horizon"]) == (4, 2)
    assert summary["decentralised"] is True
    assert summary["calls"] + summary["fallbacks"] == 12 == score["steps"]
    assert summary["estimate_s"] > 0 and len(score["flight_return"]) == 4
    events = read_flight_log(tmp_path / "a" / "flight.jsonl")["events"]
    kinds = [e["event"] for e in events]
    assert kinds.count("expert_fallback") == summary["fallbacks"]
    assert kinds.count("expert_overrun") == summary["overruns"]
    quiet = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
    argv = [f"checkpoint={checkpoints['cimorl']}", f"out={tmp_path / 'c'}", "steps=3"]
    argv += ["--dry-run", "expert=monts", "expert.samples=3", "expert.horizon=2"]
    monkeypatch.setattr(sys, "argv", ["cimorl-deploy", *argv, "expert.decentralised=false", *quiet])
    main()
    printed = capsys.readouterr().out
    assert "expert monts 3 x 2 centralised: acted" in printed and "fallback" in printed, printed
    written = json.loads((tmp_path / "c" / "score.json").read_text())["expert"]
    assert written["kind"] == "monts" and written["decentralised"] is False


@pytest.mark.integration
def test_a_decentralised_expert_flies_on_local_states_alone(
    checkpoints, tmp_path, monkeypatch, one_thread
):
    """A dry run with the decentralised MPPI at a tiny budget: the flight and its twin write
    ``(agents, "local_state")``, and the expert, on every step (a fixed period it fits), is
    handed those and never the privileged ``"state"``."""
    from cimorl.experts import DecentralisedPlanner

    seen = []
    plan = DecentralisedPlanner.__call__

    def spy(self, local_state, weights):
        assert "state" not in local_state.keys(), "the decentralised expert was handed 'state'"
        seen.append(tuple(local_state["agents", "local_state"].batch_size))
        return plan(self, local_state, weights)

    monkeypatch.setattr(DecentralisedPlanner, "__call__", spy)
    expert = {"kind": "mppi", "samples": 2, "horizon": 1, "period_s": 10.0}
    score = deploy(checkpoints["cimorl"], tmp_path, dry_run=True, steps=4, expert=expert)
    summary = score["expert"]
    assert summary["decentralised"] is True
    assert (summary["calls"], summary["fallbacks"]) == (4, 0), summary
    assert (summary["simulated"]["calls"], summary["simulated"]["fallbacks"]) == (4, 0)
    assert (3,) in seen and (1, 3) in seen, seen  # the flight's [n] and the twin's [1, n]


def test_expert_options_are_checked_before_anything_flies(checkpoints, tmp_path):
    with pytest.raises(ConfigError, match="expert must be one of"):
        deploy(checkpoints["cimorl"], tmp_path, dry_run=True, expert={"kind": "ilqr"})
    with pytest.raises(ConfigError, match=r"expert.samples must be an integer >= 1"):
        deploy(checkpoints["cimorl"], tmp_path, dry_run=True, expert={"kind": "mppi"})
    bad_period = {"kind": "mppi", "samples": 2, "horizon": 1, "period_s": 0.0}
    with pytest.raises(ConfigError, match=r"expert.period_s must be > 0"):
        deploy(checkpoints["cimorl"], tmp_path, dry_run=True, expert=bad_period)
    with pytest.raises(ConfigError, match="plans with a checkpoint's policy"):
        deploy(None, tmp_path, env=RESOURCE, dry_run=True, expert=bad_period | {"period_s": None})


def test_the_simulated_twin_starts_where_the_flight_started(checkpoints):
    """A primed env (the weight ODE's states) passes only its primers' keys on to reset: the
    twin must still branch from the flight's measured start, not draw its own."""
    from omegaconf import OmegaConf

    from cimorl.training.checkpoint import load_checkpoint
    from cimorl.training.deployment import _acting, _rollout
    from cimorl.training.envs import make_env_factory

    path = checkpoints["cimorl"]
    sim = make_env_factory(OmegaConf.create(load_checkpoint(path)["config"]).env)(1, 0)
    module, env, predicts, _ = _acting(path, sim, None, 1)
    assert predicts
    start = sim.scenario.reset((1,), torch.Generator().manual_seed(7))
    td = _rollout(module, env, 2, start.clone())
    torch.testing.assert_close(td[:, 0]["state", "pos"], start["pos"])
