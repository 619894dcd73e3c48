"""Collectors from the ``experiment`` config: one process, several (``MultiSyncCollector``), distributed."""

from __future__ import annotations

import os
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv

from cimorl.errors import ConfigError
from cimorl.training.envs import EnvFactory

__all__ = ["COLLECTORS", "EnvMaker", "make_collector"]

COLLECTORS = ("sync", "multi", "distributed")
#: first TCP port of torch.distributed's rendezvous; the process id spreads concurrent runs
_BASE_PORT = 29500
_PORT_SPREAD = 1000


class EnvMaker:
    """Picklable constructor of a worker's env: the base env and fresh copies of the transforms."""

    def __init__(self, make_env: EnvFactory, num_envs: int, transforms: list[Transform]) -> None:
        self.make_env, self.num_envs, self.transforms = make_env, num_envs, transforms

    def __call__(self) -> EnvBase:
        base = self.make_env(self.num_envs, None)
        return TransformedEnv(base, Compose(*[t.clone() for t in self.transforms]))


def make_collector(
    kind: str,
    env: EnvBase,
    policy: TensorDictModuleBase,
    *,
    frames_per_batch: int,
    total_frames: int,
    device: torch.device | str,
    workers: int = 1,
    worker_env: EnvMaker | None = None,
    **collector_kwargs: Any,
):
    """A TorchRL collector of ``policy`` on ``env`` (or on ``workers`` copies of ``worker_env``).

    Args:
        kind: ``"sync"`` (one process, or ``MultiSyncCollector`` when ``workers > 1``),
            ``"multi"`` (``MultiSyncCollector``) or ``"distributed"``
            (``torchrl.collectors.distributed.DistributedCollector``, gloo, local processes).
        env: the transformed training env (single-process collectors).
        policy: what the collector runs.
        frames_per_batch: frames per batch.
        total_frames: frames to collect in all.
        device: the policy's device.
        workers: worker processes of the multi-process kinds.
        worker_env: builds one worker's env (multi-process kinds).
        **collector_kwargs: the algorithm's own needs (e.g. ``reset_at_each_iter``).
    """
    if kind not in COLLECTORS:
        raise ConfigError(f"unknown experiment.collector={kind!r}: use one of {list(COLLECTORS)}")
    from torchrl.collectors import Collector, MultiSyncCollector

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
    if worker_env is None:
        raise ValueError(f"experiment.collector={kind!r} needs worker_env")
    if kind in ("sync", "multi"):
        from torchrl.weight_update import SharedMemWeightSyncScheme

        return MultiSyncCollector(
            [worker_env] * workers,
            policy,
            # workers see new weights only after update_policy_weights_ (torchrl 0.16's default)
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **kwargs,
        )
    from torchrl.collectors.distributed import DistributedCollector

    return DistributedCollector(
        [worker_env] * workers,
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
