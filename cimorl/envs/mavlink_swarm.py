"""The ground side of a MAVLink swarm: its links, the ACK-checked start-up and the shut-down.

:class:`Swarm` owns one :class:`~cimorl.envs.mavlink_link.VehicleLink` per vehicle: it opens
them, reads them, sends setpoints and commands, runs the start-up handshake (HEARTBEAT, mode,
arm, take-off, first telemetry, each command resent until acknowledged) and lands or holds every
vehicle when the env closes. :class:`~cimorl.envs.mavlink.MAVLinkSwarmEnv` composes it.
"""

from __future__ import annotations

import select
import time
from collections.abc import Sequence

import torch

from cimorl.envs.mavlink_link import MAVLinkConfig, MAVLinkStartupError, VehicleLink
from cimorl.envs.mavlink_safety import EventRecorder
from cimorl.sim.mavlink_wire import connect, mavutil

__all__ = ["Swarm"]


class Swarm:
    """N vehicle links (vehicle order: group-major), opened at construction.

    Args:
        connections: one pymavlink connection string per vehicle.
        config: the timing and start-up settings.
        geofence: ``(low, high)`` ``[3]`` NED bounds (float64) every setpoint is clamped to.
        recorder: where start-up and shut-down events go.
    """

    def __init__(
        self,
        connections: Sequence[str],
        config: MAVLinkConfig,
        geofence: tuple[torch.Tensor, torch.Tensor],
        recorder: EventRecorder,
    ) -> None:
        self.connections = list(connections)
        self.config = config
        self.geofence = geofence
        self.recorder = recorder
        self.links: list[VehicleLink] = []
        self.started = False
        self._ignored: dict[str, int] = {}  # message counts of closed links

    # ------------------------------------------------------------------ I/O
    def ms(self) -> int:
        """Milliseconds since the env's boot (the setpoints' ``time_boot_ms``)."""
        return int((time.monotonic() - self.recorder.boot) * 1000) % 2**32

    def poll(self) -> float:
        """Read every link's pending datagrams; the monotonic time of the read."""
        now = time.monotonic()
        for link in self.links:
            link.poll(now)
        return now

    def measured(self) -> torch.Tensor:
        """``[V, 6]`` latest NED position and velocity of every vehicle."""
        return torch.stack([link.ned for link in self.links])

    def ages(self, now: float) -> torch.Tensor:
        """``[V]`` telemetry ages (s) at ``now`` (float64)."""
        return torch.tensor([link.age(now) for link in self.links], dtype=torch.float64)

    def fenced(self, ned: torch.Tensor) -> torch.Tensor:
        """``ned`` clamped to the geofence."""
        low, high = self.geofence
        return torch.maximum(torch.minimum(ned, high), low)

    def send(self, ned: torch.Tensor, active: torch.Tensor) -> None:
        """A position setpoint ``ned[v]`` to every ``active`` vehicle ``v``."""
        ms = self.ms()
        for v in torch.nonzero(active).flatten().tolist():
            self.links[v].setpoint(ned[v].tolist(), ms)

    def ignored(self) -> dict[str, int]:
        """Counts of ignored messages by kind, of the open and the closed links."""
        ignored = dict(self._ignored)
        for link in self.links:
            for k, c in link.counts.items():
                ignored[k] = ignored.get(k, 0) + c
        return ignored

    # ------------------------------------------------------------------ commands
    def await_acks(
        self, vehicles: set[int], command: int, *params: float
    ) -> tuple[dict[int, int], set[int]]:
        """Send ``command`` to ``vehicles``, resent every 0.25 s until each answers (``IN_PROGRESS``
        waits on) or ``ack_timeout`` passes: ``({vehicle: MAV_RESULT}, unanswered)``."""
        m = mavutil().mavlink
        pending, results = set(vehicles), {}
        deadline = time.monotonic() + self.config.ack_timeout
        resend, tries = 0.0, 0
        while pending and time.monotonic() < deadline:
            if time.monotonic() >= resend:
                for v in pending:
                    self.links[v].command(command, *params, confirmation=min(tries, 255))
                tries += 1
                resend = time.monotonic() + 0.25
            time.sleep(0.005)
            self.poll()
            for v in list(pending):
                result = self.links[v].acks.get(command)
                if result is not None and result != m.MAV_RESULT_IN_PROGRESS:
                    results[v] = result
                    pending.discard(v)
        return results, pending

    def command_all(self, what: str, command: int, *params: float) -> None:
        """Send ``command`` to every vehicle and require an ACCEPTED ack from each."""
        m = mavutil().mavlink
        results, unanswered = self.await_acks(set(range(len(self.links))), command, *params)
        failed: dict[int, str] = {}
        for v, result in results.items():
            if result != m.MAV_RESULT_ACCEPTED:
                known = m.enums["MAV_RESULT"]
                failed[v] = (
                    f"answered {what} with {known[result].name if result in known else result}"
                )
        for v in unanswered:
            failed[v] = (
                f"did not acknowledge {what} (COMMAND_LONG {command}) within "
                f"{self.config.ack_timeout} s"
            )
        if failed:
            lines = "; ".join(f"{self.links[v].name()} {why}" for v, why in sorted(failed.items()))
            raise MAVLinkStartupError(f"MAVLinkSwarmEnv start-up: {lines}")

    def command(self, vehicle: int, command: int, *params: float, timeout: float) -> tuple:
        """One COMMAND_LONG to ``vehicle``, waiting up to ``timeout`` s for its ACK:
        ``(MAV_RESULT, seconds)``, or ``(None, timeout)``."""
        link = self.links[vehicle]
        sent = time.monotonic()
        link.command(command, *params)
        while time.monotonic() - sent < timeout:
            link.poll(time.monotonic())
            if command in link.acks:
                return link.acks[command], time.monotonic() - sent
            select.select([link.link.port], [], [], 0.001)
        return None, timeout

    # ------------------------------------------------------------------ start-up / shut-down
    def connect(self) -> None:
        """Open one connection per vehicle (a ``udpin`` one binds its port now)."""
        try:
            for v, connection in enumerate(self.connections):
                try:
                    link = connect(connection, source_system=255)
                except Exception as err:
                    raise MAVLinkStartupError(
                        f"MAVLinkSwarmEnv: vehicle {v} ({connection}) cannot be opened: {err}"
                    ) from err
                self.links.append(VehicleLink(v, connection, link))
        except BaseException:
            self.shutdown()
            raise

    def start_up(self, takeoff_altitude: float | None) -> None:
        """Connect, wait for every HEARTBEAT, set the mode, arm, take off to ``takeoff_altitude``
        metres (``None``: no take-off), wait for telemetry; each command ACK-checked."""
        m = mavutil().mavlink
        if not self.links:
            self.connect()
        deadline = time.monotonic() + self.config.heartbeat_timeout
        while time.monotonic() < deadline:
            self.poll()
            if all(link.system is not None for link in self.links):
                break
            time.sleep(0.01)
        silent = [link.name() for link in self.links if link.system is None]
        if silent:
            raise MAVLinkStartupError(
                f"MAVLinkSwarmEnv start-up: no HEARTBEAT within {self.config.heartbeat_timeout} s "
                f"from {', '.join(silent)}"
            )
        flag = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.command_all("set mode", m.MAV_CMD_DO_SET_MODE, flag, self.config.custom_mode)
        self.command_all("arm", m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if takeoff_altitude is not None:
            self.command_all("take-off", m.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, takeoff_altitude)
        deadline = time.monotonic() + self.config.heartbeat_timeout
        while time.monotonic() < deadline and any(link.boot_ms is None for link in self.links):
            time.sleep(0.01)
            self.poll()
        quiet = [link.name() for link in self.links if link.boot_ms is None]
        if quiet:
            raise MAVLinkStartupError(
                f"MAVLinkSwarmEnv start-up: no LOCAL_POSITION_NED from {', '.join(quiet)}"
            )
        self.started = True

    def shutdown(self) -> None:
        """Land (or hold) every vehicle, close every socket; never raises."""
        m = mavutil().mavlink if self.links else None
        try:
            if m is not None:
                if self.config.shutdown == "land":
                    known = {v for v, link in enumerate(self.links) if link.system is not None}
                    _, unanswered = self.await_acks(known, m.MAV_CMD_NAV_LAND)
                    pending = unanswered | (set(range(len(self.links))) - known)
                    self.recorder.event("shutdown", action="land", unacknowledged=sorted(pending))
                else:
                    self.poll()
                    ned = self.measured()
                    known = torch.isfinite(ned[:, :3]).all(-1)
                    self.send(self.fenced(torch.nan_to_num(ned[:, :3])), known)
                    self.recorder.event("shutdown", action="hold")
        except Exception as err:  # the sockets are closed below whatever happened
            self.recorder.event("shutdown_error", error=repr(err))
        finally:
            for link in self.links:
                for k, c in link.counts.items():
                    self._ignored[k] = self._ignored.get(k, 0) + c
                try:
                    link.link.close()
                except Exception:
                    pass
            self.links = []
            self.started = False
