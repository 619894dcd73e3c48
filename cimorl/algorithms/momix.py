"""MO-MIX (Hu et al., TPAMI 2023): weight-conditioned value decomposition, off-policy, discrete moves.

What the algorithm owns (docs/momix.md has the readings of the paper):

* the env side: :class:`~cimorl.envs.CompassActions` (stay or a move of ``compass_step`` toward
  one of the ``3^d - 1`` compass points) and :class:`~cimorl.envs.EpisodeWeights` (one training
  preference per episode, drawn from ``num_policy_weights`` candidates);
* per group, agent Q-vector networks ``Q_i(o_i, ·, w)`` and a :class:`ParallelMixer` (TorchRL
  ``QMixer`` per objective), target copies updated by TorchRL's ``HardUpdate``/``SoftUpdate``,
  one :class:`~cimorl.objectives.MOMixLoss` per group and one Adam;
* acting: the greedy ``argmax_a w·Q_i`` (TorchRL's ``QValueModule``) behind TorchRL's
  ``EGreedyModule`` (ε annealed over ``eps_anneal_frames`` collected frames);
* a TorchRL replay buffer (``TensorDictReplayBuffer`` on ``LazyTensorStorage``): each ``update``
  extends it with the collected transitions and takes ``updates_per_batch`` sampled minibatch
  steps (none until it holds ``learning_starts`` transitions);
* MO-MIX's exploration guide: every ``guide_interval`` iterations the candidates' predicted
  team values are computed on states of the batch, and the preferences are drawn more often
  where the predicted non-dominated set is sparse (crowding distance), mixed with uniform.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from omegaconf import MISSING
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import EGreedyModule
from torchrl.objectives import HardUpdate, SoftUpdate

from cimorl._utils import derived_seed, scenario_of
from cimorl.algorithms.base import Algorithm, make_adam
from cimorl.algorithms.config import AlgorithmConfig, ModelConfig, check_choice, check_range
from cimorl.algorithms.registry import register, to_config
from cimorl.envs import CompassActions, CompassReference, EpisodeWeights, compass_directions
from cimorl.errors import ConfigError
from cimorl.modules.qmix import MOMixModules, make_momix_modules
from cimorl.objectives import (
    MOMixLoss,
    ParetoArchive,
    crowding_distance,
    non_dominated,
    uniform_simplex,
)

__all__ = ["MOMIX", "MOMIXConfig"]

#: random streams of the training seed (cimorl._utils.derived_seed)
_WEIGHT_SET_STREAM, _EPISODE_STREAM = 1, 2


@dataclass
class MOMIXConfig(AlgorithmConfig):
    """MO-MIX's hyperparameters (the paper's table in ``conf/preset/paper.yaml``; defaults in YAML).

    ``frames_per_batch`` is what the collector gathers between two updates: whole episodes of
    every env (``env.num_envs x env.max_steps`` or a multiple), as QMIX's episode runner.
    """

    lr: float = MISSING
    max_grad_norm: float = MISSING
    minibatch_size: int = MISSING  # transitions per gradient step (the table: 256)
    buffer_size: int = MISSING  # replay capacity in transitions (the table: 150e3)
    updates_per_batch: int = MISSING  # gradient steps per collected batch
    learning_starts: int = MISSING  # transitions in the buffer before the first step
    eps_init: float = MISSING
    eps_end: float = MISSING  # the table's "entropy 0.05" read as QMIX's final epsilon
    eps_anneal_frames: int = MISSING
    target_update: str = MISSING  # hard | soft
    target_update_interval: int = MISSING  # gradient steps between hard copies
    tau: float = MISSING  # soft update: target <- (1 - tau) target + tau online
    mixing_embed_dim: int = MISSING
    compass_step: float = MISSING  # length of a discrete move in arena units
    position_key: str | None = MISSING  # observation leaf of the agent's position (None: moves)
    num_policy_weights: int = MISSING  # candidate training preferences
    guide: bool = MISSING  # MO-MIX's exploration guide (else uniform over the candidates)
    guide_interval: int = MISSING  # iterations between two guide updates
    guide_states: int = MISSING  # states of the batch the candidates are valued on
    guide_uniform: float = MISSING  # share of the uniform draw in the guide's probabilities
    vector_coeff: float = MISSING
    scalarised_coeff: float = MISSING
    double_q: bool = MISSING
    loss_function: str = MISSING  # l2 | l1 | smooth_l1
    archive_capacity: int = MISSING
    archive_points: int = MISSING  # team value vectors inserted per iteration, at most
    checkpoint_replay: bool = MISSING  # save the replay buffer (exact resume; ~2.4 KB/transition)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_range("algo.lr", self.lr, 0.0, low_open=True)
        check_range("algo.max_grad_norm", self.max_grad_norm, 0.0, low_open=True)
        for name in ("minibatch_size", "buffer_size", "eps_anneal_frames", "num_policy_weights"):
            check_range(f"algo.{name}", getattr(self, name), 1)
        for name in ("updates_per_batch", "learning_starts"):
            check_range(f"algo.{name}", getattr(self, name), 0)
        for name in ("eps_init", "eps_end", "guide_uniform"):
            check_range(f"algo.{name}", getattr(self, name), 0.0, 1.0)
        check_choice("algo.target_update", self.target_update, ("hard", "soft"))
        check_range("algo.target_update_interval", self.target_update_interval, 1)
        check_range("algo.tau", self.tau, 0.0, 1.0, low_open=True)
        check_range("algo.mixing_embed_dim", self.mixing_embed_dim, 1)
        check_range("algo.compass_step", self.compass_step, 0.0, 2.0, low_open=True)
        check_range("algo.guide_interval", self.guide_interval, 1)
        check_range("algo.guide_states", self.guide_states, 1)
        for name in ("vector_coeff", "scalarised_coeff"):
            check_range(f"algo.{name}", getattr(self, name), 0.0)
        if self.vector_coeff + self.scalarised_coeff == 0:
            raise ValueError("algo.vector_coeff and algo.scalarised_coeff cannot both be 0")
        check_choice("algo.loss_function", self.loss_function, ("l2", "l1", "smooth_l1"))
        check_range("algo.archive_capacity", self.archive_capacity, 1)
        check_range("algo.archive_points", self.archive_points, 1)
        if self.learning_starts > self.buffer_size:
            raise ValueError(
                f"algo.learning_starts ({self.learning_starts}) must be <= algo.buffer_size "
                f"({self.buffer_size}): the buffer would never hold enough transitions"
            )


@register("momix", MOMIXConfig)
class MOMIX(Algorithm):
    """MO-MIX on the shared training loop (see the module docstring).

    Args:
        config: a :class:`MOMIXConfig` (or ``DictConfig`` / mapping).
        env: the untransformed env (its specs size every network).
        model: a :class:`~cimorl.algorithms.config.ModelConfig` (sizes, conditioning, sharing).

    Keyword Args:
        seed, weights_seed, total_iterations, device: as for the PPO family.
    """

    on_policy: ClassVar[bool] = False
    #: the exploration guide sets the training env's transform: collection must be in-process
    single_process_collector: ClassVar[bool] = True

    config: MOMIXConfig
    modules: dict[str, MOMixModules]

    def __init__(
        self,
        config: MOMIXConfig | Mapping[str, Any],
        env: EnvBase,
        model: ModelConfig | Mapping[str, Any],
        *,
        seed: int = 0,
        weights_seed: int | None = None,
        total_iterations: int = 1,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(
            to_config(MOMIXConfig, config), seed=seed, total_iterations=total_iterations
        )
        c, model = self.config, to_config(ModelConfig, model)
        self.device = torch.device(device)
        groups = list(env.full_action_spec.keys())
        dims = {env.full_action_spec[g, "action"].shape[-1] for g in groups}
        if len(dims) != 1:
            raise ConfigError(f"momix needs one action size for every group, got {sorted(dims)}")
        directions = compass_directions(dims.pop())  # [3^d, d]: the discrete moves
        num_actions = directions.shape[0]
        self.modules = make_momix_modules(
            env,
            num_actions=num_actions,
            features=model.features,
            hidden=tuple(model.hidden),
            normalisation=model.normalisation,
            conditioning=model.conditioning,
            embed_dim=c.mixing_embed_dim,
            share_parameters=model.share_parameters,
            encoder_kind=model.encoder,
            encoder_options=dict(model.encoder_options or {}),
        )
        ks = {m.num_objectives for m in self.modules.values()}
        if len(ks) != 1:
            raise ConfigError(f"every group must have the same number of objectives, got {ks}")
        k = ks.pop()
        self.archive = ParetoArchive(
            k,
            capacity=c.archive_capacity,
            num_weights=c.num_eval_weights,
            seed=seed if weights_seed is None else weights_seed,
        ).to(self.device)
        self.reward_scale = self._reward_scale(env, k)
        self.losses = {
            g: MOMixLoss(
                m.q_network,
                m.mixer,
                m.mixer_state,
                group=g,
                gamma=c.gamma,
                reward_scale=self.reward_scale,
                vector_coeff=c.vector_coeff,
                scalarised_coeff=c.scalarised_coeff,
                double_q=c.double_q,
                loss_function=c.loss_function,
            ).to(self.device)
            for g, m in self.modules.items()
        }
        self.updaters = [
            HardUpdate(loss, value_network_update_interval=c.target_update_interval)
            if c.target_update == "hard"
            else SoftUpdate(loss, tau=c.tau)
            for loss in self.losses.values()
        ]
        self.params = self._unique_parameters()
        self.optimiser = make_adam(self.params, c.lr)
        # training preferences: a stream of the training seed, apart from w* (the evaluation)
        gen = torch.Generator().manual_seed(derived_seed(self.seed, _WEIGHT_SET_STREAM))
        self.candidates = uniform_simplex(c.num_policy_weights, k, gen)
        self.episode_weights = EpisodeWeights(
            self.candidates, seed=derived_seed(self.seed, _EPISODE_STREAM)
        )
        self.compass = CompassActions(c.compass_step, c.position_key, groups=groups)
        # the same map on the policy side, for the continuous envs of evaluation and deployment
        self.reference = CompassReference(
            {g: directions for g in groups}, c.compass_step, c.position_key
        )
        self.mixers_loaded = True  # False once only the agent networks fit (another team size)
        self.transforms = [self.compass, self.episode_weights]
        self.explore = {
            g: EGreedyModule(
                m.action_spec,
                eps_init=c.eps_init,
                eps_end=c.eps_end,
                annealing_num_steps=c.eps_anneal_frames,
                action_key=(g, "action"),
            ).to(self.device)
            for g, m in self.modules.items()
        }
        self.policy = TensorDictSequential(
            *[part for g, m in self.modules.items() for part in (m.greedy, self.explore[g])]
        )
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(c.buffer_size, device=self.device),
            batch_size=c.minibatch_size,
        )
        self.updates = 0  # gradient steps so far

    @staticmethod
    def _reward_scale(env: EnvBase, k: int) -> torch.Tensor:
        """``1 / (r_max - r_min)`` per objective from the scenario's reward bounds (else 1)."""
        scenario = scenario_of(env)
        scale = torch.ones(k)
        if scenario is not None:
            low, high = (torch.tensor(b, dtype=torch.float64) for b in scenario.reward_bounds())
            span = high - low
            ok = torch.isfinite(span) & (span > 0)
            scale[ok] = (1.0 / span[ok]).float()
        return scale

    def _unique_parameters(self) -> list[nn.Parameter]:
        seen: dict[int, nn.Parameter] = {}
        for loss in self.losses.values():
            for p in loss.parameters():
                seen.setdefault(id(p), p)
        return list(seen.values())

    # ------------------------------------------------------------------ budgets
    @classmethod
    def check_budget(
        cls, config: MOMIXConfig, *, num_envs: int, max_steps: int, total_frames: int
    ) -> None:
        super().check_budget(
            config, num_envs=num_envs, max_steps=max_steps, total_frames=total_frames
        )
        episode_frames = num_envs * max_steps
        if config.frames_per_batch % episode_frames:
            raise ConfigError(
                f"algo.frames_per_batch ({config.frames_per_batch}) must be a multiple of "
                f"env.num_envs x env.max_steps ({num_envs} x {max_steps} = {episode_frames}): "
                "MO-MIX collects whole episodes (as QMIX's episode runner does), so that a "
                "checkpoint falls between episodes and a resumed run is exact"
            )
        if total_frames < config.frames_per_batch:
            raise ConfigError(
                f"experiment.total_frames ({total_frames}) must be >= algo.frames_per_batch "
                f"({config.frames_per_batch})"
            )

    def collector_kwargs(self) -> dict[str, Any]:
        # whole episodes per batch: every env restarts at the start of a batch
        return {"reset_at_each_iter": True}

    # ------------------------------------------------------------------ update
    def _transitions(self, batch: TensorDictBase) -> TensorDictBase:
        """The keys the losses read, flattened to ``[E * T]`` transitions (what the buffer holds)."""
        keys = [k for loss in self.losses.values() for k in loss.in_keys]
        keys.append(("next", "done"))
        return batch.select(*dict.fromkeys(keys)).reshape(-1)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """Extend the replay buffer with ``batch``, then ``updates_per_batch`` minibatch steps.

        Returns ``loss_qvalue`` (summed over groups, averaged over the steps; absent before
        ``learning_starts``), ``td_error_<k>``, ``q_tot_<k>`` (scaled units), ``grad_norm``,
        ``epsilon``, ``buffer_size``, ``updates`` and ``archive_size``.
        """
        c = self.config
        with torch.no_grad():
            self.buffer.extend(self._transitions(batch).to(self.device))
        for explore in self.explore.values():
            explore.step(batch.numel())
        sums: dict[str, float] = {}
        steps = c.updates_per_batch if len(self.buffer) >= max(1, c.learning_starts) else 0
        for _ in range(steps):
            sample = self.buffer.sample()
            total: Any = 0.0
            for loss in self.losses.values():
                out = loss(sample)
                total = total + out["loss_qvalue"]
                for key, value in out.items():
                    flat = value.detach().float().reshape(-1).tolist()
                    names = [key] if len(flat) == 1 else [f"{key}_{i}" for i in range(len(flat))]
                    for name, v in zip(names, flat, strict=True):
                        sums[name] = sums.get(name, 0.0) + v
            self.optimiser.zero_grad(set_to_none=True)
            total.backward()
            grad = torch.nn.utils.clip_grad_norm_(self.params, c.max_grad_norm)
            sums["grad_norm"] = sums.get("grad_norm", 0.0) + float(grad)
            self.optimiser.step()
            for updater in self.updaters:
                updater.step()
            self.updates += 1
        groups = len(self.losses)
        row = {
            k: v / steps if k in ("loss_qvalue", "grad_norm") else v / (steps * groups)
            for k, v in sums.items()
        }
        with torch.no_grad():
            self._archive_values(batch)
            if c.guide and (self.iteration + 1) % c.guide_interval == 0 and steps:
                probabilities = self.guide_probabilities(batch)
                self.episode_weights.set_probabilities(probabilities)
                row["guide_max_probability"] = float(probabilities.max())
        self.iteration += 1
        row["epsilon"] = float(next(iter(self.explore.values())).eps)
        row["buffer_size"] = len(self.buffer)
        row["updates"] = self.updates
        row["archive_size"] = len(self.archive)
        return row

    # ------------------------------------------------------------------ values
    def _team_values(self, td: TensorDictBase, weights: torch.Tensor) -> torch.Tensor:
        """Greedy ``Q_tot`` [*B, K] (raw reward units, mean over groups) at ``weights`` [*B, K]."""
        values = []
        for g, m in self.modules.items():
            loss = self.losses[g]
            sub = td.copy()
            w_agents = weights.unsqueeze(-2).expand(*weights.shape[:-1], m.n_agents, -1)
            sub.set((g, "weights"), w_agents)
            q = loss.q_vectors(sub)  # [*B, N, A, K]
            best = (q * w_agents.unsqueeze(-2)).sum(-1).argmax(-1)
            values.append(loss.mixed(loss._chosen(q, best), sub, weights))
        return torch.stack(values).mean(0) / self.reward_scale.to(weights.device)

    def _archive_values(self, batch: TensorDictBase) -> None:
        """The batch's greedy team values at its own preferences into the archive (the front
        seen in training, for the metrics)."""
        flat = batch.reshape(-1)
        idx = torch.linspace(0, flat.shape[0] - 1, min(self.config.archive_points, flat.shape[0]))
        sample = flat[idx.round().long()]
        g = next(iter(self.modules))
        weights = sample.get((g, "weights")).mean(-2)
        self.archive.insert(self._team_values(sample, weights.to(self.device)))

    def guide_probabilities(self, batch: TensorDictBase) -> torch.Tensor:
        """MO-MIX's exploration guide: ``[M]`` draw probabilities of the candidate preferences.

        Each candidate ``w_j`` is valued by the greedy team value averaged over ``guide_states``
        states of ``batch``; candidates on the predicted non-dominated set get probability in
        proportion to their crowding distance (sparse regions are explored more; the extremes
        get the largest finite distance), dominated ones none; ``guide_uniform`` of the mass is
        spread uniformly so that every candidate keeps being tried.
        """
        c = self.config
        flat = batch.reshape(-1)
        count = min(c.guide_states, flat.shape[0])
        idx = torch.linspace(0, flat.shape[0] - 1, count).round().long()
        states = flat[idx]  # [S]
        m = self.candidates.shape[0]
        expanded = states.unsqueeze(0).expand(m, count).clone()  # [M, S]
        w = self.candidates.to(self.device).unsqueeze(1).expand(m, count, -1)  # [M, S, K]
        values = self._team_values(expanded, w).mean(1)  # [M, K]
        front = non_dominated(values)
        p = torch.zeros(m, dtype=torch.float64)
        if front.sum() > 2:
            crowd = crowding_distance(values[front]).double().cpu()
            finite = crowd[torch.isfinite(crowd)]
            top = float(finite.max()) if finite.numel() and finite.max() > 0 else 1.0
            p[front.cpu()] = torch.where(torch.isfinite(crowd), crowd, torch.tensor(top))
        else:
            p[front.cpu()] = 1.0
        if p.sum() <= 0:
            p[:] = 1.0
        p = p / p.sum()
        return c.guide_uniform / m + (1.0 - c.guide_uniform) * p

    @staticmethod
    def _load_acting(loss: MOMixLoss, saved: Mapping[str, torch.Tensor]) -> bool:
        """Load the agent networks (strictly) and the mixers if they fit; whether they did."""
        own = loss.state_dict()
        mixer = {k for k in own if "mixer_params." in k or k.startswith("mixer_state.")}
        fits = all(k in saved and saved[k].shape == own[k].shape for k in mixer)
        keep = {k: v for k, v in saved.items() if fits or k not in mixer}
        missing, unexpected = loss.load_state_dict(keep, strict=False)
        if unexpected or [k for k in missing if k not in mixer]:
            raise RuntimeError(
                f"agent networks do not fit: missing {missing}, unexpected {unexpected}"
            )
        return fits

    # ------------------------------------------------------------------ acting and values
    def eval_policy(self) -> TensorDictModuleBase:
        """Greedy at the written weights, the move mapped to the continuous env's action."""
        greedy = [m.greedy for m in self.modules.values()]
        return TensorDictSequential(*greedy, self.reference)

    @torch.no_grad()
    def critic_values(self, td: TensorDictBase, weights: torch.Tensor) -> torch.Tensor:
        if not self.mixers_loaded:
            raise ConfigError(
                "MO-MIX's mixers were trained for another team size (only the agent networks "
                "were loaded): its team values are not available on this env"
            )
        return self._team_values(td, weights.to(self.device))

    def generators(self) -> dict[str, torch.Generator]:
        return {"episode_weights": self.episode_weights.generator}

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "losses": {g: loss.state_dict() for g, loss in self.losses.items()},
            "archive": self.archive.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "explore": {g: e.state_dict() for g, e in self.explore.items()},
            # the filled rows only (the storage is allocated at its capacity) and the cursor
            "buffer": {
                "data": self.buffer.storage[: len(self.buffer)].clone()
                if len(self.buffer) and self.config.checkpoint_replay
                else None,
                "writer": self.buffer.writer.state_dict(),
            },
            "guide": self.episode_weights.probabilities.clone(),
            "iteration": self.iteration,
            "updates": self.updates,
            "target_counters": [getattr(u, "counter", 0) for u in self.updaters],
        }

    def load_state_dict(self, state: Mapping[str, Any], *, networks_only: bool = False) -> None:
        saved = state["losses"]
        if set(saved) != set(self.losses):
            raise ConfigError(
                f"the checkpoint holds MO-MIX networks for groups {sorted(saved)}, this env has "
                f"{sorted(self.losses)}: it was trained on another scenario"
            )
        self.mixers_loaded = True
        for g, loss in self.losses.items():
            if networks_only:  # acting needs the agent networks; the mixers are sized by the team
                self.mixers_loaded &= self._load_acting(loss, saved[g])
            else:
                loss.load_state_dict(saved[g])
        self.archive.load_state_dict(state["archive"])
        if networks_only:
            return
        self.optimiser.load_state_dict(state["optimiser"])
        for g, explore in self.explore.items():
            explore.load_state_dict(state["explore"][g])
        self.buffer.empty()
        if state["buffer"]["data"] is not None:  # else (checkpoint_replay=false) it refills
            self.buffer.extend(state["buffer"]["data"].to(self.device))
            self.buffer.writer.load_state_dict(state["buffer"]["writer"])
        guide = state["guide"]
        self.episode_weights.set_probabilities(guide if guide.numel() else None)
        self.iteration = int(state["iteration"])
        self.updates = int(state["updates"])
        for updater, counter in zip(self.updaters, state["target_counters"], strict=True):
            if hasattr(updater, "counter"):  # HardUpdate: steps since the last copy
                updater.counter = int(counter)
