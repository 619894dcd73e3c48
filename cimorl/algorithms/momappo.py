"""MOMAPPO (MOMAland's baseline): MAPPO on the linear scalarisation, weights from a fixed set.

Each episode of each env draws one weight vector from a fixed set (``algo.num_policy_weights``
points, uniform on the simplex, seeded); every agent of the env is conditioned on it. The
weight-conditioned policy replaces MOMAland's one-policy-per-weight outer loop (same weights,
one network).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from omegaconf import MISSING
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.objectives import LossModule

from cimorl._utils import derived_seed
from cimorl.algorithms.config import check_range
from cimorl.algorithms.ppo import PPOAlgorithm, PPOConfig
from cimorl.algorithms.registry import register
from cimorl.envs import EpisodeWeights
from cimorl.errors import ConfigError
from cimorl.modules import CIMORLModules
from cimorl.objectives import MOMAPPOLoss, archive_values, uniform_simplex

__all__ = ["MOMAPPO", "MOMAPPOConfig"]

#: random streams of the training seed (cimorl._utils.derived_seed)
_WEIGHT_SET_STREAM, _EPISODE_STREAM = 1, 2


@dataclass
class MOMAPPOConfig(PPOConfig):
    """MOMAPPO's options on top of the PPO family's."""

    num_policy_weights: int = MISSING  # size of the fixed weight set

    def __post_init__(self) -> None:
        super().__post_init__()
        check_range("algo.num_policy_weights", self.num_policy_weights, 1)


@register("momappo", MOMAPPOConfig)
class MOMAPPO(PPOAlgorithm):
    """MOMAPPO: no weight predictor; :class:`~cimorl.envs.EpisodeWeights` gives every episode a
    weight of the fixed set, and :class:`~cimorl.objectives.MOMAPPOLoss` trains on the linear
    scalarisation. The archive only records the front of training values (for the metrics).
    """

    config: MOMAPPOConfig
    weight_mode = None

    def __init__(
        self,
        config: MOMAPPOConfig,
        *args: Any,
        weight_set: torch.Tensor | None = None,
        **kwargs: Any,
    ) -> None:
        """``weight_set`` ``[M, K]`` overrides the set drawn from the training seed."""
        if config.archive_source not in ("value", "value_target"):
            raise ConfigError(
                f"algo.archive_source must be 'value' or 'value_target', got {config.archive_source!r}"
            )
        if config.num_policy_weights < 1:
            raise ConfigError(
                f"momappo needs algo.num_policy_weights >= 1, got {config.num_policy_weights}"
            )
        super().__init__(config, *args, **kwargs)
        # the training weights and the episodes' draws: streams of the training seed, apart from
        # w* (the archive's weights_seed), so that MOMAPPO is never trained on its evaluation set
        gen = torch.Generator().manual_seed(derived_seed(self.seed, _WEIGHT_SET_STREAM))
        if weight_set is None:
            weight_set = uniform_simplex(config.num_policy_weights, self.num_objectives, gen)
        self.weight_set = weight_set
        self.policy = TensorDictSequential(*[m.acting for m in self.modules.values()])
        episodes = derived_seed(self.seed, _EPISODE_STREAM)
        self.transforms = [EpisodeWeights(self.weight_set, seed=episodes)]

    def make_loss(self, modules: CIMORLModules) -> LossModule:
        return MOMAPPOLoss.from_modules(modules, **self.loss_kwargs())

    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """Vector GAE, and the batch's values into the archive (the front seen in training)."""
        source = self.config.archive_source
        for loss in self.losses.values():
            loss.compute_advantage(batch)
            key = getattr(loss.tensor_keys, source)
            archive_values(
                batch,
                self.archive,
                key,
                points=self.config.archive_points,
                agent_mask=loss.tensor_keys.agent_mask,
            )
        return batch
