"""Config schemas of training and evaluation, as dataclasses (Hydra stores them; this module does not).

Every field that has a default in ``cimorl/conf`` is ``MISSING`` here, so each default is written
exactly once, in YAML (BenchMARL's rule); the schemas give types and reject unknown keys. Each
algorithm has its own schema next to its code (``cimorl/algorithms/``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

from cimorl.algorithms.config import ModelConfig

__all__ = [
    "DeployConfig",
    "DeployExpertConfig",
    "EnvConfig",
    "EvalConfig",
    "ExperimentConfig",
    "LoggerConfig",
    "MatchConfig",
    "ModelConfig",
    "TrainConfig",
]


@dataclass
class EnvConfig:
    """Which environment, how many copies, and its options.

    ``_target_`` names the env class or factory (``package.module:Name``); it is called as
    ``target(num_envs=..., device=..., seed=..., max_steps=..., **options)``.
    """

    name: str = MISSING  # a label: run directories, plots, summaries
    _target_: str = MISSING
    num_envs: int = MISSING  # parallel envs of the training collector
    max_steps: int = MISSING  # episode length (the paper: 250)
    options: dict[str, Any] = field(default_factory=dict)  # the target's own options


@dataclass
class LoggerConfig:
    """TorchRL logger backend and how a wandb run is filed (the CSV logger ignores the rest)."""

    backend: str = MISSING  # csv | wandb
    project: str = MISSING
    mode: str = MISSING  # wandb: offline | online (online only when logged in) | disabled
    entity: str | None = MISSING  # wandb team or user; null: your default entity
    group: str | None = MISSING  # null: a multirun's sweep directory, else no group
    tags: list[str] = MISSING
    name: str | None = MISSING  # null: a multirun job's overrides, else <algo>_<env>_seed<s>
    notes: str | None = MISSING
    checkpoint_artifact: bool = MISSING  # upload checkpoint.pt as a wandb artifact at the end


@dataclass
class ExperimentConfig:
    """Budgets, evaluation, checkpoints, device and collection."""

    total_frames: int = MISSING
    eval_every: int = MISSING  # in collector iterations; 0 = only at start and end
    eval_weights: int = MISSING  # evaluation rollouts: the first points of w*
    eval_episodes: int = MISSING  # initial states per weight (every weight starts from the same)
    final_eval_episodes: int = MISSING  # initial states per weight of the final evaluation only
    ref_point: list[float] | None = (
        None  # HV reference in normalised units; None: 0 (random policy)
    )
    eval_seed: int = MISSING
    eval_actions: str = MISSING  # mean (the Gaussian's mean) | sample (seeded draws)
    weights_seed: int = MISSING  # seed of w*, fixed across training seeds
    kmeans_clusters: int = MISSING  # pruning of the critic's front
    checkpoint_every: int = MISSING  # in collector iterations
    resume: str | None = None  # path of a checkpoint to resume from
    overwrite: bool = MISSING  # replace a run already in the output directory
    device: str = MISSING
    collector: str = MISSING  # sync | multi | async | distributed
    collector_workers: int = MISSING
    progress: bool = MISSING
    plots: bool = MISSING  # draw the run's figures (front, objectives, ...); false: metrics only
    stop_after: int | None = None  # stop after this many iterations (tests of resume)
    objective: str = MISSING  # the final metric the app returns (what a sweep maximises)
    compile: bool = False  # torch.compile the update's losses (forward and backward)
    threads: str = "auto"  # torch threads: auto (1 for minibatches < 1000, else torch's) | count
    eval_background: str = "auto"  # evaluations in a forked process: auto | true | false


@dataclass
class TrainConfig:
    """``cimorl-train``'s whole config; ``algo`` is one of the registered algorithms' schemas."""

    env: EnvConfig = MISSING
    algo: Any = MISSING
    model: ModelConfig = MISSING
    logger: LoggerConfig = MISSING
    experiment: ExperimentConfig = MISSING
    seed: int = MISSING


@dataclass
class EvalConfig:
    """Options of ``cimorl-eval``; their defaults live in ``cimorl/conf/eval.yaml``."""

    policy: str = MISSING  # checkpoint | scripted (the scenario's scripted controller, env=...)
    checkpoint: str | None = MISSING  # a checkpoint.pt written by cimorl-train (policy=checkpoint)
    env: EnvConfig = MISSING  # policy=scripted: the env, as cimorl-train takes it
    script: Any = MISSING  # policy=scripted: controller arguments (a mapping; Any: Hydra sets a dict over null)
    env_options: Any = (
        MISSING  # a checkpoint: scenario options over its env's, e.g. {keep_range: 0.9}
    )
    out: str = MISSING  # output dir (also Hydra's run dir)
    eval_weights: int | None = MISSING  # the first N of w*; null: the run's experiment.eval_weights
    episodes: int | None = MISSING  # starts per weight; null: the run's final_eval_episodes
    seed: int | None = MISSING  # env seed; null: the run's experiment.eval_seed
    weights_seed: int | None = MISSING  # policy=scripted: the seed of w*; null: training's
    actions: str | None = MISSING  # mean | sample; null: the run's experiment.eval_actions
    device: str | None = MISSING  # null: the run's experiment.device
    ref_point: list[float] | None = MISSING  # [K], normalised units; null: the run's
    team_sizes: list[int] | None = MISSING  # also evaluate with these agents per team (scaling)
    plots: bool = MISSING  # false: metrics.json only


@dataclass
class MatchConfig:
    """Options of ``cimorl-match``; their defaults live in ``cimorl/conf/match.yaml``."""

    checkpoints: list[str] = MISSING  # one cimorl-train checkpoint (or scripted[:k=v]) per team
    env: EnvConfig = MISSING  # the env when every entry is scripted (else the first checkpoint's)
    out: str = MISSING  # output dir (also Hydra's run dir)
    episodes: int = MISSING  # seeded episodes per match (one batched env each)
    seed: int = MISSING  # env seed of every match
    max_steps: int | None = MISSING  # null: the first checkpoint's env.max_steps
    team_size: int | None = MISSING  # agents per team; null: the first checkpoint's
    weights: list[float] | None = MISSING  # [K] for policies that act from given weights
    actions: str = MISSING  # mean | sample


@dataclass
class DeployExpertConfig:
    """The expert in ``cimorl-deploy``'s flight loop (``expert=none|mppi|monts``, ``expert.*``)."""

    kind: str = MISSING  # none | mppi (MOMPPI) | monts (MONTS)
    decentralised: bool = MISSING  # plan per vehicle from its local state (else from "state")
    samples: int = MISSING  # MPPI samples / MONTS simulations per step
    horizon: int = MISSING  # imagined steps / tree levels
    period_s: float | None = MISSING  # seconds per step to fit; null: the loop's own tick
    margin_s: float = MISSING  # seconds kept free before the deadline
    smoothing: float = MISSING  # weight of the newest call in the expected latency
    forget: float = MISSING  # factor on the expected latency at each fallback (1: never retry)
    temperature: float = MISSING  # MPPI
    branching: int = MISSING  # MONTS
    c: list[float] = MISSING  # MONTS (c1, c2, c3)
    risk: float = MISSING  # risk-sensitive V_max with several teams
    std_floor: float = MISSING
    max_states: int = MISSING


@dataclass
class DeployConfig:
    """Options of ``cimorl-deploy``; their defaults live in ``cimorl/conf/deploy.yaml``."""

    policy: str = MISSING  # checkpoint | scripted (the scenario's scripted controller, env=...)
    checkpoint: str | None = MISSING  # a checkpoint.pt written by cimorl-train (policy=checkpoint)
    env: EnvConfig = MISSING  # policy=scripted: the env, as cimorl-train takes it
    out: str = MISSING  # output dir (also Hydra's run dir)
    dry_run: bool = MISSING  # fly the shipped vehicle simulator on free loopback ports
    connections: list[str] | None = MISSING  # one pymavlink connection string per vehicle
    host: str = MISSING  # default connections: udpin:<host>:<base_port + v>
    base_port: int = MISSING
    steps: int | None = MISSING  # control steps; null: the checkpoint's env.max_steps
    seed: int = MISSING  # the mission's start (sampled by the scenario)
    weights: list[float] | None = MISSING  # [K] for policies that act from given weights
    exchanges: int | None = MISSING  # weight-ODE neighbour exchanges per step; null: training's
    arena: dict[str, Any] = field(default_factory=dict)  # ArenaBox: center (NED m), scale (m)
    mavlink: dict[str, Any] = field(default_factory=dict)  # MAVLinkConfig fields
    expert: DeployExpertConfig = MISSING  # the expert in the loop (expert=none: the policy alone)
