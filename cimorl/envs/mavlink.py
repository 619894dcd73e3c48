"""Real vehicles over MAVLink: a TorchRL face of a scenario whose motion is measured, not simulated.

:class:`MAVLinkSwarmEnv` has the keys and specs of the simulated scenario it mirrors (batch
``[]``), so a policy trained in simulation acts on it unchanged. Per step (20 Hz by default) it
sends each vehicle a ``SET_POSITION_TARGET_LOCAL_NED`` position setpoint from the action, waits
for the next tick of a monotonic clock, reads every vehicle's latest ``LOCAL_POSITION_NED`` and
builds observations and rewards with the scenario's own :meth:`~cimorl.envs.scenario.Scenario.events`
and :meth:`~cimorl.envs.scenario.Scenario.outputs` on the measured positions.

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
offset being the smallest ``receive time - time_boot_ms`` seen (no TIMESYNC). With
``local_state=True`` every group's ``(group, "local_state")`` (what each vehicle knows of the
world, for a decentralised expert) is written from the measured state too.

The I/O loops over vehicles (one socket each); the maths (mapping, failsafes, pair distances,
observations) is batched.

The env composes three collaborators: :class:`~cimorl.envs.mavlink_swarm.Swarm` (the links,
the ACK-checked start-up, the shut-down), :class:`~cimorl.envs.mavlink_safety.Failsafes` (who
holds, who lands) with :class:`~cimorl.envs.mavlink_safety.EventRecorder` (events, counters, the
flight log) and :class:`~cimorl.envs.mavlink_safety.TickClock` (the ``rate_hz`` grid).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Unbounded
from torchrl.envs import EnvBase

from cimorl.envs.flight_log import FlightLog
from cimorl.envs.mavlink_link import (
    POSITION_ONLY,
    ArenaBox,
    MAVLinkConfig,
    MAVLinkStartupError,
    VehicleLink,
)
from cimorl.envs.mavlink_safety import EventRecorder, Failsafes, TickClock
from cimorl.envs.mavlink_swarm import Swarm
from cimorl.envs.scenario import Scenario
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
        scenario: a :class:`~cimorl.envs.scenario.Scenario`, or ``"resource"`` /
            ``"attack_defend"`` with the scenario's options as keyword arguments.
        connections: one pymavlink connection string per vehicle (vehicle order: group-major);
            default ``udpin:{host}:{base_port + v}``.
        arena: the arena ↔ NED map.
        config: timing, start-up and failsafe settings.
        seed: seed of the env's generator (episode starts).
        log: path of the flight log (JSON lines, :mod:`cimorl.envs.flight_log`), or ``None``.
        logger: a TorchRL ``Logger``: per-step period, holds and telemetry age as scalars.
        local_state: also write each group's ``(g, "local_state")`` ``[n, ...]``
            (:meth:`~cimorl.envs.scenario.Scenario.local_state` of the measured state: what each
            vehicle knows of the world, for a decentralised expert; ignored by a scenario without
            one). Off by default, as on the simulated face.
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
        local_state: bool = False,
        **options: Any,
    ) -> None:
        super().__init__(batch_size=torch.Size([]), device=device)
        self.scenario = sc = _scenario(scenario, options)
        self.local_state = bool(local_state) and bool(sc.local_state_leaves)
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
        self._state: TensorDict | None = None
        self._boot = time.monotonic()
        log_file = None
        if log is not None:
            log_file = FlightLog(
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
        #: events and failsafe counters (and the flight log)
        self.recorder = EventRecorder(self._boot, log_file)
        self.counters: dict[str, int] = self.recorder.counters
        self.events: list[dict[str, Any]] = self.recorder.events
        #: the ``rate_hz`` grid of the steps and its measured periods
        self.clock = TickClock(self.period, self.recorder, self.config.tick_tolerance)
        self.periods: list[float] = self.clock.periods  # measured tick-to-tick periods (s)
        #: who holds, who lands
        self.failsafes = Failsafes(self.num_vehicles, self.config, self.recorder)
        #: the vehicles' links, the start-up handshake and the shut-down
        self.swarm = Swarm(connections, self.config, self.geofence, self.recorder)
        self.busy: list[float] = []  # per step: seconds of work (I/O, failsafes, observations)
        self.simulator = None  # set by with_simulator
        self.logger = logger
        self._make_specs()
        self.swarm.connect()  # ports bound now: nothing the vehicles send from here on is lost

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
        obs, act, rew, done = scenario_specs(self.scenario, (), self.device, self.local_state)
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

    @property
    def out(self) -> torch.Tensor:
        """``[V]`` bool: vehicles landed or landing (they get no setpoints)."""
        return self.failsafes.out

    def _start_up(self) -> None:
        """Connect, wait for every HEARTBEAT, set the mode, arm, take off (ACK-checked)."""
        altitude = -float(self.arena.center[2]) if self.config.takeoff else None
        self.swarm.start_up(altitude)
        self.recorder.event("started", vehicles=self.num_vehicles)

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        sc = self.scenario
        given = tensordict.get("state", None) if tensordict is not None else None
        if not self.swarm.started:
            try:
                self._start_up()
            except BaseException:
                self.swarm.shutdown()
                raise
        if given is not None:
            sc.validate_state(given, f"{type(self).__name__}.reset")
            state = given.clone()
        else:
            state = sc.reset((), self._generator)
        state = self._fly_to(state)
        self._state = state
        self.clock.restart()  # the 20 Hz grid starts at the episode's first step
        self.recorder.write("reset", state=state)
        holding = ~self.failsafes.active()
        out = sc.observation_from_state(state)
        self._write_local_state(out, state, {g: out[g, "observation"] for g in sc.group_names})
        return self._output(state, out, holding, False)

    def _fly_to(self, state: TensorDict) -> TensorDict:
        """Fly every active vehicle to ``state``'s positions; the state with the measured motion."""
        dim = self.scenario.dim
        target = self.swarm.fenced(self.arena.to_ned(state["pos"].reshape(-1, dim)))
        tolerance = self.config.start_tolerance * self.arena.scale
        deadline = time.monotonic() + self.config.start_timeout
        while True:
            active = self.failsafes.active()
            self.swarm.send(target, active)
            time.sleep(self.period)
            now = self.swarm.poll()
            ned = self.swarm.measured()
            far = (ned[:, :3] - target).norm(dim=-1) > tolerance
            if not bool((far & active).any()):
                break
            if now > deadline:
                self.recorder.event(
                    "start_not_reached", vehicles=torch.nonzero(far & active).flatten()
                )
                break
        ned = self.swarm.measured()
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

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        sc = self.scenario
        prev = self._state
        if prev is None:
            raise RuntimeError("step() called before reset()")
        entered = time.monotonic()
        action = self._actions(tensordict)  # [V, dim], NaN kept for the failsafe
        if sc.guarded:  # the vehicles' own guard (keep_range), from the measured state
            action = self._guarded(prev, action)
        now = self.swarm.poll()
        measured = self.swarm.measured()  # [V, 6]
        here = measured[:, :3]
        hold = self.failsafes.check(  # [V] bool, events logged
            self.swarm.links, now, action, self.swarm.ages(now), self._in_play()
        )
        wanted = self.arena.to_ned(torch.nan_to_num(action).clamp(-1.0, 1.0))  # [V, 3]
        fenced = self.swarm.fenced(wanted)
        outside = (fenced != wanted).any(-1) & ~hold
        self.recorder.flag("geofence", outside, setpoint=wanted)
        hold |= self.failsafes.closing_pairs(here, fenced, hold)
        setpoint = torch.where(hold.unsqueeze(-1), self.swarm.fenced(here), fenced)
        active = self.failsafes.active()
        self.swarm.send(setpoint, active)
        overrun = self.clock.wait()
        now = self.swarm.poll()
        ned = self.swarm.measured()
        if not overrun:  # one event per missed tick: a measurement taken off its tick
            overrun = self.clock.late(time.monotonic())
        moved = self._arena_motion(ned, prev["step_count"] + 1)
        state = sc.events(prev, moved)
        obs, adj, rew = sc.outputs(prev, state)
        self._state = state
        out = sc.observation_from_state(state, computed=(obs, adj))
        for g in sc.group_names:
            out.set((g, "reward"), rew[g])
        self._write_local_state(out, state, obs)
        held = hold | ~active
        result = self._output(state, out, held, overrun, now)
        self.busy.append(time.monotonic() - entered - self.clock.slept)
        if self.recorder.log is not None:
            self.recorder.write(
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
                "mavlink/max_telemetry_age", float(self.swarm.ages(now).max()), step=step
            )
            if self.periods:
                self.logger.log_scalar("mavlink/period", self.periods[-1], step=step)
        return result

    def _write_local_state(self, out: TensorDict, state: TensorDict, obs) -> None:
        """``(g, "local_state")`` of the measured ``state`` into ``out`` (with ``local_state``)."""
        if self.local_state:
            for g, local in self.scenario.local_state(state, obs).items():
                out.set((g, "local_state"), local)

    def _in_play(self) -> torch.Tensor:
        """``[V]`` bool: the agents the scenario still has in play (all without an agent mask)."""
        mask = self.scenario.agent_mask(self._state)
        if mask is None:
            return torch.ones(self.num_vehicles, dtype=torch.bool)
        return torch.cat([mask[g].reshape(-1) for g in self.scenario.group_names])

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

    def _guarded(self, state: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        """``Scenario.guard`` on the stacked actions ``[V, dim]`` of one state (group-major)."""
        sc = self.scenario
        n, dtype = sc.group_size, state["pos"].dtype
        groups = {g: action[i * n : (i + 1) * n].to(dtype) for i, g in enumerate(sc.group_names)}
        kept = sc.guard(state, groups)
        return torch.cat([kept[g].to(action.dtype) for g in sc.group_names], 0)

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
        ages = self.swarm.ages(time.monotonic() if now is None else now).float()
        for i, g in enumerate(self.scenario.group_names):
            out.set((g, "holding"), holding[i * n : (i + 1) * n].clone())
            out.set((g, "telemetry_age"), ages[i * n : (i + 1) * n].clone())
        out.set("overrun", torch.tensor([overrun]))
        if bool(self.out.all()):
            out.set("terminated", torch.ones(1, dtype=torch.bool))
            out.set("done", torch.ones(1, dtype=torch.bool))
        return out

    # ------------------------------------------------------------------ shut-down
    def close(self, *, raise_if_closed: bool = True) -> None:
        """Land or hold every vehicle, close the sockets, the log and an owned simulator."""
        if hasattr(self, "swarm"):  # a constructor that failed early has none
            self.swarm.shutdown()
            self.recorder.close()
        if getattr(self, "simulator", None) is not None:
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
        if not self.swarm.started:
            raise RuntimeError("command() needs a started swarm: call reset() first")
        if not 0 <= vehicle < self.num_vehicles:
            raise ValueError(f"vehicle must lie in 0..{self.num_vehicles - 1}, got {vehicle}")
        timeout = self.config.ack_timeout if timeout is None else timeout
        return self.swarm.command(vehicle, command, *params, timeout=timeout)

    def status(self) -> dict[str, Any]:
        """Counters of failsafes and ignored messages, and the measured loop periods."""
        return {
            "failsafes": dict(self.counters),
            "ignored": self.swarm.ignored(),
            "periods": list(self.periods),
            "busy": list(self.busy),
        }


_ENV_KWARGS = {
    "connections",
    "base_port",
    "host",
    "arena",
    "config",
    "log",
    "logger",
    "device",
    "local_state",
}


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
