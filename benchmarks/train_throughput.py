"""Training throughput: CIMORL's update against a plain TorchRL MAPPO update on the same batch size.

Run: ``python benchmarks/train_throughput.py [--iterations 2] [--threads 1] [--preset paper]
[--profile] [--compile] [--collector sync|async]``.

For the preset's config (``paper``: the training-parameter table, 8 envs x 250 steps = 2000
frames, 6 epochs of minibatches of 200; ``throughput``: ``docs/benchmarks.md``), one process
measures, per iteration:

* collection (TorchRL ``Collector``), ``prepare`` (vector GAE, archive, regret) and the epochs of
  CIMORL's update, and the same for MOMAPPO (the same networks without the weight predictor);
* the **reference**: a plain TorchRL MAPPO update (``ClipPPOLoss``, ``MultiAgentMLP`` actor and
  centralised critic, [32, 32] tanh, 5 agents, the resource scenario's flat 36-d observation) on a
  batch of the same number of frames, with the same epochs and minibatch size;

and prints the ratios to the reference, the frames per second collected-and-trained, and, with
``--profile``, where one CIMORL minibatch spends its time (encoders, critic, weight ODE).
``--collector async`` collects in a worker process during the update (``experiment.collector=
async``): ``collect`` is then the wait for the next batch, which the update hides.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import torch
from hydra import compose, initialize_config_module
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, TransformedEnv
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss

from cimorl.algorithms import build_algorithm
from cimorl.apps.config import register_configs
from cimorl.training import make_env_factory
from cimorl.training.collectors import EnvMaker, make_collector

PRESETS = {
    # the config presets of cimorl/conf/preset/ (docs/benchmarks.md, "Training throughput")
    "paper": ["+preset=paper"],
    "throughput": ["+preset=throughput"],
    # what the tests run: a few frames, to keep the benchmark from rotting
    "smoke": [
        "env.num_envs=2",
        "env.max_steps=10",
        "algo.frames_per_batch=20",
        "algo.minibatch_size=10",
        "algo.epochs=1",
        "algo.num_eval_weights=8",
    ],
}


def _timed(fn: Callable[[], object], repeats: int) -> float:
    """Mean wall time of ``fn`` over ``repeats`` calls after one warm-up call."""
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def mappo_reference(
    frames: int, epochs: int, minibatch: int, agents: int = 5
) -> Callable[[], None]:
    """One plain TorchRL MAPPO update (ClipPPOLoss, MultiAgentMLP) on ``frames`` random frames."""
    obs_dim, act_dim = 36, 2
    actor_net = nn.Sequential(
        MultiAgentMLP(
            obs_dim,
            2 * act_dim,
            agents,
            centralised=False,
            share_params=True,
            depth=2,
            num_cells=32,
            activation_class=nn.Tanh,
        ),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(
            actor_net, [("agents", "observation")], [("agents", "loc"), ("agents", "scale")]
        ),
        in_keys=[("agents", "loc"), ("agents", "scale")],
        out_keys=[("agents", "action")],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    critic = TensorDictModule(
        MultiAgentMLP(
            obs_dim,
            1,
            agents,
            centralised=True,
            share_params=True,
            depth=2,
            num_cells=32,
            activation_class=nn.Tanh,
        ),
        [("agents", "observation")],
        [("agents", "state_value")],
    )
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=0.3,
        entropy_coeff=0.02,
        normalize_advantage=True,
        normalize_advantage_exclude_dims=(-2,),  # one team advantage per agent, as MAPPO
    )
    loss.set_keys(
        action=("agents", "action"),
        sample_log_prob=("agents", "action_log_prob"),
        value=("agents", "state_value"),
        advantage=("agents", "advantage"),
        value_target=("agents", "value_target"),
    )
    optim = torch.optim.Adam(loss.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    data = TensorDict(
        {
            "agents": TensorDict(
                {
                    "observation": torch.randn(frames, agents, obs_dim, generator=g),
                    "action": torch.rand(frames, agents, act_dim, generator=g) * 1.8 - 0.9,
                    "action_log_prob": torch.randn(frames, agents, generator=g),
                    "advantage": torch.randn(frames, agents, 1, generator=g),
                    "value_target": torch.randn(frames, agents, 1, generator=g),
                },
                [frames, agents],
            )
        },
        [frames],
    )

    def update() -> None:
        for _ in range(epochs):
            for idx in torch.randperm(frames).split(minibatch):
                out = loss(data[idx])
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                optim.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
                optim.step()

    return update


def measure(
    algo: str,
    overrides: list[str],
    iterations: int,
    compile_update: bool = False,
    collector_kind: str = "sync",
) -> dict[str, float]:
    """Seconds per iteration of collection, prepare and the epochs, for ``algo`` on the preset.

    ``compile_update``: the update's losses through ``torch.compile`` (``experiment.compile``);
    ``"first"`` is the warm-up update, which pays for compiling. ``collector_kind="async"``: one
    worker process collects (``collect`` is the wait for its batch).
    """
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"algo={algo}", "experiment.progress=false", *overrides])
    torch.manual_seed(0)
    env = make_env_factory(cfg.env)(cfg.env.num_envs, 0)
    algorithm = build_algorithm(cfg.algo, env, cfg.model, seed=0, total_iterations=iterations + 2)
    frames = cfg.algo.frames_per_batch
    threads = torch.get_num_threads()
    if collector_kind == "async":
        maker = EnvMaker(make_env_factory(cfg.env), cfg.env.num_envs, algorithm.transforms, seed=0)
        collector = make_collector(
            "async",
            None,
            algorithm.policy,
            frames_per_batch=frames,
            total_frames=frames * (iterations + 1),
            device="cpu",
            workers=1,
            worker_envs=[maker],
            **algorithm.collector_kwargs(),
        )
    else:
        collector = Collector(
            TransformedEnv(env, Compose(*algorithm.transforms)),
            algorithm.policy,
            frames_per_batch=frames,
            total_frames=frames * (iterations + 1),
            auto_register_policy_transforms=False,
            **algorithm.collector_kwargs(),
        )
    if compile_update:
        algorithm.compile_update()
    batches = iter(collector)
    first = next(batches)
    t0 = time.perf_counter()
    algorithm.update(first)  # warm-up (and compilation)
    first_s = time.perf_counter() - t0
    times = {"collect": 0.0, "prepare": 0.0, "epochs": 0.0}
    for _ in range(iterations):
        t0 = time.perf_counter()
        batch = next(batches)
        t1 = time.perf_counter()
        with torch.no_grad():
            algorithm.prepare(batch.clone())  # what update runs first, timed on its own
        t2 = time.perf_counter()
        algorithm.update(batch)
        t3 = time.perf_counter()
        times["collect"] += t1 - t0
        times["prepare"] += t2 - t1
        times["epochs"] += (t3 - t2) - (t2 - t1)
    collector.shutdown()
    torch.set_num_threads(threads)  # a worker collector's shutdown moves them
    out = {k: v / iterations for k, v in times.items()}
    out["first"] = first_s
    out["frames"] = frames
    out["epochs_n"], out["minibatch"] = cfg.algo.epochs, cfg.algo.minibatch_size
    return out


def profile_minibatch(overrides: list[str]) -> dict[str, float]:
    """Milliseconds of forward + backward of CIMORL's parts on one minibatch of the preset."""
    with initialize_config_module("cimorl.conf", version_base="1.3"):
        cfg = compose("config", overrides=["algo=cimorl", *overrides])
    torch.manual_seed(0)
    env = make_env_factory(cfg.env)(cfg.env.num_envs, 0)
    algorithm = build_algorithm(cfg.algo, env, cfg.model, seed=0, total_iterations=4)
    collector = Collector(
        TransformedEnv(env, Compose(*algorithm.transforms)),
        algorithm.policy,
        frames_per_batch=cfg.algo.frames_per_batch,
        total_frames=cfg.algo.frames_per_batch,
        auto_register_policy_transforms=False,
        **algorithm.collector_kwargs(),
    )
    batch = next(iter(collector))
    collector.shutdown()
    with torch.no_grad():
        algorithm.prepare(batch)
    mb = batch.reshape(-1)[: cfg.algo.minibatch_size]
    m = algorithm.modules["agents"]
    loss = algorithm.losses["agents"]

    def whole() -> None:
        out = loss(mb)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()

    def encoder() -> None:
        out = m.encoder(mb.clone(False))
        (out["agents", "features"].sum() + out["agents", "embedding"].sum()).backward()

    def critic() -> None:
        m.critic(mb.clone(False))["agents", "state_value"].sum().backward()

    def ode() -> None:
        td = m.encoder(mb.clone(False))
        td["agents", "embedding"] = td["agents", "embedding"].detach().requires_grad_()
        m.weights(td)["agents", "concentration"].sum().backward()

    parts = {
        "whole loss": whole,
        "policy encoder": encoder,
        "critic": critic,
        "encoder fwd + ODE": ode,
    }
    return {name: 1e3 * _timed(fn, 5) for name, fn in parts.items()}


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument(
        "--compile", action="store_true", help="torch.compile the update (experiment.compile)"
    )
    parser.add_argument(
        "--collector",
        choices=["sync", "async"],
        default="sync",
        help="async: a worker process collects during the update (experiment.collector=async)",
    )
    parser.add_argument("overrides", nargs="*", help="more Hydra overrides")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    register_configs()
    overrides = [*PRESETS[args.preset], *args.overrides]
    results = {
        algo: measure(algo, overrides, args.iterations, args.compile, args.collector)
        for algo in ("cimorl", "momappo")
    }
    ref = results["cimorl"]
    reference = mappo_reference(int(ref["frames"]), int(ref["epochs_n"]), int(ref["minibatch"]))
    mappo = _timed(reference, max(1, args.iterations))
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{args.threads} thread(s), preset {args.preset}: {int(ref['frames'])} frames/iteration, "
        f"{int(ref['epochs_n'])} epochs of minibatches of {int(ref['minibatch'])}, "
        f"{args.collector} collector"
    )
    head = (
        f"{'':28}{'collect s':>10}{'prepare s':>10}{'epochs s':>10}{'x MAPPO':>9}{'frames/s':>10}"
    )
    print(f"{head}{'first update s':>16}" + (" (compiles)" if args.compile else ""))
    for algo, r in results.items():
        total = r["collect"] + r["prepare"] + r["epochs"]
        print(
            f"{algo:28}{r['collect']:>10.3f}{r['prepare']:>10.3f}{r['epochs']:>10.3f}"
            f"{r['epochs'] / mappo:>9.2f}{r['frames'] / total:>10.0f}{r['first']:>16.2f}"
        )
    print(f"{'plain TorchRL MAPPO (epochs)':28}{'':>20}{mappo:>10.3f}{1.0:>9.2f}")
    print(
        f"CIMORL update / plain MAPPO update: {ref['epochs'] / mappo:.2f}x; "
        f"CIMORL / MOMAPPO (same networks): {ref['epochs'] / results['momappo']['epochs']:.2f}x"
    )
    results["mappo"] = {"epochs": mappo}
    if args.profile:
        parts = profile_minibatch(overrides)
        print(
            "one CIMORL minibatch, forward + backward, ms: "
            + ", ".join(f"{k} {v:.1f}" for k, v in parts.items())
        )
        results["profile"] = parts
    return results


if __name__ == "__main__":
    main()
