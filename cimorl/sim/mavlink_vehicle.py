"""A MAVLink 2 vehicle simulator: the peers that ``MAVLinkSwarmEnv`` and its tests talk to.

No ArduPilot / PX4 SITL installs here, so the project ships its own vehicles: real MAVLink 2
messages (pymavlink, the common dialect) over loopback UDP, one socket per vehicle, all vehicles
of a :class:`SimulatedSwarm` stepped together (one batched ``[N, 3]`` PD step, the simulator's
:class:`~cimorl.sim.dynamics.PDDynamics`, so that sim-to-"real" differences are measurable).

Each vehicle (system id ``1 + i``, component 1) sends to ``127.0.0.1:base_port + i`` (where the
ground side listens, ``udpin:127.0.0.1:<port>``) and answers on the same socket:

* out: ``HEARTBEAT`` at 1 Hz (quadrotor, ArduPilot-style custom mode, armed flag in
  ``base_mode``), ``LOCAL_POSITION_NED`` at ``telemetry_hz`` (≥ 50 Hz), ``POSITION_TARGET_LOCAL_NED``
  echoing every accepted setpoint, ``COMMAND_ACK`` for every ``COMMAND_LONG``;
* in: ``SET_POSITION_TARGET_LOCAL_NED`` (position setpoints; honoured when armed and in a guided
  mode), ``COMMAND_LONG`` arm/disarm (400), set mode (176), take-off (22), land (21) — anything
  else is answered ``MAV_RESULT_UNSUPPORTED``.

Faults for the tests (:meth:`SimulatedSwarm.inject`): ``drop`` (stop sending and receiving for a
while), ``delay`` (telemetry held back by a lag), ``garbage`` (bytes that are not MAVLink),
``freeze`` (the vehicle stops moving and its telemetry repeats the last timestamp),
``silent`` (no heartbeat), ``no_ack`` (commands are not answered). Positions are NED metres:
x north, y east, z down (z = -altitude); the ground is z = 0.
"""

from __future__ import annotations

import argparse
import random
import select
import signal
import socket
import threading
import time
from dataclasses import dataclass, field

import torch

from cimorl.sim.dynamics import PDDynamics
from cimorl.sim.mavlink_wire import connect, mavutil

__all__ = ["FAULTS", "SimulatedSwarm", "VehicleState", "free_ports", "main"]

#: the faults :meth:`SimulatedSwarm.inject` knows
FAULTS = ("drop", "delay", "garbage", "freeze", "silent", "no_ack")
#: ArduCopter's custom modes (the ones a swarm uses)
MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
_GUIDED = (MODES["GUIDED"],)


def free_ports(count: int, host: str = "127.0.0.1", tries: int = 200) -> int:
    """A base port with ``count`` consecutive free UDP ports on ``host`` (bound and released)."""
    rng = random.Random()
    for _ in range(tries):
        base = rng.randint(20000, 60000 - count)
        socks = []
        try:
            for i in range(count):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(sock)
                sock.bind((host, base + i))
            return base
        except OSError:
            continue
        finally:
            for sock in socks:
                sock.close()
    raise RuntimeError(f"no {count} consecutive free UDP ports on {host} after {tries} tries")


@dataclass
class VehicleState:
    """What one vehicle knows about itself (the swarm's tensors hold the motion)."""

    armed: bool = False
    mode: int = MODES["STABILIZE"]
    landing: bool = False
    faults: dict[str, float] = field(default_factory=dict)  # fault -> time it ends (monotonic)
    lag: float = 0.0  # seconds of telemetry delay while "delay" is active
    frozen_ms: int | None = None  # the timestamp telemetry repeats while frozen
    setpoints: int = 0  # accepted SET_POSITION_TARGET_LOCAL_NED
    rejected: int = 0  # setpoints refused (not armed / not guided)


class SimulatedSwarm:
    """N MAVLink vehicles on loopback UDP, stepped together in a background thread.

    Args:
        count: number of vehicles.
        base_port: vehicle ``i`` talks to ``127.0.0.1:base_port + i``.
        start: ``[N, 3]`` NED start positions in metres (default: a row 2 m apart, on the ground).
        kp, kd: the PD gains (the simulator's defaults).
        physics_hz: integration rate.
        telemetry_hz: ``LOCAL_POSITION_NED`` rate (>= 50).
        bound: half-size of the flight box in metres (the PD's wall).

    Use as a context manager (``with SimulatedSwarm(3, 14550) as swarm: ...``): the thread stops
    and every socket is closed on exit, whatever happens.
    """

    def __init__(
        self,
        count: int,
        base_port: int,
        *,
        start: torch.Tensor | None = None,
        kp: float = 7.0,
        kd: float = 5.0,
        physics_hz: float = 100.0,
        telemetry_hz: float = 50.0,
        bound: float = 100.0,
    ) -> None:
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        if not 1 <= base_port <= 65535 - count:
            raise ValueError(f"base_port must leave room for {count} ports, got {base_port}")
        if telemetry_hz < 50:
            raise ValueError(f"telemetry_hz must be >= 50 (autopilots' rate), got {telemetry_hz}")
        self.count, self.base_port = count, base_port
        self.pd = PDDynamics(kp=kp, kd=kd, dt=1.0 / physics_hz, bound=bound)
        self.telemetry_period = 1.0 / telemetry_hz
        if start is None:
            start = torch.zeros(count, 3)
            start[:, 1] = 2.0 * torch.arange(count)
        if start.shape != (count, 3):
            raise ValueError(f"start must be [{count}, 3] NED metres, got {list(start.shape)}")
        self.pos = start.clone().double()  # [N, 3] NED
        self.vel = torch.zeros_like(self.pos)
        self.target = self.pos.clone()
        self.states = [VehicleState() for _ in range(count)]
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._links: list = []
        self._boot = time.monotonic()
        self._history: list[tuple[float, torch.Tensor, torch.Tensor]] = []  # delayed telemetry
        self._sampled = self._boot  # the time the current pos/vel are the state of
        #: seconds the physics fell behind its 100 Hz grid, one entry per stall (> 2 steps late):
        #: a thread starved of the GIL or a paused process; telemetry is stamped with the
        #: physics time, so a stall shows as telemetry age, as an autopilot's late estimate would
        self.stalls: list[float] = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SimulatedSwarm:
        """Open one socket per vehicle and start stepping."""
        try:
            for i in range(self.count):
                link = connect(
                    f"udpout:127.0.0.1:{self.base_port + i}",
                    source_system=1 + i,
                    source_component=1,
                )
                self._links.append(link)
        except Exception:
            self.close()
            raise
        self._thread = threading.Thread(target=self._run, name="cimorl-sim-swarm", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close every socket (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        for link in self._links:
            link.close()
        self._links = []

    def __enter__(self) -> SimulatedSwarm:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ faults
    def inject(self, vehicle: int, fault: str, seconds: float = 1.0, lag: float = 0.5) -> None:
        """Start ``fault`` (one of :data:`FAULTS`) on ``vehicle`` for ``seconds``."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; faults: {list(FAULTS)}")
        if not 0 <= vehicle < self.count:
            raise ValueError(f"vehicle must lie in 0..{self.count - 1}, got {vehicle}")
        with self._lock:
            state = self.states[vehicle]
            state.faults[fault] = time.monotonic() + seconds
            if fault == "delay":
                state.lag = lag
            if fault == "garbage":
                self._links[vehicle].write(b"\x00\xfenot mavlink\xff" * 4)

    def _active(self, state: VehicleState, fault: str, now: float) -> bool:
        end = state.faults.get(fault)
        if end is None:
            return False
        if now >= end:
            del state.faults[fault]
            if fault == "freeze":
                state.frozen_ms = None
            return False
        return True

    # ------------------------------------------------------------------ the loop
    def _run(self) -> None:
        next_physics = next_telemetry = next_heartbeat = time.monotonic()
        stalled = False
        while not self._stop.is_set():
            now = time.monotonic()
            self._receive(now)
            if now >= next_physics:
                behind = now - next_physics
                if behind > 2 * self.pd.dt and not stalled:
                    self.stalls.append(round(behind, 4))
                stalled = behind > 2 * self.pd.dt
                self._physics(now, next_physics)
                next_physics += self.pd.dt
            if now >= next_telemetry:
                self._telemetry(now)
                next_telemetry += self.telemetry_period
            if now >= next_heartbeat:
                self._heartbeat(now)
                next_heartbeat += 1.0
            wake = min(next_physics, next_telemetry, next_heartbeat)
            # sleep in select() until a datagram or the next event: few wake-ups, so the thread
            # leaves the GIL to the process it lives in (a deploy dry run, the tests)
            timeout = max(0.0, min(wake - time.monotonic(), 0.01))
            sockets = [link.port for link in self._links]
            try:
                select.select(sockets, [], [], timeout)
            except (OSError, ValueError):  # a socket closed under us: close() is under way
                self._stop.wait(timeout)

    def _ms(self, now: float) -> int:
        return int((now - self._boot) * 1000)

    def _physics(self, now: float, sampled: float) -> None:
        """One physics step; ``sampled``: the grid time the new state is the state of (a step
        caught up after a stall is stamped with its own time, not with ``now``)."""
        with self._lock:
            moving = torch.tensor(
                [s.armed and not self._active(s, "freeze", now) for s in self.states]
            ).unsqueeze(-1)
            pos, vel = self.pd(self.pos, self.vel, self.target)
            ground = pos[:, 2:] > 0.0  # below the ground (NED: z > 0): stop there
            pos[:, 2:] = torch.where(ground, torch.zeros_like(pos[:, 2:]), pos[:, 2:])
            vel[:, 2:] = torch.where(ground, torch.zeros_like(vel[:, 2:]), vel[:, 2:])
            self.pos = torch.where(moving, pos, self.pos)
            self.vel = torch.where(moving, vel, torch.zeros_like(self.vel))
            for i, s in enumerate(self.states):
                if s.landing and self.pos[i, 2] >= -0.01:  # touched down: disarm
                    s.landing, s.armed = False, False
            self._sampled = sampled
            self._history.append((sampled, self.pos.clone(), self.vel.clone()))
            lag = max((s.lag for s in self.states), default=0.0) + 1.0
            while self._history and self._history[0][0] < now - lag:
                self._history.pop(0)

    def _delayed(self, now: float, lag: float) -> tuple[float, torch.Tensor, torch.Tensor]:
        """The sample taken ``lag`` seconds ago: (its time, positions, velocities)."""
        for sample in reversed(self._history):
            if sample[0] <= now - lag:
                return sample
        return self._history[0]

    def _telemetry(self, now: float) -> None:
        with self._lock:
            for i, (link, s) in enumerate(zip(self._links, self.states, strict=True)):
                if self._active(s, "drop", now):
                    continue
                taken, pos, vel = self._sampled, self.pos, self.vel
                if self._active(s, "delay", now) and self._history:
                    taken, pos, vel = self._delayed(now, s.lag)
                ms = self._ms(taken)  # the time the sample was taken, as autopilots stamp it
                if self._active(s, "freeze", now):
                    s.frozen_ms = ms if s.frozen_ms is None else s.frozen_ms
                    ms = s.frozen_ms
                p, v = pos[i].tolist(), vel[i].tolist()
                link.mav.local_position_ned_send(ms, *p, *v)

    def _heartbeat(self, now: float) -> None:
        m = mavutil().mavlink
        with self._lock:
            for link, s in zip(self._links, self.states, strict=True):
                if self._active(s, "drop", now) or self._active(s, "silent", now):
                    continue
                base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_GUIDED_ENABLED
                if s.armed:
                    base |= m.MAV_MODE_FLAG_SAFETY_ARMED
                status = m.MAV_STATE_ACTIVE if s.armed else m.MAV_STATE_STANDBY
                link.mav.heartbeat_send(
                    m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, base, s.mode, status
                )

    def _receive(self, now: float) -> None:
        for i, link in enumerate(self._links):
            while True:
                try:
                    msg = link.recv_match(blocking=False)
                except (OSError, ValueError):  # a closed socket, an unparsable datagram
                    break
                if msg is None:
                    break
                with self._lock:
                    if self._active(self.states[i], "drop", now):
                        continue
                    self._handle(i, link, msg)

    def _handle(self, i: int, link, msg) -> None:
        m = mavutil().mavlink
        s = self.states[i]
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system not in (0, 1 + i):
                return
            if not (s.armed and s.mode in _GUIDED) or s.landing:
                s.rejected += 1
                return
            self.target[i] = torch.tensor([msg.x, msg.y, msg.z], dtype=self.target.dtype)
            s.setpoints += 1
            link.mav.position_target_local_ned_send(
                self._ms(time.monotonic()),
                m.MAV_FRAME_LOCAL_NED,
                msg.type_mask,
                msg.x,
                msg.y,
                msg.z,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            )
        elif kind == "COMMAND_LONG":
            if msg.target_system not in (0, 1 + i):
                return
            result = self._command(i, msg)
            if not self._active(s, "no_ack", time.monotonic()):
                link.mav.command_ack_send(msg.command, result)

    def _command(self, i: int, msg) -> int:
        m = mavutil().mavlink
        s = self.states[i]
        if msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
            s.armed = msg.param1 >= 0.5
            if s.armed:
                self.target[i] = self.pos[i].clone()  # hold where it is
            return m.MAV_RESULT_ACCEPTED
        if msg.command == m.MAV_CMD_DO_SET_MODE:
            mode = int(msg.param2)
            if mode not in MODES.values():
                return m.MAV_RESULT_DENIED
            s.mode = mode
            if mode == MODES["LAND"]:
                self._land(i)
            return m.MAV_RESULT_ACCEPTED
        if msg.command == m.MAV_CMD_NAV_TAKEOFF:
            if not s.armed:
                return m.MAV_RESULT_DENIED
            self.target[i, 2] = -abs(float(msg.param7))  # altitude up = -z
            return m.MAV_RESULT_ACCEPTED
        if msg.command == m.MAV_CMD_NAV_LAND:
            self._land(i)
            return m.MAV_RESULT_ACCEPTED
        return m.MAV_RESULT_UNSUPPORTED

    def _land(self, i: int) -> None:
        self.states[i].landing = True
        self.target[i, 2] = 0.0


def main(argv: list[str] | None = None) -> None:
    """``cimorl-sim-vehicle --count N --base-port P``: a simulated swarm until SIGINT / SIGTERM."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--count", type=int, default=3)
    parser.add_argument("--base-port", type=int, default=14550)
    parser.add_argument("--telemetry-hz", type=float, default=50.0)
    args = parser.parse_args(argv)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    with SimulatedSwarm(args.count, args.base_port, telemetry_hz=args.telemetry_hz):
        print(
            f"cimorl-sim-vehicle: {args.count} vehicles sending to 127.0.0.1:{args.base_port}"
            f"..{args.base_port + args.count - 1} (system ids 1..{args.count})",
            flush=True,
        )
        done.wait()
    print("cimorl-sim-vehicle: stopped, ports released", flush=True)


if __name__ == "__main__":
    main()
