"""The multi-objective, multi-agent PPO-clip loss that CIMORL and MOMAPPO share.

The CIMORL paper's Sec. V. :class:`MultiObjectivePPOLoss` is a TorchRL ``LossModule`` with one
hook, ``_scalarise``, that maps the vector advantage ``[*B, N, K]`` to the team advantage
``[*B]``; :class:`CIMORLLoss` and :class:`MOMAPPOLoss` implement it. This file reads and checks
the batch and assembles the loss; its parts: ``ppo_keys.py`` (the accepted keys, their group
defaults, the expert's entries), ``ppo_terms.py`` (the per-sample expert, entropy and critic
terms and the masked reduction), ``surrogate.py`` (the PPO-clip surrogate and the advantage
standardisation, shared with the CIMORL weight term). Equations as implemented, signs and
gradient paths: ``docs/objectives.md`` (section "Losses").

Shapes: ``*B`` are the batch dims of the data (``[num_envs, T]`` from a collector, or one flat
minibatch dim), ``N`` the agents of the group, ``K`` the objectives, ``d`` the action size.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import ValueEstimatorBase

from cimorl._utils import as_tuple, check_shape, require
from cimorl.objectives.ppo_keys import PPOKeys, expert_entries, group_defaults
from cimorl.objectives.ppo_terms import (
    IMITATE,
    REDUCTIONS,
    CriticLossType,
    critic_distance,
    expert_distance,
    masked_reduce,
    policy_entropy,
)
from cimorl.objectives.surrogate import clipped_surrogate, standardise
from cimorl.objectives.value import VectorGAE, install_value_estimator, shared_critic_values

__all__ = ["MultiObjectivePPOLoss"]


class MultiObjectivePPOLoss(LossModule):
    """Multi-agent PPO-clip on a scalarisation of the vector advantage, plus the expert blend.

    The common part of :class:`CIMORLLoss` and :class:`MOMAPPOLoss`; subclasses implement one
    hook, ``_scalarise``, that maps the vector advantage ``A`` ``[*B, N, K]`` to the team
    advantage ``A_team`` ``[*B]``. With ``rho = pi_theta(u | z, w) / pi_old(u | z, w)`` per agent
    and ``A_team`` broadcast over the agents (MAPPO's shared team advantage):

    * ``loss_policy = alpha* E[-min(rho Â, clip(rho, 1 - eps, 1 + eps) Â)]``, ``Â`` the team
      advantage, standardised over the batch when ``normalize_advantage``;
    * ``loss_expert = expert_coeff (1 - alpha*) E[||mu* - mu||^2 + ||sigma* - sigma||^2]``
      (the paper's Eq. (12), the expert loss), when the expert term is on (``use_expert``);
      without it the entry is absent and ``loss_policy`` is the plain PPO-clip term (``alpha*``
      is ignored);
    * ``loss_entropy = -entropy_coeff E[H(pi_theta)]``;
    * ``loss_critic = critic_coeff E[sum_i (V_phi(z, w)_i - V_target_i)^2]`` over all ``K``
      objectives (the paper's critic loss ``J_V``, Sec. V; ``loss_critic_type`` picks the
      distance).

    The sum of the ``loss_*`` entries is the objective to minimise. ``E`` is a mean over the batch
    dims and the agents (agents outside ``agent_mask`` left out, when the batch has one).

    The data: a tensordict ``[*B]`` (``[num_envs, T]`` from a collector, any shape for a
    minibatch once the advantages exist) holding the keys of ``_AcceptedKeys`` under the group
    ``g`` (renamable with :meth:`set_keys`, readable from ``loss.tensor_keys``; the table of keys,
    shapes and meanings is in ``docs/objectives.md``, "Losses"), plus whatever the networks read
    (observations, adjacency, x1/x2 ...). The actor must write ``(g, "loc")``/``(g, "scale")``
    (the Gaussian parameters ``mu``, ``sigma``) when its distribution is built; the expert term
    reads them.

    Several groups (attacker–defender teams): one loss per group, ``group="team_0"`` etc., summed
    by the caller (the networks may be shared across groups).

    Args:
        actor_network: a ``ProbabilisticActor`` (anything with ``get_dist``) reading the features
            and the stored weights; it writes ``loc``/``scale`` and gives ``log_prob(action)``
            ``[*B, N]``.
        critic_network: ``V(z, w)`` writing the ``value`` key ``[*B, N, K]``.

    Keyword Args:
        encoder: optional module run once on the data before the actor (and the weight predictor
            of :class:`CIMORLLoss`), so that the losses reach its parameters.
        group: the TorchRL group; prefixes every default key but ``done``/``terminated``.
        clip_epsilon: PPO clip ``eps`` (paper: 0.3).
        entropy_coeff: ``alpha_H`` (paper: 0.02).
        critic_coeff: weight of ``loss_critic``.
        expert_coeff: weight of ``loss_expert``.
        alpha: initial ``alpha*`` of the paper's Eq. (12), in ``[0, 1]``; decay it to 0 with
            :meth:`set_alpha` or :meth:`anneal_alpha`.
        use_expert: whether the expert term is on. ``None`` (default): when the batch holds
            ``expert_loc`` and ``expert_scale``. ``True``: the algorithm trains with an expert,
            and a batch without those keys raises ``ValueError`` (instead of silently training
            plain PPO); they are then in :attr:`in_keys`. ``False``: never (plain PPO, expert keys
            ignored).
        normalize_advantage: standardise the team advantage over the (unmasked) batch.
        loss_critic_type: ``"l2"`` (the paper's squared error), ``"l1"`` or ``"smooth_l1"``.
        reduction: ``"mean"`` or ``"sum"`` over the batch and the agents.
        imitate: what ``loss_expert`` imitates: ``"both"`` (the expert's mean and standard
            deviation, Eq. (12)) or ``"mean"`` (the policy's σ left to PPO and the entropy).

    Examples:
        A new scalarisation is one hook (here: PPO on the team advantage of objective 0):

        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.modules import make_resource_modules
        >>> from cimorl.objectives import MultiObjectivePPOLoss
        >>> class FirstObjectivePPO(MultiObjectivePPOLoss):
        ...     def _scalarise(self, advantage, value, weights, mask):
        ...         return advantage[..., 0].sum(-1), {}  # [*B, N, K] -> [*B]
        >>> _ = torch.manual_seed(0)
        >>> env = ResourceAssignmentEnv(num_envs=2, seed=0, max_steps=4)
        >>> m = make_resource_modules(env)
        >>> env = TransformedEnv(env, m.env_transforms())
        >>> with torch.no_grad():
        ...     rollout = env.rollout(4, m.policy)
        >>> loss = FirstObjectivePPO(m.actor, m.critic, encoder=m.encoder, use_expert=False)
        >>> sorted(k for k in loss(rollout).keys() if k.startswith("loss_"))
        ['loss_critic', 'loss_entropy', 'loss_policy']
    """

    #: the keys read and written (:class:`~cimorl.objectives.ppo_keys.PPOKeys`; ``set_keys``)
    _AcceptedKeys = PPOKeys
    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.GAE
    _schedulable_buffers = frozenset(
        {"alpha", "clip_epsilon", "entropy_coeff", "critic_coeff", "expert_coeff"}
    )

    _loss_names: tuple[str, ...] = ("loss_policy", "loss_expert", "loss_entropy", "loss_critic")
    #: compute_advantage encodes each observation once (False: the estimator's own two passes,
    #: the reference the tests compare against)
    _shared_critic_pass: bool = True
    _diagnostic_names: tuple[str, ...] = (
        "entropy",
        "clip_fraction",
        "kl_approx",
        "alpha",
        "team_advantage",
    )

    alpha: Tensor
    clip_epsilon: Tensor
    entropy_coeff: Tensor
    critic_coeff: Tensor
    expert_coeff: Tensor

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        critic_network: TensorDictModuleBase,
        *,
        encoder: TensorDictModuleBase | None = None,
        group: str | tuple[str, ...] = "agents",
        clip_epsilon: float = 0.3,
        entropy_coeff: float = 0.02,
        critic_coeff: float = 1.0,
        expert_coeff: float = 1.0,
        alpha: float = 1.0,
        use_expert: bool | None = None,
        normalize_advantage: bool = True,
        loss_critic_type: CriticLossType = "l2",
        reduction: str = "mean",
        imitate: str = "both",
    ) -> None:
        if not hasattr(actor_network, "get_dist"):
            raise ValueError(
                "actor_network must build its distribution with get_dist(tensordict) (a "
                f"ProbabilisticActor), got {type(actor_network).__name__}"
            )
        if loss_critic_type not in ("l2", "l1", "smooth_l1"):
            raise ValueError(
                f"loss_critic_type must be 'l2', 'l1' or 'smooth_l1', got {loss_critic_type!r}"
            )
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
        if imitate not in IMITATE:
            raise ValueError(f"imitate must be one of {list(IMITATE)}, got {imitate!r}")
        if not clip_epsilon > 0:
            raise ValueError(f"clip_epsilon must be > 0, got {clip_epsilon}")
        if use_expert not in (None, True, False):
            raise ValueError(f"use_expert must be None, True or False, got {use_expert!r}")
        super().__init__()
        self.actor_network = actor_network
        self.critic_network = critic_network
        self.encoder = encoder
        self.group = group
        self.use_expert = use_expert
        self.normalize_advantage = bool(normalize_advantage)
        self.loss_critic_type = loss_critic_type
        self.reduction = reduction
        self.imitate = imitate
        try:
            device = next(actor_network.parameters()).device
        except StopIteration:
            device = None
        self.register_coeff_buffer("clip_epsilon", float(clip_epsilon), device=device)
        self.register_coeff_buffer("entropy_coeff", float(entropy_coeff), device=device)
        self.register_coeff_buffer("critic_coeff", float(critic_coeff), device=device)
        self.register_coeff_buffer("expert_coeff", float(expert_coeff), device=device)
        self.register_coeff_buffer("alpha", 1.0, device=device)
        self.set_alpha(alpha)
        self._group_defaults = group_defaults(self._AcceptedKeys, group)
        self.set_keys(**self._group_defaults)

    # ------------------------------------------------------------------ keys and schedules
    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the data: the networks' in_keys and the loss's own entries."""
        keys: list[NestedKey] = []
        for net in self._networks_in_order():
            keys.extend(k for k in net.in_keys if k not in keys)
        tk = self.tensor_keys
        for key in (tk.action, tk.action_log_prob, tk.weights, *self._extra_in_keys()):
            if key not in keys:
                keys.append(key)
        if self.use_expert:
            keys.extend(k for k in (tk.expert_loc, tk.expert_scale) if k not in keys)
        for key in (tk.reward, tk.done, tk.terminated):
            keys.append(("next", *as_tuple(key)))
        return keys

    def set_keys(self, **kwargs: NestedKey | None) -> None:
        """Rename tensordict keys (an unknown name raises ``ValueError``).

        ``None`` restores the default of this loss's group. The value estimator's keys follow.

        Args:
            **kwargs: ``name=key`` pairs, names from ``_AcceptedKeys``.
        """
        defaults = getattr(self, "_group_defaults", {})
        kwargs = {
            k: defaults.get(k) if v is None and k in defaults else v for k, v in kwargs.items()
        }
        super().set_keys(**kwargs)

    @property
    def out_keys(self) -> list[str]:
        """Entries of the output: ``loss_*`` terms (``loss_expert`` only with an expert) and diagnostics."""
        return [*self._loss_names, *self._diagnostic_names]

    def _networks_in_order(self) -> list[TensorDictModuleBase]:
        nets = [self.encoder] if self.encoder is not None else []
        return [*nets, self.actor_network, self.critic_network]

    def _extra_in_keys(self) -> tuple[NestedKey, ...]:
        return ()

    def set_alpha(self, value: float) -> None:
        """Set ``alpha*`` of the paper's Eq. (12): the weight of the PPO term (the expert's is
        ``1 - alpha*``).

        Args:
            value: in ``[0, 1]``; the paper decays it from 1 to 0 over training.
        """
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got alpha={value}")
        self.alpha.fill_(value)

    def anneal_alpha(self, step: int, total_steps: int, *, start: float = 1.0) -> float:
        """Linear decay of ``alpha*`` from ``start`` (step 0) to 0 (``total_steps`` and after).

        Args:
            step: the current training iteration (or frame count).
            total_steps: when ``alpha*`` reaches 0, ``> 0``.
            start: ``alpha*`` at step 0.

        Returns:
            The new ``alpha*``.
        """
        if total_steps <= 0:
            raise ValueError(f"total_steps must be > 0, got total_steps={total_steps}")
        value = start * max(0.0, 1.0 - step / total_steps)
        self.set_alpha(value)
        return value

    # ------------------------------------------------------------------ value estimation
    def make_value_estimator(
        self, value_type: ValueEstimators | ValueEstimatorBase | type | None = None, **hyperparams
    ) -> MultiObjectivePPOLoss:
        """Build the value estimator: :class:`VectorGAE` on the critic (the default), or your own.

        Args:
            value_type: ``ValueEstimators.GAE`` (default; ``gamma=0.99``, ``lmbda=0.95`` as in the
                paper's table), a ``ValueEstimatorBase`` instance, or a subclass to instantiate
                with ``hyperparams`` (``value_network`` defaults to the critic). The other
                ``ValueEstimators`` do not broadcast team-shared done flags over the objective
                dim and are not supported.
            **hyperparams: estimator arguments (``gamma``, ``lmbda``, ``time_dim``, ...).

        Returns:
            ``self``.
        """
        install_value_estimator(self, value_type, **hyperparams)
        self._forward_value_estimator_keys()
        return self

    @torch.no_grad()
    def compute_advantage(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the vector ``advantage``, ``value_target`` and ``value`` into a rollout, in place.

        Runs the value estimator (:class:`VectorGAE` by default) on a ``[*B, T]`` rollout. The
        bootstrap value ``V(z_{t+1}, w_t)`` reuses the weights of step ``t``: they are copied to
        ``("next", weights)`` when that entry is absent. With the default :class:`VectorGAE` on a
        two-stage critic (encoder, then head on the features and weights) the encoder runs once
        per observation: on the ``T`` root ones and on the ``next`` ones that are not the
        following step's root observation (the last step, episode ends); the head runs on both
        weights (:func:`~cimorl.objectives.value.shared_critic_values`). The values are those
        of the estimator's own pass over root and ``next`` entries, to float rounding.

        Args:
            tensordict: ``[*B, T]`` rollout (time last, or the dim named ``"time"``).

        Returns:
            The same tensordict.
        """
        next_weights = ("next", *as_tuple(self.tensor_keys.weights))
        if tensordict.get(next_weights, None) is None:
            tensordict.set(next_weights, self._require(tensordict, "weights"))
        estimator = self.value_estimator
        values = None
        if self._shared_critic_pass and self._estimator_takes_values(estimator, tensordict):
            values = shared_critic_values(self.critic_network, tensordict, self.tensor_keys.value)
        if values is None:  # the estimator evaluates its critic on the root and next entries
            estimator(tensordict)
            return tensordict
        value_key = self.tensor_keys.value
        tensordict.set(value_key, values[0])
        tensordict.set(("next", *as_tuple(value_key)), values[1])
        # the estimator reads the values written above instead of calling its network; TorchRL
        # keeps the network in __dict__ (not a submodule, so it is not saved twice): so here
        network = estimator.__dict__["value_network"]
        estimator.__dict__["value_network"] = None
        try:
            estimator(tensordict)
        finally:
            estimator.__dict__["value_network"] = network
        return tensordict

    def _estimator_takes_values(self, estimator: ValueEstimatorBase, td: TensorDictBase) -> bool:
        """Whether ``estimator`` (a plain GAE on this critic, time last) can take given values."""
        names = list(td.names) if td.ndim else []
        time_last = "time" not in names or names.index("time") == td.ndim - 1
        fixed = getattr(estimator, "time_dim", None)
        time_last = time_last and fixed in (None, -1, td.ndim - 1)
        return (
            isinstance(estimator, VectorGAE)
            and estimator.value_network is self.critic_network
            and not getattr(estimator, "shifted", False)
            and estimator.tensor_keys.value == self.tensor_keys.value
            and time_last
        )

    # ------------------------------------------------------------------ helpers
    def _require(self, tensordict: TensorDictBase, name: str) -> Tensor:
        """``tensordict[tensor_keys.<name>]``; a missing key raises naming it (``require``)."""
        return require(tensordict, getattr(self.tensor_keys, name), type(self).__name__, name)

    def _check(self, name: str, value: Tensor, shape: Sequence[int], what: str = "") -> None:
        """``check_shape`` on the entry ``tensor_keys.<name>``."""
        key = getattr(self.tensor_keys, name, name)
        check_shape(type(self).__name__, key, value, shape, what)

    def _agent_mask(self, tensordict: TensorDictBase, agent_shape: torch.Size) -> Tensor | None:
        mask = tensordict.get(self.tensor_keys.agent_mask, None)
        if mask is None:
            return None
        if mask.dtype != torch.bool:
            raise ValueError(
                f"{type(self).__name__}: {self.tensor_keys.agent_mask!r} must be bool, got "
                f"{mask.dtype}"
            )
        self._check("agent_mask", mask, agent_shape, " ([*B, N])")
        return mask

    def _reduce(self, loss: Tensor, mask: Tensor | None) -> Tensor:
        """``loss`` ``[*B, N]`` reduced with :attr:`reduction` over the agents in play."""
        return masked_reduce(loss, self.reduction, mask)

    @staticmethod
    def _mean(x: Tensor, mask: Tensor | None) -> Tensor:
        """The detached mean of a diagnostic ``[*B, N]`` over the agents in play."""
        return masked_reduce(x.detach(), "mean", mask)

    def _inputs(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """``(advantage, value, weights, mask)`` from the data, shape-checked."""
        advantage = self._require(tensordict, "advantage")
        if advantage.ndim < 2:
            raise ValueError(
                f"{type(self).__name__}: {self.tensor_keys.advantage!r} must have shape "
                f"[*B, N, K], got {list(advantage.shape)}"
            )
        shape = advantage.shape
        value = self._require(tensordict, "value").detach()
        self._check("value", value, shape, " (the advantage's shape [*B, N, K])")
        weights = self._require(tensordict, "weights").detach()
        self._check("weights", weights, shape, " (the advantage's shape [*B, N, K])")
        return advantage.detach(), value, weights, self._agent_mask(tensordict, shape[:-1])

    def _expert(self, td: TensorDictBase) -> tuple[Tensor, Tensor] | None:
        """``(expert_loc, expert_scale)`` when the expert term is on (``use_expert``), else ``None``."""
        return expert_entries(td, self.tensor_keys, self.use_expert, type(self).__name__)

    # ------------------------------------------------------------------ the scalarisation hook
    @abc.abstractmethod
    def _scalarise(
        self, advantage: Tensor, value: Tensor, weights: Tensor, mask: Tensor | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Team advantage ``[*B]`` from the vector advantage ``[*B, N, K]``, and diagnostics."""

    def team_advantage(self, tensordict: TensorDictBase) -> Tensor:
        """The (unnormalised) team advantage ``A_team`` ``[*B]`` the policy term uses.

        Args:
            tensordict: data with ``advantage``, ``value`` and ``weights`` (``[*B, N, K]``).

        Returns:
            ``[*B]``.
        """
        advantage, value, weights, mask = self._inputs(tensordict)
        return self._scalarise(advantage, value, weights, mask)[0]

    # ------------------------------------------------------------------ forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute the loss entries on a batch (``[*B]``, any batch shape once advantages exist).

        When ``advantage`` is missing the value estimator runs first (the batch must then be a
        ``[*B, T]`` rollout), on a shallow copy: the input is not modified.

        Args:
            tensordict: the data described in the class docstring.

        Returns:
            A ``TensorDict`` with ``batch_size=[]``: scalar ``loss_*`` entries and detached
            diagnostics.
        """
        td = tensordict.clone(False)
        if td.get(self.tensor_keys.advantage, None) is None:
            self.compute_advantage(td)
        advantage, value, weights, mask = self._inputs(td)
        team, diagnostics = self._scalarise(advantage, value, weights, mask)
        team_mask = None if mask is None else mask.any(-1)
        team_hat = standardise(team, team_mask) if self.normalize_advantage else team

        if self.encoder is not None:
            self.encoder(td)
        out = TensorDict({}, batch_size=[], device=advantage.device)
        self._policy_terms(td, team_hat, mask, out)
        self._extra_terms(td, team_hat, advantage, value, weights, mask, out)
        out.set("loss_critic", self._critic_term(td, mask))
        out.set("team_advantage", team.detach().mean())
        for name, diag in diagnostics.items():
            out.set(name, diag)
        return out

    def _policy_terms(
        self, td: TensorDictBase, team_hat: Tensor, mask: Tensor | None, out: TensorDict
    ) -> None:
        """``loss_policy``, ``loss_expert`` (when the expert term is on), ``loss_entropy``."""
        action = self._require(td, "action")
        prev_log_prob = self._require(td, "action_log_prob")
        if action.requires_grad or prev_log_prob.requires_grad:
            raise ValueError(
                f"{type(self).__name__}: the stored {self.tensor_keys.action!r} and "
                f"{self.tensor_keys.action_log_prob!r} must not require grad"
            )
        dist = self.actor_network.get_dist(td)
        log_prob = dist.log_prob(action)
        self._check("action_log_prob", prev_log_prob, log_prob.shape, " ([*B, N])")
        loss, clipped, kl = clipped_surrogate(
            log_prob, prev_log_prob, team_hat.unsqueeze(-1), self.clip_epsilon
        )
        expert = self._expert(td)
        policy_weight = self.alpha if expert is not None else 1.0
        out.set("loss_policy", policy_weight * self._reduce(loss, mask))
        if expert is not None:
            expert_loc, expert_scale = expert
            loc, scale = self._require(td, "loc"), self._require(td, "scale")
            self._check("expert_loc", expert_loc, loc.shape, " (the actor's loc)")
            self._check("expert_scale", expert_scale, scale.shape, " (the actor's scale)")
            imitation = expert_distance(  # [*B, N]
                expert_loc, expert_scale, loc, scale, self.imitate
            )
            out.set(
                "loss_expert",
                self.expert_coeff * (1.0 - self.alpha) * self._reduce(imitation, mask),
            )
        entropy = policy_entropy(dist)
        out.set("loss_entropy", -self.entropy_coeff * self._reduce(entropy, mask))
        out.set("entropy", self._mean(entropy, mask))
        out.set("clip_fraction", self._mean(clipped, mask))
        out.set("kl_approx", self._mean(kl, mask))
        out.set("alpha", self.alpha.detach().clone())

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
        """Further loss entries of a subclass (CIMORL: ``loss_weights``)."""

    def _critic_term(self, td: TensorDictBase, mask: Tensor | None) -> Tensor:
        target = self._require(td, "value_target").detach()
        pred = self.critic_network(td).get(self.tensor_keys.value, None)
        if pred is None:
            raise ValueError(
                f"{type(self).__name__}: the critic did not write {self.tensor_keys.value!r}"
            )
        self._check("value_target", target, pred.shape, " (the critic's output)")
        squared = critic_distance(pred, target, self.loss_critic_type)  # [*B, N]
        return self.critic_coeff * self._reduce(squared, mask)
