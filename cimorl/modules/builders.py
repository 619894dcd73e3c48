"""Builders that assemble encoder -> weight dynamics -> Dirichlet sampler -> policy (and critic).

The trainable networks of an agent type (:class:`AgentNetworks`) are built once; each TorchRL
group wraps them under its own keys (:class:`CIMORLModules`). Groups that share networks
(self-play teams) hold the very same ``nn.Module`` objects, re-keyed by :meth:`CIMORLModules.rekeyed`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    TensorDictModule,
    TensorDictSequential,
)
from torch import nn
from torchrl.data import Composite, TensorSpec
from torchrl.envs import Compose, EnvBase, InitTracker, TensorDictPrimer
from torchrl.modules import ProbabilisticActor

from cimorl._utils import group_key, locate, scenario_of
from cimorl.modules.encoders import (
    AttackDefendEncoder,
    FlatEncoder,
    LeanAttackDefendEncoder,
    LeanResourceEncoder,
    Normalisation,
    ResourceEncoder,
)
from cimorl.modules.policy import VectorValueHead, WeightConditionedHead, make_actor, make_critic
from cimorl.modules.sampler import make_weight_sampler
from cimorl.modules.weights import OpinionDynamicsWeights

__all__ = [
    "ENCODER_KINDS",
    "LEAN_ENCODERS",
    "AgentNetworks",
    "CIMORLModules",
    "encoder_class",
    "encoder_variant",
    "make_attack_defend_modules",
    "make_cimorl_modules",
    "make_flat_modules",
    "make_modules",
    "make_resource_modules",
]


@dataclass
class AgentNetworks:
    """The trainable networks of one agent type, shared by every group that uses them.

    Attributes:
        encoder: the policy's encoder (its embedding also drives the weight predictor).
        critic_encoder: the critic's own encoder.
        head: the weight-conditioned Gaussian head.
        value_head: the vector critic's head.
        weights: the weight predictor, keyed for the group that built it; ``None`` for
            algorithms whose weights are given (MOMAPPO, evaluation with fixed weights).
    """

    encoder: nn.Module
    critic_encoder: nn.Module
    head: WeightConditionedHead
    value_head: VectorValueHead
    weights: OpinionDynamicsWeights | None


@dataclass
class CIMORLModules:
    """The parts of one group's CIMORL agent, each a TensorDict module on ``(group, ...)`` keys.

    ``policy`` (encoder -> weights -> sampler -> actor) is what a collector runs; the loss calls
    the parts one by one so that the stored weights are reused instead of resampled. ``acting``
    (encoder -> actor) acts from weights written by someone else (a fixed set, an evaluation).

    Attributes:
        group: the TorchRL group the keys live in.
        n_agents: N.
        num_objectives: K.
        networks: the trainable networks (shared across groups when the teams share).
        encoder: observation -> ``(group, "features")`` [*B, N, K, F], ``(group, "embedding")``.
        weights: ``OpinionDynamicsWeights`` -> ``(group, "concentration")`` and next states, or
            ``None`` when the weights are given.
        sampler: ``Dirichlet(concentration)`` -> ``(group, "weights")`` and its log-prob
            (``None`` without a weight predictor).
        actor: features + weights -> ``(group, "loc")``, ``"scale"``, ``"action"``, log-prob.
        critic: observation + weights -> ``(group, "state_value")`` [*B, N, K].
        action_spec: the group's action spec (kept on the actor).
    """

    group: str
    n_agents: int
    num_objectives: int
    networks: AgentNetworks
    encoder: TensorDictModule
    weights: OpinionDynamicsWeights | None
    sampler: ProbabilisticTensorDictModule | None
    actor: ProbabilisticActor
    critic: TensorDictSequential
    action_spec: TensorSpec | None = None

    @classmethod
    def wrap(
        cls,
        networks: AgentNetworks,
        *,
        group: str,
        n_agents: int,
        num_objectives: int,
        action_spec: TensorSpec | None = None,
    ) -> CIMORLModules:
        """Key ``networks`` under ``group`` (the networks are used as they are, not copied)."""
        weights = networks.weights
        if weights is not None and weights.concentration_key != group_key(group, "concentration"):
            weights = weights.rekeyed(group)
        sampler = None
        if weights is not None:
            # deterministic outside an exploration context, like TorchRL's ProbabilisticActor;
            # collectors sample both the weights and the actions
            sampler = make_weight_sampler(
                group=group, default_interaction_type=InteractionType.DETERMINISTIC
            )
        return cls(
            group=group,
            n_agents=n_agents,
            num_objectives=num_objectives,
            networks=networks,
            encoder=networks.encoder.as_module(group),
            weights=weights,
            sampler=sampler,
            actor=make_actor(networks.head, action_spec, group=group),
            critic=make_critic(
                networks.critic_encoder.as_module(group), networks.value_head, group
            ),
            action_spec=action_spec,
        )

    def rekeyed(
        self, group: str, *, n_agents: int | None = None, action_spec: TensorSpec | None = None
    ) -> CIMORLModules:
        """The same networks under another group's keys (parameter sharing across teams)."""
        return CIMORLModules.wrap(
            self.networks,
            group=group,
            n_agents=self.n_agents if n_agents is None else n_agents,
            num_objectives=self.num_objectives,
            action_spec=action_spec,
        )

    @property
    def policy(self) -> TensorDictSequential:
        """The acting chain for collectors: encoder -> weights -> sampler -> actor."""
        if self.weights is None or self.sampler is None:
            raise ValueError(
                f"group {self.group!r} has no weight predictor: act with `acting` and give the "
                f"weights in ({self.group!r}, 'weights')"
            )
        return TensorDictSequential(self.encoder, self.weights, self.sampler, self.actor)

    @property
    def acting(self) -> TensorDictSequential:
        """Encoder -> actor: acts from ``(group, "weights")`` written by someone else."""
        return TensorDictSequential(self.encoder, self.actor)

    def primer(self, reset_key: str = "_reset") -> TensorDictPrimer:
        """The ``TensorDictPrimer`` of the weight-dynamics states ``x1``/``x2``.

        ``reset_key`` is the env's root reset key (wrapped PettingZoo envs also have one per
        group, which TorchRL cannot choose between).
        """
        if self.weights is None:
            raise ValueError(f"group {self.group!r} has no weight predictor, hence no states")
        primer = self.weights.make_tensordict_primer(self.n_agents)
        primer.reset_key = reset_key
        return primer

    def env_transforms(self) -> Compose:
        """``InitTracker`` + primer: append to the env (``TransformedEnv(env, m.env_transforms())``)."""
        return Compose(InitTracker(), self.primer())

    def parameters(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by part: ``encoder``, ``weights``, ``actor``, ``critic`` (no duplicates)."""
        return {
            "encoder": list(self.encoder.parameters()),
            "weights": [] if self.weights is None else list(self.weights.parameters()),
            "actor": list(self.actor.parameters()),
            "critic": list(self.critic.parameters()),
        }


def make_cimorl_modules(
    encoder_factory: Callable[[], nn.Module],
    *,
    n_agents: int,
    num_objectives: int,
    action_dim: int,
    action_spec: TensorSpec | None = None,
    group: str = "agents",
    features: int = 32,
    hidden: Sequence[int] = (32, 32),
    mode: str | None = "full",
    weights_kwargs: dict[str, Any] | None = None,
    share: CIMORLModules | None = None,
    conditioning: str = "scale",
    head_kwargs: dict[str, Any] | None = None,
) -> CIMORLModules:
    """Assemble one group's modules from an encoder factory (called twice: policy and critic).

    Args:
        encoder_factory: builds an encoder with ``as_module(group)`` (``ResourceEncoder`` ...).
        n_agents: N of the group.
        num_objectives: K.
        action_dim: size of each agent's action.
        action_spec: the group's action spec (kept on the actor).
        group: key prefix.
        features: F of the encoder (must match what the factory builds).
        hidden: hidden sizes of the policy and critic heads.
        mode: weight-predictor mode (``"full"``, ``"no_sync"`` or ``"no_clust"``), or ``None``
            for no weight predictor (the weights are given, as in MOMAPPO).
        weights_kwargs: more arguments of ``OpinionDynamicsWeights``.
        share: reuse this group's networks (parameter sharing across teams) under ``group``.
        conditioning: how the actor and the critic take their weights (``WeightConditionedHead``).
        head_kwargs: more arguments of ``WeightConditionedHead`` (``reference``, ``reach``,
            ``init_scale``, ...).
    """
    if share is not None:
        return share.rekeyed(group, n_agents=n_agents, action_spec=action_spec)
    encoder, critic_encoder = encoder_factory(), encoder_factory()
    weights = None
    if mode is not None:
        kwargs = {"num_objectives": num_objectives, "mode": mode, "n_agents": n_agents}
        kwargs.update(weights_kwargs or {})
        weights = OpinionDynamicsWeights(**kwargs, group=group)
    networks = AgentNetworks(
        encoder=encoder,
        critic_encoder=critic_encoder,
        head=WeightConditionedHead(
            num_objectives,
            features,
            action_dim,
            hidden,
            conditioning=conditioning,
            **(head_kwargs or {}),
        ),
        value_head=VectorValueHead(num_objectives, features, hidden, conditioning=conditioning),
        weights=weights,
    )
    return CIMORLModules.wrap(
        networks,
        group=group,
        n_agents=n_agents,
        num_objectives=num_objectives,
        action_spec=action_spec,
    )


#: the values of ``model.encoder``: the paper's DeepSets encoders, or their lean variants
ENCODER_KINDS = ("deepsets", "lean")
#: a scenario's (DeepSets) encoder -> its lean variant; a new scenario's lean encoder goes here
LEAN_ENCODERS: dict[type, type] = {
    ResourceEncoder: LeanResourceEncoder,
    AttackDefendEncoder: LeanAttackDefendEncoder,
}


def encoder_variant(cls: type, kind: str = "deepsets") -> type:
    """The ``kind`` (``model.encoder``) of encoder class ``cls``: ``cls`` itself, or its lean variant.

    A ``FlatEncoder`` (one MLP, no sets) and a lean encoder are their own lean variant; any
    other encoder without an entry in :data:`LEAN_ENCODERS` is a ``ValueError`` naming it.

    Examples:
        >>> encoder_variant(ResourceEncoder, "lean").__name__
        'LeanResourceEncoder'
    """
    if kind not in ENCODER_KINDS:
        raise ValueError(f"model.encoder must be one of {list(ENCODER_KINDS)}, got {kind!r}")
    if kind == "deepsets" or cls in LEAN_ENCODERS.values() or issubclass(cls, FlatEncoder):
        return cls
    if cls not in LEAN_ENCODERS:
        raise ValueError(
            f"model.encoder=lean: encoder {cls.__name__} has no lean variant (known: "
            f"{sorted(c.__name__ for c in LEAN_ENCODERS)}); add one to "
            "cimorl.modules.builders.LEAN_ENCODERS or use model.encoder=deepsets"
        )
    return LEAN_ENCODERS[cls]


def encoder_class(env: EnvBase, kind: str = "deepsets") -> type:
    """The encoder an env's scenario names (``Scenario.encoder``, else :class:`FlatEncoder`), of ``kind``."""
    path = getattr(scenario_of(env), "encoder", None)
    return encoder_variant(FlatEncoder if path is None else locate(path), kind)


def _group_signature(env: EnvBase, group: str) -> tuple:
    """What two groups must agree on to share networks: per-agent observation shapes, d and K."""
    prefix = len(env.full_observation_spec[group].shape)  # [*B, N]
    obs = env.full_observation_spec[group, "observation"]
    if isinstance(obs, Composite):
        leaves = tuple((k, tuple(obs[k].shape[prefix:])) for k in obs.keys(True, True))
    else:
        leaves = (("observation", tuple(obs.shape[prefix:])),)
    return (
        leaves,
        env.full_action_spec[group, "action"].shape[-1],
        env.full_reward_spec[group, "reward"].shape[-1],
    )


def make_modules(
    env: EnvBase,
    *,
    features: int = 32,
    hidden: Sequence[int] = (32, 32),
    normalisation: Normalisation = "minmax",
    mode: str | None = "full",
    weights_kwargs: dict[str, Any] | None = None,
    share_parameters: bool = True,
    encoder: type | None = None,
    conditioning: str = "scale",
    head_kwargs: dict[str, Any] | None = None,
    encoder_kind: str = "deepsets",
    encoder_options: dict[str, Any] | None = None,
) -> dict[str, CIMORLModules]:
    """CIMORL modules for every group of ``env`` (an untransformed env: its specs give every size).

    The encoder is the one the env's scenario names (:func:`encoder_class`), or ``encoder``;
    any env without one gets :class:`FlatEncoder` over its flattened observation leaves. With
    ``share_parameters`` groups whose per-agent specs agree (the teams of a self-play scenario)
    share one set of networks; the first group builds them.

    Args:
        env: the env whose groups get modules (groups in the order of its action spec).
        features: F.
        hidden: hidden sizes of every MLP.
        normalisation: how the encoder's scores become Ξ.
        mode: weight-predictor mode, or ``None`` for none (see :func:`make_cimorl_modules`).
        weights_kwargs: more arguments of ``OpinionDynamicsWeights``.
        share_parameters: share networks between groups with the same per-agent specs.
        encoder: an encoder class with ``for_env(env, group, features=, hidden=,
            normalisation=)``, overriding the scenario's.
        conditioning: how the actor and the critic take their weights (``WeightConditionedHead``).
        head_kwargs: more arguments of ``WeightConditionedHead``; ``reference="relative"`` needs
            a ``position`` leaf in every group's observation.
        encoder_kind: ``"deepsets"`` or ``"lean"`` (``model.encoder``, :func:`encoder_variant`
            of the encoder class).
        encoder_options: keyword arguments of the encoder class (``model.encoder_options``,
            e.g. :class:`~cimorl.modules.AttackDefendEncoder`'s ``intruders``); one it does not
            take is a ``ValueError`` naming those it does.

    Examples:
        >>> from cimorl.envs import AttackDefendEnv
        >>> modules = make_modules(AttackDefendEnv(num_envs=2, seed=0, n_teams=3, n_agents=2))
        >>> list(modules), modules["team_0"].networks is modules["team_2"].networks
        (['team_0', 'team_1', 'team_2'], True)
    """
    cls = encoder_variant(encoder or encoder_class(env), encoder_kind)
    out: dict[str, CIMORLModules] = {}
    built: dict[tuple, CIMORLModules] = {}
    for group in env.full_action_spec.keys():
        action_spec = env.full_action_spec[group, "action"]
        if (head_kwargs or {}).get("reference", "absolute") == "relative":
            _check_position(env, group, action_spec.shape[-1])
        signature = _group_signature(env, group)
        first = built.get(signature) if share_parameters else None
        out[group] = make_cimorl_modules(
            lambda g=group: cls.for_env(
                env,
                g,
                features=features,
                hidden=hidden,
                normalisation=normalisation,
                **(encoder_options or {}),
            ),
            n_agents=action_spec.shape[-2],
            num_objectives=env.full_reward_spec[group, "reward"].shape[-1],
            action_dim=action_spec.shape[-1],
            action_spec=action_spec,
            group=group,
            features=features,
            hidden=hidden,
            mode=mode,
            weights_kwargs=weights_kwargs,
            share=first,
            conditioning=conditioning,
            head_kwargs=head_kwargs,
        )
        built.setdefault(signature, out[group])
    return out


def _check_position(env: EnvBase, group: str, action_dim: int) -> None:
    """Relative actions read ``(group, "observation", "position")`` [*B, N, d]: it must exist."""
    obs = env.full_observation_spec[group, "observation"]
    if not isinstance(obs, Composite) or "position" not in obs.keys():
        raise ValueError(
            f"reference='relative' needs a ({group!r}, 'observation', 'position') leaf of size "
            f"{action_dim} (the agents' own positions), which this env's observation does not "
            "have; use reference='absolute'"
        )
    if obs["position"].shape[-1] != action_dim:
        raise ValueError(
            f"({group!r}, 'observation', 'position') has size {obs['position'].shape[-1]}, the "
            f"action has {action_dim}: relative actions need one position entry per action entry"
        )


def _from_sizes(
    encoder_cls: type,
    dim: int,
    *,
    n_agents: int,
    num_objectives: int,
    features: int = 32,
    hidden: Sequence[int] = (32, 32),
    normalisation: Normalisation = "minmax",
    encoder_kind: str = "deepsets",
    **kwargs: Any,
) -> CIMORLModules:
    """One group's modules from sizes alone (no env): ``encoder_cls(dim, features, hidden, ...)``."""
    encoder_cls = encoder_variant(encoder_cls, encoder_kind)
    return make_cimorl_modules(
        lambda: encoder_cls(dim, features, hidden, normalisation),
        n_agents=n_agents,
        num_objectives=num_objectives,
        action_dim=dim,
        features=features,
        hidden=hidden,
        **kwargs,
    )


def make_resource_modules(
    env: EnvBase | None = None,
    *,
    n_agents: int | None = None,
    n_consumers: int | None = None,
    dim: int | None = None,
    **kwargs: Any,
) -> CIMORLModules:
    """CIMORL modules for the multi-resource assignment scenario (K = n_consumers + 2).

    Sizes come from ``env`` (a ``ResourceAssignmentEnv``: :func:`make_modules`, whose keyword
    options ``features``, ``hidden``, ``normalisation``, ``mode``, ``weights_kwargs``,
    ``encoder_kind`` are accepted) or from the keyword arguments.

    Examples:
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> env = ResourceAssignmentEnv(num_envs=4, seed=0)
        >>> m = make_resource_modules(env)
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(env, m.env_transforms())
        >>> td = env.rollout(3, m.policy)
        >>> td["agents", "weights"].shape, td["agents", "action"].shape
        (torch.Size([4, 3, 5, 6]), torch.Size([4, 3, 5, 2]))
    """
    if env is not None:
        return make_modules(env, encoder=ResourceEncoder, **kwargs)["agents"]
    if None in (n_agents, n_consumers, dim):
        raise ValueError("give env= or all of n_agents, n_consumers and dim")
    return _from_sizes(
        ResourceEncoder, dim, n_agents=n_agents, num_objectives=n_consumers + 2, **kwargs
    )


def make_attack_defend_modules(
    env: EnvBase | None = None,
    *,
    n_teams: int | None = None,
    n_agents: int | None = None,
    dim: int | None = None,
    share_parameters: bool = True,
    **kwargs: Any,
) -> dict[str, CIMORLModules]:
    """CIMORL modules for every team of the attacker–defender scenario (K = n_teams objectives).

    With ``share_parameters`` (self-play, the default) all teams use the same networks. Sizes
    come from ``env`` (:func:`make_modules` and its keyword options) or the keyword arguments.
    """
    if env is not None:
        return make_modules(
            env, encoder=AttackDefendEncoder, share_parameters=share_parameters, **kwargs
        )
    if None in (n_teams, n_agents, dim):
        raise ValueError("give env= or all of n_teams, n_agents and dim")
    out: dict[str, CIMORLModules] = {}
    first = None
    for t in range(n_teams):
        group = f"team_{t}"
        out[group] = _from_sizes(
            AttackDefendEncoder,
            dim,
            n_agents=n_agents,
            num_objectives=n_teams,
            group=group,
            share=first if share_parameters else None,
            **kwargs,
        )
        first = first or out[group]
    return out


def make_flat_modules(
    *,
    observation_size: int,
    num_objectives: int,
    features: int = 32,
    hidden: Sequence[int] = (32, 32),
    normalisation: Normalisation = "minmax",
    **kwargs: Any,
) -> CIMORLModules:
    """CIMORL modules with the scenario-independent ``FlatEncoder`` (flat PettingZoo observations).

    ``kwargs`` are those of :func:`make_cimorl_modules` (``n_agents``, ``action_dim``, ...).
    """
    return make_cimorl_modules(
        lambda: FlatEncoder(observation_size, num_objectives, features, hidden, normalisation),
        num_objectives=num_objectives,
        features=features,
        hidden=hidden,
        **kwargs,
    )
