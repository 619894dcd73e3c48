"""The weight-conditioned Gaussian policy and the vector critic V(z, w) (paper Sec. IV-B, Appendix)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F
from torchrl.data import TensorSpec
from torchrl.modules import IndependentNormal, ProbabilisticActor

from cimorl.modules.encoders import mlp

__all__ = ["VectorValueHead", "WeightConditionedHead", "make_actor", "make_critic"]


def _check_reference(reference: str) -> str:
    if reference not in ("absolute", "relative"):
        raise ValueError(f"reference must be 'absolute' or 'relative', got {reference!r}")
    return reference


def _check_conditioning(conditioning: str) -> str:
    if conditioning not in ("concat", "scale"):
        raise ValueError(f"conditioning must be 'concat' or 'scale', got {conditioning!r}")
    return conditioning


class WeightConditionedHead(nn.Module):
    """Gaussian parameters from objective features and weights: ``[f_1..f_K, w] -> MLP -> (μ, σ)``.

    ``μ = bound * tanh(·)`` stays inside the action box; ``σ = softplus(·) + min_scale``. With
    ``reference="relative"`` the head outputs an offset from the agent's own position instead:
    ``μ = position + reach * tanh(·)``, so that the untrained policy (offsets near 0) holds its
    place instead of sending every agent to one point (the action is still a position reference;
    the env clips it to its box). How the
    weights enter (the Appendix: the policy "integrates the sampled weight vector w with the
    extracted objective features"): ``conditioning="concat"`` appends ``w`` to the features;
    ``"scale"`` also multiplies each objective's features by ``K w_k`` (1 at uniform weights), so
    that a weight on objective ``k`` selects what the policy sees of it and the policy cannot
    ignore its weight.

    Args:
        num_objectives: K.
        features: F, the size of each objective's feature vector.
        action_dim: size of the action.
        hidden: hidden sizes (the paper: [32, 32], tanh).
        min_scale: floor of the standard deviation.
        bound: half-width of the action box the mean is squashed into.
        init_scale: standard deviation at initialisation.
        conditioning: ``"scale"`` (default) or ``"concat"`` (see above).
        reference: ``"absolute"`` (default, the paper: μ is a point of the box) or
            ``"relative"`` (μ is the agent's position plus an offset; ``forward`` then needs it).
        reach: half-width of the offset box with ``reference="relative"``.
    """

    def __init__(
        self,
        num_objectives: int,
        features: int,
        action_dim: int,
        hidden: Sequence[int] = (32, 32),
        min_scale: float = 1e-3,
        bound: float = 1.0,
        init_scale: float = 0.5,
        conditioning: str = "scale",
        reference: str = "absolute",
        reach: float = 0.5,
    ) -> None:
        super().__init__()
        if reach <= 0:
            raise ValueError(f"reach must be > 0, got {reach}")
        self.reference, self.reach = _check_reference(reference), reach
        if init_scale <= min_scale:
            raise ValueError(f"init_scale ({init_scale}) must exceed min_scale ({min_scale})")
        self.conditioning = _check_conditioning(conditioning)
        self.num_objectives, self.features = num_objectives, features
        self.net = mlp(num_objectives * features + num_objectives, 2 * action_dim, hidden)
        self.min_scale, self.bound = min_scale, bound
        # softplus(bias) + min_scale = init_scale
        with torch.no_grad():
            self.net[-1].bias[action_dim:] = torch.log(
                torch.expm1(torch.tensor(init_scale - min_scale))
            )

    def forward(
        self, features: torch.Tensor, weights: torch.Tensor, position: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``features`` [*B, N, K, F], ``weights`` [*B, N, K] (``position`` [*B, N, d] with
        ``reference="relative"``) -> loc, scale [*B, N, d]."""
        if features.shape[-2:] != (self.num_objectives, self.features):
            raise ValueError(
                f"features must be [*B, N, {self.num_objectives}, {self.features}], got {list(features.shape)}"
            )
        if weights.shape[-1] != self.num_objectives:
            raise ValueError(
                f"weights must be [*B, N, {self.num_objectives}], got {list(weights.shape)}"
            )
        if self.conditioning == "scale":  # [*B, N, K, F] * [*B, N, K, 1]
            features = features * (self.num_objectives * weights).unsqueeze(-1)
        out = self.net(torch.cat([features.flatten(-2), weights], -1))
        loc, scale = out.chunk(2, -1)
        scale = F.softplus(scale) + self.min_scale
        if self.reference == "absolute":
            return self.bound * torch.tanh(loc), scale
        if position is None or position.shape != loc.shape:
            got = None if position is None else list(position.shape)
            raise ValueError(
                f"reference='relative' needs the agents' positions [*B, N, d] = {list(loc.shape)}, "
                f"got {got}"
            )
        return position + self.reach * torch.tanh(loc), scale


class VectorValueHead(nn.Module):
    """The vector critic's head: ``[f_1..f_K, w] -> MLP -> V ∈ ℝ^K`` per agent.

    ``conditioning`` as in :class:`WeightConditionedHead`: with ``"scale"`` objective k's
    features are multiplied by ``K w_k`` first, so that ``V(z, w)`` varies with ``w`` and the
    critic's front over w* (Sec. VII) is more than one point.
    """

    def __init__(
        self,
        num_objectives: int,
        features: int,
        hidden: Sequence[int] = (32, 32),
        conditioning: str = "scale",
    ) -> None:
        super().__init__()
        self.conditioning = _check_conditioning(conditioning)
        self.num_objectives, self.features = num_objectives, features
        self.net = mlp(num_objectives * features + num_objectives, num_objectives, hidden)

    def forward(self, features: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``features`` [*B, N, K, F], ``weights`` [*B, N, K] -> values [*B, N, K]."""
        if self.conditioning == "scale":  # [*B, N, K, F] * [*B, N, K, 1]
            features = features * (self.num_objectives * weights).unsqueeze(-1)
        return self.net(torch.cat([features.flatten(-2), weights], -1))


def make_actor(
    head: WeightConditionedHead,
    action_spec: TensorSpec | None = None,
    group: str = "agents",
    features_key: NestedKey | None = None,
    weights_key: NestedKey | None = None,
    action_key: NestedKey | None = None,
    return_log_prob: bool = True,
    position_key: NestedKey | None = None,
) -> ProbabilisticActor:
    """The Gaussian head as a TorchRL ``ProbabilisticActor`` on ``(group, ...)`` keys.

    Keys: in ``(group, "features")`` ``[*B, N, K, F]``, ``(group, "weights")`` ``[*B, N, K]``;
    out ``(group, "loc")``, ``(group, "scale")``, ``(group, "action")`` ``[*B, N, d]`` and
    ``(group, "action_log_prob")`` ``[*B, N]``. The mean lies inside [-1, 1]; samples may not,
    and the envs clip them (the log-probability is that of the unclipped sample, as in PPO
    implementations that clip in the env). A head with ``reference="relative"`` also reads
    ``position_key`` (default ``(group, "observation", "position")``), and its mean may leave
    [-1, 1] by up to its reach.
    """
    loc, scale = (group, "loc"), (group, "scale")
    in_keys = [features_key or (group, "features"), weights_key or (group, "weights")]
    if getattr(head, "reference", "absolute") == "relative":
        in_keys.append(position_key or (group, "observation", "position"))
    module = TensorDictModule(head, in_keys=in_keys, out_keys=[loc, scale])
    action_key = action_key or (group, "action")
    return ProbabilisticActor(
        module,
        in_keys={"loc": loc, "scale": scale},
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=IndependentNormal,
        return_log_prob=return_log_prob,
        log_prob_key=(group, "action_log_prob"),
    )


def make_critic(
    encoder: TensorDictModule,
    head: VectorValueHead,
    group: str = "agents",
    weights_key: NestedKey | None = None,
    value_key: NestedKey | None = None,
) -> TensorDictSequential:
    """Critic ``V(z, w)``: its own encoder (writing ``(group, "critic_features")``) then the head.

    ``encoder`` must be a ``TensorDictModule`` whose first out_key is the features; it is
    re-keyed here so that the critic never overwrites the policy's features.
    """
    critic_features = (group, "critic_features")
    encoder = TensorDictModule(
        encoder.module,
        in_keys=list(encoder.in_keys),
        out_keys=[critic_features, (group, "critic_embedding")],
    )
    value = TensorDictModule(
        head,
        in_keys=[critic_features, weights_key or (group, "weights")],
        out_keys=[value_key or (group, "state_value")],
    )
    return TensorDictSequential(encoder, value)
