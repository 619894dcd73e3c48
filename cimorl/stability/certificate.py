"""Theorem 2's certificate for one group's modules in one scenario, and the region it holds in.

:func:`certify` assembles the factors of :mod:`cimorl.stability.lipschitz` and
:mod:`cimorl.stability.rates`; :func:`measure_region` measures where it applies.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
from tensordict.nn import InteractionType, set_interaction_type
from torch import nn
from torchrl.envs import EnvBase, TransformedEnv

from cimorl.envs import LeafSpec
from cimorl.modules import CIMORLModules, FlatEncoder
from cimorl.modules.encoders import ObjectiveHead
from cimorl.sim.dynamics import PDDynamics
from cimorl.stability.lipschitz import (
    encoder_lipschitz,
    normalisation_lipschitz,
    observation_lipschitz,
    policy_feature_lipschitz,
    policy_weight_lipschitz,
)
from cimorl.stability.rates import (
    EPSILON,
    _check_dynamics,
    embedding_coupling,
    pd_contraction_rate,
    small_gain_rate,
    weight_contraction_rate,
    weight_output_lipschitz,
)

__all__ = [
    "Region",
    "StabilityCertificate",
    "certify",
    "encoder_scores",
    "measure_region",
]


@dataclass(frozen=True)
class Region:
    """Where the certificate holds: the bounds that the min–max embedding and the ``x1`` input need.

    Attributes:
        span_floor: smallest span ``max_k s_k - min_k s_k`` of an agent's raw scores.
        x1_spread: largest ``max_k (max_i x1_ik - min_i x1_ik)``.
    """

    span_floor: float
    x1_spread: float


@dataclass(frozen=True)
class StabilityCertificate:
    """The factors of Theorem 2 for one set of modules, the small-gain margin and its verdict.

    Rates and gains are per second of the agents' time (the weight ODE runs ``time_scale`` ODE
    time units per second). Norms: ∞-norm over agents and objectives for ``x2`` and Ξ, the
    per-agent M-norm (max over agents) for the agents' states, 2-norms inside one agent.

    Attributes:
        encoder_lipschitz: ``L_Z``, raw scores (∞) w.r.t. one agent's observation (2-norm).
        encoder_feature_lipschitz: the stacked features w.r.t. the observation (2-norms).
        normalisation_lipschitz: Ξ w.r.t. the raw scores (∞-norms), ``2 / span_floor`` for min–max.
        observation_lipschitz: one observation w.r.t. the agents' states.
        embedding_coupling: ``L_G`` of the ``x2`` vector field w.r.t. Ξ (per ODE time).
        weight_rate: ``min_k tau_k`` (per ODE time).
        weight_output_lipschitz: the Dirichlet mean w.r.t. ``x2`` (per agent, 2-norms).
        policy_lipschitz: ``L_w``, the action mean w.r.t. the weights (2-norms).
        policy_feature_lipschitz: the action mean w.r.t. the features (2-norms).
        kp, kd, epsilon: the PD gains and the metric's cross term.
        pd_rate_paper: ``min(eps kp, kd - eps)``.
        pd_rate: rate of the M-norm under the PD law alone.
        metric_min_eigenvalue: ``λ_min(M)``.
        time_scale: ODE time of the weight dynamics per second (``dt * substeps / env dt``).
        weight_rate_per_second: ``time_scale * weight_rate``.
        agents_to_weights: ``γ_wz``, gain from the agents' states to ``ẋ2``.
        weights_to_agents: ``γ_zw``, gain from ``x2`` to the agents' accelerations, ``kp L_w ...``.
        policy_feedback: gain from the agents' states to their accelerations through the policy's
            features (0 when not charged).
        agent_rate: ``pd_rate - policy_feedback``.
        margin: ``weight_rate_per_second * agent_rate - agents_to_weights * weights_to_agents``.
        closed_loop_rate: :func:`small_gain_rate` (positive iff ``verdict``).
        span_floor, x1_spread: the :class:`Region`.
        verdict: ``margin > 0`` and ``agent_rate > 0``: the loop contracts (in the sense of
            docs/stability.md).
    """

    encoder_lipschitz: float
    encoder_feature_lipschitz: float
    normalisation_lipschitz: float
    observation_lipschitz: float
    embedding_coupling: float
    weight_rate: float
    weight_output_lipschitz: float
    policy_lipschitz: float
    policy_feature_lipschitz: float
    kp: float
    kd: float
    epsilon: float
    pd_rate_paper: float
    pd_rate: float
    metric_min_eigenvalue: float
    time_scale: float
    weight_rate_per_second: float
    agents_to_weights: float
    weights_to_agents: float
    policy_feedback: float
    agent_rate: float
    margin: float
    closed_loop_rate: float
    span_floor: float
    x1_spread: float
    verdict: bool

    def summary(self) -> dict[str, float]:
        """Every figure as a float (``verdict`` as 1.0 / 0.0), for JSON."""
        return {name: float(value) for name, value in asdict(self).items()}


# ---------------------------------------------------------------------------- region
def _raw_score_hooks(encoder: nn.Module, store: list[torch.Tensor]) -> list[Any]:
    """Forward hooks that append the encoder's raw objective scores ``[*B, N, K_role]`` to ``store``."""
    heads = [m for m in encoder.modules() if isinstance(m, ObjectiveHead)]
    if heads:
        return [h.register_forward_hook(lambda _m, _i, out: store.append(out[1])) for h in heads]
    if isinstance(encoder, FlatEncoder):
        hook = encoder.score.register_forward_hook(lambda _m, _i, out: store.append(out[..., 0]))
        return [hook]
    raise TypeError(f"cannot read the raw scores of encoder {type(encoder).__name__}")


def encoder_scores(encoder: nn.Module, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The encoder's features ``[*B, N, K, F]`` and its raw scores ``[*B, N, K]`` (before Ξ's normalisation).

    Examples:
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.modules import ResourceEncoder
        >>> env = ResourceAssignmentEnv(num_envs=3, seed=0)
        >>> encoder = ResourceEncoder(dim=2)
        >>> obs = env.reset()["agents", "observation"]
        >>> features, scores = encoder_scores(encoder, *[obs[k] for k in encoder.observation_keys])
        >>> features.shape, scores.shape
        (torch.Size([3, 5, 6, 32]), torch.Size([3, 5, 6]))
    """
    store: list[torch.Tensor] = []
    hooks = _raw_score_hooks(encoder, store)
    try:
        features, _ = encoder(*inputs)
    finally:
        for hook in hooks:
            hook.remove()
    return features, torch.cat(store, -1)


def measure_region(modules: CIMORLModules, env: EnvBase, steps: int = 250) -> Region:
    """The :class:`Region` visited by a rollout of the deterministic policy (Dirichlet means, action means).

    Args:
        modules: the group's modules (with a weight predictor).
        env: an untransformed env of the scenario (its batch gives the number of episodes).
        steps: env steps of the rollout.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    encoder, group = modules.networks.encoder, modules.group
    scores: list[torch.Tensor] = []
    hooks = _raw_score_hooks(encoder, scores)
    try:
        rollout_env = TransformedEnv(env, modules.env_transforms())
        with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
            td = rollout_env.rollout(steps, modules.policy)
    finally:
        for hook in hooks:
            hook.remove()
    per_call = [
        torch.cat(scores[i : i + len(hooks)], -1) for i in range(0, len(scores), len(hooks))
    ]
    raw = torch.stack(per_call)  # [calls, *B, N, K]
    span = raw.amax(-1) - raw.amin(-1)
    x1 = td["next", group, "x1"]  # [*B, T, N, K]
    spread = x1.amax(-2) - x1.amin(-2)
    return Region(span_floor=float(span.min()), x1_spread=float(spread.max()))


# ---------------------------------------------------------------------------- certificate
def _scenario_of(env: Any) -> Any:
    """The scenario core of a cimorl env (or ``env`` itself when it is one); it must have ``pd``."""
    scenario = getattr(env, "scenario", env)
    if not isinstance(getattr(scenario, "pd", None), PDDynamics):
        raise ValueError(
            f"certify needs a cimorl scenario with PD dynamics (a `pd` attribute), got "
            f"{type(env).__name__}"
        )
    return scenario


def certify(
    modules: CIMORLModules,
    env: Any,
    *,
    region: Region | None = None,
    region_steps: int = 250,
    epsilon: float = EPSILON,
    policy_feedback: bool = True,
) -> StabilityCertificate:
    """Theorem 2's small-gain test for ``modules`` acting in ``env``'s scenario.

    Args:
        modules: one group's :class:`~cimorl.modules.CIMORLModules` (mode ``"full"`` or
            ``"no_clust"``).
        env: a cimorl env (``ResourceAssignmentEnv``, ...) or its ``Scenario``.
        region: where to certify; measured by :func:`measure_region` over ``region_steps`` steps
            when omitted (``env`` must then be a TorchRL env).
        region_steps: rollout length for the measured region.
        epsilon: cross term of the metric ``M``.
        policy_feedback: charge the policy's dependence on the observations to the agents' rate
            (the implemented loop); ``False`` is the Appendix's PD-only rate.

    Examples:
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.modules import make_resource_modules
        >>> env = ResourceAssignmentEnv(num_envs=2, seed=0)
        >>> modules = make_resource_modules(env)
        >>> cert = certify(modules, env, region=Region(span_floor=0.5, x1_spread=0.1))
        >>> cert.verdict, cert.margin < 0, cert.weight_rate == min(modules.weights.tau.tolist())
        (False, True, True)
    """
    weights = modules.weights
    if weights is None:
        raise ValueError(f"group {modules.group!r} has no weight predictor: nothing to certify")
    _check_dynamics(weights)
    if getattr(modules.networks.head, "reference", "absolute") != "absolute":
        raise ValueError(
            "certify covers policies whose mean is an absolute position reference (the PD loop "
            "of Theorem 2); this head's reference is "
            f"{modules.networks.head.reference!r} (model.action_reference=absolute)"
        )
    scenario = _scenario_of(env)
    if region is None:
        if not isinstance(env, EnvBase):
            raise ValueError("certify needs region= when env is a Scenario (no rollout possible)")
        region = measure_region(modules, env, region_steps)
    leaves: Mapping[str, LeafSpec] = scenario.observation_leaves
    shapes = {name: spec.shape for name, spec in leaves.items()}
    encoder, head = modules.networks.encoder, modules.networks.head
    k = modules.num_objectives

    bound = encoder_lipschitz(encoder, shapes)
    norm = normalisation_lipschitz(encoder.normalisation, region.span_floor)
    xi_floor = 1.0 if encoder.normalisation == "minmax" else 1.0 / math.sqrt(k)
    obs = observation_lipschitz(leaves)
    coupling = embedding_coupling(
        weights, x1_spread=region.x1_spread, embedding_norm_floor=xi_floor
    )
    lam = weight_contraction_rate(weights)
    w_out = weight_output_lipschitz(weights)
    l_w, l_f = policy_weight_lipschitz(head), policy_feature_lipschitz(head)
    pd = scenario.pd
    rate = pd_contraction_rate(pd.kp, pd.kd, epsilon)
    to_two = 1.0 / math.sqrt(rate.metric_min_eigenvalue)  # |δx_j|_2 <= |δx_j|_M / sqrt(λ_min)

    time_scale = weights.dt * weights.substeps / pd.dt
    # agents (M-norm, max over agents) -> observation -> scores -> Ξ (∞) -> ẋ2 (∞), per second
    agents_to_weights = time_scale * coupling * norm * bound.scores * obs * to_two
    # x2 (∞) -> w_i (2, sqrt(K) from ∞) -> u_i (2) -> (0, kp δu) whose M-norm is kp |δu|
    weights_to_agents = pd.kp * l_w * w_out * math.sqrt(k)
    feedback = pd.kp * l_f * bound.features * obs * to_two if policy_feedback else 0.0
    agent_rate = rate.metric - feedback
    lam_s = time_scale * lam
    margin = lam_s * agent_rate - agents_to_weights * weights_to_agents
    return StabilityCertificate(
        encoder_lipschitz=bound.scores,
        encoder_feature_lipschitz=bound.features,
        normalisation_lipschitz=norm,
        observation_lipschitz=obs,
        embedding_coupling=coupling,
        weight_rate=lam,
        weight_output_lipschitz=w_out,
        policy_lipschitz=l_w,
        policy_feature_lipschitz=l_f,
        kp=pd.kp,
        kd=pd.kd,
        epsilon=epsilon,
        pd_rate_paper=rate.paper,
        pd_rate=rate.metric,
        metric_min_eigenvalue=rate.metric_min_eigenvalue,
        time_scale=time_scale,
        weight_rate_per_second=lam_s,
        agents_to_weights=agents_to_weights,
        weights_to_agents=weights_to_agents,
        policy_feedback=feedback,
        agent_rate=agent_rate,
        margin=margin,
        closed_loop_rate=small_gain_rate(lam_s, agent_rate, agents_to_weights, weights_to_agents),
        span_floor=region.span_floor,
        x1_spread=region.x1_spread,
        verdict=bool(margin > 0 and agent_rate > 0),
    )
