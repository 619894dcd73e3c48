"""The MAVLink face's bookkeeping and safety rules: events and counters, the control clock, failsafes.

:class:`EventRecorder` keeps the events and failsafe counters of a flight (and writes them to the
flight log); :class:`TickClock` paces the steps on a monotonic ``rate_hz`` grid and measures the
periods; :class:`Failsafes` decides, per step, which vehicles hold (stale telemetry, a lost link, a
bad action, a closing pair) and lands those lost for too long.
:class:`~cimorl.envs.mavlink.MAVLinkSwarmEnv` composes them; ``docs/mavlink.md`` lists the rules.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import torch

from cimorl.envs._geometry import pairwise_distance
from cimorl.envs.flight_log import FlightLog
from cimorl.envs.mavlink_link import MAVLinkConfig, VehicleLink
from cimorl.sim.mavlink_wire import mavutil

__all__ = ["COUNTERS", "EventRecorder", "Failsafes", "TickClock"]

#: the failsafe counters of :attr:`EventRecorder.counters` (vehicle-steps, or events)
COUNTERS = ("stale", "link_lost", "land", "geofence", "safety", "nonfinite", "overrun")


def _plain_value(x: torch.Tensor) -> Any:
    """A JSON-ready value of a tensor (rounded floats)."""
    if x.is_floating_point():
        return [round(v, 4) for v in x.tolist()] if x.ndim else round(float(x), 4)
    return x.tolist()


class EventRecorder:
    """The events and failsafe counters of one env's flights, written to its flight log if any.

    Args:
        boot: the env's ``time.monotonic()`` origin (event times are seconds since it).
        log: the flight log, or ``None``.
    """

    def __init__(self, boot: float, log: FlightLog | None = None) -> None:
        self.boot = boot
        self.log = log
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.events: list[dict[str, Any]] = []
        self._flags: dict[str, torch.Tensor] = {}  # per-vehicle failsafe flags of the last step

    def event(
        self, kind: str, vehicle: int | None = None, *, count: bool = True, **detail: Any
    ) -> None:
        """Record (and log) one event; ``count``: add it to :attr:`counters` too."""
        record = {"t": round(time.monotonic() - self.boot, 4), "event": kind, **detail}
        if vehicle is not None:
            record["vehicle"] = vehicle
        self.events.append(record)
        if count and kind in self.counters:
            self.counters[kind] += 1
        self.write("event", **record)

    def flag(self, kind: str, mask: torch.Tensor, **detail: torch.Tensor) -> None:
        """Count ``mask``'s vehicle-steps under ``kind``; log an event where a condition starts
        (a vehicle that stays stale for 10 steps is one event and 10 counts)."""
        self.counters[kind] += int(mask.sum())
        before = self._flags.get(kind)
        onset = mask if before is None else mask & ~before
        self._flags[kind] = mask.clone()
        for v in torch.nonzero(onset).flatten().tolist():
            values = {k: _plain_value(x[v]) for k, x in detail.items()}
            self.event(kind, v, count=False, **values)

    def write(self, kind: str, **fields: Any) -> None:
        """One record of the flight log (nothing without a log)."""
        if self.log is not None:
            self.log.write(kind, **fields)

    def close(self) -> None:
        """Close the flight log."""
        if self.log is not None:
            self.log.close()


class TickClock:
    """The control loop's clock: a monotonic grid of ``period`` seconds, restarted every episode.

    A step misses its tick (an ``overrun``) when it reaches :meth:`wait` after the tick, when its
    sleep ends more than ``tolerance`` periods after the tick, or when its measurement
    (:meth:`late`) is taken that long after it: on a busy or paused machine the vehicles fly the
    last setpoint for longer than one period, which only the first case would otherwise show.

    Args:
        period: seconds between ticks (``1 / rate_hz``).
        recorder: where a missed tick is recorded (``"overrun"``).
        tolerance: periods a wake-up or a measurement may come after its tick.
    """

    def __init__(self, period: float, recorder: EventRecorder, tolerance: float = 0.25) -> None:
        if not tolerance > 0:
            raise ValueError(f"TickClock tolerance must be > 0 periods, got {tolerance!r}")
        self.period = period
        self.recorder = recorder
        self.tolerance = tolerance
        self.periods: list[float] = []  # measured tick-to-tick periods (s)
        self.slept = 0.0  # seconds the last wait slept
        self._next_tick: float | None = None
        self._last_tick: float | None = None

    def restart(self) -> None:
        """Start a new grid at the next wait (an episode's first step)."""
        self._next_tick = None
        self._last_tick = None

    def time_left(self) -> float:
        """Seconds until the next tick (a full period before an episode's first step): what a
        controller computing the next action has before its setpoint is late."""
        if self._next_tick is None:
            return self.period
        return self._next_tick - time.monotonic()

    def wait(self) -> bool:
        """Sleep until the next tick of the grid; ``True`` if it was missed (arrived after it, or
        woke more than ``tolerance`` periods after it). The grid skips missed ticks: no drift."""
        now = time.monotonic()
        self.slept = 0.0
        if self._next_tick is None:
            self._next_tick = now + self.period
        tick = now
        if now <= self._next_tick:
            time.sleep(self._next_tick - now)
            tick = time.monotonic()
            self.slept = tick - now  # when it actually woke (its jitter is measured)
        late = tick - self._next_tick
        overrun = now > self._next_tick or late > self.tolerance * self.period
        if overrun:
            missed = math.floor(late / self.period) + 1
            at = "step" if now > self._next_tick else "wake"
            self.recorder.event("overrun", late=round(late, 4), missed=missed, at=at)
            self._next_tick += missed * self.period
        else:
            self._next_tick += self.period
        if self._last_tick is not None:
            self.periods.append(tick - self._last_tick)
        self._last_tick = tick
        return overrun

    def late(self, now: float) -> bool:
        """``True`` (and an ``overrun`` event) if a measurement taken at ``now`` is more than
        ``tolerance`` periods after the last tick: the state it reads is not the tick's."""
        if self._last_tick is None:
            return False
        late = now - self._last_tick
        if late <= self.tolerance * self.period:
            return False
        self.recorder.event("overrun", late=round(late, 4), missed=0, at="measure")
        return True


class Failsafes:
    """Who holds this step and who lands, from the links' health and the actions.

    Args:
        num_vehicles: V.
        config: the thresholds (``stale_after``, ``link_lost_after``, ``land_after``,
            ``safety_radius``).
        recorder: where counts and events go.

    Attributes:
        out: ``[V]`` bool, vehicles landed or landing (they get no setpoints).
    """

    def __init__(self, num_vehicles: int, config: MAVLinkConfig, recorder: EventRecorder) -> None:
        self.num_vehicles = num_vehicles
        self.config = config
        self.recorder = recorder
        self.out = torch.zeros(num_vehicles, dtype=torch.bool)
        self._lost_since: list[float | None] = [None] * num_vehicles
        self._landing_acked = [False] * num_vehicles

    def active(self) -> torch.Tensor:
        """``[V]`` bool: vehicles still flying the mission (not landing or lost)."""
        return ~self.out

    def check(
        self,
        links: Sequence[VehicleLink],
        now: float,
        action: torch.Tensor,
        ages: torch.Tensor,
        in_play: torch.Tensor,
    ) -> torch.Tensor:
        """``[V]`` bool: who holds this step for stale telemetry, a lost link, a bad action or
        being out of play (``in_play``); lands the vehicles lost for too long.

        Args:
            links: the vehicles' links.
            now: the monotonic time of the step.
            action: ``[V, dim]`` actions (NaN kept).
            ages: ``[V]`` telemetry ages (s).
            in_play: ``[V]`` bool, agents the scenario still has in play.
        """
        cfg = self.config
        m = mavutil().mavlink
        silent = torch.tensor(
            [now - (link.last_message or -math.inf) for link in links], dtype=torch.float64
        )
        lost = silent > cfg.link_lost_after
        stale = (ages > cfg.stale_after) & ~lost
        nonfinite = ~torch.isfinite(action).all(-1)
        active = self.active()
        self.recorder.flag("stale", stale & active, age=ages)
        self.recorder.flag("nonfinite", nonfinite & active)
        for v in range(self.num_vehicles):
            if not lost[v]:
                if self._lost_since[v] is not None:
                    self.recorder.event("link_back", v)
                self._lost_since[v] = None
                continue
            if self._lost_since[v] is None:
                self._lost_since[v] = now
                self.recorder.event("link_lost", v, silent=round(float(silent[v]), 4))
            if now - self._lost_since[v] > cfg.land_after and not self._landing_acked[v]:
                if not self.out[v]:
                    self.out[v] = True
                    self.recorder.event("land", v, after=round(now - self._lost_since[v], 4))
                links[v].command(m.MAV_CMD_NAV_LAND)
        for v in torch.nonzero(self.out).flatten().tolist():  # resend land until acknowledged
            link = links[v]
            if link.acks.get(m.MAV_CMD_NAV_LAND) == m.MAV_RESULT_ACCEPTED:
                self._landing_acked[v] = True
            elif not lost[v]:
                link.command(m.MAV_CMD_NAV_LAND)
        return stale | lost | nonfinite | ~in_play

    def closing_pairs(
        self, here: torch.Tensor, setpoint: torch.Tensor, hold: torch.Tensor
    ) -> torch.Tensor:
        """``[V]`` bool: vehicles in a pair closer than the safety radius whose setpoints close in."""
        if self.config.safety_radius <= 0 or self.num_vehicles < 2:
            return torch.zeros(self.num_vehicles, dtype=torch.bool)
        goal = torch.where(hold.unsqueeze(-1), here, setpoint)
        now_d = pairwise_distance(here)  # [V, V]
        next_d = pairwise_distance(goal)
        eye = torch.eye(self.num_vehicles, dtype=torch.bool)
        close = (now_d < self.config.safety_radius) & (next_d < now_d) & ~eye
        close &= self.active().unsqueeze(0) & self.active().unsqueeze(1)
        flagged = close.any(-1)
        for v in torch.nonzero(flagged).flatten().tolist():
            others = torch.nonzero(close[v]).flatten().tolist()
            self.recorder.event(
                "safety", v, too_close=others, distance=round(float(now_d[v, others].min()), 4)
            )
        return flagged
