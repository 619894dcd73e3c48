"""``MAVLinkSwarmEnv`` against the shipped vehicle simulator: start-up, failsafes, a whole flight.

Every env here flies a :class:`~cimorl.sim.mavlink_vehicle.SimulatedSwarm` on free loopback
ports (``MAVLinkSwarmEnv.with_simulator``), closed by the fixture whatever happens.
"""

from __future__ import annotations

import math
import socket
import struct
import time

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("pymavlink")
from pymavlink import mavutil

from cimorl.envs import ResourceAssignmentEnv
from cimorl.envs.flight_log import read_flight_log, replay_rewards
from cimorl.envs.mavlink import (
    ArenaBox,
    MAVLinkConfig,
    MAVLinkStartupError,
    MAVLinkSwarmEnv,
)
from cimorl.sim.mavlink_vehicle import MODES, SimulatedSwarm, free_ports

OPTIONS = dict(n_agents=3, n_consumers=2, max_steps=250)
#: accept wherever the vehicles are at reset (no flight to the start): fast tests
NO_FLY = dict(start_tolerance=5.0)
OPEN: list = []
#: the simulator's telemetry period (50 Hz): a measurement within two of them is this step's
FRESH = 0.02


@pytest.fixture(autouse=True)
def _close_everything():
    yield
    while OPEN:
        OPEN.pop().close()


def make_env(**config) -> MAVLinkSwarmEnv:
    """A 3-vehicle resource env on a fresh simulator (closed after the test)."""
    kwargs = {k: config.pop(k) for k in ("log", "arena", "local_state") if k in config}
    env = MAVLinkSwarmEnv.with_simulator(
        "resource", seed=0, config=MAVLinkConfig(**{**NO_FLY, **config}), **kwargs, **OPTIONS
    )
    OPEN.append(env)
    return env


def step(env: MAVLinkSwarmEnv, action: torch.Tensor) -> TensorDict:
    td = TensorDict({"agents": TensorDict({"action": action}, [3])}, [])
    return env.step(td)["next"]


def hold_still(env: MAVLinkSwarmEnv) -> torch.Tensor:
    """The action that keeps every vehicle where it is."""
    return env.state["pos"].clone()


def steps_until(env, action, condition, limit: int = 60) -> TensorDict | None:
    for _ in range(limit):
        out = step(env, action)
        if condition(out):
            return out
    return None


def test_arena_box_maps_both_ways_and_documents_its_axes():
    arena = ArenaBox(center=(5.0, -3.0, -12.0), scale=4.0)
    pos3 = torch.tensor([[0.5, -0.25, 1.0]])
    ned = arena.to_ned(pos3)
    assert ned.tolist() == [[7.0, -4.0, -16.0]]  # x north, y east, z up (down = -4 m more)
    assert torch.allclose(arena.from_ned(ned, 3), pos3.double())
    pos2 = torch.tensor([[1.0, 1.0]])
    assert arena.to_ned(pos2).tolist() == [[9.0, 1.0, -12.0]]  # 2-D flies at the centre altitude
    low, high = arena.bounds(2)
    assert low.tolist() == [1.0, -7.0, -12.0] and high.tolist() == [9.0, 1.0, -12.0]
    with pytest.raises(ValueError, match="not above the ground"):
        ArenaBox(center=(0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="scale"):
        ArenaBox(scale=0.0)


def test_config_and_connections_are_checked():
    with pytest.raises(ValueError, match="stale_after"):
        MAVLinkConfig(stale_after=0.0)
    with pytest.raises(ValueError, match="shutdown"):
        MAVLinkConfig(shutdown="crash")
    with pytest.raises(ValueError, match="2 connection"):
        MAVLinkSwarmEnv("resource", connections=["udpin:127.0.0.1:1", "udpin:127.0.0.1:2"])
    with pytest.raises(ValueError, match="unknown scenario"):
        MAVLinkSwarmEnv("racing")


def test_local_state_is_opt_in_matches_its_spec_and_the_simulated_face():
    """``local_state=True``: ``(g, "local_state")`` of the measured state, in the spec (checked by
    TorchRL's own spec check) and equal to the simulated face's local state of the same state."""
    from torchrl.envs.utils import check_env_specs

    assert ("agents", "local_state") not in make_env().observation_spec.keys(True)
    env = make_env(local_state=True)
    check_env_specs(env, seed=0)
    sim = ResourceAssignmentEnv(num_envs=1, local_state=True, **OPTIONS)
    assert (
        env.observation_spec["agents", "local_state"]
        == sim.observation_spec["agents", "local_state"][0]
    )
    td = env.reset()
    for out in (td, step(env, hold_still(env) * 0.9)):
        local = out["agents", "local_state"]
        assert local.batch_size == torch.Size([3])
        state = out["state"].unsqueeze(0).clone()  # [1]
        twin = sim.reset(TensorDict({"state": state}, [1]))["agents", "local_state"][0]
        assert (twin == local).all(), (twin, local)
    assert out["agents", "local_state", "supply"].tolist() == out["state", "supply"].tolist()


@pytest.mark.integration
def test_reset_flies_every_vehicle_to_the_start_and_measures_it():
    env = make_env(start_tolerance=0.02)
    start = env.scenario.reset((), torch.Generator().manual_seed(7))
    out = env.reset(TensorDict({"state": start}, []))
    measured = out["state", "pos"]
    assert (measured - start["pos"]).norm(dim=-1).max() <= 0.02 + 1e-6
    assert torch.equal(out["state", "demand"], start["demand"])  # the task leaves are the given
    ned = env.simulator.pos[:, :2].float()
    assert torch.allclose(env.arena.to_ned(measured)[:, :2].float(), ned, atol=0.3)


@pytest.mark.integration
def test_a_waypoint_flight_matches_the_simulated_scenario_and_replays_from_its_log(tmp_path):
    """100 steps at 20 Hz, waypoints from a seeded generator: positions and returns against the
    simulated scenario stepped with the same references from the same measured start (the
    200-step flight of a trained policy: tests/training/test_deployment.py)."""
    log = tmp_path / "flight.jsonl"
    env = make_env(safety_radius=0.0, log=log)
    swarm = env.simulator  # its stalls (physics behind its grid) explain a failure
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    target = torch.rand(3, 2, generator=gen) * 1.6 - 0.8
    start, actions, flown = td["state"].clone(), [], []
    for t in range(100):
        if t % 25 == 0:  # a new waypoint every 1.25 s: the vehicles move the whole time
            target = torch.rand(3, 2, generator=gen) * 1.6 - 0.8
        actions.append(target)
        flown.append(step(env, target))
    env.close()
    overruns = env.counters["overrun"]
    assert overruns <= 5, f"{overruns} overruns: the machine is too busy for a 20 Hz check"
    sim = ResourceAssignmentEnv(num_envs=1, **OPTIONS)
    out = sim.reset(TensorDict({"state": start.unsqueeze(0)}, [1]))
    errors, sim_rewards, kept, anchored = [], [], [], True
    for action, real in zip(actions, flown, strict=True):
        out = sim.step(out.set(("agents", "action"), action.unsqueeze(0)))["next"]
        # a step on the grid: its tick kept (an overrun: a busy or paused machine flew that
        # setpoint for longer than one step) and telemetry of this step (a paused process reads
        # what its vehicles sent before the pause)
        fresh = bool(real["agents", "telemetry_age"].max() < 2 * FRESH)
        if bool(real["overrun"]) or not fresh or not anchored:
            # the simulated flight goes on from where the vehicles were measured, and that step
            # is not scored; a stale measurement is no anchor: restart again at the next step
            out = sim.reset(TensorDict({"state": real["state"].unsqueeze(0)}, [1]))
            anchored = fresh
            continue
        errors.append((out["state", "pos"][0] - real["state", "pos"]).norm(dim=-1).max())
        sim_rewards.append(out["agents", "reward"][0])
        kept.append(real["agents", "reward"])
    assert len(errors) >= 80, f"{len(errors)} of 100 steps on the grid: the machine is too busy"
    errors = torch.stack(errors)
    # the tolerance docs/mavlink.md states: 100 Hz vehicle physics vs the 20 Hz scenario step,
    # and telemetry up to one 50 Hz period old
    assert errors.max() < 0.15 and errors.mean() < 0.05, (errors.max(), errors.mean(), swarm.stalls)
    real = torch.stack(kept).mean(1)  # [T', K] team means on the scored steps
    simulated = torch.stack(sim_rewards).mean(1)
    # events (deliveries, collisions) are discrete: measured, they often move by a step, and one
    # at the edge of a disc can happen in one run only; so returns agree within 10 % (+0.05)
    # up to at most one event of the objective's size (its largest per-step team reward)
    one_event = torch.maximum(real.abs().max(0).values, simulated.abs().max(0).values)
    gap = (real.sum(0) - simulated.sum(0)).abs()
    allowed = 0.1 * simulated.sum(0).abs() + 0.05 + one_event
    assert (gap <= allowed).all(), (real.sum(0), simulated.sum(0), allowed)
    # the log holds enough to score the flight again
    record = read_flight_log(log)
    assert [len(e["steps"]) for e in record["episodes"]] == [100]
    replayed = replay_rewards(record, env.scenario)[0]["agents"]
    assert torch.equal(replayed, torch.stack([r["agents", "reward"] for r in flown]))
    assert record["meta"]["objectives"] == list(env.scenario.objective_names)


@pytest.mark.integration
def test_frozen_or_delayed_telemetry_makes_that_vehicle_hold_and_is_counted():
    env = make_env()
    env.reset()
    still = hold_still(env)
    env.simulator.inject(1, "freeze", seconds=0.6)
    out = steps_until(env, still, lambda o: bool(o["agents", "holding"][1]))
    assert out is not None and not out["agents", "holding"][[0, 2]].any()
    assert out["agents", "telemetry_age"][1] > env.config.stale_after
    assert env.status()["ignored"]["out_of_order"] > 0  # the repeated timestamps
    assert steps_until(env, still, lambda o: not o["agents", "holding"].any()) is not None
    env.simulator.inject(2, "delay", seconds=0.8, lag=0.5)
    assert steps_until(env, still, lambda o: bool(o["agents", "holding"][2])) is not None
    assert any(e["event"] == "stale" and e["vehicle"] == 2 for e in env.events)
    assert env.counters["stale"] >= 2


@pytest.mark.integration
def test_a_lost_link_holds_then_lands_and_the_others_fly_on():
    env = make_env(link_lost_after=0.2, land_after=0.3)
    env.reset()
    still = hold_still(env)
    env.simulator.inject(0, "drop", seconds=1.0)
    out = steps_until(env, still, lambda o: bool(o["agents", "holding"][0]))
    assert out is not None
    assert steps_until(env, still, lambda o: env.counters["land"] == 1) is not None
    kinds = [e["event"] for e in env.events if e.get("vehicle") == 0]
    assert kinds.index("link_lost") < kinds.index("land")
    # once the link is back the LAND command gets through; the vehicle stays out of the mission
    vehicle = env.simulator.states[0]
    assert steps_until(env, still, lambda o: vehicle.landing or not vehicle.armed) is not None
    out = step(env, still)
    assert out["agents", "holding"][0] and not out["agents", "holding"][1:].any()
    assert env.simulator.states[1].armed and not env.simulator.states[1].landing


def test_setpoints_are_clamped_to_the_geofence():
    fence = ((-3.0, -3.0, -10.5), (3.0, 3.0, -9.5))  # inside the default 10 m arena
    env = make_env(geofence=fence)
    env.reset()
    corner = torch.ones(3, 2)  # arena (1, 1) = 10 m north, 10 m east
    step(env, corner)
    assert env.simulator.target[:, :2].tolist() == [[3.0, 3.0]] * 3
    assert env.counters["geofence"] == 3
    assert sum(e["event"] == "geofence" for e in env.events) == 3  # one event per onset
    step(env, corner)
    assert sum(e["event"] == "geofence" for e in env.events) == 3
    assert env.counters["geofence"] == 6


def test_vehicles_closer_than_the_safety_radius_hold_only_while_closing_in():
    env = make_env(safety_radius=100.0)  # every pair is "too close"
    env.reset()
    here = hold_still(env)
    centre = here.mean(0, keepdim=True)
    out = step(env, centre.expand(3, 2).clone())  # all toward the centre: closing in
    assert out["agents", "holding"].all()
    assert env.counters["safety"] == 3
    away = (here - centre) * 1.5 + centre
    out = step(env, away.clamp(-1, 1))  # apart: allowed
    assert not out["agents", "holding"].any()


def test_the_scenario_guard_bends_the_setpoints_as_in_simulation():
    """env.options.keep_range: the vehicles fly the guarded references, as the scenario does."""
    env = MAVLinkSwarmEnv.with_simulator(
        "resource", seed=0, config=MAVLinkConfig(**NO_FLY), keep_range=0.01, **OPTIONS
    )
    OPEN.append(env)
    env.reset()
    here = hold_still(env)
    away = ((here - here.mean(0, keepdim=True)) * 10).clamp(-1, 1)  # everyone flies apart
    kept = env.scenario.guard(env.state, {"agents": away.to(here.dtype)})["agents"]
    assert not torch.allclose(kept, away)  # some vehicle keeps its last link
    step(env, away)
    expected = env.arena.to_ned(kept.double())
    torch.testing.assert_close(
        env.simulator.target[:, :2], expected[:, :2].to(env.simulator.target.dtype)
    )


def test_a_nan_action_holds_that_vehicle_and_raises_nothing():
    env = make_env()
    env.reset()
    action = hold_still(env)
    action[2] = math.nan
    out = step(env, action)
    assert out["agents", "holding"].tolist() == [False, False, True]
    assert torch.isfinite(env.simulator.target).all()
    assert env.counters["nonfinite"] == 1
    with pytest.raises(ValueError, match="shape"):  # a wrong shape is a bug: it raises
        step(env, torch.zeros(3, 3))


def _raw_frame(msgid: int, system: int, payload: bytes) -> bytes:
    """A MAVLink 2 frame of a message id no dialect knows (the CRC cannot be checked)."""
    header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, 0, system, 1)
    return header + msgid.to_bytes(3, "little") + payload + b"\x00\x00"


def test_malformed_unknown_and_foreign_messages_are_ignored_and_counted():
    env = make_env()
    env.reset()
    port = env.simulator.base_port
    env.simulator.inject(0, "garbage")
    for _ in range(3):  # the stream parser resynchronises (and may drop a few messages)
        step(env, hold_still(env))
    intruder = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=42, dialect="common"
    )
    try:
        intruder.mav.local_position_ned_send(10**6, 50.0, 50.0, -5.0, 0, 0, 0)
        intruder.write(_raw_frame(60000, 1, b"\x01\x02\x03"))
        before = env.state["pos"][0].clone()
        for _ in range(3):
            out = step(env, hold_still(env))
    finally:
        intruder.close()
    ignored = env.status()["ignored"]
    assert ignored["malformed"] > 0 and ignored["foreign"] >= 1 and ignored["unknown"] >= 1
    assert (out["state", "pos"][0] - before).norm() < 0.05  # the intruder's position was not used
    assert not out["agents", "holding"].any()


@pytest.mark.integration
def test_start_up_refuses_a_vehicle_without_heartbeat_or_ack():
    base = free_ports(3)
    # the env listens before the swarm starts: the first heartbeats arrive at once
    config = MAVLinkConfig(heartbeat_timeout=0.5, ack_timeout=0.5)
    env = MAVLinkSwarmEnv("resource", base_port=base, config=config, **OPTIONS)
    OPEN.append(env)
    with SimulatedSwarm(2, base):  # vehicle 2 does not exist
        with pytest.raises(MAVLinkStartupError, match="no HEARTBEAT") as err:
            env.reset()
        assert str(err.value).endswith(f"from vehicle 2 (udpin:127.0.0.1:{base + 2})")
    base = free_ports(3)
    env = MAVLinkSwarmEnv("resource", base_port=base, config=config, **OPTIONS)
    OPEN.append(env)
    swarm = SimulatedSwarm(3, base)
    swarm.states[1].faults["no_ack"] = time.monotonic() + 10.0  # from its very first command
    with swarm:
        with pytest.raises(MAVLinkStartupError, match=r"vehicle 1 .* did not acknowledge set mode"):
            env.reset()
        assert not any(s.armed for s in swarm.states)  # nothing was left armed


def test_close_lands_every_vehicle_and_releases_the_ports():
    env = make_env()
    swarm = env.simulator
    with env:
        env.reset()
        step(env, hold_still(env))
        assert all(s.armed and s.mode == MODES["GUIDED"] for s in swarm.states)
        base = swarm.base_port
    assert all(s.landing for s in swarm.states)  # land was sent and acknowledged before closing
    assert env.events[-1]["event"] == "shutdown" and env.events[-1]["unacknowledged"] == []
    for port in range(base, base + 3):  # the env's and the simulator's sockets are gone
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", port))
        sock.close()


def test_an_exception_inside_the_flight_still_lands_the_vehicles():
    env = make_env()
    swarm = env.simulator
    with pytest.raises(RuntimeError, match="mission aborted"), env:
        env.reset()
        raise RuntimeError("mission aborted")
    assert all(s.landing for s in swarm.states)


@pytest.mark.integration
def test_the_step_loop_keeps_its_rate_without_drift():
    env = make_env()
    env.reset()
    still = hold_still(env)
    start = time.monotonic()
    for _ in range(20):
        step(env, still)
    elapsed = time.monotonic() - start
    # a missed tick is skipped, not made up: each overrun lengthens the loop by what it missed
    missed = sum(e.get("missed", 1) for e in env.events if e["event"] == "overrun")
    assert abs(elapsed - 20 * env.period) < (2 + missed) * env.period, (elapsed, missed)
    # a slow policy: one late step is reported and the grid is kept (no drift)
    time.sleep(0.12)
    out = step(env, still)
    assert bool(out["overrun"]) and env.counters["overrun"] >= 1
    assert env.events[-1]["event"] == "overrun" and env.events[-1]["missed"] >= 2


def test_the_recorder_counts_every_flagged_step_and_logs_each_onset_once(monkeypatch):
    """A vehicle stale for 3 steps is 3 counts and one event; a new onset is a new event."""
    from types import SimpleNamespace

    from cimorl.envs import mavlink_safety
    from cimorl.envs.mavlink_safety import EventRecorder, TickClock

    recorder = EventRecorder(time.monotonic())
    ages = torch.tensor([0.5, 0.0], dtype=torch.float64)
    for mask in ([True, False], [True, False], [True, True]):
        recorder.flag("stale", torch.tensor(mask), age=ages)
    assert recorder.counters["stale"] == 4
    assert [(e["event"], e["vehicle"]) for e in recorder.events] == [("stale", 0), ("stale", 1)]
    assert recorder.events[0]["age"] == 0.5
    # the clock on a fake time that sleeps exactly (a loaded machine wakes real sleeps late)
    now = [100.0]
    fake = SimpleNamespace(monotonic=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s))
    monkeypatch.setattr(mavlink_safety, "time", fake)
    clock = TickClock(0.01, recorder)
    overruns = [clock.wait() for _ in range(3)]
    assert overruns == [False, False, False]  # a new grid starts one period ahead
    assert clock.periods == pytest.approx([0.01, 0.01])


def test_the_clock_says_how_long_until_its_next_tick(monkeypatch):
    """What a controller has left before its setpoint is late (a full period before a grid)."""
    from types import SimpleNamespace

    from cimorl.envs import mavlink_safety
    from cimorl.envs.mavlink_safety import EventRecorder, TickClock

    now = [100.0]
    fake = SimpleNamespace(monotonic=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s))
    monkeypatch.setattr(mavlink_safety, "time", fake)  # the clock's own time only
    clock = TickClock(0.05, EventRecorder(0.0))
    assert clock.time_left() == 0.05  # no grid yet: the episode's first step has a period
    clock.wait()  # the grid: ticks at 100.05, 100.10, ...
    now[0] += 0.02
    assert clock.time_left() == pytest.approx(0.03)
    clock.restart()
    assert clock.time_left() == 0.05


def test_a_late_wake_or_a_late_measurement_is_a_missed_tick(monkeypatch):
    """A paused or busy machine wakes the loop late: past ``tick_tolerance`` periods that step is an
    overrun (the vehicles flew its setpoint for longer), the grid skips what was missed, and a
    measurement taken that late is one too; jitter within the tolerance is not."""
    from types import SimpleNamespace

    from cimorl.envs import mavlink_safety
    from cimorl.envs.mavlink_safety import EventRecorder, TickClock

    now, oversleep = [100.0], [0.0]
    fake = SimpleNamespace(
        monotonic=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s + oversleep[0])
    )
    monkeypatch.setattr(mavlink_safety, "time", fake)
    recorder = EventRecorder(0.0)
    clock = TickClock(0.05, recorder, tolerance=0.25)
    oversleep[0] = 0.01  # 0.2 periods of jitter: on its tick
    assert clock.wait() is False and not clock.late(now[0] + 0.002)
    oversleep[0] = 0.07  # the grid's next tick is 100.10; it wakes at 100.17 (1.4 periods late)
    assert clock.wait() is True
    assert recorder.events[-1] == {
        "t": 100.17,
        "event": "overrun",
        "late": 0.07,
        "missed": 2,
        "at": "wake",
    }
    oversleep[0] = 0.0
    assert clock.wait() is False and now[0] == pytest.approx(100.20)  # back on the grid, no drift
    assert clock.late(now[0] + 0.02) is True and recorder.events[-1]["at"] == "measure"
    assert recorder.counters["overrun"] == 2
    with pytest.raises(ValueError, match="tolerance"):
        TickClock(0.05, recorder, tolerance=0.0)
