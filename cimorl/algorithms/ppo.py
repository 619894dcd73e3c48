"""The PPO family (CIMORL, its ablations, MOMAPPO): one builder, one update, one hook per variant.

:class:`PPOAlgorithm` builds per-group modules (:func:`~cimorl.modules.make_modules`), one loss
per group with every option of :class:`PPOConfig` routed to it, one Adam over every parameter,
a linear learning-rate decay and the α* schedule of Eq. (12), and runs the paper's update:
``epochs`` passes of shuffled minibatches over the whole collected batch. A variant overrides
:meth:`PPOAlgorithm.make_loss`, :meth:`PPOAlgorithm.prepare`, :attr:`PPOAlgorithm.weight_mode`
and its acting parts.
"""

from __future__ import annotations

import abc
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from omegaconf import MISSING
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule

from cimorl._utils import scenario_of
from cimorl.algorithms.base import Algorithm, make_adam
from cimorl.algorithms.config import AlgorithmConfig, ModelConfig, check_choice, check_range
from cimorl.algorithms.registry import to_config
from cimorl.errors import ConfigError
from cimorl.modules import CIMORLModules, make_modules
from cimorl.objectives import ParetoArchive

__all__ = ["CompiledLoss", "PPOAlgorithm", "PPOConfig"]

#: the parts of :class:`~cimorl.modules.AgentNetworks` that hold parameters
_NETWORK_PARTS = ("encoder", "critic_encoder", "head", "value_head", "weights")


@dataclass
class PPOConfig(AlgorithmConfig):
    """Hyperparameters of the PPO family (the paper's training-parameter table; defaults in YAML).

    ``frames_per_batch`` is the rollout buffer (env steps x envs).
    """

    lmbda: float = MISSING  # GAE lambda
    minibatch_size: int = MISSING
    epochs: int = MISSING
    lr: float = MISSING
    lr_final_fraction: float = MISSING  # linear decay of the learning rate to lr * this
    max_grad_norm: float = MISSING
    # loss options (MultiObjectivePPOLoss)
    clip_epsilon: float = MISSING
    entropy_coeff: float = MISSING
    critic_coeff: float = MISSING
    expert_coeff: float = MISSING
    use_expert: bool = MISSING  # the batch must carry expert_loc / expert_scale
    # alpha* (the PPO term's share; the expert's is 1 - alpha*) over the run: distil (the paper,
    # Eq. (12): 1 -> 0, the policy ends on the expert) | guide (0 -> 1 over the first
    # guide_fraction of the run, then PPO alone: the policy starts from the expert)
    expert_schedule: str = "distil"
    guide_fraction: float = 0.5
    # alpha* kept inside [alpha_min, alpha_max] whatever the schedule: alpha_max < 1 keeps the
    # expert's share (and the guide's DAgger steps) for the whole run, alpha_min > 0 keeps PPO's
    alpha_min: float = 0.0
    alpha_max: float = 1.0
    normalize_advantage: bool = MISSING
    loss_critic_type: str = MISSING  # l2 | l1 | smooth_l1
    # Pareto archive
    archive_capacity: int = MISSING
    archive_source: str = MISSING  # value_target (GAE targets) | value (critic outputs)
    archive_points: int = MISSING  # per-agent value vectors inserted per batch, at most
    deviation: str = MISSING  # range (utopia-nadir) | paper (Eq. (8)'s |v*|)
    deviation_floor: float = MISSING  # smallest range, as a fraction of the value scale

    def __post_init__(self) -> None:
        super().__post_init__()
        check_range("algo.lmbda", self.lmbda, 0.0, 1.0)
        check_range("algo.minibatch_size", self.minibatch_size, 1)
        check_range("algo.epochs", self.epochs, 1)
        check_range("algo.lr", self.lr, 0.0, low_open=True)
        check_range("algo.lr_final_fraction", self.lr_final_fraction, 0.0, 1.0, low_open=True)
        check_range("algo.max_grad_norm", self.max_grad_norm, 0.0, low_open=True)
        check_range("algo.clip_epsilon", self.clip_epsilon, 0.0, low_open=True)
        for name in ("entropy_coeff", "critic_coeff", "expert_coeff"):
            check_range(f"algo.{name}", getattr(self, name), 0.0)
        check_choice("algo.loss_critic_type", self.loss_critic_type, ("l2", "l1", "smooth_l1"))
        check_choice("algo.expert_schedule", self.expert_schedule, ("distil", "guide"))
        check_range("algo.guide_fraction", self.guide_fraction, 0.0, 1.0, low_open=True)
        check_range("algo.alpha_min", self.alpha_min, 0.0, 1.0)
        check_range("algo.alpha_max", self.alpha_max, 0.0, 1.0)
        if self.alpha_min > self.alpha_max:
            raise ConfigError(
                f"algo.alpha_min ({self.alpha_min}) must not exceed algo.alpha_max "
                f"({self.alpha_max}): alpha* is kept inside [alpha_min, alpha_max]"
            )
        check_choice("algo.archive_source", self.archive_source, ("value", "value_target"))
        check_range("algo.archive_points", self.archive_points, 1)
        check_range("algo.archive_capacity", self.archive_capacity, 1)
        check_choice("algo.deviation", self.deviation, ("range", "paper"))
        check_range("algo.deviation_floor", self.deviation_floor, 0.0)


class CompiledLoss:
    """A loss module's forward through ``torch.compile``, or its eager forward once compiling fails.

    The first call compiles (graph breaks fall back to Python inside the compiled function);
    when compiling raises (no C++ toolchain, an unsupported op), a ``RuntimeWarning`` names the
    error and this and every later call run the eager module, so a run never stops for it. An
    error of the loss itself is raised again by the eager call.
    """

    def __init__(self, loss: LossModule, compiler: Callable[..., Any] | None = None) -> None:
        """``compiler``: what compiles the module (``torch.compile`` when ``None``)."""
        self.loss = loss
        self.compiled: Callable[..., Any] | None = None
        try:
            self.compiled = (compiler or torch.compile)(loss)
        except Exception as err:  # torch.compile itself unavailable: run eagerly
            self._fall_back(err)

    def _fall_back(self, err: Exception) -> None:
        self.compiled = None
        lines = str(err).strip().splitlines() or [""]
        warnings.warn(
            f"experiment.compile: torch.compile of {type(self.loss).__name__} failed "
            f"({type(err).__name__}: {lines[0][:300]}); the update runs eagerly",
            RuntimeWarning,
            stacklevel=3,
        )

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.compiled is not None:
            try:
                return self.compiled(tensordict)
            except Exception as err:  # any compiler failure: run eagerly
                self._fall_back(err)
        return self.loss(tensordict)


class PPOAlgorithm(Algorithm):
    """Multi-agent PPO on a multi-objective loss, one loss per group on (possibly shared) networks.

    Args:
        config: a :class:`PPOConfig` (or a subclass's) dataclass, ``DictConfig`` or mapping.
        env: the untransformed env (its specs size every network).
        model: a :class:`~cimorl.algorithms.config.ModelConfig` (or mapping).

    Keyword Args:
        seed: seeds the variants' own generators (not torch's global RNG: network initialisation
            draws from it, so seed it first for a reproducible run).
        weights_seed: seeds the archive's fixed weights ``w*``, which are also the evaluation
            weights: keep it fixed across training seeds so that seeds are compared on the same
            weights (default: ``seed``).
        total_iterations: the number of updates of the run (lr and α* decay over it).
        device: where the networks, losses and archive live.
    """

    config: PPOConfig
    #: ``OpinionDynamicsWeights`` mode of the modules, or ``None`` for none (weights are given)
    weight_mode: str | None = "full"

    def __init__(
        self,
        config: PPOConfig,
        env: EnvBase,
        model: ModelConfig | Mapping[str, Any],
        *,
        seed: int = 0,
        weights_seed: int | None = None,
        total_iterations: int = 1,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(config, seed=seed, total_iterations=total_iterations)
        model = to_config(ModelConfig, model)
        c = self.config
        self.device = torch.device(device)
        self.modules = make_modules(
            env,
            features=model.features,
            hidden=tuple(model.hidden),
            normalisation=model.normalisation,
            mode=self.weight_mode,
            weights_kwargs=dict(model.weights),
            share_parameters=model.share_parameters,
            conditioning=model.conditioning,
            head_kwargs=model.head_kwargs(),
            encoder_kind=model.encoder,
            encoder_options=dict(model.encoder_options or {}),
        )
        k = {m.num_objectives for m in self.modules.values()}
        if len(k) != 1:
            raise ConfigError(f"every group must have the same number of objectives, got {k}")
        self.archive = ParetoArchive(
            k.pop(),
            capacity=c.archive_capacity,
            num_weights=c.num_eval_weights,
            seed=seed if weights_seed is None else weights_seed,
            normalisation=c.deviation,
            range_floor=self.range_floor(env),
        )
        self.losses: dict[str, LossModule] = {}
        for group, m in self.modules.items():
            loss = self.make_loss(m)
            loss.make_value_estimator(gamma=c.gamma, lmbda=c.lmbda)
            self.losses[group] = loss.to(self.device)
        self.archive.to(self.device)
        #: what the update calls per group: the losses, or their compiled forwards
        self.loss_fns: dict[str, Callable[[TensorDictBase], TensorDictBase]] = dict(self.losses)
        self.params = self.parameters()
        self.param_groups = self.network_parameters()
        self.optimiser = make_adam(
            [{"params": ps, "name": name} for name, ps in self.param_groups.items() if ps], c.lr
        )
        self.scheduler = torch.optim.lr_scheduler.LinearLR(
            self.optimiser,
            start_factor=1.0,
            end_factor=c.lr_final_fraction,
            total_iters=self.total_iterations,
        )

    def range_floor(self, env: EnvBase) -> torch.Tensor | None:
        """``deviation_floor`` x each objective's value scale, ``(r_max - r_min) / (1 - gamma)``.

        The scale comes from the scenario's per-step reward bounds; envs without finite bounds get
        no floor.
        """
        scenario = scenario_of(env)
        if scenario is None:
            return None
        low, high = (torch.tensor(b, dtype=torch.float64) for b in scenario.reward_bounds())
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
            return None
        return (self.config.deviation_floor * (high - low) / (1.0 - self.config.gamma)).float()

    # ------------------------------------------------------------------ variant hooks
    @abc.abstractmethod
    def make_loss(self, modules: CIMORLModules) -> LossModule:
        """The loss of one group (its options from :meth:`loss_kwargs`)."""

    @abc.abstractmethod
    def prepare(self, batch: TensorDictBase) -> TensorDictBase:
        """Advantages (and archive updates) of a collected ``[*B, T]`` batch, in place."""

    def loss_kwargs(self) -> dict[str, Any]:
        """The :class:`~cimorl.objectives.MultiObjectivePPOLoss` options of the config."""
        c = self.config
        return {
            "clip_epsilon": c.clip_epsilon,
            "entropy_coeff": c.entropy_coeff,
            "critic_coeff": c.critic_coeff,
            "expert_coeff": c.expert_coeff,
            "use_expert": c.use_expert,
            "normalize_advantage": c.normalize_advantage,
            "loss_critic_type": c.loss_critic_type,
        }

    # ------------------------------------------------------------------ budgets
    @classmethod
    def check_budget(
        cls, config: PPOConfig, *, num_envs: int, max_steps: int, total_frames: int
    ) -> None:
        super().check_budget(
            config, num_envs=num_envs, max_steps=max_steps, total_frames=total_frames
        )
        c = config
        if c.frames_per_batch < 1 or total_frames < c.frames_per_batch:
            raise ConfigError(
                f"experiment.total_frames ({total_frames}) must be >= algo.frames_per_batch "
                f"({c.frames_per_batch}) >= 1"
            )
        if c.minibatch_size < 1 or c.epochs < 1:
            raise ConfigError("algo.minibatch_size and algo.epochs must be >= 1")
        episode_frames = num_envs * max_steps
        if c.frames_per_batch % episode_frames:
            raise ConfigError(
                f"algo.frames_per_batch ({c.frames_per_batch}) must be a multiple of env.num_envs x "
                f"env.max_steps ({num_envs} x {max_steps} = {episode_frames}): the "
                "collector resets every env at the start of a batch, so a batch must hold whole "
                "episodes; change one of the three"
            )

    def collector_kwargs(self) -> dict[str, Any]:
        # on-policy batches of whole episodes: every env restarts at the start of a batch
        return {"reset_at_each_iter": True}

    # ------------------------------------------------------------------ update
    def parameters(self) -> list[nn.Parameter]:
        """Every trainable parameter once (shared networks are not repeated), in loss order."""
        seen: dict[int, nn.Parameter] = {}
        for loss in self.losses.values():
            for p in loss.parameters():
                seen.setdefault(id(p), p)
        return list(seen.values())

    def network_parameters(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by network, each once: ``actor`` (policy encoder and head), ``weights``
        (the weight predictor) and ``critic`` (its encoder and head); each is clipped alone."""
        groups: dict[str, dict[int, nn.Parameter]] = {"actor": {}, "weights": {}, "critic": {}}
        for nets in self._unique_networks().values():
            parts = {
                "actor": (nets.encoder, nets.head),
                "weights": (nets.weights,),
                "critic": (nets.critic_encoder, nets.value_head),
            }
            for name, modules in parts.items():
                for module in modules:
                    for p in [] if module is None else module.parameters():
                        groups[name].setdefault(id(p), p)
        out = {name: list(ps.values()) for name, ps in groups.items()}
        if sum(map(len, out.values())) != len(self.params):
            raise RuntimeError("the losses train parameters outside the algorithm's networks")
        return out

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """``epochs`` passes of shuffled minibatches over ``batch`` (a ``[*B, T]`` rollout).

        Returns the iteration's diagnostics: every ``loss_*`` summed over groups and averaged over
        minibatches, the other loss outputs averaged over groups too (vector ones as
        ``name_i``), ``grad_norm_<network>`` (before clipping; each network is clipped to
        ``max_grad_norm`` on its own, as MAPPO implementations clip actor and critic apart),
        ``lr``, ``archive_size`` and ``archive_selected`` (distinct entries the ``w*`` select).
        """
        c = self.config
        with torch.no_grad():
            self.prepare(batch)
        if c.use_expert:  # alpha* of Eq. (12) (no expert: PPO alone, 1)
            last = max(1, self.total_iterations - 1)
            if c.expert_schedule == "distil":  # 1 -> 0 over the run
                alpha = max(0.0, 1.0 - self.iteration / last)
            else:  # guide: 0 -> 1 over the first guide_fraction of the run
                alpha = min(1.0, self.iteration / max(1.0, c.guide_fraction * last))
            for loss in self.losses.values():
                loss.set_alpha(min(max(alpha, c.alpha_min), c.alpha_max))
        data = batch.reshape(-1)
        sums: dict[str, float] = {}
        count = 0
        for _ in range(c.epochs):
            perm = torch.randperm(data.shape[0], device=data.device)
            for idx in perm.split(c.minibatch_size):
                total = self._minibatch_loss(data[idx], sums)
                self.optimiser.zero_grad(set_to_none=True)
                total.backward()
                for name, params in self.param_groups.items():
                    if params:
                        grad = torch.nn.utils.clip_grad_norm_(params, c.max_grad_norm)
                        key = f"grad_norm_{name}"
                        sums[key] = sums.get(key, 0.0) + float(grad)
                self.optimiser.step()
                count += 1
        self.scheduler.step()
        self.iteration += 1
        groups = len(self.losses)
        # losses: summed over groups (the objective minimised); diagnostics: averaged over them
        row = {
            k: v / count if k.startswith(("loss_", "grad_norm")) else v / (count * groups)
            for k, v in sums.items()
        }
        row["lr"] = self.optimiser.param_groups[0]["lr"]
        row["archive_size"] = len(self.archive)
        row["archive_selected"] = int(self.archive.assignment()[0].unique().numel())
        return row

    def compile_update(self) -> None:
        """Every loss's forward (and so the update's backward) through ``torch.compile``.

        The values are those of the eager update to float rounding; each minibatch shape
        compiles once (the first update pays for it). A failing compiler warns and runs eagerly
        (:class:`CompiledLoss`).
        """
        self.loss_fns = {g: CompiledLoss(loss) for g, loss in self.losses.items()}

    def _minibatch_loss(self, minibatch: TensorDictBase, sums: dict[str, float]) -> torch.Tensor:
        """Sum of every group's ``loss_*``; every output is added to ``sums`` (floats)."""
        total: Any = 0.0
        for loss in self.loss_fns.values():
            out = loss(minibatch)
            for key, value in out.items():
                if key.startswith("loss_"):
                    total = total + value
                flat = value.detach().float().reshape(-1)
                names = [key] if flat.numel() == 1 else [f"{key}_{i}" for i in range(flat.numel())]
                for name, v in zip(names, flat.tolist(), strict=True):
                    sums[name] = sums.get(name, 0.0) + v
        return total

    # ------------------------------------------------------------------ acting and values
    def eval_policy(self) -> TensorDictModuleBase:
        return TensorDictSequential(*[m.acting for m in self.modules.values()])

    @torch.no_grad()
    def critic_values(self, td: TensorDictBase, weights: torch.Tensor) -> torch.Tensor:
        values = []
        for g, m in self.modules.items():
            sub = td.clone(False)
            w = weights.to(sub.device) if sub.device is not None else weights
            sub.set((g, "weights"), w.unsqueeze(-2).expand(*w.shape[:-1], m.n_agents, -1))
            values.append(m.critic(sub)[self.losses[g].tensor_keys.value])
        return torch.cat(values, -2).mean(-2)

    # ------------------------------------------------------------------ state
    def _unique_networks(self) -> dict[str, Any]:
        """Each distinct :class:`~cimorl.modules.AgentNetworks`, under the first group using it."""
        out: dict[str, Any] = {}
        seen: set[int] = set()
        for g, m in self.modules.items():
            if id(m.networks) not in seen:
                seen.add(id(m.networks))
                out[g] = m.networks
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "networks": {
                g: {
                    part: getattr(nets, part).state_dict()
                    for part in _NETWORK_PARTS
                    if getattr(nets, part) is not None
                }
                for g, nets in self._unique_networks().items()
            },
            "loss_buffers": {
                g: {k: v.clone() for k, v in loss.named_buffers(recurse=False)}
                for g, loss in self.losses.items()
            },
            "archive": self.archive.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "iteration": self.iteration,
        }

    def load_state_dict(self, state: Mapping[str, Any], *, networks_only: bool = False) -> None:
        nets = self._unique_networks()
        saved = state["networks"]
        if set(saved) != set(nets):
            raise ConfigError(
                f"the checkpoint holds networks for groups {sorted(saved)}, this algorithm for "
                f"{sorted(nets)}: it was trained on another scenario or with other sharing"
            )
        for g, networks in nets.items():
            for part in _NETWORK_PARTS:
                module = getattr(networks, part)
                if module is not None:
                    module.load_state_dict(saved[g][part])
        self.archive.load_state_dict(state["archive"])
        if networks_only:
            return
        for g, loss in self.losses.items():
            for name, value in state["loss_buffers"][g].items():
                getattr(loss, name).copy_(value)
        self.optimiser.load_state_dict(state["optimiser"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.iteration = int(state["iteration"])
