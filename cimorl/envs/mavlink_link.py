"""The pieces of the MAVLink face below the env: the arena map, the settings, one vehicle's link.

:class:`VehicleLink` reads one vehicle's datagrams (pymavlink), keeps its latest
``LOCAL_POSITION_NED`` with its timestamp, its acknowledgements and counts of what it ignored;
:class:`ArenaBox` maps the scenario's normalised arena to NED metres; :class:`MAVLinkConfig`
holds the timing, start-up and failsafe settings. :class:`~cimorl.envs.mavlink.MAVLinkSwarmEnv`
composes them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from cimorl.sim.mavlink_wire import mavutil

__all__ = ["POSITION_ONLY", "ArenaBox", "MAVLinkConfig", "MAVLinkStartupError", "VehicleLink"]

#: SET_POSITION_TARGET_LOCAL_NED type mask: use x, y, z; ignore velocity, acceleration, yaw, rate
POSITION_ONLY = 0b0000_1101_1111_1000


class MAVLinkStartupError(RuntimeError):
    """A vehicle was not ready: no heartbeat, a command refused or not acknowledged."""


@dataclass(frozen=True)
class ArenaBox:
    """The map between the normalised arena ``[-1, 1]^dim`` and NED metres.

    ``north = center[0] + scale * x``, ``east = center[1] + scale * y``, and in 3-D
    ``down = center[2] - scale * z`` (arena z is up); 2-D arenas fly at ``down = center[2]``.
    """

    center: tuple[float, float, float] = (0.0, 0.0, -10.0)
    scale: float = 10.0

    def __post_init__(self) -> None:
        if len(self.center) != 3 or not all(math.isfinite(c) for c in self.center):
            raise ValueError(f"ArenaBox.center must be 3 finite NED metres, got {self.center}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"ArenaBox.scale must be a finite number > 0, got {self.scale}")
        if self.center[2] >= 0:
            raise ValueError(
                f"ArenaBox.center[2] = {self.center[2]} is not above the ground (NED down must be "
                "< 0: altitude = -down)"
            )

    def to_ned(self, pos: torch.Tensor) -> torch.Tensor:
        """``[..., dim]`` arena positions → ``[..., 3]`` NED metres (float64)."""
        c = torch.tensor(self.center, dtype=torch.float64)
        pos = pos.double()
        ned = c.expand(*pos.shape[:-1], 3).clone()
        ned[..., :2] += self.scale * pos[..., :2]
        if pos.shape[-1] == 3:
            ned[..., 2] -= self.scale * pos[..., 2]
        return ned

    def from_ned(self, ned: torch.Tensor, dim: int, velocity: bool = False) -> torch.Tensor:
        """``[..., 3]`` NED metres (or m/s with ``velocity``) → ``[..., dim]`` arena units."""
        c = torch.zeros(3, dtype=torch.float64) if velocity else torch.tensor(self.center).double()
        rel = (ned.double() - c) / self.scale
        rel[..., 2] = -rel[..., 2]
        return rel[..., :dim]

    def bounds(self, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The arena box in NED metres ``(low [3], high [3])`` (2-D: a flat box at the altitude)."""
        corners = self.to_ned(torch.tensor([[-1.0] * dim, [1.0] * dim]))
        return corners.min(0).values, corners.max(0).values


@dataclass(frozen=True)
class MAVLinkConfig:
    """Timing, start-up and failsafe settings of :class:`MAVLinkSwarmEnv` (seconds, metres)."""

    rate_hz: float = 20.0  # control rate (the scenario's dt is 1 / 20 s)
    heartbeat_timeout: float = 5.0  # start-up: every vehicle's first HEARTBEAT within this
    ack_timeout: float = 1.5  # each COMMAND_LONG acknowledged within this (resent every 0.25 s)
    custom_mode: int = 4  # the guided mode set at start-up: ArduCopter GUIDED = 4 (PX4 OFFBOARD:
    # main mode 6 << 16 = 393216, which PX4 accepts only while setpoints stream)
    takeoff: bool = True  # send MAV_CMD_NAV_TAKEOFF to the arena's altitude after arming
    start_tolerance: float = 0.05  # reset: every vehicle within this (arena units) of its start
    start_timeout: float = 10.0  # ... within this many seconds (else an event, not an error)
    stale_after: float = 0.25  # telemetry older than this: hold
    tick_tolerance: float = 0.25  # periods a wake-up or a measurement may come after its tick
    # before the step counts as an overrun (a busy or paused machine: the setpoint flew longer)
    link_lost_after: float = 1.0  # no message at all for this long: the link is lost (hold)
    land_after: float = 2.0  # lost for this much longer: land
    safety_radius: float = 0.5  # metres: closer pairs closing in hold
    geofence: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    shutdown: str = "land"  # on close: "land" every vehicle, or "hold" where it is

    def __post_init__(self) -> None:
        positive = (
            "rate_hz",
            "heartbeat_timeout",
            "ack_timeout",
            "start_tolerance",
            "start_timeout",
            "stale_after",
            "tick_tolerance",
            "link_lost_after",
            "land_after",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MAVLinkConfig.{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.safety_radius) and self.safety_radius >= 0):
            raise ValueError(f"MAVLinkConfig.safety_radius must be >= 0, got {self.safety_radius}")
        if self.shutdown not in ("land", "hold"):
            raise ValueError(
                f"MAVLinkConfig.shutdown must be 'land' or 'hold', got {self.shutdown!r}"
            )
        if self.geofence is not None:
            low, high = (torch.tensor(b, dtype=torch.float64) for b in self.geofence)
            if low.shape != (3,) or high.shape != (3,) or not bool((low <= high).all()):
                raise ValueError(
                    "MAVLinkConfig.geofence must be ((north, east, down) low, (...) high) with "
                    f"low <= high, got {self.geofence}"
                )


@dataclass
class VehicleLink:
    """One vehicle's MAVLink connection and what has been read from it."""

    index: int
    connection: str
    link: Any
    system: int | None = None  # learnt from the first HEARTBEAT
    last_message: float | None = None  # monotonic receive time of any valid message
    boot_ms: int | None = None  # time_boot_ms of the latest accepted LOCAL_POSITION_NED
    offset: float = math.inf  # min(receive time - time_boot) over accepted samples (s)
    ned: torch.Tensor = field(
        default_factory=lambda: torch.full((6,), math.nan, dtype=torch.float64)
    )
    acks: dict[int, int] = field(default_factory=dict)  # command -> latest MAV_RESULT
    armed: bool = False
    counts: dict[str, int] = field(
        default_factory=lambda: {"malformed": 0, "unknown": 0, "foreign": 0, "out_of_order": 0}
    )

    def name(self) -> str:
        system = f", system {self.system}" if self.system is not None else ""
        return f"vehicle {self.index} ({self.connection}{system})"

    def poll(self, now: float) -> None:
        """Read every datagram waiting on the socket; keep the latest position, count the rest."""
        while True:
            try:
                msg = self.link.recv_msg()
            except (OSError, ValueError):  # a socket error or an unparsable datagram
                self.counts["malformed"] += 1
                continue
            if msg is None:
                return
            self._take(msg, now)

    def _take(self, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counts["malformed"] += 1
            return
        if kind.startswith("UNKNOWN"):
            self.counts["unknown"] += 1
            return
        source = msg.get_srcSystem()
        if kind == "HEARTBEAT" and self.system is None and msg.get_srcComponent() == 1:
            self.system = source
        if self.system is None:  # nothing is trusted before the vehicle's first heartbeat
            return
        if source != self.system:
            self.counts["foreign"] += 1
            return
        self.last_message = now
        if kind == "HEARTBEAT":
            m = mavutil().mavlink
            self.armed = bool(msg.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "LOCAL_POSITION_NED":
            if self.boot_ms is not None and msg.time_boot_ms <= self.boot_ms:
                self.counts["out_of_order"] += 1
                return
            values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not all(math.isfinite(v) for v in values):
                self.counts["malformed"] += 1
                return
            self.boot_ms = msg.time_boot_ms
            self.offset = min(self.offset, now - msg.time_boot_ms / 1000.0)
            self.ned = torch.tensor(values, dtype=torch.float64)
        elif kind == "COMMAND_ACK":
            self.acks[msg.command] = msg.result

    def age(self, now: float) -> float:
        """Seconds since the latest accepted position sample was taken (inf: none yet)."""
        if self.boot_ms is None:
            return math.inf
        return max(0.0, now - (self.offset + self.boot_ms / 1000.0))

    def command(self, command: int, *params: float, confirmation: int = 0) -> None:
        """Send a COMMAND_LONG (seven params, missing ones 0) and forget any older ACK of it."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.acks.pop(command, None)
        self.link.mav.command_long_send(self.system or 0, 1, command, confirmation, *p)

    def setpoint(self, ned: Sequence[float], boot_ms: int) -> None:
        """A position-only SET_POSITION_TARGET_LOCAL_NED."""
        m = mavutil().mavlink
        x, y, z = (float(v) for v in ned)
        self.link.mav.set_position_target_local_ned_send(
            boot_ms, self.system or 0, 1, m.MAV_FRAME_LOCAL_NED, POSITION_ONLY,
            x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        )  # fmt: skip
