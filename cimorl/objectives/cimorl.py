"""The CIMORL loss (paper Sec. IV-B and V): PPO-clip on the worst weighted objective + weight loss.

:class:`CIMORLLoss` is :class:`~cimorl.objectives.ppo.MultiObjectivePPOLoss` with the ``j_max``
scalarisation and one more entry, ``loss_weights``, the regret-based loss of the weight
distribution. It reads the utopia and the regret from a :class:`ParetoArchive`, which may be shared
by the losses of several groups and is therefore saved by its owner, not by the loss.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from cimorl.objectives.pareto import ParetoArchive, RegretKind
from cimorl.objectives.ppo import MultiObjectivePPOLoss
from cimorl.objectives.scalarisation import worst_objective
from cimorl.objectives.surrogate import clipped_surrogate, standardise
from cimorl.objectives.utils import ARCHIVE_POINTS, archive_values, keep_out_of_state_dict

__all__ = ["POLICY_SIGNALS", "CIMORLLoss", "checked_preference"]

#: the policy advantages ``CIMORLLoss`` can scalarise with (its ``policy_signal``)
POLICY_SIGNALS = ("j_max", "weighted_sum", "utility")

ArchiveSource = Literal["value", "value_target"]


class CIMORLLoss(MultiObjectivePPOLoss):
    """The CIMORL loss (paper Sec. IV-B and V) as a TorchRL ``LossModule``.

    With ``d_ji`` the archive's deviation of agent ``j``'s stored critic value on objective ``i``
    (:func:`~cimorl.objectives.objective_deviation`: by default ``(v*_i - V_ji)_+ / (v*_i -
    z^nad_i + eps)`` with the archive's utopia ``v*`` and nadir ``z^nad``; the archive's
    ``normalisation="paper"`` gives Eq. (8)'s ``|V - v*| / (|v*| + eps)``) and ``s_i`` that
    objective's denominator (:meth:`ParetoArchive.scale`):

    * ``j_max = argmax_i sum_j w_ji d_ji`` per sample (:func:`worst_objective`; Sec. IV-B, the
      ``j_max`` display), the worst weighted objective of the team;
    * ``A_team = sum_j A_{j, j_max} / s_{j_max}``, the team advantage of that objective in the
      same units as the deviation (so that objectives of different scales weigh alike once
      standardised), on which the policy's PPO-clip term runs (Sec. V, ``J_pi``) — see :class:`MultiObjectivePPOLoss` for
      ``loss_policy``, ``loss_expert`` (Eq. (12), the expert loss), ``loss_entropy`` and
      ``loss_critic``;
    * ``loss_weights`` (Sec. IV-B, the weight loss ``L_w``) on the log-density ``log W(ŵ | p_w)``
      of the stored weights under the Dirichlet the weight predictor gives now, PPO-clipped with
      ``rho_w = W(ŵ | p_w) / W_old(ŵ | p_w)`` per agent::

          c_j = Â_team - regret_coeff r̂(ŵ_j | w*)
          loss_weights = weights_coeff E[-min(rho_w c, clip(rho_w, 1 - eps, 1 + eps) c)]

      ``r`` is :meth:`ParetoArchive.regret` of the agent's weight and value vector (Sec. IV-B, the
      regret ``r(ŵ|w*)``; ``>= 0``, to minimise; ``regret_kind="paper"`` uses the printed
      formula). At ``rho_w = 1`` the gradient is that of the paper's
      ``E[log W r] - E[log W sum_j A_{j, j_max}]``. With ``normalize_advantage`` both ``Â_team``
      and ``r̂`` are standardised over the batch (a baseline: the expected gradient keeps its
      direction).

    Gradient paths: ``loss_weights`` reaches the weight predictor and the encoder (through the
    embedding); ``loss_policy``/``loss_expert``/``loss_entropy`` reach the actor and the encoder
    (through the features) — the weights are the stored samples, an input, so never the weight
    predictor; ``loss_critic`` reaches the critic only (it has its own encoder). Advantages,
    values, ``j_max`` and the regret carry no gradient.

    The archive: :meth:`compute_advantage` (run once per rollout, or by ``forward`` when the
    batch has no advantage) inserts per-agent value vectors into the :class:`ParetoArchive`
    (:meth:`update_archive`), which updates the utopia (the paper's schedule: once per rollout
    iteration). ``forward`` needs a non-empty archive. The archive is a registered submodule
    (``loss.to(device)`` moves it) but is **not** in ``loss.state_dict()``, and
    ``loss.load_state_dict`` leaves it as it is (see :func:`keep_out_of_state_dict`): the losses of
    several groups share one archive, so its owner saves ``archive.state_dict()`` once.

    Args:
        actor_network: the policy (``ProbabilisticActor``) on features and stored weights.
        critic_network: the vector critic ``V(z, w)``.
        weight_network: the weight predictor (``OpinionDynamicsWeights``) writing the Dirichlet
            concentration from the embedding, adjacency and the stored ``x1``/``x2``.
        weight_sampler: the Dirichlet ``ProbabilisticTensorDictModule`` (its ``get_dist`` reads the
            concentration).

    Keyword Args:
        encoder: the encoder shared by the actor and the weight predictor (run once per call).
        archive: the Pareto archive (front, utopia, ``w*``); default a new
            ``ParetoArchive(num_objectives)``.
        num_objectives: ``K``, needed when ``archive`` is not given.
        group: the TorchRL group; prefixes every default key but ``done``/``terminated``.
        weights_coeff: weight of ``loss_weights``.
        regret_coeff: weight of the regret inside the weight term's coefficient.
        regret_kind: ``"selection"`` (default, ``>= 0``) or ``"paper"``; see
            :meth:`ParetoArchive.regret`.
        archive_points: at most this many per-agent value vectors (evenly strided) are inserted
            per :meth:`update_archive` (:func:`archive_values`), which keeps the archive's
            pairwise dominance cheap.
        archive_source: insert the critic values (``"value"``, the paper's ``V^{pi, w}``) or the
            GAE targets (``"value_target"``).
        policy_signal: ``"j_max"`` (the paper: the team advantage of the worst weighted
            objective) or ``"weighted_sum"`` (an ablation: ``sum_j sum_i w_ji A_ji / s_i``, every
            objective's advantage in every sample, as MOMAPPO's linear scalarisation gives it;
            ``j_max_hist`` is still reported) or ``"utility"``: the (sub)gradient direction of the
            utility the evaluation scores, Eq. (3) ``min_i sum_j w_ji g_ji + rho sum_ji g_ji``
            with ``g = (V - z) / s`` the gain over the nadir in range units, i.e.
            ``sum_j w_{j,b} A_{j,b} / s_b + rho sum_ji A_ji / s_i`` with ``b`` the binding
            objective ``argmin_i sum_j w_ji g_ji`` (reported as ``binding_hist``). ``j_max`` and
            ``weighted_sum`` read a large ``w_k`` as "serve k"; this utility's optimum has
            ``J_k`` proportional to ``1 / w_k`` (docs/objectives.md, "Which way a weight
            points"). ``loss_weights`` uses the same team advantage.
        rho: the augmentation ``rho >= 0`` of the ``"utility"`` signal (the evaluation's).
        signal_mix: ``lambda`` in [0, 1]: the ``"weighted_sum"`` signal weighs the advantages with
            ``(1 - lambda) w + lambda / K`` instead of ``w``, so that an objective of near-zero
            weight keeps ``lambda / K`` of the signal (the policy still acts from ``w``; the
            weight term and ``j_max`` are unchanged). 0, the default, is ``weighted_sum`` as
            above; 1 is the unweighted sum.
        signal_floor: ``f >= 0``: the ``"weighted_sum"`` signal weighs the advantages with
            ``max(w, f)`` (after ``signal_mix``): an objective keeps ``f`` of the signal at the
            weights that give it less, and its signal elsewhere is the weights'. 0, the
            default: off.
        signal_objectives: the objectives (indices into ``K``, negative from the end) that
            ``signal_mix`` and ``signal_floor`` apply to; the others keep ``w``. ``None``, the
            default: every objective. ``(-2, -1)`` picks the resource scenario's collision and
            connectivity, so the deliveries' signal stays the weights'.
        **kwargs: the options of :class:`MultiObjectivePPOLoss` (``clip_epsilon``,
            ``entropy_coeff``, ``critic_coeff``, ``expert_coeff``, ``alpha``, ``use_expert``,
            ``normalize_advantage``, ``loss_critic_type``, ``reduction``).

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.modules import make_resource_modules
        >>> from cimorl.objectives import CIMORLLoss
        >>> _ = torch.manual_seed(0)
        >>> env = ResourceAssignmentEnv(num_envs=2, seed=0, max_steps=4)
        >>> m = make_resource_modules(env)
        >>> env = TransformedEnv(env, m.env_transforms())
        >>> with torch.no_grad():
        ...     rollout = env.rollout(4, m.policy)  # [2, 4]
        >>> loss = CIMORLLoss.from_modules(m)
        >>> _ = loss.make_value_estimator(gamma=0.99, lmbda=0.95)  # the default, made explicit
        >>> rollout = loss.compute_advantage(rollout)  # + archive insertion
        >>> rollout["agents", "advantage"].shape  # [*B, T, N, K]
        torch.Size([2, 4, 5, 6])
        >>> out = loss(rollout)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_critic', 'loss_entropy', 'loss_policy', 'loss_weights']
        >>> out["j_max_hist"].shape  # share of samples whose worst objective is i
        torch.Size([6])
        >>> total = sum(v for k, v in out.items() if k.startswith("loss_"))
        >>> total.backward()
        >>> any(k.startswith("archive.") for k in loss.state_dict())  # saved by its owner
        False
    """

    @dataclass
    class _AcceptedKeys(MultiObjectivePPOLoss._AcceptedKeys):
        """The keys of :class:`MultiObjectivePPOLoss` plus the weights' log-probability.

        Attributes:
            weights_log_prob: ``log W_old(ŵ | p_w)`` ``[*B, N]`` at collection.
            regret: ``r(ŵ | w*)`` ``[*B, N]``, written by :meth:`CIMORLLoss.compute_advantage`
                (computed in ``forward`` when absent).
        """

        weights_log_prob: NestedKey = ("agents", "weights_log_prob")
        regret: NestedKey = ("agents", "regret")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _schedulable_buffers = frozenset({"weights_coeff", "regret_coeff"})
    _loss_names = (*MultiObjectivePPOLoss._loss_names, "loss_weights")
    _diagnostic_names = (
        *MultiObjectivePPOLoss._diagnostic_names,
        "regret",
        "weights_clip_fraction",
        "weights_kl_approx",
        "j_max_hist",
    )

    weights_coeff: Tensor
    regret_coeff: Tensor

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        critic_network: TensorDictModuleBase,
        weight_network: TensorDictModuleBase,
        weight_sampler: TensorDictModuleBase,
        *,
        encoder: TensorDictModuleBase | None = None,
        archive: ParetoArchive | None = None,
        num_objectives: int | None = None,
        group: str | tuple[str, ...] = "agents",
        weights_coeff: float = 1.0,
        regret_coeff: float = 1.0,
        regret_kind: RegretKind = "selection",
        archive_points: int = ARCHIVE_POINTS,
        archive_source: ArchiveSource = "value",
        policy_signal: str = "j_max",
        preference: Tensor | None = None,
        preference_coeff: float = 0.0,
        rho: float = 0.01,
        signal_mix: float = 0.0,
        signal_floor: float = 0.0,
        signal_objectives: Sequence[int] | None = None,
        **kwargs: Any,
    ) -> None:
        if policy_signal not in POLICY_SIGNALS:
            raise ValueError(
                f"policy_signal must be one of {list(POLICY_SIGNALS)}, got {policy_signal!r}"
            )
        if not rho >= 0:  # also NaN
            raise ValueError(f"rho must be >= 0, got {rho}")
        for name, value, verb in (
            ("signal_mix", signal_mix, "mixes"),
            ("signal_floor", signal_floor, "floors"),
        ):
            if not 0.0 <= value <= 1.0:  # also NaN
                raise ValueError(f"{name} must lie in [0, 1], got {value}")
            if value and policy_signal != "weighted_sum":
                raise ValueError(
                    f"{name}={value} {verb} the weights of policy_signal='weighted_sum' only, "
                    f"got policy_signal={policy_signal!r}"
                )
        if not hasattr(weight_sampler, "get_dist"):
            raise ValueError(
                "weight_sampler must build the Dirichlet with get_dist(tensordict) (a "
                f"ProbabilisticTensorDictModule), got {type(weight_sampler).__name__}"
            )
        if archive is None:
            if num_objectives is None:
                raise ValueError("give archive= or num_objectives= (K) to build the ParetoArchive")
            archive = ParetoArchive(num_objectives)
        elif num_objectives is not None and num_objectives != archive.num_objectives:
            raise ValueError(
                f"num_objectives={num_objectives} does not match the archive's "
                f"{archive.num_objectives}"
            )
        if regret_kind not in ("selection", "paper"):
            raise ValueError(f"regret_kind must be 'selection' or 'paper', got {regret_kind!r}")
        if archive_points < 1:
            raise ValueError(f"archive_points must be >= 1, got {archive_points}")
        if archive_source not in ("value", "value_target"):
            raise ValueError(
                f"archive_source must be 'value' or 'value_target', got {archive_source!r}"
            )
        super().__init__(actor_network, critic_network, encoder=encoder, group=group, **kwargs)
        self.weight_network = weight_network
        self.weight_sampler = weight_sampler
        self.archive = archive
        keep_out_of_state_dict(self, "archive")
        self.regret_kind = regret_kind
        self.archive_points = int(archive_points)
        self.archive_source = archive_source
        self.policy_signal = policy_signal
        self.rho = float(rho)
        self.signal_mix = float(signal_mix)
        self.signal_floor = float(signal_floor)
        k = archive.num_objectives
        self.signal_objectives = _objective_indices(signal_objectives, k)
        # [K]: 1 where signal_mix / signal_floor apply; a plain tensor, not a buffer, so that the
        # loss's buffers (what a checkpoint must hold) are the same with or without the options
        self._signal_chosen = torch.zeros(k)
        self._signal_chosen[list(self.signal_objectives)] = 1.0
        device = self.alpha.device
        self.register_coeff_buffer("weights_coeff", float(weights_coeff), device=device)
        self.register_coeff_buffer("regret_coeff", float(regret_coeff), device=device)
        self.register_buffer("preference", checked_preference(preference, k).to(device))
        if preference_coeff < 0:
            raise ValueError(f"preference_coeff must be >= 0, got {preference_coeff}")
        self.register_coeff_buffer("preference_coeff", float(preference_coeff), device=device)

    @classmethod
    def from_modules(
        cls, modules: Any, *, archive: ParetoArchive | None = None, **kwargs: Any
    ) -> CIMORLLoss:
        """Build the loss from a :class:`~cimorl.modules.CIMORLModules` (one group's parts).

        Args:
            modules: has ``actor``, ``critic``, ``weights``, ``sampler``, ``encoder``, ``group``
                and ``num_objectives``.
            archive: the Pareto archive; default ``ParetoArchive(modules.num_objectives)``.
            **kwargs: further options of :class:`CIMORLLoss`.
        """
        kwargs.setdefault("group", modules.group)
        return cls(
            modules.actor,
            modules.critic,
            modules.weights,
            modules.sampler,
            encoder=modules.encoder,
            archive=archive,
            num_objectives=None if archive is not None else modules.num_objectives,
            **kwargs,
        )

    def _networks_in_order(self) -> list[TensorDictModuleBase]:
        nets = super()._networks_in_order()
        return [*nets[:-2], self.weight_network, *nets[-2:]]

    def _extra_in_keys(self) -> tuple[NestedKey, ...]:
        return (self.tensor_keys.weights_log_prob, self.tensor_keys.regret)

    # ------------------------------------------------------------------ archive
    def update_archive(self, tensordict: TensorDictBase) -> Tensor:
        """Insert the batch's per-agent value vectors into the archive (and update the utopia).

        :func:`archive_values` on the ``archive_source`` key with ``archive_points``, the agent
        mask respected.

        Args:
            tensordict: holds ``value`` (or ``value_target``, see ``archive_source``)
                ``[*B, N, K]``.

        Returns:
            ``[P]`` bool: which of the inserted vectors are archive entries afterwards.
        """
        tk = self.tensor_keys
        source = getattr(tk, self.archive_source)
        return archive_values(
            tensordict, self.archive, source, self.archive_points, agent_mask=tk.agent_mask
        )

    def compute_advantage(
        self, tensordict: TensorDictBase, *, update_archive: bool = True
    ) -> TensorDictBase:
        """Vector advantages (see :meth:`MultiObjectivePPOLoss.compute_advantage`) + archive update.

        After the estimator, the batch's values are inserted into the archive and the regret of
        every sample is written to the ``regret`` key (:meth:`regret`), so that the PPO epochs
        over this rollout do not recompute it.

        Args:
            tensordict: ``[*B, T]`` rollout; modified in place.
            update_archive: insert the batch's values into the archive afterwards (once per
                rollout iteration is the paper's schedule).

        Returns:
            The same tensordict.
        """
        super().compute_advantage(tensordict)
        if update_archive:
            self.update_archive(tensordict)
        if len(self.archive) > 0:
            tensordict.set(self.tensor_keys.regret, self.regret(tensordict))
        return tensordict

    @torch.no_grad()
    def regret(self, tensordict: TensorDictBase) -> Tensor:
        """Regret ``r(ŵ_j | w*)`` ``[*B, N]`` of the stored weights, for the stored values.

        :meth:`ParetoArchive.regret` of each agent's weight and value vector. It only depends on
        the data and the archive, so :meth:`compute_advantage` stores it once per rollout (the
        ``regret`` key) instead of recomputing it for every minibatch.

        Args:
            tensordict: holds ``weights`` and ``value`` ``[*B, N, K]``.

        Returns:
            ``[*B, N]``, ``>= 0`` with the default ``regret_kind="selection"``.
        """
        self._utopia()
        weights = self._require(tensordict, "weights")
        value = self._require(tensordict, "value")
        self._check("value", value, weights.shape, " (the weights' shape [*B, N, K])")
        return self.archive.regret(weights, value, kind=self.regret_kind).to(value.dtype)

    # ------------------------------------------------------------------ hook and weight term
    def _utopia(self) -> Tensor:
        if len(self.archive) == 0:
            raise ValueError(
                "CIMORLLoss: the ParetoArchive is empty (no utopia yet): run "
                "loss.compute_advantage(rollout) (or loss.update_archive(rollout)) before the loss"
            )
        return self.archive.utopia

    def _scalarise(
        self, advantage: Tensor, value: Tensor, weights: Tensor, mask: Tensor | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        if mask is not None:  # agents out of the team neither weigh in j_max nor in the sum
            weights = weights * mask.unsqueeze(-1)
            advantage = advantage * mask.unsqueeze(-1)
        a = self.archive
        utopia = self._utopia().to(value.dtype)
        nadir = a.deviation_nadir().to(value.dtype)  # with the archive's range floor
        j_max = worst_objective(
            weights, value, utopia, nadir=nadir, normalisation=a.normalisation, eps=a.eps
        )  # [*B]
        scale = a.scale().to(value.dtype)
        advantage = advantage / scale  # each objective in deviation units
        k = advantage.shape[-1]
        diagnostics = {"j_max_hist": _share(j_max, k, value.dtype)}
        if self.policy_signal == "weighted_sum":  # the ablation: every objective, every sample
            w = weights
            if self.signal_mix:  # (1 - lambda) w + lambda / K, masked agents kept at zero
                uniform = torch.full_like(weights, 1.0 / k)
                if mask is not None:
                    uniform = uniform * mask.unsqueeze(-1)
                mix = self.signal_mix * self._signal_chosen.to(weights)  # [K]: lambda or 0
                w = weights + mix * (uniform - weights)
            if self.signal_floor:  # max(w, f) on the chosen objectives, masked agents at zero
                floor = (self.signal_floor * self._signal_chosen.to(weights)).expand_as(w)
                if mask is not None:
                    floor = floor * mask.unsqueeze(-1)
                w = torch.maximum(w, floor)
            team = (w * advantage).sum((-1, -2))  # sum_j sum_i w_ji A_ji / s_i
        elif self.policy_signal == "utility":  # d/dJ of min_i sum_j w_ji g_ji + rho sum g
            gain = (value - nadir) / scale  # [*B, N, K]: V over the nadir, in range units
            binding = (weights * gain).sum(-2).argmin(-1)  # [*B]
            index = binding[..., None, None].expand(*advantage.shape[:-1], 1)
            team = (weights * advantage).gather(-1, index).squeeze(-1).sum(-1)
            team = team + self.rho * advantage.sum((-1, -2))
            diagnostics["binding_hist"] = _share(binding, k, value.dtype)
        else:
            index = j_max[..., None, None].expand(*advantage.shape[:-1], 1)
            team = advantage.gather(-1, index).squeeze(-1).sum(-1)  # sum_j A_{j,j_max} / s_{j_max}
        return team, diagnostics

    def _extra_terms(
        self,
        td: TensorDictBase,
        team_hat: Tensor,
        advantage: Tensor,
        value: Tensor,
        weights: Tensor,
        mask: Tensor | None,
        out: TensorDict,
    ) -> None:
        """``loss_weights``: regret + advantage term through ``log W(ŵ | p_w)``, PPO-clipped."""
        prev_log_prob = self._require(td, "weights_log_prob")
        if prev_log_prob.requires_grad:
            raise ValueError(
                f"CIMORLLoss: the stored {self.tensor_keys.weights_log_prob!r} must not require grad"
            )
        self._check("weights_log_prob", prev_log_prob, weights.shape[:-1], " ([*B, N])")
        regret = td.get(self.tensor_keys.regret, None)
        if regret is None:
            regret = self.regret(td)
        self._check("regret", regret, weights.shape[:-1], " ([*B, N])")
        regret = regret.detach()
        regret_hat = standardise(regret, mask) if self.normalize_advantage else regret
        coeff = team_hat.unsqueeze(-1) - self.regret_coeff * regret_hat  # [*B, N]
        self.weight_network(td)
        log_prob = self.weight_sampler.get_dist(td).log_prob(weights)  # log W(ŵ | p_w), [*B, N]
        loss, clipped, kl = clipped_surrogate(log_prob, prev_log_prob, coeff, self.clip_epsilon)
        out.set("loss_weights", self.weights_coeff * self._reduce(loss, mask))
        if self.preference.numel() and float(self.preference_coeff) > 0:
            # the human-preference prior (Sec. IV-B, Remark): cross-entropy of the Dirichlet
            # mean against the preference, - sum_k p_k log E[w_k]  [*B, N]
            mean = self.weight_sampler.get_dist(td).mean.clamp_min(1e-8)
            ce = -(self.preference.to(mean.dtype) * mean.log()).sum(-1)
            out.set("loss_preference", self.preference_coeff * self._reduce(ce, mask))
        out.set("regret", self._mean(regret, mask))
        out.set("weights_clip_fraction", self._mean(clipped, mask))
        out.set("weights_kl_approx", self._mean(kl, mask))


def _share(index: Tensor, k: int, dtype: torch.dtype) -> Tensor:
    """``[K]``: the share of ``index``'s entries equal to each objective."""
    hist = torch.bincount(index.reshape(-1), minlength=k).to(dtype)
    return hist / hist.sum().clamp_min(1)


def checked_preference(preference: Tensor | None, k: int) -> Tensor:
    """The preference prior ``[K]`` (every agent) or ``[N, K]`` (per agent), rows on the simplex.

    The loss and the algorithm's config both validate a prior with it, so that both refuse the
    same inputs with the same message.

    Args:
        preference: the prior, or ``None`` (no prior: an empty tensor is returned).
        k: the number of objectives ``K``.

    Raises:
        ValueError: naming the shape received when it is not ``[K]`` / ``[N, K]``, or the values
            when a row is negative, not finite or does not sum to 1.
    """
    if preference is None:
        return torch.empty(0)
    p = torch.as_tensor(preference, dtype=torch.float32)
    if p.dim() not in (1, 2) or p.shape[-1] != k:
        raise ValueError(f"preference must be [K={k}] or [N, K={k}], got shape {list(p.shape)}")
    if (
        not torch.isfinite(p).all()
        or (p < 0).any()
        or not torch.allclose(p.sum(-1), torch.ones(()))
    ):
        raise ValueError(f"preference rows must be >= 0 and sum to 1, got {p.tolist()}")
    return p


def _objective_indices(objectives: Sequence[int] | None, k: int) -> tuple[int, ...]:
    """``signal_objectives`` as sorted non-negative indices into ``K`` (``None``: all)."""
    if objectives is None:
        return tuple(range(k))
    if isinstance(objectives, (str, bytes)) or not isinstance(objectives, Sequence):
        raise ValueError(
            f"signal_objectives must be a list of objective indices, got {objectives!r}"
        )
    indices = []
    for i in objectives:
        if isinstance(i, bool) or not isinstance(i, int) or not -k <= i < k:
            raise ValueError(
                f"signal_objectives must hold indices in [-{k}, {k}) (K={k} objectives), "
                f"got {list(objectives)}"
            )
        indices.append(i % k)
    if not indices or len(set(indices)) != len(indices):
        raise ValueError(
            f"signal_objectives must name each objective at most once and at least one, "
            f"got {list(objectives)}"
        )
    return tuple(sorted(indices))
