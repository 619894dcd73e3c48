"""Lipschitz bounds of the policy's parts: layers, encoders (per encoder type), Ξ, observations, head.

The factors of Theorem 2 that depend on the networks alone (``docs/stability.md``, sections 2-3).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from cimorl.envs import LeafSpec
from cimorl.envs.scenario import LEAF_MOTIONS
from cimorl.modules import (
    AttackDefendEncoder,
    FlatEncoder,
    ResourceEncoder,
    WeightConditionedHead,
)
from cimorl.modules.activations import Tanh
from cimorl.modules.encoders import DeepSet, ObjectiveHead

__all__ = [
    "EncoderBound",
    "deepset_lipschitz",
    "encoder_lipschitz",
    "leaf_motion",
    "mlp_lipschitz",
    "normalisation_lipschitz",
    "observation_lipschitz",
    "policy_feature_lipschitz",
    "policy_weight_lipschitz",
    "spectral_norm",
]


# Lipschitz constants of the element-wise activations the encoders and heads may use
_ACTIVATIONS: dict[type[nn.Module], float] = {
    nn.Tanh: 1.0,
    Tanh: 1.0,  # tanh through sigmoid (cimorl.modules.activations): the same function
    nn.ReLU: 1.0,
    nn.Sigmoid: 0.25,
    nn.Identity: 1.0,
}
#: observation leaves that move with two agents' positions (``p_i - p_j``) when their
#: ``LeafSpec`` does not say (``LeafSpec.motion``); other ``rel_pos`` leaves are relative to fixed
#: points (consumers, home areas)
_AGENT_RELATIVE = ("teammates/rel_pos", "opponents/rel_pos")


def leaf_motion(name: str, leaf: LeafSpec | tuple[int, ...]) -> str:
    """How observation leaf ``name`` moves with the agents' states (:data:`LEAF_MOTIONS`).

    A :class:`~cimorl.envs.LeafSpec` with ``motion`` set says so itself; otherwise (or for a
    bare shape) the name decides: ``velocity`` / ``position`` move with the agent (``"own"``),
    ``.../mask`` does not move (``"none"``), ``teammates/rel_pos`` / ``opponents/rel_pos`` move
    with two agents (``"agents"``), other ``.../rel_pos`` with one agent against fixed points
    (``"fixed"``). A ``ValueError`` names any other leaf.
    """
    motion = leaf.motion if isinstance(leaf, LeafSpec) else None
    if motion is not None:
        return motion
    if name in ("velocity", "position"):
        return "own"
    if name.endswith("mask"):
        return "none"
    if name in _AGENT_RELATIVE:
        return "agents"
    if name.endswith("rel_pos"):
        return "fixed"
    raise ValueError(
        f"observation leaf {name!r} is neither a state, a relative position nor a mask: its "
        f"dependence on the agents' states is unknown; declare it in the scenario's "
        f"observation_leaves with LeafSpec(..., motion=...), one of {LEAF_MOTIONS}"
    )


# ---------------------------------------------------------------------------- layers
def spectral_norm(weight: torch.Tensor) -> float:
    """Largest singular value of a weight matrix: the 2-norm Lipschitz constant of ``x -> W x``."""
    if weight.numel() == 0:
        return 0.0
    return float(torch.linalg.matrix_norm(weight.detach().double(), ord=2))


def _activation_lipschitz(module: nn.Module) -> float:
    """Lipschitz constant of one element-wise activation; a ``TypeError`` names any other module."""
    for cls, value in _ACTIVATIONS.items():
        if type(module) is cls:
            return value
    raise TypeError(
        f"no Lipschitz constant known for layer {type(module).__name__}; known activations: "
        f"{sorted(c.__name__ for c in _ACTIVATIONS)}"
    )


def mlp_lipschitz(
    net: nn.Sequential, *, skip_first: bool = False, out_rows: slice | None = None
) -> float:
    """Product of spectral norms and activation constants of an MLP (2-norm in, 2-norm out).

    Args:
        net: ``nn.Linear`` layers and element-wise activations, in order.
        skip_first: leave out the first ``nn.Linear`` (its factor is bounded block-wise by the
            caller).
        out_rows: only these rows of the last ``nn.Linear`` (one half of a ``(loc, scale)`` head).

    Examples:
        >>> net = nn.Sequential(nn.Linear(2, 3), nn.Tanh(), nn.Linear(3, 1))
        >>> with torch.no_grad():
        ...     _ = net[0].weight.copy_(torch.eye(3, 2) * 2.0)
        ...     _ = net[2].weight.fill_(1.0)
        >>> round(mlp_lipschitz(net), 4)  # 2 * sqrt(3)
        3.4641
    """
    linears = [i for i, layer in enumerate(net) if isinstance(layer, nn.Linear)]
    if not linears:
        raise ValueError(f"mlp_lipschitz needs at least one nn.Linear, got {net}")
    value = 1.0
    for i, layer in enumerate(net):
        if isinstance(layer, nn.Linear):
            if skip_first and i == linears[0]:
                continue
            weight = layer.weight
            if out_rows is not None and i == linears[-1]:
                weight = weight[out_rows]
            value *= spectral_norm(weight)
        else:
            value *= _activation_lipschitz(layer)
    return value


def deepset_lipschitz(
    deepset: DeepSet, set_size: int, readout: torch.Tensor | None = None
) -> float:
    """Lipschitz constant of ``R φ2(Σ_j m_j φ1(x_j))`` w.r.t. the stacked set ``[x_1..x_M]`` (2-norms).

    Sum pooling: ``|Σ_j δφ1(x_j)| <= L1 Σ_j |δx_j| <= L1 sqrt(M) |δx|``, for any fixed mask.
    ``readout`` (``R``, default the identity) is the linear map applied to the DeepSet's output
    (the columns of the next layer that read it): ``φ2`` ends in a ``Linear`` with no activation,
    so the two are one matrix and its norm replaces the product of theirs.
    """
    if set_size < 0:
        raise ValueError(f"set_size must be >= 0, got {set_size}")
    pooled = mlp_lipschitz(deepset.phi1) * math.sqrt(set_size)
    if len(deepset.phi2) == 0:  # no φ2 (a lean encoder): R Σ_j φ1(x_j)
        return pooled * (1.0 if readout is None else spectral_norm(readout))
    last = deepset.phi2[-1].weight  # [F, hidden]
    last_norm = spectral_norm(last if readout is None else readout @ last)
    rest = mlp_lipschitz(deepset.phi2[:-1]) if len(deepset.phi2) > 1 else 1.0
    return last_norm * rest * pooled


# ---------------------------------------------------------------------------- encoder Z
@dataclass(frozen=True)
class EncoderBound:
    """Lipschitz constants of one agent's encoder w.r.t. its observation (2-norm of the moving leaves).

    Attributes:
        scores: ``L_Z``, of the raw objective scores, ∞-norm over the K objectives.
        features: of the stacked objective features ``[K, F]``, 2-norm (what the policy reads).
    """

    scores: float
    features: float


def _head_bound(
    head: ObjectiveHead, direct: Sequence[slice], pooled: Sequence[tuple[slice, DeepSet, int]]
) -> tuple[float, float]:
    """``(features, score)`` Lipschitz constants of one ``ObjectiveHead`` (2-norm in, 2-norm out).

    The first layer is split by input columns: ``direct`` columns copy observation entries,
    ``pooled`` columns ``(columns, deepset, set size)`` read a DeepSet's output (merged with its
    last layer, :func:`deepset_lipschitz`), the remaining columns (a set that does not move, such
    as a consumer's resources) contribute nothing. The parts read disjoint observation entries,
    so Cauchy–Schwarz combines them.
    """
    first = head.g[0].weight  # [hidden, in]
    direct_norm = spectral_norm(torch.cat([first[:, s] for s in direct], dim=1))
    squares = direct_norm**2 + sum(
        deepset_lipschitz(ds, size, readout=first[:, s]) ** 2 for s, ds, size in pooled
    )
    features = math.sqrt(squares) * mlp_lipschitz(head.g, skip_first=True)
    return features, features * spectral_norm(head.score.weight)


@functools.singledispatch
def encoder_lipschitz(
    encoder: nn.Module, leaf_shapes: Mapping[str, tuple[int, ...]]
) -> EncoderBound:
    """Upper bounds of the encoder's Lipschitz constants (:class:`EncoderBound`), per encoder type.

    The norm on the observation is the 2-norm over its leaves that move with the agents
    (velocity, position, relative positions); event-driven leaves (a consumer's resources) and
    masks are held fixed, so the bound holds inside one sensing pattern (docs/stability.md).

    Args:
        encoder: a ``ResourceEncoder``, ``AttackDefendEncoder`` or ``FlatEncoder``.
        leaf_shapes: one agent's observation leaf shapes (``Scenario.observation_leaves``,
            nested keys joined by ``/``); they give the set sizes of the DeepSets pooling.

    Examples:
        >>> from cimorl.envs import ResourceAssignmentScenario
        >>> leaves = ResourceAssignmentScenario().observation_leaves
        >>> bound = encoder_lipschitz(ResourceEncoder(dim=2), {k: v.shape for k, v in leaves.items()})
        >>> bound.scores > 0 and bound.features > 0
        True
    """
    raise TypeError(
        f"no Lipschitz bound for encoder {type(encoder).__name__}; supported: ResourceEncoder, "
        "AttackDefendEncoder, FlatEncoder"
    )


def _leaf(leaf_shapes: Mapping[str, tuple[int, ...]], name: str, encoder: nn.Module) -> tuple:
    """The shape of leaf ``name``; a ``ValueError`` names the encoder and the leaves it got."""
    if name not in leaf_shapes:
        raise ValueError(
            f"{type(encoder).__name__} reads observation leaf {name!r}, not in {sorted(leaf_shapes)}"
        )
    return tuple(leaf_shapes[name])


@encoder_lipschitz.register
def _(encoder: ResourceEncoder, leaf_shapes: Mapping[str, tuple[int, ...]]) -> EncoderBound:
    n_mates, d = _leaf(leaf_shapes, "teammates/rel_pos", encoder)
    k = _leaf(leaf_shapes, "consumers/rel_pos", encoder)[0]
    f = encoder.teammates.out_features  # every set's Φ size
    # deliver_in = [p_i - ds_k (d), Φ_k (F, fixed), v_i, p_i (2d), Φ_s (F)]
    own, mates = slice(d + f, 3 * d + f), (slice(3 * d + f, None), encoder.teammates, n_mates)
    deliver = _head_bound(encoder.deliver, [slice(0, d), own], [mates])
    # [v_i, p_i (2d), Φ_s (F)]
    others = [
        _head_bound(head, [slice(0, 2 * d)], [(slice(2 * d, None), encoder.teammates, n_mates)])
        for head in (encoder.collision, encoder.connectivity)
    ]
    roles = [deliver] * k + others
    return EncoderBound(
        scores=max(s for _, s in roles), features=math.sqrt(sum(f**2 for f, _ in roles))
    )


@encoder_lipschitz.register
def _(encoder: AttackDefendEncoder, leaf_shapes: Mapping[str, tuple[int, ...]]) -> EncoderBound:
    n_mates, d = _leaf(leaf_shapes, "teammates/rel_pos", encoder)
    n_teams_1, n_opp = _leaf(leaf_shapes, "opponents/rel_pos", encoder)[:2]
    f = encoder.teammates.out_features  # every set's Φ size
    # [p_i - ds (d), Φ_m or Φ_all (F), v_i, p_i (2d), Φ_s (F)]
    direct = [slice(0, d), slice(d + f, 3 * d + f)]
    mates = (slice(3 * d + f, None), encoder.teammates, n_mates)
    team = (slice(d, d + f), encoder.opponent_team, n_opp)
    everyone = (slice(d, d + f), encoder.all_opponents, n_teams_1 * n_opp)
    attack = _head_bound(encoder.attack, direct, [team, mates])
    defend = _head_bound(encoder.defend, direct, [everyone, mates])
    roles = [attack] * n_teams_1 + [defend]
    return EncoderBound(
        scores=max(s for _, s in roles), features=math.sqrt(sum(f**2 for f, _ in roles))
    )


@encoder_lipschitz.register
def _(encoder: FlatEncoder, leaf_shapes: Mapping[str, tuple[int, ...]]) -> EncoderBound:
    k, f = encoder.num_objectives, encoder.features
    hidden = mlp_lipschitz(encoder.body[:-2])  # every layer but the last Linear and its tanh
    last = encoder.body[-2].weight  # [K F, hidden]
    per_objective = max(spectral_norm(last[i * f : (i + 1) * f]) for i in range(k))
    return EncoderBound(
        scores=hidden * per_objective * spectral_norm(encoder.score.weight),
        features=hidden * spectral_norm(last),
    )


def normalisation_lipschitz(kind: str, span_floor: float) -> float:
    """Lipschitz constant (∞-norm in and out) of the map scores -> Ξ of the encoders.

    Min–max: ``|∂Ξ_k/∂s|_1 = (1 + (1 - Ξ_k) + Ξ_k) / span = 2 / span``, unbounded as the span of
    the scores goes to 0: the bound holds where the span is at least ``span_floor``. Softmax: the
    rows of ``diag(p) - p pᵀ`` sum in absolute value to ``2 p_k (1 - p_k) <= 1/2``.
    """
    if kind == "softmax":
        return 0.5
    if kind != "minmax":
        raise ValueError(f"normalisation must be 'minmax' or 'softmax', got {kind!r}")
    if not span_floor > 0:
        raise ValueError(f"min-max normalisation needs span_floor > 0, got {span_floor}")
    return 2.0 / span_floor


def observation_lipschitz(leaves: Mapping[str, LeafSpec | tuple[int, ...]]) -> float:
    """Lipschitz constant of one agent's observation w.r.t. the agents' states (per-agent 2-norm, max over agents).

    ``|δo_i|² = |δv_i|² + (1 + n_fixed) |δp_i|² + Σ_j |δp_i - δp_j|² <= (1 + n_fixed + 4 n_agents) max_j |δx_j|²``
    with ``n_fixed`` positions relative to fixed points and ``n_agents`` relative to other agents.

    Args:
        leaves: one agent's observation leaves (``Scenario.observation_leaves``), or their
            shapes; how each moves comes from :func:`leaf_motion`.

    Examples:
        >>> shapes = {"velocity": (2,), "position": (2,), "consumers/rel_pos": (4, 2),
        ...           "teammates/rel_pos": (4, 2), "teammates/mask": (4,)}
        >>> observation_lipschitz(shapes)  # sqrt(1 + 4 + 16)
        4.58257569495584
    """
    fixed = agents = 0
    for name, leaf in leaves.items():
        motion = leaf_motion(name, leaf)
        if motion in ("own", "none"):
            continue
        shape = leaf.shape if isinstance(leaf, LeafSpec) else leaf
        count = math.prod(shape[:-1])
        if motion == "agents":
            agents += count
        else:
            fixed += count
    return math.sqrt(1 + fixed + 4 * agents)


# ---------------------------------------------------------------------------- policy head
def _head_first_layer(head: WeightConditionedHead) -> tuple[torch.Tensor, torch.Tensor]:
    """The policy's first weight split into feature columns ``[h, K F]`` and weight columns ``[h, K]``."""
    first = head.net[0].weight
    kf = head.num_objectives * head.features
    return first[:, :kf], first[:, kf:]


def _head_rest(head: WeightConditionedHead) -> float:
    """Lipschitz constant of the loc half of the head after its first layer (incl. ``bound * tanh``,
    ``reach * tanh`` for a relative head)."""
    action_dim = head.net[-1].out_features // 2
    scale = head.reach if getattr(head, "reference", "absolute") == "relative" else head.bound
    return scale * mlp_lipschitz(head.net, skip_first=True, out_rows=slice(0, action_dim))


def policy_weight_lipschitz(
    head: WeightConditionedHead, feature_norm: float | None = None
) -> float:
    """``L_w``: Lipschitz constant of the action mean w.r.t. the weights (2-norms), for any features.

    With ``conditioning="scale"`` the first layer sees ``[K w_k f_k, w]``, whose Jacobian in ``w``
    is ``K W_f blockdiag(f_k) + W_w``; ``|f_k| <= feature_norm`` (default ``sqrt(F)``: the encoders'
    features are tanh outputs). With ``"concat"`` it is ``W_w``.
    """
    w_f, w_w = _head_first_layer(head)
    k, f = head.num_objectives, head.features
    norm = math.sqrt(f) if feature_norm is None else float(feature_norm)
    first = spectral_norm(w_w)
    if head.conditioning == "scale":
        blocks = [spectral_norm(w_f[:, i * f : (i + 1) * f]) for i in range(k)]
        blockdiag = min(spectral_norm(w_f), math.sqrt(sum(b**2 for b in blocks))) * norm
        first += k * blockdiag
    return first * _head_rest(head)


def policy_feature_lipschitz(head: WeightConditionedHead) -> float:
    """Lipschitz constant of the action mean w.r.t. the stacked features (2-norms), for any w on the simplex.

    ``"scale"`` multiplies feature ``k`` by ``K w_k <= K``.
    """
    w_f, _ = _head_first_layer(head)
    scale = head.num_objectives if head.conditioning == "scale" else 1.0
    return scale * spectral_norm(w_f) * _head_rest(head)
