"""The MAVLink control loop: achieved rate, period jitter, work per step and command round trip.

Run: ``python benchmarks/mavlink_loop.py [--vehicles 5 20] [--steps 200] [--simulator process]``.
For each swarm size, a resource scenario with one agent per vehicle is flown by
``MAVLinkSwarmEnv`` against the shipped simulator (``process``: ``cimorl-sim-vehicle`` in its
own process, as real vehicles would be; ``thread``: in this process) with a fixed hover action
(the loop alone, no policy). Printed: the achieved rate, the p50 / p99 tick-to-tick period
against the 20 Hz target, overruns, the work per step (I/O, failsafes, observations: the
period minus the sleep) and the COMMAND_LONG -> COMMAND_ACK round trip. The reference, measured
in the same process, is a bare loop on the same monotonic grid that does nothing but sleep: the
ratio p99 / reference p99 is the loop's own jitter.
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import time

import torch
from tensordict import TensorDict

from cimorl.envs.mavlink import MAVLinkConfig, MAVLinkSwarmEnv
from cimorl.sim.mavlink_vehicle import free_ports


def _ms(values: list[float], q: float) -> float:
    return float(torch.tensor(values, dtype=torch.float64).quantile(q)) * 1e3


def bare_grid(steps: int, period: float) -> list[float]:
    """Tick-to-tick periods of a loop that only sleeps to the next tick of a monotonic grid."""
    tick, last, out = time.monotonic() + period, None, []
    for _ in range(steps):
        time.sleep(max(0.0, tick - time.monotonic()))
        now = time.monotonic()
        if last is not None:
            out.append(now - last)
        last, tick = now, tick + period
    return out


def fly(vehicles: int, steps: int, simulator: str, commands: int) -> dict[str, float]:
    """One swarm: ``steps`` hover steps and ``commands`` round trips per vehicle."""
    # no flight to the start; a simulator process needs a few seconds to import torch
    config = MAVLinkConfig(start_tolerance=5.0, safety_radius=0.0, heartbeat_timeout=60.0)
    options = dict(n_agents=vehicles, max_steps=steps + 10)
    proc = None
    command = [sys.executable, "-m", "cimorl.sim.mavlink_vehicle", "--count", str(vehicles)]
    if simulator == "thread":
        env = MAVLinkSwarmEnv.with_simulator("resource", seed=0, config=config, **options)
    else:
        base = free_ports(vehicles)
        env = MAVLinkSwarmEnv("resource", base_port=base, seed=0, config=config, **options)
        proc = subprocess.Popen(
            [*command, "--base-port", str(base)],
            stdout=subprocess.DEVNULL,
        )
    try:
        with env:
            td = env.reset()
            hover = TensorDict({"agents": {"action": td["state", "pos"].clone()}}, [])
            for _ in range(steps):
                env.step(hover)
            m = __import__("pymavlink.mavutil", fromlist=["mavlink"]).mavlink
            trips = []
            for _ in range(commands):
                for v in range(vehicles):
                    result, seconds = env.command(v, m.MAV_CMD_DO_SET_MODE, 1, 4)
                    if result is not None:
                        trips.append(seconds)
            status = env.status()
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=20)
    periods, busy = status["periods"], status["busy"]
    return {
        "rate_hz": len(periods) / sum(periods),
        "p50_ms": _ms(periods, 0.5),
        "p99_ms": _ms(periods, 0.99),
        "overruns": status["failsafes"]["overrun"],
        "busy_p50_ms": _ms(busy, 0.5),
        "busy_p99_ms": _ms(busy, 0.99),
        "ack_p50_ms": _ms(trips, 0.5) if trips else float("nan"),
        "ack_p99_ms": _ms(trips, 0.99) if trips else float("nan"),
        "acks": f"{len(trips)}/{commands * vehicles}",
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--vehicles", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--commands", type=int, default=10, help="round trips per vehicle")
    parser.add_argument("--simulator", choices=("process", "thread"), default="process")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    period = 1.0 / MAVLinkConfig().rate_hz
    reference = bare_grid(args.steps, period)
    ref99 = _ms(reference, 0.99)
    print(
        f"# {platform.processor() or platform.machine()}, torch threads {args.threads}, "
        f"simulator in a {args.simulator}, target period {period * 1e3:.1f} ms"
    )
    print(f"reference bare grid: p50 {_ms(reference, 0.5):.2f} ms, p99 {ref99:.2f} ms")
    header = (
        "vehicles | rate Hz | p50 ms | p99 ms | p99 / ref | overruns | work p50 ms | "
        "work p99 ms | ack p50 ms | ack p99 ms | acks"
    )
    print(header)
    for n in args.vehicles:
        r = fly(n, args.steps, args.simulator, args.commands)
        print(
            f"{n} | {r['rate_hz']:.2f} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | "
            f"{r['p99_ms'] / ref99:.3f} | {r['overruns']} | {r['busy_p50_ms']:.2f} | "
            f"{r['busy_p99_ms']:.2f} | {r['ack_p50_ms']:.2f} | {r['ack_p99_ms']:.2f} | {r['acks']}"
        )


if __name__ == "__main__":
    main()
