"""Real vehicles over MAVLink: a TorchRL face of a scenario whose motion is measured, not simulated.

:class:`MAVLinkSwarmEnv` has the keys and specs of the simulated scenario it mirrors (batch
``[]``), so a policy trained in simulation acts on it unchanged. Per step (20 Hz by default) it
sends each vehicle a ``SET_POSITION_TARGET_LOCAL_NED`` position setpoint from the action, waits
for the next tick of a monotonic clock, reads every vehicle's latest ``LOCAL_POSITION_NED`` and
builds observations and rewards with the scenario's own :meth:`~cimorl.envs._common.Scenario.events`
and :meth:`~cimorl.envs._common.Scenario.outputs` on the measured positions.

Axes: the arena is the scenario's normalised box ``[-1, 1]^dim``; :class:`ArenaBox` maps arena
``x`` to north, ``y`` to east and (3-D) ``z`` to up, ``metres = center + scale * arena``; a 2-D
arena flies at the centre's altitude. Vehicle ``v`` is agent ``v % n`` of group ``v // n``.

Failsafes (each logged as an event and counted in :attr:`MAVLinkSwarmEnv.counters`; none raises):

* telemetry older than ``stale_after`` s → that vehicle holds its last measured position;
* no message at all for ``link_lost_after`` s → hold, then after ``land_after`` more seconds a
  ``MAV_CMD_NAV_LAND`` is sent (repeated until acknowledged) and the vehicle leaves the mission;
* setpoints outside the geofence (default: the arena box) are clamped to it;
* two vehicles closer than ``safety_radius`` m whose setpoints would bring them closer → both hold;
* a NaN / inf action → that vehicle holds; an agent the scenario takes out of play holds;
* malformed (``BAD_DATA``), unknown (``UNKNOWN_*``), foreign (another system id) and
  out-of-order (non-increasing ``time_boot_ms``) messages are ignored and counted.

Holding = a position setpoint at the vehicle's last measured position. Every step reports
``(group, "holding")`` and ``(group, "telemetry_age")`` per agent and ``"overrun"`` (the step
missed its tick). Telemetry age uses the vehicle's clock: ``now - (offset + time_boot_ms)``, the
offset being the smallest ``receive time - time_boot_ms`` seen (no TIMESYNC).

The I/O loops over vehicles (one socket each); the maths (mapping, failsafes, pair distances,
observations) is batched.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Unbounded
from torchrl.envs import EnvBase

from cimorl.envs._common import Scenario, pairwise_distance
from cimorl.envs.flight_log import FlightLog
from cimorl.envs.mavlink_link import (
    POSITION_ONLY,
    ArenaBox,
    MAVLinkConfig,
    MAVLinkStartupError,
    VehicleLink,
    _mavutil,
)
from cimorl.envs.torchrl_env import scenario_specs

__all__ = [
    "POSITION_ONLY",
    "ArenaBox",
    "MAVLinkConfig",
    "MAVLinkStartupError",
    "MAVLinkSwarmEnv",
    "VehicleLink",
]

#: the scenario names the env knows (``scenario=``), as (module, scenario class, config class)
SCENARIOS = {
    "resource": (
        "cimorl.envs.resource",
        "ResourceAssignmentScenario",
        "ResourceAssignmentConfig",
    ),
    "attack_defend": ("cimorl.envs.attack_defend", "AttackDefendScenario", "AttackDefendConfig"),
}


def _scenario(scenario: Scenario | str, options: Mapping[str, Any]) -> Scenario:
    """The scenario object of ``scenario=`` (an instance, or a name of :data:`SCENARIOS`)."""
    if isinstance(scenario, Scenario):
        if options:
            raise ValueError(
                f"MAVLinkSwarmEnv: scenario options {sorted(options)} given with a Scenario "
                "instance; configure the instance instead"
            )
        return scenario
    if scenario not in SCENARIOS:
        raise ValueError(
            f"MAVLinkSwarmEnv: unknown scenario {scenario!r}; known: {sorted(SCENARIOS)} "
            "(or pass a Scenario instance)"
        )
    import importlib

    from cimorl.envs._common import config_from_kwargs

    module_name, cls_name, config_name = SCENARIOS[scenario]
    module = importlib.import_module(module_name)
    config = config_from_kwargs(getattr(module, config_name), dict(options), "MAVLinkSwarmEnv")
    return getattr(module, cls_name)(config)


class MAVLinkSwarmEnv(EnvBase):
    """A scenario flown by MAVLink vehicles: the simulated scenario's keys, batch size ``[]``.

    Start-up happens at the first ``reset``: a HEARTBEAT from every vehicle, then
    ``MAV_CMD_DO_SET_MODE`` (``custom_mode``), arming and (optionally) take-off through
    COMMAND_LONG, each checked against its COMMAND_ACK; any vehicle that is not ready stops the
    start-up with a :class:`MAVLinkStartupError` naming it (the vehicles already armed are landed
    first). Each ``reset`` flies the vehicles to the episode's start (sampled by the scenario, or
    the ``"state"`` given to ``reset``) and takes the measured positions as the state.

    ``close()`` (also on ``with`` exit) lands every vehicle (``shutdown="hold"``: holds) and
    closes the sockets; an env built by :meth:`with_simulator` then stops its simulator.

    Args:
        scenario: a :class:`~cimorl.envs._common.Scenario`, or ``"resource"`` /
            ``"attack_defend"`` with the scenario's options as keyword arguments.
        connections: one pymavlink connection string per vehicle (vehicle order: group-major);
            default ``udpin:{host}:{base_port + v}``.
        arena: the arena ↔ NED map.
        config: timing, start-up and failsafe settings.
        seed: seed of the env's generator (episode starts).
        log: path of the flight log (JSON lines, :mod:`cimorl.envs.flight_log`), or ``None``.
        logger: a TorchRL ``Logger``: per-step period, holds and telemetry age as scalars.
    """

    #: real-time vehicles: two rollouts with the same seed are not bit-identical
    deterministic = False

    def __init__(
        self,
        scenario: Scenario | str = "resource",
        connections: Sequence[str] | None = None,
        *,
        base_port: int = 14550,
        host: str = "127.0.0.1",
        arena: ArenaBox | None = None,
        config: MAVLinkConfig | None = None,
        seed: int | None = None,
        log: Path | str | None = None,
        logger: Any = None,
        device: torch.device | str = "cpu",
        **options: Any,
    ) -> None:
        super().__init__(batch_size=torch.Size([]), device=device)
        self.scenario = sc = _scenario(scenario, options)
        self.arena = arena or ArenaBox()
        self.config = config or MAVLinkConfig()
        self._pos_shape = tuple(sc.state_leaves["pos"].shape)  # (..., dim), group-major
        self.num_vehicles = math.prod(self._pos_shape[:-1])
        if connections is None:
            connections = [f"udpin:{host}:{base_port + v}" for v in range(self.num_vehicles)]
        connections = list(connections)
        if len(connections) != self.num_vehicles:
            raise ValueError(
                f"MAVLinkSwarmEnv: {len(connections)} connection(s) given, the scenario has "
                f"{self.num_vehicles} agents ({len(sc.group_names)} group(s) x {sc.group_size})"
            )
        self.connections = connections
        low, high = (
            self.arena.bounds(sc.dim) if self.config.geofence is None else self.config.geofence
        )
        self.geofence = (torch.as_tensor(low).double(), torch.as_tensor(high).double())
        self.period = 1.0 / self.config.rate_hz
        self._generator = torch.Generator().manual_seed(
            int(torch.randint(0, 2**62, ())) if seed is None else seed
        )
        self._links: list[VehicleLink] = []
        self._started = False
        self._state: TensorDict | None = None
        self._lost_since: list[float | None] = [None] * self.num_vehicles
        self.out = torch.zeros(
            self.num_vehicles, dtype=torch.bool
        )  # landed / landing: no setpoints
        self._landing_acked = [False] * self.num_vehicles
        self._next_tick: float | None = None
        self._last_tick: float | None = None
        self._boot = time.monotonic()
        self.counters: dict[str, int] = {
            k: 0
            for k in ("stale", "link_lost", "land", "geofence", "safety", "nonfinite", "overrun")
        }
        self.events: list[dict[str, Any]] = []
        self._ignored: dict[str, int] = {}  # message counts of closed links
        self._flags: dict[str, torch.Tensor] = {}  # per-vehicle failsafe flags of the last step
        self.periods: list[float] = []  # measured tick-to-tick periods (s)
        self.busy: list[float] = []  # per step: seconds of work (I/O, failsafes, observations)
        self._slept = 0.0
        self.simulator = None  # set by with_simulator
        self.logger = logger
        self._log = None
        if log is not None:
            self._log = FlightLog(
                log,
                {
                    "scenario": type(sc).__name__,
                    "scenario_config": _config_dict(sc),
                    "connections": connections,
                    "arena": asdict(self.arena),
                    "config": asdict(self.config),
                    "objectives": list(sc.objective_names),
                },
            )
        self._make_specs()
        self._connect()  # ports bound now: nothing the vehicles send from here on is lost

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def with_simulator(
        cls, scenario: Scenario | str = "resource", *, seed: int = 0, **kwargs: Any
    ) -> MAVLinkSwarmEnv:
        """An env flying a :class:`~cimorl.sim.mavlink_vehicle.SimulatedSwarm` on free loopback
        ports, its vehicles hovering at the first episode's start (``close`` stops it too)."""
        from cimorl.sim.mavlink_vehicle import SimulatedSwarm, free_ports

        options = {k: kwargs.pop(k) for k in list(kwargs) if k not in _ENV_KWARGS}
        sc = _scenario(scenario, options)
        count = math.prod(sc.state_leaves["pos"].shape[:-1])
        env = None
        try:
            base = free_ports(count)
            env = cls(sc, seed=seed, base_port=base, **kwargs)
            first = env.scenario.reset((), _clone(env._generator))
            start = env.arena.to_ned(first["pos"].reshape(-1, env.scenario.dim))
            env.simulator = SimulatedSwarm(env.num_vehicles, base, start=start).start()
        except BaseException:
            if env is not None:
                env.close()
            raise
        return env

    def _make_specs(self) -> None:
        obs, act, rew, done = scenario_specs(self.scenario, (), self.device)
        n = self.scenario.group_size
        for g in self.scenario.group_names:
            obs[g, "holding"] = Binary(n=n, shape=(n,), dtype=torch.bool, device=self.device)
            obs[g, "telemetry_age"] = Unbounded(shape=(n,), device=self.device)
        obs["overrun"] = Binary(n=1, shape=(1,), dtype=torch.bool, device=self.device)
        self.observation_spec, self.action_spec, self.reward_spec, self.done_spec = (
            obs,
            act,
            rew,
            done,
        )

    @property
    def state(self) -> TensorDict | None:
        """The current scenario state (measured positions)."""
        return self._state

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._generator.manual_seed(seed)

    # ------------------------------------------------------------------ I/O helpers
    def _ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000) % 2**32

    def _poll(self) -> float:
        now = time.monotonic()
        for link in self._links:
            link.poll(now)
        return now

    def _measured(self) -> torch.Tensor:
        """``[V, 6]`` latest NED position and velocity of every vehicle."""
        return torch.stack([link.ned for link in self._links])

    def _event(
        self, kind: str, vehicle: int | None = None, *, count: bool = True, **detail: Any
    ) -> None:
        """Record (and log) one event; ``count``: add it to :attr:`counters` too."""
        record = {"t": round(time.monotonic() - self._boot, 4), "event": kind, **detail}
        if vehicle is not None:
            record["vehicle"] = vehicle
        self.events.append(record)
        if count and kind in self.counters:
            self.counters[kind] += 1
        if self._log is not None:
            self._log.write("event", **record)

    def _flag(self, kind: str, mask: torch.Tensor, **detail: torch.Tensor) -> None:
        """Count ``mask``'s vehicle-steps under ``kind``; log an event where a condition starts
        (a vehicle that stays stale for 10 steps is one event and 10 counts)."""
        self.counters[kind] += int(mask.sum())
        before = self._flags.get(kind)
        onset = mask if before is None else mask & ~before
        self._flags[kind] = mask.clone()
        for v in torch.nonzero(onset).flatten().tolist():
            values = {k: _plain_value(x[v]) for k, x in detail.items()}
            self._event(kind, v, count=False, **values)

    def _await_acks(
        self, vehicles: set[int], command: int, *params: float
    ) -> tuple[dict[int, int], set[int]]:
        """Send ``command`` to ``vehicles``, resent every 0.25 s until each answers (``IN_PROGRESS``
        waits on) or ``ack_timeout`` passes: ``({vehicle: MAV_RESULT}, unanswered)``."""
        m = _mavutil().mavlink
        pending, results = set(vehicles), {}
        deadline = time.monotonic() + self.config.ack_timeout
        resend, tries = 0.0, 0
        while pending and time.monotonic() < deadline:
            if time.monotonic() >= resend:
                for v in pending:
                    self._links[v].command(command, *params, confirmation=min(tries, 255))
                tries += 1
                resend = time.monotonic() + 0.25
            time.sleep(0.005)
            self._poll()
            for v in list(pending):
                result = self._links[v].acks.get(command)
                if result is not None and result != m.MAV_RESULT_IN_PROGRESS:
                    results[v] = result
                    pending.discard(v)
        return results, pending

    def _command_all(self, what: str, command: int, *params: float) -> None:
        """Send ``command`` to every vehicle and require an ACCEPTED ack from each."""
        m = _mavutil().mavlink
        results, unanswered = self._await_acks(set(range(len(self._links))), command, *params)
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
            lines = "; ".join(f"{self._links[v].name()} {why}" for v, why in sorted(failed.items()))
            raise MAVLinkStartupError(f"MAVLinkSwarmEnv start-up: {lines}")

    def _connect(self) -> None:
        """Open one connection per vehicle (a ``udpin`` one binds its port now)."""
        mavutil = _mavutil()
        try:
            for v, connection in enumerate(self.connections):
                try:
                    link = mavutil.mavlink_connection(
                        connection, source_system=255, dialect="common"
                    )
                except Exception as err:
                    raise MAVLinkStartupError(
                        f"MAVLinkSwarmEnv: vehicle {v} ({connection}) cannot be opened: {err}"
                    ) from err
                self._links.append(VehicleLink(v, connection, link))
        except BaseException:
            self._shutdown()
            raise

    def _start_up(self) -> None:
        """Connect, wait for every HEARTBEAT, set the mode, arm, take off (ACK-checked)."""
        m = _mavutil().mavlink
        if not self._links:
            self._connect()
        deadline = time.monotonic() + self.config.heartbeat_timeout
        while time.monotonic() < deadline:
            self._poll()
            if all(link.system is not None for link in self._links):
                break
            time.sleep(0.01)
        silent = [link.name() for link in self._links if link.system is None]
        if silent:
            raise MAVLinkStartupError(
                f"MAVLinkSwarmEnv start-up: no HEARTBEAT within {self.config.heartbeat_timeout} s "
                f"from {', '.join(silent)}"
            )
        flag = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self._command_all("set mode", m.MAV_CMD_DO_SET_MODE, flag, self.config.custom_mode)
        self._command_all("arm", m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if self.config.takeoff:
            altitude = -float(self.arena.center[2])
            self._command_all("take-off", m.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, altitude)
        deadline = time.monotonic() + self.config.heartbeat_timeout
        while time.monotonic() < deadline and any(link.boot_ms is None for link in self._links):
            time.sleep(0.01)
            self._poll()
        quiet = [link.name() for link in self._links if link.boot_ms is None]
        if quiet:
            raise MAVLinkStartupError(
                f"MAVLinkSwarmEnv start-up: no LOCAL_POSITION_NED from {', '.join(quiet)}"
            )
        self._started = True
        self._event("started", vehicles=self.num_vehicles)

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        sc = self.scenario
        given = tensordict.get("state", None) if tensordict is not None else None
        if not self._started:
            try:
                self._start_up()
            except BaseException:
                self._shutdown()
                raise
        if given is not None:
            sc.validate_state(given, f"{type(self).__name__}.reset")
            state = given.clone()
        else:
            state = sc.reset((), self._generator)
        state = self._fly_to(state)
        self._state = state
        self._next_tick = None  # the 20 Hz grid starts at the episode's first step
        self._last_tick = None
        if self._log is not None:
            self._log.write("reset", state=state)
        holding = ~self._active()
        return self._output(state, sc.observation_from_state(state), holding, False)

    def _fly_to(self, state: TensorDict) -> TensorDict:
        """Fly every active vehicle to ``state``'s positions; the state with the measured motion."""
        dim = self.scenario.dim
        target = self._fenced(self.arena.to_ned(state["pos"].reshape(-1, dim)))
        tolerance = self.config.start_tolerance * self.arena.scale
        deadline = time.monotonic() + self.config.start_timeout
        while True:
            self._send(target, self._active())
            time.sleep(self.period)
            now = self._poll()
            ned = self._measured()
            far = (ned[:, :3] - target).norm(dim=-1) > tolerance
            if not bool((far & self._active()).any()):
                break
            if now > deadline:
                self._event(
                    "start_not_reached", vehicles=torch.nonzero(far & self._active()).flatten()
                )
                break
        ned = self._measured()
        moved = self._arena_motion(ned, state["step_count"])
        state = state.clone()
        state["pos"], state["vel"] = moved["pos"], moved["vel"]
        return state

    def _arena_motion(self, ned: torch.Tensor, step_count: torch.Tensor) -> TensorDict:
        """``{"pos", "vel", "step_count"}`` in arena units (positions clamped to the arena)."""
        dim, dtype = self.scenario.dim, self.scenario.state_leaves["pos"].dtype
        pos = self.arena.from_ned(ned[:, :3], dim).clamp(-1.0, 1.0)
        vel = self.arena.from_ned(ned[:, 3:], dim, velocity=True)
        return TensorDict(
            {
                "pos": pos.to(dtype).reshape(self._pos_shape),
                "vel": vel.to(dtype).reshape(self._pos_shape),
                "step_count": step_count,
            },
            batch_size=[],
        )

    def _active(self) -> torch.Tensor:
        """``[V]`` bool: vehicles still flying the mission (not landing or lost)."""
        return ~self.out

    def _fenced(self, ned: torch.Tensor) -> torch.Tensor:
        low, high = self.geofence
        return torch.maximum(torch.minimum(ned, high), low)

    def _send(self, ned: torch.Tensor, active: torch.Tensor) -> None:
        ms = self._ms()
        for v in torch.nonzero(active).flatten().tolist():
            self._links[v].setpoint(ned[v].tolist(), ms)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        sc = self.scenario
        prev = self._state
        if prev is None:
            raise RuntimeError("step() called before reset()")
        entered = time.monotonic()
        action = self._actions(tensordict)  # [V, dim], NaN kept for the failsafe
        now = self._poll()
        measured = self._measured()  # [V, 6]
        here = measured[:, :3]
        hold = self._failsafes(now, action)  # [V] bool, events logged
        wanted = self.arena.to_ned(torch.nan_to_num(action).clamp(-1.0, 1.0))  # [V, 3]
        fenced = self._fenced(wanted)
        outside = (fenced != wanted).any(-1) & ~hold
        self._flag("geofence", outside, setpoint=wanted)
        hold |= self._closing_pairs(here, fenced, hold)
        setpoint = torch.where(hold.unsqueeze(-1), self._fenced(here), fenced)
        active = self._active()
        self._send(setpoint, active)
        overrun = self._wait_for_tick()
        now = self._poll()
        ned = self._measured()
        moved = self._arena_motion(ned, prev["step_count"] + 1)
        state = sc.events(prev, moved)
        obs, adj, rew = sc.outputs(prev, state)
        self._state = state
        out = sc.observation_from_state(state, computed=(obs, adj))
        for g in sc.group_names:
            out.set((g, "reward"), rew[g])
        held = hold | ~active
        result = self._output(state, out, held, overrun, now)
        self.busy.append(time.monotonic() - entered - self._slept)
        if self._log is not None:
            self._log.write(
                "step",
                step=int(state["step_count"]),
                t=round(now - self._boot, 4),
                period=self.periods[-1] if self.periods else None,
                overrun=overrun,
                ned=ned,
                pos=moved["pos"],
                vel=moved["vel"],
                action=action,
                setpoint=setpoint,
                holding=held,
                reward={g: rew[g] for g in sc.group_names},
            )
        if self.logger is not None:
            step = int(state["step_count"])
            self.logger.log_scalar("mavlink/holding", float(held.sum()), step=step)
            self.logger.log_scalar(
                "mavlink/max_telemetry_age", float(self._ages(now).max()), step=step
            )
            if self.periods:
                self.logger.log_scalar("mavlink/period", self.periods[-1], step=step)
        return result

    def _actions(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Every group's action stacked ``[V, dim]`` (group-major); shapes and dtypes checked."""
        sc = self.scenario
        rows = []
        for g in sc.group_names:
            action = tensordict.get((g, "action"), None)
            expected = (sc.group_size, sc.dim)
            if not isinstance(action, torch.Tensor) or tuple(action.shape) != expected:
                got = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action)
                raise ValueError(
                    f"action {(g, 'action')!r} must be a tensor of shape {expected}, got {got}"
                )
            if not action.is_floating_point():
                raise ValueError(
                    f"action {(g, 'action')!r} must be floating point, got {action.dtype}"
                )
            rows.append(action.detach().double().cpu())
        return torch.cat(rows, 0)

    def _ages(self, now: float) -> torch.Tensor:
        return torch.tensor([link.age(now) for link in self._links], dtype=torch.float64)

    def _failsafes(self, now: float, action: torch.Tensor) -> torch.Tensor:
        """``[V]`` bool: who holds this step for stale telemetry, a lost link or a bad action;
        lands the vehicles lost for too long."""
        cfg = self.config
        m = _mavutil().mavlink
        ages = self._ages(now)
        silent = torch.tensor(
            [now - (link.last_message or -math.inf) for link in self._links], dtype=torch.float64
        )
        lost = silent > cfg.link_lost_after
        stale = (ages > cfg.stale_after) & ~lost
        nonfinite = ~torch.isfinite(action).all(-1)
        mask = self.scenario.agent_mask(self._state)
        if mask is None:
            in_play = torch.ones(self.num_vehicles, dtype=torch.bool)
        else:
            in_play = torch.cat([mask[g].reshape(-1) for g in self.scenario.group_names])
        active = self._active()
        self._flag("stale", stale & active, age=ages)
        self._flag("nonfinite", nonfinite & active)
        for v in range(self.num_vehicles):
            if not lost[v]:
                if self._lost_since[v] is not None:
                    self._event("link_back", v)
                self._lost_since[v] = None
                continue
            if self._lost_since[v] is None:
                self._lost_since[v] = now
                self._event("link_lost", v, silent=round(float(silent[v]), 4))
            if now - self._lost_since[v] > cfg.land_after and not self._landing_acked[v]:
                link = self._links[v]
                if not self.out[v]:
                    self.out[v] = True
                    self._event("land", v, after=round(now - self._lost_since[v], 4))
                link.command(m.MAV_CMD_NAV_LAND)
        for v in torch.nonzero(self.out).flatten().tolist():  # resend land until acknowledged
            link = self._links[v]
            if link.acks.get(m.MAV_CMD_NAV_LAND) == m.MAV_RESULT_ACCEPTED:
                self._landing_acked[v] = True
            elif not lost[v]:
                link.command(m.MAV_CMD_NAV_LAND)
        return stale | lost | nonfinite | ~in_play

    def _closing_pairs(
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
        close &= self._active().unsqueeze(0) & self._active().unsqueeze(1)
        flagged = close.any(-1)
        for v in torch.nonzero(flagged).flatten().tolist():
            others = torch.nonzero(close[v]).flatten().tolist()
            self._event(
                "safety", v, too_close=others, distance=round(float(now_d[v, others].min()), 4)
            )
        return flagged

    def _wait_for_tick(self) -> bool:
        """Sleep until the next tick of the ``rate_hz`` grid; ``True`` if it was already missed."""
        now = time.monotonic()
        self._slept = 0.0
        if self._next_tick is None:
            self._next_tick = now + self.period
        overrun = now > self._next_tick
        if overrun:
            missed = math.floor((now - self._next_tick) / self.period) + 1
            self._event("overrun", late=round(now - self._next_tick, 4), missed=missed)
            self._next_tick += missed * self.period
            tick = now
        else:
            time.sleep(self._next_tick - now)
            tick = time.monotonic()
            self._slept = tick - now  # when it actually woke (its jitter is measured)
            self._next_tick += self.period
        if self._last_tick is not None:
            self.periods.append(tick - self._last_tick)
        self._last_tick = tick
        return overrun

    def _output(
        self,
        state: TensorDict,
        out: TensorDict,
        holding: torch.Tensor,
        overrun: bool,
        now: float | None = None,
    ) -> TensorDict:
        """``out`` with the per-agent status keys; the episode ends when no vehicle flies."""
        n = self.scenario.group_size
        ages = self._ages(time.monotonic() if now is None else now).float()
        for i, g in enumerate(self.scenario.group_names):
            out.set((g, "holding"), holding[i * n : (i + 1) * n].clone())
            out.set((g, "telemetry_age"), ages[i * n : (i + 1) * n].clone())
        out.set("overrun", torch.tensor([overrun]))
        if bool(self.out.all()):
            out.set("terminated", torch.ones(1, dtype=torch.bool))
            out.set("done", torch.ones(1, dtype=torch.bool))
        return out

    # ------------------------------------------------------------------ shut-down
    def _shutdown(self) -> None:
        """Land (or hold) every vehicle, close every socket; never raises."""
        m = _mavutil().mavlink if self._links else None
        try:
            if m is not None:
                if self.config.shutdown == "land":
                    known = {v for v, link in enumerate(self._links) if link.system is not None}
                    _, unanswered = self._await_acks(known, m.MAV_CMD_NAV_LAND)
                    pending = unanswered | (set(range(len(self._links))) - known)
                    self._event("shutdown", action="land", unacknowledged=sorted(pending))
                else:
                    self._poll()
                    ned = self._measured()
                    known = torch.isfinite(ned[:, :3]).all(-1)
                    self._send(self._fenced(torch.nan_to_num(ned[:, :3])), known)
                    self._event("shutdown", action="hold")
        except Exception as err:  # the sockets are closed below whatever happened
            self._event("shutdown_error", error=repr(err))
        finally:
            for link in self._links:
                for k, c in link.counts.items():
                    self._ignored[k] = self._ignored.get(k, 0) + c
                try:
                    link.link.close()
                except Exception:
                    pass
            self._links = []
            self._started = False

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Land or hold every vehicle, close the sockets, the log and an owned simulator."""
        self._shutdown()
        if self._log is not None:
            self._log.close()
        if self.simulator is not None:
            self.simulator.close()
            self.simulator = None
        super().close(raise_if_closed=raise_if_closed)

    def __enter__(self) -> MAVLinkSwarmEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def command(
        self, vehicle: int, command: int, *params: float, timeout: float | None = None
    ) -> tuple[int | None, float]:
        """Send one COMMAND_LONG to ``vehicle`` and wait for its ACK: ``(MAV_RESULT, seconds)``.

        ``(None, timeout)`` when no ACK came within ``timeout`` (default ``ack_timeout``).
        """
        if not self._started:
            raise RuntimeError("command() needs a started swarm: call reset() first")
        if not 0 <= vehicle < self.num_vehicles:
            raise ValueError(f"vehicle must lie in 0..{self.num_vehicles - 1}, got {vehicle}")
        timeout = self.config.ack_timeout if timeout is None else timeout
        link = self._links[vehicle]
        sent = time.monotonic()
        link.command(command, *params)
        while time.monotonic() - sent < timeout:
            link.poll(time.monotonic())
            if command in link.acks:
                return link.acks[command], time.monotonic() - sent
            select.select([link.link.port], [], [], 0.001)
        return None, timeout

    def status(self) -> dict[str, Any]:
        """Counters of failsafes and ignored messages, and the measured loop periods."""
        ignored = dict(self._ignored)
        for link in self._links:
            for k, c in link.counts.items():
                ignored[k] = ignored.get(k, 0) + c
        return {
            "failsafes": dict(self.counters),
            "ignored": ignored,
            "periods": list(self.periods),
            "busy": list(self.busy),
        }


_ENV_KWARGS = {"connections", "base_port", "host", "arena", "config", "log", "logger", "device"}


def _plain_value(x: torch.Tensor) -> Any:
    """A JSON-ready value of a tensor (rounded floats)."""
    if x.is_floating_point():
        return [round(v, 4) for v in x.tolist()] if x.ndim else round(float(x), 4)
    return x.tolist()


def _clone(generator: torch.Generator) -> torch.Generator:
    twin = torch.Generator(device=generator.device)
    twin.set_state(generator.get_state())
    return twin


def _config_dict(scenario: Scenario) -> dict[str, Any]:
    config = getattr(scenario, "config", None)
    try:
        return asdict(config) if config is not None else {}
    except TypeError:
        return {}
