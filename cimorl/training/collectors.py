"""Collectors from the ``experiment`` config: one process, several, pipelined, distributed.

``sync`` collects in the training process (or in ``MultiSyncCollector`` workers), ``async``
collects the next batch in worker processes while the training process updates on this one
(``MultiAsyncCollector``: every batch comes from the policy one update behind), ``distributed``
uses torch.distributed workers.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv

from cimorl._utils import derived_seed
from cimorl.errors import ConfigError
from cimorl.training.envs import EnvFactory

__all__ = ["COLLECTORS", "EnvMaker", "make_collector"]

COLLECTORS = ("sync", "multi", "async", "distributed")
#: first TCP port of torch.distributed's rendezvous; the process id spreads concurrent runs
_BASE_PORT = 29500
_PORT_SPREAD = 1000
#: the stream of a worker's seed that seeds its global torch RNG (its transforms take 0, 1, ...)
_ACTION_STREAM = 1_000


class EnvMaker:
    """Picklable constructor of one worker's env: its base env and its own transforms.

    The transforms are cloned here (detached from the training env, which would otherwise be
    pickled with them); with a ``seed`` the env, every transform with a ``generator`` (e.g.
    ``EpisodeWeights``) and the worker process's global torch RNG (which the policy samples its
    actions from) get seeds of their own, so that workers draw different episodes and actions and
    a multi-process run is reproducible.
    """

    def __init__(
        self,
        make_env: EnvFactory,
        num_envs: int,
        transforms: list[Transform],
        seed: int | None = None,
    ) -> None:
        self.make_env, self.num_envs, self.seed = make_env, num_envs, seed
        self.transforms = [t.clone() for t in transforms]

    def __call__(self) -> EnvBase:
        if self.seed is not None:  # called in the worker process, before its first policy call
            torch.manual_seed(derived_seed(self.seed, _ACTION_STREAM))
        base = self.make_env(self.num_envs, self.seed)
        transforms = [t.clone() for t in self.transforms]
        for i, t in enumerate(transforms):
            generator = getattr(t, "generator", None)
            if self.seed is not None and isinstance(generator, torch.Generator):
                generator.manual_seed(derived_seed(self.seed, i))
        return TransformedEnv(base, Compose(*transforms))


def make_collector(
    kind: str,
    env: EnvBase,
    policy: TensorDictModuleBase,
    *,
    frames_per_batch: int,
    total_frames: int,
    device: torch.device | str,
    workers: int = 1,
    worker_envs: list[EnvMaker] | None = None,
    **collector_kwargs: Any,
):
    """A TorchRL collector of ``policy`` on ``env`` (or on ``workers`` copies of ``worker_env``).

    Args:
        kind: ``"sync"`` (one process, or ``MultiSyncCollector`` when ``workers > 1``),
            ``"multi"`` (``MultiSyncCollector``), ``"async"`` (``MultiAsyncCollector``: each
            worker collects its next batch while this process updates, with the weights of the
            update before; the weights reach a worker only between two of its batches, so a
            seeded run is reproducible) or ``"distributed"``
            (``torchrl.collectors.distributed.DistributedCollector``, gloo, local processes).
        env: the transformed training env (single-process collectors).
        policy: what the collector runs.
        frames_per_batch: frames per batch.
        total_frames: frames to collect in all.
        device: the policy's device.
        workers: worker processes of the multi-process kinds.
        worker_envs: one env constructor per worker (multi-process kinds).
        **collector_kwargs: the algorithm's own needs (e.g. ``reset_at_each_iter``).
    """
    if kind not in COLLECTORS:
        raise ConfigError(f"unknown experiment.collector={kind!r}: use one of {list(COLLECTORS)}")
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

    kwargs = {
        "frames_per_batch": frames_per_batch,
        "total_frames": total_frames,
        "device": device,
        # the algorithm lists the transforms its policy needs; nothing is added behind its back
        "auto_register_policy_transforms": False,
        **collector_kwargs,
    }
    multi = kind != "sync" or workers > 1
    if not multi:
        return Collector(env, policy, **kwargs)
    if worker_envs is None or len(worker_envs) != workers:
        raise ValueError(f"experiment.collector={kind!r} needs one worker env per worker")
    if kind != "distributed":
        from torchrl.weight_update import SharedMemWeightSyncScheme

        # workers see new weights only after update_policy_weights_ (torchrl 0.16's default)
        schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
        if kind != "async":
            return MultiSyncCollector(
                list(worker_envs), policy, weight_sync_schemes=schemes, **kwargs
            )
        # the collector sends the weights when it hands a worker its next batch, while that
        # worker waits: never inside a rollout (the Trainer leaves the call to it)
        return MultiAsyncCollector(
            list(worker_envs),
            policy,
            weight_sync_schemes=schemes,
            update_at_each_batch=True,
            **kwargs,
        )
    from torchrl.collectors.distributed import DistributedCollector

    return DistributedCollector(
        list(worker_envs),
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        collector_kwargs={
            k: v
            for k, v in kwargs.items()
            if k not in ("frames_per_batch", "total_frames", "device")
        },
        launcher="mp",
        backend="gloo",
        tcp_port=str(_BASE_PORT + os.getpid() % _PORT_SPREAD),
    )
