"""The MAVLink vehicle simulator: a real MAVLink 2 peer on loopback UDP, its commands and faults."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

pytest.importorskip("pymavlink")
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from cimorl.sim.mavlink_vehicle import MODES, SimulatedSwarm
from cimorl.sim.mavlink_vehicle import free_ports as free_base

M = mavutil.mavlink
POSITION_ONLY = 0b110111111000  # SET_POSITION_TARGET_LOCAL_NED: x, y, z only


OPEN: list = []  # ground links of the running test, closed by the fixture below


@pytest.fixture(autouse=True)
def _close_links():
    yield
    while OPEN:
        OPEN.pop().close()


def ground(port: int):
    """The ground side of vehicle ``port``: listens there (closed after the test)."""
    link = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, dialect="common"
    )
    OPEN.append(link)
    return link


def drain(link) -> None:
    """Drop what the socket holds (messages sent while the test was not reading)."""
    while link.recv_match(blocking=False) is not None:
        pass


def wait_for(condition, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def expect(link, kind: str, timeout: float = 2.0, **fields):
    """The next ``kind`` message whose fields match, or an assertion error."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = link.recv_match(type=kind, blocking=True, timeout=end - time.monotonic())
        if msg is not None and all(getattr(msg, k) == v for k, v in fields.items()):
            return msg
    raise AssertionError(f"no {kind} {fields} within {timeout} s")


def command(link, cmd: int, *params: float, system: int = 1):
    p = [*params, *[0.0] * (7 - len(params))]
    link.mav.command_long_send(system, 1, cmd, 0, *p)
    return expect(link, "COMMAND_ACK", command=cmd)


def ready(link) -> None:
    """Guided and armed, as a swarm env's start-up makes a vehicle."""
    expect(link, "HEARTBEAT")
    assert command(link, M.MAV_CMD_DO_SET_MODE, 1, MODES["GUIDED"]).result == M.MAV_RESULT_ACCEPTED
    assert command(link, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED


def setpoint(link, x: float, y: float, z: float, system: int = 1) -> None:
    link.mav.set_position_target_local_ned_send(
        0, system, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0
    )


@pytest.mark.integration
def test_a_vehicle_flies_to_its_setpoint_and_reports_at_50_hz():
    base = free_base(2)
    links = [ground(base), ground(base + 1)]  # listening first: the first heartbeat arrives
    with SimulatedSwarm(2, base) as swarm:
        for i, link in enumerate(links):
            hb = expect(link, "HEARTBEAT")
            assert hb.get_srcSystem() == 1 + i and hb.type == M.MAV_TYPE_QUADROTOR
            assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        ready(links[0])
        assert expect(links[0], "HEARTBEAT").base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        setpoint(links[0], 3.0, 1.0, -2.0)
        echo = expect(links[0], "POSITION_TARGET_LOCAL_NED")
        assert (echo.x, echo.y, echo.z) == (3.0, 1.0, -2.0)
        start, count, last = time.monotonic(), 0, None
        while time.monotonic() - start < 2.5:
            last = expect(links[0], "LOCAL_POSITION_NED")
            count += 1
        assert count / 2.5 >= 45  # >= 50 Hz, less what the test's own loop costs
        assert abs(last.x - 3.0) < 0.05 and abs(last.y - 1.0) < 0.05 and abs(last.z + 2.0) < 0.05
        # vehicle 1 was never armed: it refuses setpoints and stays where it started
        setpoint(links[1], 5.0, 5.0, -5.0, system=2)
        time.sleep(0.3)
        assert swarm.states[1].rejected == 1 and torch.equal(
            swarm.pos[1], torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64)
        )
        for link in links:
            link.close()


@pytest.mark.integration
def test_commands_are_acknowledged_and_unknown_ones_refused():
    base = free_base(1)
    link = ground(base)
    with SimulatedSwarm(1, base) as swarm:
        expect(link, "HEARTBEAT")
        assert (
            command(link, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3).result == M.MAV_RESULT_DENIED
        )
        assert command(link, M.MAV_CMD_DO_SET_MODE, 1, 77).result == M.MAV_RESULT_DENIED
        assert command(link, M.MAV_CMD_DO_REPOSITION).result == M.MAV_RESULT_UNSUPPORTED
        ready(link)
        assert (
            command(link, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5).result
            == M.MAV_RESULT_ACCEPTED
        )
        assert wait_for(lambda: abs(float(swarm.pos[0, 2]) + 1.5) < 0.05, 6.0)
        assert command(link, M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
        assert wait_for(lambda: not swarm.states[0].armed, 6.0)  # down, then disarmed
        assert abs(float(swarm.pos[0, 2])) <= 0.01
        link.close()


@pytest.mark.integration
def test_faults_drop_freeze_silence_delay_and_garbage():
    base = free_base(1)
    link = ground(base)
    with SimulatedSwarm(1, base) as swarm:
        ready(link)
        swarm.inject(0, "drop", seconds=0.6)
        time.sleep(0.1)
        drain(link)  # what was sent before the drop
        assert link.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.3) is None
        time.sleep(0.4)
        expect(link, "LOCAL_POSITION_NED")  # back after the drop
        swarm.inject(0, "freeze", seconds=0.5)
        time.sleep(0.05)
        drain(link)
        stamps = {expect(link, "LOCAL_POSITION_NED").time_boot_ms for _ in range(10)}
        assert len(stamps) <= 2  # one repeated timestamp (and the last one before the freeze)
        swarm.inject(0, "no_ack", seconds=0.5)
        link.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert link.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.4) is None
        swarm.inject(0, "garbage")
        expect(link, "LOCAL_POSITION_NED")  # the bytes that are not MAVLink are skipped
        swarm.inject(0, "delay", seconds=1.5, lag=0.4)
        setpoint(link, 4.0, 0.0, -1.0)
        time.sleep(0.5)
        drain(link)
        reported = expect(link, "LOCAL_POSITION_NED")
        assert float(swarm.pos[0, 0]) - reported.x > 0.2  # the telemetry lags the motion
        swarm.inject(0, "silent", seconds=1.6)
        drain(link)
        assert link.recv_match(type="HEARTBEAT", blocking=True, timeout=1.2) is None
        with pytest.raises(ValueError, match="unknown fault 'smoke'"):
            swarm.inject(0, "smoke")
        link.close()


@pytest.mark.integration
def test_a_slow_physics_thread_shows_as_telemetry_age_not_as_fresh_stale_positions():
    """Physics slower than its 100 Hz grid (a thread short of the GIL) is recorded as a stall,
    and telemetry carries the physics time: it falls behind the wall clock instead of stamping
    a late state as new (which made lagging vehicles look on time to the flight loop)."""
    base = free_base(1)
    link = ground(base)
    with SimulatedSwarm(1, base) as swarm:
        expect(link, "HEARTBEAT")
        physics = swarm._physics

        def slow(*args):  # 15 ms per 10 ms step
            time.sleep(0.015)
            return physics(*args)

        swarm._physics = slow
        time.sleep(0.6)
        drain(link)
        sample = expect(link, "LOCAL_POSITION_NED")
        lag = (time.monotonic() - swarm._boot) - sample.time_boot_ms / 1000
        assert lag > 0.1, lag  # ~0.2 s behind after 0.6 s at 2/3 speed
        assert swarm.stalls and swarm.stalls[0] > 2 * swarm.pd.dt
        swarm._physics = physics
        assert wait_for(lambda: swarm._sampled > time.monotonic() - 0.05, 2.0)  # caught up
        link.close()


def test_closing_releases_everything_and_the_ports_can_be_reused():
    base = free_base(2)
    swarm = SimulatedSwarm(2, base).start()
    swarm.close()
    assert swarm._thread is not None and not swarm._thread.is_alive()
    with SimulatedSwarm(2, base):  # the same ports again
        link = ground(base)
        expect(link, "HEARTBEAT")
        link.close()
    with pytest.raises(ValueError, match="telemetry_hz must be >= 50"):
        SimulatedSwarm(1, base, telemetry_hz=10)


@pytest.mark.integration
def test_the_console_script_runs_a_swarm_an_env_flies_and_it_stops_on_sigterm(tmp_path):
    """The simulator in its own process (as vehicles are): MAVLinkSwarmEnv starts it up, flies
    a few steps and lands it; SIGTERM then stops it with exit code 0."""
    from tensordict import TensorDict

    from cimorl.envs.mavlink import MAVLinkConfig, MAVLinkSwarmEnv

    base = free_base(2)
    config = MAVLinkConfig(start_tolerance=5.0, heartbeat_timeout=60.0)  # torch imports first
    env = MAVLinkSwarmEnv("resource", base_port=base, config=config, n_agents=2, n_consumers=2)
    command = [sys.executable, "-m", "cimorl.sim.mavlink_vehicle", "--count", "2"]
    proc = subprocess.Popen([*command, "--base-port", str(base)], stdout=subprocess.PIPE, text=True)
    try:
        with env:
            td = env.reset()
            assert [link.system for link in env.swarm.links] == [1, 2]
            hover = TensorDict({"agents": {"action": td["state", "pos"].clone()}}, [])
            for _ in range(5):
                out = env.step(hover)["next"]
            assert not out["agents", "holding"].any()
        assert env.events[-1]["event"] == "shutdown" and env.events[-1]["unacknowledged"] == []
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert "2 vehicles" in out and "ports released" in out


@pytest.mark.integration
def test_importing_the_package_leaves_mavlink20_alone_and_opening_a_link_sets_it():
    """``MAVLINK20`` is set where a link is opened (``mavlink_wire.connect``), never on import."""
    script = (
        "import os\n"
        "import cimorl.envs, cimorl.envs.mavlink, cimorl.sim.mavlink_vehicle\n"
        "assert 'MAVLINK20' not in os.environ, 'set at import'\n"
        "from cimorl.sim.mavlink_wire import connect, mavutil\n"
        f"link = connect('udpin:127.0.0.1:{free_base(1)}', source_system=255)\n"
        "assert os.environ['MAVLINK20'] == '1'\n"
        "assert mavutil().mavlink.WIRE_PROTOCOL_VERSION == '2.0'\n"
        "link.close()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
