"""CIMORL (and its ablations w/o Sync, w/o Clust): the weight predictor + one CIMORLLoss per group."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from omegaconf import MISSING
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase, InitTracker
from torchrl.objectives import LossModule

from cimorl._utils import scenario_of
from cimorl.algorithms.config import check_choice, check_range
from cimorl.algorithms.ppo import PPOAlgorithm, PPOConfig
from cimorl.algorithms.registry import register
from cimorl.errors import ConfigError
from cimorl.modules import CIMORLModules
from cimorl.objectives import CIMORLLoss
from cimorl.objectives.cimorl import POLICY_SIGNALS, checked_preference

__all__ = ["CIMORL", "CIMORLConfig"]


@dataclass
class CIMORLConfig(PPOConfig):
    """CIMORL's options on top of the PPO family's."""

    weight_mode: str = MISSING  # full | no_sync | no_clust (the paper's ablations)
    weights_coeff: float = MISSING  # weight of loss_weights
    regret_coeff: float = MISSING  # weight of the regret inside loss_weights
    regret_kind: str = MISSING  # selection | paper (ParetoArchive.regret)
    policy_signal: str = MISSING  # weighted_sum | j_max (the paper) | utility, see CIMORLLoss
    signal_mix: float = MISSING  # weighted_sum's weights mixed toward uniform: (1 - l) w + l / K
    signal_floor: float = MISSING  # weighted_sum's weights floored: max(w, f); 0: off
    # the objectives signal_mix and signal_floor apply to: scenario objective names or indices
    # (negative from the end), e.g. [collision, connectivity]; null: every objective
    signal_objectives: Any = MISSING
    # the human-preference prior (Sec. IV-B, Remark): [K] for every agent, [N][K] per agent, or
    # {group: [K] | [N][K]} per team; null: none
    preference: Any = MISSING
    preference_coeff: float = MISSING  # weight of loss_preference
    # spectral-norm regularisation (Sec. VI): coeff / 2 * sum of squared largest singular values
    # of the policy's layers (encoder and head), which bound the Lipschitz constants L_Z and L_w
    # of the stability certificate (cimorl.stability); 0: off
    spectral_coeff: float = MISSING
    #: values of fields added after checkpoints were written: what those runs used (to_config)
    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {
        "policy_signal": "j_max",
        "signal_mix": 0.0,
        "signal_floor": 0.0,
        "signal_objectives": None,
        "preference": None,
        "preference_coeff": 0.0,
        "spectral_coeff": 0.0,
    }

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice("algo.weight_mode", self.weight_mode, ("full", "no_sync", "no_clust"))
        check_range("algo.weights_coeff", self.weights_coeff, 0.0)
        check_range("algo.regret_coeff", self.regret_coeff, 0.0)
        check_choice("algo.regret_kind", self.regret_kind, ("selection", "paper"))
        check_choice("algo.policy_signal", self.policy_signal, POLICY_SIGNALS)
        for name, verb in (("signal_mix", "mixes"), ("signal_floor", "floors")):
            value = getattr(self, name)
            check_range(f"algo.{name}", value, 0.0, 1.0)
            if value and self.policy_signal != "weighted_sum":
                raise ValueError(
                    f"algo.{name}={value} {verb} the weights of "
                    f"algo.policy_signal=weighted_sum only, got {self.policy_signal!r}"
                )
        objectives = self.signal_objectives
        if objectives is not None and (
            isinstance(objectives, str)
            or not isinstance(objectives, Sequence)
            or not objectives
            or any(isinstance(o, bool) or not isinstance(o, (int, str)) for o in objectives)
        ):
            raise ValueError(
                "algo.signal_objectives must be null or a non-empty list of objective names "
                f"or indices, got {objectives!r}"
            )
        check_range("algo.preference_coeff", self.preference_coeff, 0.0)
        check_range("algo.spectral_coeff", self.spectral_coeff, 0.0)


@register("cimorl", CIMORLConfig)
class CIMORL(PPOAlgorithm):
    """CIMORL (paper Sec. IV–V): agents predict their weights with the opinion-dynamics ODE, Eq. (7).

    The collector's policy runs encoder -> weight predictor -> Dirichlet sampler -> actor per
    group; the loss is :class:`~cimorl.objectives.CIMORLLoss` (PPO-clip on the worst weighted
    objective, the regret-weighted weight term, the vector critic). ``weight_mode`` selects the
    ablations (``no_sync``: Ξ straight to the concentration; ``no_clust``: one consensus).
    """

    config: CIMORLConfig

    def __init__(self, config: CIMORLConfig, env: EnvBase, *args: Any, **kwargs: Any) -> None:
        self.weight_mode = config.weight_mode
        scenario = scenario_of(env)
        #: the scenario's objective names, which algo.signal_objectives may use
        self.objective_names: tuple[str, ...] | None = (
            None if scenario is None else tuple(scenario.objective_names)
        )
        super().__init__(config, env, *args, **kwargs)
        self.policy = TensorDictSequential(*[m.policy for m in self.modules.values()])
        self.transforms = [InitTracker(), *[m.primer() for m in self.modules.values()]]

    def make_loss(self, modules: CIMORLModules) -> LossModule:
        c = self.config
        return CIMORLLoss.from_modules(
            modules,
            archive=self.archive,
            weights_coeff=c.weights_coeff,
            regret_coeff=c.regret_coeff,
            regret_kind=c.regret_kind,
            policy_signal=c.policy_signal,
            signal_mix=c.signal_mix,
            signal_floor=c.signal_floor,
            signal_objectives=self._signal_objectives(),
            rho=c.rho,
            preference=self._preference(modules.group),
            preference_coeff=c.preference_coeff,
            archive_source=c.archive_source,
            archive_points=c.archive_points,
            **self.loss_kwargs(),
        )

    def _signal_objectives(self) -> list[int] | None:
        """``algo.signal_objectives`` as indices, names read from the scenario's objectives."""
        objectives = self.config.signal_objectives
        if objectives is None:
            return None
        names = self.objective_names
        indices = []
        for o in objectives:
            if isinstance(o, str):
                if names is None or o not in names:
                    known = "the env has no scenario to name them" if names is None else names
                    raise ConfigError(
                        f"algo.signal_objectives names {o!r}, not an objective of this "
                        f"scenario: {known} (or give indices)"
                    )
                o = names.index(o)
            indices.append(int(o))
        return indices

    def _preference(self, group: str) -> torch.Tensor | None:
        """The group's preference prior (``algo.preference``: one for all, or per team)."""
        p = self.config.preference
        if isinstance(p, Mapping):
            if group not in p:
                raise ConfigError(
                    f"algo.preference names teams {sorted(p)} but not {group!r}: give every team"
                )
            p = p[group]
        if p is None:
            return None
        try:
            return checked_preference(torch.as_tensor(p, dtype=torch.float32), self.num_objectives)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"algo.preference ({group}): {err}") from None

    def spectral_penalty(self) -> torch.Tensor:
        """``1/2 sum_l sigma_max(W_l)^2`` over the policy's weight matrices (each network once)."""
        layers = {
            id(p): p
            for nets in self._unique_networks().values()
            for module in (nets.encoder, nets.head)
            for p in module.parameters()
            if p.dim() == 2
        }
        sigma = [torch.linalg.matrix_norm(p, ord=2) for p in layers.values()]
        return 0.5 * torch.stack(sigma).square().sum()

    def _minibatch_loss(self, minibatch: TensorDictBase, sums: dict[str, float]) -> torch.Tensor:
        total = super()._minibatch_loss(minibatch, sums)
        if self.config.spectral_coeff > 0:
            spectral = self.config.spectral_coeff * self.spectral_penalty()
            sums["loss_spectral"] = sums.get("loss_spectral", 0.0) + float(spectral.detach())
            total = total + spectral
        return total

    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """Vector GAE, the archive (and utopia) update and the regret of every sample."""
        for loss in self.losses.values():
            loss.compute_advantage(batch)
        return batch
