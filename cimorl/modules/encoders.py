"""Permutation-invariant set encoders: observation sets -> objective features.

``model.encoder`` picks one of two per scenario: ``deepsets``, the paper's Appendix encoder
(:class:`ResourceEncoder`, :class:`AttackDefendEncoder`), or ``lean``
(:class:`LeanResourceEncoder`, :class:`LeanAttackDefendEncoder`), the same layout with one
``Linear + tanh`` per set element and per objective and no readout MLP, 15-23x fewer FLOPs.

Each scenario encoder turns one agent's observation (a nested TensorDict of masked sets) into
objective-specific features ``[*B, N, K, F]`` and the preference embedding Ξ ``[*B, N, K]``
(Eq. (6), min–max normalised to [0, 1] per agent, or a softmax). Sets are aggregated with
``Φ = φ2(Σ_j m_j φ1(x_j))``; masked entries are removed with ``torch.where`` before the sum, so
an agent's output does not change when what it cannot see changes.

Objectives that play the same role share one MLP ``g`` (all K delivery objectives, all attack
objectives): the encoder scales to other numbers of consumers or teams without new parameters.
"""

from __future__ import annotations

import inspect
import itertools
import math
from collections.abc import Sequence
from typing import Any, Literal

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torch._C._functorch import is_batchedtensor
from torchrl.data import Composite
from torchrl.envs import EnvBase

from cimorl.modules.activations import Tanh

__all__ = [
    "AttackDefendEncoder",
    "DeepSet",
    "FlatEncoder",
    "LeanAttackDefendEncoder",
    "LeanResourceEncoder",
    "ObjectiveHead",
    "ResourceEncoder",
    "build_encoder",
    "mlp",
    "normalise_embedding",
]

Normalisation = Literal["minmax", "softmax"]


def mlp(
    in_features: int,
    out_features: int,
    hidden: Sequence[int] = (32, 32),
    activation: type[nn.Module] = Tanh,
    out_activation: bool = False,
) -> nn.Sequential:
    """Linear layers with ``activation`` between them (and after the last if ``out_activation``).

    The default activation is ``tanh`` (the paper's), computed by :class:`~cimorl.modules.activations.Tanh`.
    """
    sizes = [in_features, *hidden, out_features]
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2 or out_activation:
            layers.append(activation())
    return nn.Sequential(*layers)


def normalise_embedding(raw: torch.Tensor, kind: Normalisation = "minmax") -> torch.Tensor:
    """Ξ from raw scores ``[..., K]``: min–max to [0, 1] over the objectives, or a softmax.

    Min–max maps an agent whose scores are all equal to zeros (no preference) rather than
    dividing by zero.
    """
    if kind == "softmax":
        return raw.softmax(-1)
    if kind != "minmax":
        raise ValueError(f"normalisation must be 'minmax' or 'softmax', got {kind!r}")
    low = raw.amin(-1, keepdim=True)
    span = raw.amax(-1, keepdim=True) - low
    return (raw - low) / span.clamp_min(1e-6)


def build_encoder(cls: type, *args: Any, **options: Any) -> nn.Module:
    """``cls(*args, **options)``, with an option ``cls`` does not take named in a ``ValueError``.

    ``options`` are ``model.encoder_options``: keyword arguments of one scenario's encoder (an
    attacker-defender option given to the resource encoder is a mistake worth naming).
    """
    try:
        return cls(*args, **options)
    except TypeError as err:
        if not options:  # not about an option: a genuine error of the constructor
            raise
        known = sorted(
            {
                name
                for klass in cls.__mro__
                if "__init__" in vars(klass)
                for name, p in inspect.signature(vars(klass)["__init__"]).parameters.items()
                if p.kind is inspect.Parameter.KEYWORD_ONLY
            }
        )
        raise ValueError(
            f"model.encoder_options {sorted(options)}: {cls.__name__} refused them ({err}); its "
            f"options are {known}"
        ) from None


class DeepSet(nn.Module):
    """``Φ = φ2(Σ_j m_j φ1(x_j))`` over a masked set ``x`` [..., M, D], ``mask`` [..., M] -> [..., F].

    Sets of scalars (``D = 1``, the resource scenario's per-type entries) usually hold few
    distinct values (supply and demand are counts): with ``dedupe`` (default) φ1 runs once per
    distinct value and φ2 once per distinct set, and the results are gathered back, the same
    function to float rounding (the sum runs over each set's sorted entries) at a fraction of
    the FLOPs; for small inputs, when more than a quarter of the values are distinct, and under
    ``torch.vmap`` or ``torch.compile``, it computes directly.

    ``forward(x, mask, project=A)`` returns ``Φ A^T`` instead of ``Φ`` (``A`` [H, F]): the next
    layer's product with Φ, computed once per distinct set before the gather (the resource
    encoder's delivery head takes Φ_k through its first layer this way).

    Args:
        in_features: D, the size of one set element.
        out_features: F.
        hidden: hidden sizes of φ1 and φ2.
        readout: with ``False`` there is no φ2 (``Φ = Σ_j m_j φ1(x_j)``): when the next layer
            is linear, a linear-ended φ2 only adds FLOPs (the lean encoders).
        dedupe: evaluate a scalar set's φ1 and φ2 on its distinct values and sets only.
    """

    #: fewer set entries than this are computed directly: the three ``torch.unique`` calls cost
    #: more than they save below ~250 entries (measured: 4 envs of the resource scenario, 240)
    dedupe_min_entries: int = 256

    def __init__(
        self,
        in_features: int,
        out_features: int = 32,
        hidden: Sequence[int] = (32, 32),
        readout: bool = True,
        dedupe: bool = True,
    ):
        super().__init__()
        self.out_features = out_features
        self.dedupe = dedupe
        self.phi1 = mlp(in_features, out_features, hidden, out_activation=True)
        # an empty Sequential is the identity
        self.phi2 = mlp(out_features, out_features, hidden) if readout else nn.Sequential()

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor | None = None,
        project: torch.Tensor | None = None,  # [H, F]
    ) -> torch.Tensor:
        if project is not None and project.shape[-1] != self.out_features:
            raise ValueError(
                f"DeepSet: project must have shape [H, {self.out_features}] (it multiplies Φ), "
                f"got {tuple(project.shape)}"
            )
        # torch.unique has no vmap rule (TorchRL's estimators vmap a critic over root and next)
        # and its data-dependent sizes break a torch.compile graph: both take the direct path
        if (
            self.dedupe
            and x.shape[-1] == 1
            and x.shape[-2] > 0
            and x.numel() >= self.dedupe_min_entries
            and not is_batchedtensor(x)
            and not torch.compiler.is_compiling()
        ):
            out = self._distinct(x.squeeze(-1), mask, project)
            if out is not None:
                return out
        h = self.phi1(x)  # [..., M, F]
        if mask is not None:
            h = torch.where(mask.unsqueeze(-1), h, torch.zeros((), dtype=h.dtype, device=h.device))
        out = self.phi2(h.sum(-2))
        return out if project is None else nn.functional.linear(out, project)

    def _distinct(
        self, values: torch.Tensor, mask: torch.Tensor | None, project: torch.Tensor | None
    ) -> torch.Tensor | None:
        """Φ (or Φ A^T) of scalar sets ``values`` [..., M] through their distinct values and sets, or None."""
        size = values.shape[-1]
        rows = values.reshape(-1, size)  # [R, M]
        distinct, index = torch.unique(rows, return_inverse=True)  # [U], [R, M]
        if 4 * distinct.numel() > rows.numel():
            return None  # mostly distinct values: deduplicating costs more than it saves
        h = self.phi1(distinct.unsqueeze(-1))  # [U, F]
        if mask is not None:
            # a masked entry points at an extra zero row: it adds nothing to its set's sum
            h = torch.cat([h, h.new_zeros(1, h.shape[-1])])
            index = torch.where(
                mask.expand(values.shape).reshape(rows.shape), index, distinct.numel()
            )
        code = index.sort(-1).values  # [R, M]: a set's entries in one canonical order
        base = h.shape[0]
        renumber = base**size >= 2**62  # mixed-radix keys would overflow int64
        key = code[:, 0]
        for j in range(1, size):  # set positions (M, a handful), not samples
            if renumber:  # keep the keys below R * base
                key = torch.unique(key, return_inverse=True)[1]
            key = key * base + code[:, j]
        sets, which = torch.unique(key, return_inverse=True)  # [S], [R]
        first = which.new_full(sets.shape, rows.shape[0]).scatter_reduce_(
            0, which, torch.arange(rows.shape[0], device=which.device), "amin"
        )  # [S]: one row holding each distinct set
        pooled = self.phi2(h[code[first]].sum(-2))  # [S, F]
        if project is not None:
            pooled = nn.functional.linear(pooled, project)  # [S, H]: once per distinct set
        return pooled[which].reshape(*values.shape[:-1], pooled.shape[-1])


class ObjectiveHead(nn.Module):
    """The MLP ``g`` of one objective role: inputs [..., K_g, D] -> features [..., K_g, F], scores [..., K_g].

    ``forward(rows, shared)`` computes ``g([rows_k, shared])`` for every row k with the first
    layer split by columns: the part of the input shared by all K_g rows (an agent's own state)
    is multiplied once, not K_g times; the parameters and the result (up to float rounding)
    are those of ``g`` on the concatenation. ``forward(rows, shared, pre, pre_columns)`` takes
    the ``pre_columns`` row columns after ``rows``' already multiplied by the first layer
    (``pre`` [..., K_g, H], e.g. by :meth:`DeepSet.forward`'s ``project`` with
    :meth:`columns`): ``g([rows_k, x_k, shared])`` with ``pre_k = W_x x_k``.
    """

    def __init__(self, in_features: int, features: int = 32, hidden: Sequence[int] = (32, 32)):
        super().__init__()
        self.g = mlp(in_features, features, hidden, out_activation=True)
        self.score = nn.Linear(features, 1)

    def columns(self, start: int, stop: int) -> torch.Tensor:
        """The first layer's weight for input columns ``start:stop`` ([H, stop - start])."""
        return self.g[0].weight[:, start:stop]

    def forward(
        self,
        x: torch.Tensor,  # [..., K_g, D_rows]
        shared: torch.Tensor | None = None,  # [..., D_shared], the same for every row
        pre: torch.Tensor | None = None,  # [..., K_g, H]: W_x x_k of the next pre_columns
        pre_columns: int = 0,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if shared is None and pre is None:
            f = self.g(x)
        else:
            first: nn.Linear = self.g[0]
            cols = x.shape[-1]
            if (pre is None) != (pre_columns == 0):
                raise ValueError(
                    f"ObjectiveHead: pre and pre_columns go together (the columns pre stands "
                    f"for), got pre_columns={pre_columns} with pre "
                    f"{'missing' if pre is None else 'given'}"
                )
            shared_cols = 0 if shared is None else shared.shape[-1]
            if cols + pre_columns + shared_cols != first.in_features:
                raise ValueError(
                    f"ObjectiveHead expects {first.in_features} input columns, got "
                    f"{cols} per row + {pre_columns} pre-multiplied + {shared_cols} shared"
                )
            h = nn.functional.linear(x, first.weight[:, :cols])  # [..., K_g, H]
            if pre is not None:
                h = h + pre
            start = cols + pre_columns
            if shared is None:
                h = h + first.bias
            else:
                own = nn.functional.linear(shared, first.weight[:, start:], first.bias)
                h = h + own.unsqueeze(-2)  # [..., H] once per agent, not per row
            f = self.g[1:](h)  # [..., K_g, F]
        return f, self.score(f).squeeze(-1)


class _ObjectiveEncoder(nn.Module):
    """Common part: concatenate the roles' features and normalise the scores into Ξ."""

    #: observation leaves read by ``forward``, in order (relative to ``(group, "observation")``)
    observation_keys: tuple[NestedKey, ...]

    def __init__(self, normalisation: Normalisation) -> None:
        super().__init__()
        if normalisation not in ("minmax", "softmax"):
            raise ValueError(f"normalisation must be 'minmax' or 'softmax', got {normalisation!r}")
        self.normalisation = normalisation

    @classmethod
    def for_env(
        cls,
        env: EnvBase,
        group: str,
        *,
        features: int = 32,
        hidden: Sequence[int] = (32, 32),
        normalisation: Normalisation = "minmax",
        **options: Any,
    ) -> _ObjectiveEncoder:
        """This encoder for ``group`` of ``env``: the spatial dim is the action's size.

        ``options`` are the encoder's own keyword arguments (``model.encoder_options``, e.g.
        :class:`AttackDefendEncoder`'s ``intruders``); one it does not take is a ``ValueError``
        naming the options it does take.
        """
        dim = env.full_action_spec[group, "action"].shape[-1]
        return build_encoder(cls, dim, features, hidden, normalisation, **options)

    def _finish(
        self, parts: list[tuple[torch.Tensor, torch.Tensor]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        features = torch.cat([f for f, _ in parts], -2)  # [*B, N, K, F]
        scores = torch.cat([s for _, s in parts], -1)  # [*B, N, K]
        return features, normalise_embedding(scores, self.normalisation)

    def as_module(
        self,
        group: str = "agents",
        features_key: NestedKey | None = None,
        embedding_key: NestedKey | None = None,
        observation_key: NestedKey | None = None,
    ) -> TensorDictModule:
        """This encoder as a ``TensorDictModule``: observation leaves in, features and Ξ out.

        Keys: in ``(group, "observation", leaf)`` for each of ``observation_keys``; out
        ``(group, "features")`` ``[*B, N, K, F]`` and ``(group, "embedding")`` ``[*B, N, K]``.
        """
        obs = observation_key or (group, "observation")
        obs = (obs,) if isinstance(obs, str) else tuple(obs)
        in_keys = [(*obs, *((k,) if isinstance(k, str) else k)) for k in self.observation_keys]
        return TensorDictModule(
            self,
            in_keys=in_keys,
            out_keys=[features_key or (group, "features"), embedding_key or (group, "embedding")],
        )


class ResourceEncoder(_ObjectiveEncoder):
    """DeepSets encoder of the multi-resource assignment scenario (Appendix), K + 2 objectives.

    * teammates: ``Φ_s`` over ``teammates/rel_pos`` with ``teammates/mask``;
    * consumer k: ``Φ_k`` over the r entries of ``consumers/resources[k]`` (one element per
      resource type, so r may change between training and deployment), shared over k;
    * delivery objective k: ``g_deliver([p_i - ds_k, Φ_k, v_i, p_i, Φ_s])``, one ``g`` for all k;
    * collision and connectivity: their own ``g`` over ``[v_i, p_i, Φ_s]``.

    Args:
        dim: spatial dimension.
        features: F, the size of every feature vector.
        hidden: hidden sizes of every MLP (the paper: [32, 32], tanh).
        normalisation: how scores become Ξ (``"minmax"`` as in the paper, or ``"softmax"``).
        set_features: the size of each set's Φ (default F).
        set_hidden, head_hidden: hidden sizes of the sets' φ1/φ2 and of the objectives' ``g``
            (default ``hidden``).
        readout: ``False`` drops every φ2 (:class:`DeepSet`).

    Examples:
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> env = ResourceAssignmentEnv(num_envs=3, seed=0)
        >>> encoder = ResourceEncoder(dim=2).as_module()
        >>> td = encoder(env.reset())
        >>> td["agents", "features"].shape, td["agents", "embedding"].shape
        (torch.Size([3, 5, 6, 32]), torch.Size([3, 5, 6]))
    """

    observation_keys = (
        "velocity",
        "position",
        ("consumers", "rel_pos"),
        ("consumers", "resources"),
        ("teammates", "rel_pos"),
        ("teammates", "mask"),
    )

    def __init__(
        self,
        dim: int = 2,
        features: int = 32,
        hidden: Sequence[int] = (32, 32),
        normalisation: Normalisation = "minmax",
        *,
        set_features: int | None = None,
        set_hidden: Sequence[int] | None = None,
        head_hidden: Sequence[int] | None = None,
        readout: bool = True,
    ) -> None:
        super().__init__(normalisation)
        f = features
        fs = f if set_features is None else set_features  # the sets' Φ size
        sh = hidden if set_hidden is None else set_hidden
        hh = hidden if head_hidden is None else head_hidden
        self.teammates = DeepSet(dim, fs, sh, readout)
        self.resources = DeepSet(1, fs, sh, readout)
        self.deliver = ObjectiveHead(dim + fs + 2 * dim + fs, f, hh)
        self.collision = ObjectiveHead(2 * dim + fs, f, hh)
        self.connectivity = ObjectiveHead(2 * dim + fs, f, hh)

    def forward(
        self,
        velocity: torch.Tensor,  # [*B, N, d]
        position: torch.Tensor,  # [*B, N, d]
        consumer_rel: torch.Tensor,  # [*B, N, K, d]
        resources: torch.Tensor,  # [*B, N, K, r]
        mate_rel: torch.Tensor,  # [*B, N, N-1, d]
        mate_mask: torch.Tensor,  # [*B, N, N-1]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        phi_s = self.teammates(mate_rel, mate_mask)  # [*B, N, Fs]
        d, fs = consumer_rel.shape[-1], self.resources.out_features
        # W_Φ Φ_k, g_deliver's first layer on Φ_k, once per distinct resource set: [*B, N, K, H]
        w_phi_k = self.resources(resources.unsqueeze(-1), project=self.deliver.columns(d, d + fs))
        own = torch.cat([velocity, position, phi_s], -1)  # [*B, N, 2d + Fs]
        # g_deliver([p_i - ds_k, Φ_k, own]) for every k, own multiplied once
        deliver = self.deliver(consumer_rel, own, pre=w_phi_k, pre_columns=fs)
        own = own.unsqueeze(-2)
        return self._finish([deliver, self.collision(own), self.connectivity(own)])


class _Lean:
    """The lean form of a scenario encoder: its constructor with one layer per set and objective."""

    def __init__(
        self,
        dim: int = 2,
        features: int = 32,
        hidden: Sequence[int] = (32, 32),
        normalisation: Normalisation = "minmax",
        *,
        set_features: int = 16,
        **options: Any,
    ) -> None:
        super().__init__(
            dim,
            features,
            hidden,
            normalisation,
            set_features=set_features,
            set_hidden=(),
            head_hidden=(),
            readout=False,
            **options,
        )


class LeanResourceEncoder(_Lean, ResourceEncoder):
    """The lean encoder of the resource scenario: :class:`ResourceEncoder`'s layout, one layer each.

    ``Φ_s = Σ_j m_j tanh(A rel_j + a)`` and ``Φ_k = Σ_types tanh(b x + c)`` of ``set_features``
    (no φ2: the heads' first layer is linear), and every objective's ``g`` is one
    ``Linear + tanh`` to F features. Per agent it costs ~4.7k multiply-adds and ~450 tanh
    against ~72k and ~2.4k for the paper's sizes; it keeps the invariances (teammates and
    resource types are summed, consumers are rows of one shared ``g``) and the masking.

    Args:
        dim, features, normalisation: as :class:`ResourceEncoder`.
        hidden: accepted so every encoder has one signature; the lean encoder has no hidden
            layers (``model.hidden`` still sizes the actor and critic heads).
        set_features: the size of each set's Φ.
    """


class AttackDefendEncoder(_ObjectiveEncoder):
    """DeepSets encoder of the multi-team attacker–defender scenario (Appendix), T objectives.

    * teammates: ``Φ_s`` over ``teammates/rel_pos`` with its mask;
    * attack objective m: ``Φ_m`` over the visible agents of opponent team m, then
      ``g_attack([p_i - ds_m, Φ_m, v_i, p_i, Φ_s])``, one ``g`` for all opponents;
    * defence: ``Φ_all`` over every visible opponent, then ``g_defend([p_i - ds_s, Φ_all, v_i,
      p_i, Φ_s])`` with the own home ``ds_s`` (the last entry of ``safe_areas/rel_pos``).

    With ``intruders=True`` (a departure from the Appendix, off by default) each element of
    ``Φ_all``'s set is ``[p_i - p_j, p_j - ds_s]``: the opponent's offset from the own home
    besides its offset from the agent (``p_j - ds_s = (p_i - ds_s) - (p_i - p_j)``, from the same
    observation). The Appendix's elements carry ``p_i - p_j`` alone, which leaves whether an
    opponent is *inside the home* to the sum's φ2 and the head; offline, both forms fit the
    scripted guide's chase equally well (docs/attack_defend.md, "What the defence sees").

    Args:
        dim: spatial dimension.
        features: F.
        hidden: hidden sizes of every MLP.
        normalisation: ``"minmax"`` or ``"softmax"``.
        set_features: the size of each set's Φ (default F).
        set_hidden, head_hidden: hidden sizes of the sets' φ1/φ2 and of the objectives' ``g``
            (default ``hidden``).
        readout: ``False`` drops every φ2 (:class:`DeepSet`).
        intruders: the defence set's elements also carry each opponent's offset from the own
            home (above).
    """

    observation_keys = (
        "velocity",
        "position",
        ("safe_areas", "rel_pos"),
        ("teammates", "rel_pos"),
        ("teammates", "mask"),
        ("opponents", "rel_pos"),
        ("opponents", "mask"),
    )

    def __init__(
        self,
        dim: int = 2,
        features: int = 32,
        hidden: Sequence[int] = (32, 32),
        normalisation: Normalisation = "minmax",
        *,
        set_features: int | None = None,
        set_hidden: Sequence[int] | None = None,
        head_hidden: Sequence[int] | None = None,
        readout: bool = True,
        intruders: bool = False,
    ) -> None:
        super().__init__(normalisation)
        if not isinstance(intruders, bool):
            raise ValueError(f"intruders must be true or false, got {intruders!r}")
        f = features
        fs = f if set_features is None else set_features  # the sets' Φ size
        sh = hidden if set_hidden is None else set_hidden
        hh = hidden if head_hidden is None else head_hidden
        self.intruders = intruders
        self.teammates = DeepSet(dim, fs, sh, readout)
        self.opponent_team = DeepSet(dim, fs, sh, readout)
        self.all_opponents = DeepSet((2 if intruders else 1) * dim, fs, sh, readout)
        self.attack = ObjectiveHead(dim + fs + 2 * dim + fs, f, hh)
        self.defend = ObjectiveHead(dim + fs + 2 * dim + fs, f, hh)

    def forward(
        self,
        velocity: torch.Tensor,  # [*B, n, d]
        position: torch.Tensor,  # [*B, n, d]
        safe_rel: torch.Tensor,  # [*B, n, T, d]: opponents' homes, then the own home
        mate_rel: torch.Tensor,  # [*B, n, n-1, d]
        mate_mask: torch.Tensor,  # [*B, n, n-1]
        opp_rel: torch.Tensor,  # [*B, n, T-1, n, d]
        opp_mask: torch.Tensor,  # [*B, n, T-1, n]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        m = opp_rel.shape[-3]
        phi_s = self.teammates(mate_rel, mate_mask)  # [*B, n, Fs]
        phi_m = self.opponent_team(opp_rel, opp_mask)  # [*B, n, T-1, Fs]
        every = opp_rel.flatten(-3, -2)  # [*B, n, (T-1) n, d]: p_i - p_j
        if self.intruders:  # and p_j - ds_s, each opponent's offset from the own home
            every = torch.cat([every, safe_rel[..., m, :].unsqueeze(-2) - every], -1)
        phi_all = self.all_opponents(every, opp_mask.flatten(-2))  # [*B, n, Fs]
        own = torch.cat([velocity, position, phi_s], -1)  # [*B, n, 2d + Fs]
        # g_attack([p_i - ds_m, Φ_m, own]) for every opponent m, own multiplied once
        attack = self.attack(torch.cat([safe_rel[..., :m, :], phi_m], -1), own)
        defend_in = torch.cat([safe_rel[..., m, :], phi_all, own], -1).unsqueeze(-2)
        return self._finish([attack, self.defend(defend_in)])


class LeanAttackDefendEncoder(_Lean, AttackDefendEncoder):
    """The lean encoder of the attacker–defender scenario: :class:`AttackDefendEncoder`'s layout, one layer each.

    Every set (teammates, each opponent team, all opponents) is ``Σ_j m_j tanh(A x_j + a)`` of
    ``set_features`` (no φ2) and ``g_attack``/``g_defend`` are one ``Linear + tanh`` each;
    teammates and opponents stay summed under their masks, opponent teams rows of one ``g``.

    Args:
        dim, features, normalisation: as :class:`AttackDefendEncoder`.
        hidden: accepted so every encoder has one signature; the lean encoder has no hidden
            layers (``model.hidden`` still sizes the actor and critic heads).
        set_features: the size of each set's Φ.
    """


class FlatEncoder(_ObjectiveEncoder):
    """Scenario-independent encoder: one MLP over the flattened observation [*B, N, D] -> K objectives.

    The Appendix's alternative ("a unified MLP g can directly extract fixed-dimensional objective
    features from the complete observation vector"), for envs without an encoder of their own: a
    flat PettingZoo ``Box`` observation, or the leaves of a nested observation flattened and
    concatenated in spec order (booleans as 0/1).

    Args:
        in_features: D, the size of the concatenated observation.
        num_objectives: K.
        features: F.
        hidden: hidden sizes.
        normalisation: ``"minmax"`` or ``"softmax"``.
        leaf_dims: number of trailing (per-agent) dims of each observation leaf, in the order
            they are passed to ``forward``; default one flat leaf.
        observation_keys: the leaves read by :meth:`as_module`, relative to
            ``(group, "observation")``; default the observation itself (a flat tensor).
    """

    def __init__(
        self,
        in_features: int,
        num_objectives: int,
        features: int = 32,
        hidden: Sequence[int] = (32, 32),
        normalisation: Normalisation = "minmax",
        leaf_dims: Sequence[int] = (1,),
        observation_keys: Sequence[NestedKey] = (),
    ) -> None:
        super().__init__(normalisation)
        self.num_objectives, self.features = num_objectives, features
        self.leaf_dims = tuple(int(d) for d in leaf_dims)
        self.observation_keys = tuple(observation_keys)
        self.body = mlp(in_features, num_objectives * features, hidden, out_activation=True)
        self.score = nn.Linear(features, 1)

    @classmethod
    def for_env(
        cls,
        env: EnvBase,
        group: str,
        *,
        features: int = 32,
        hidden: Sequence[int] = (32, 32),
        normalisation: Normalisation = "minmax",
        **options: Any,
    ) -> FlatEncoder:
        """The flat encoder of ``group`` sized from ``env``'s observation and reward specs
        (``options``: as :meth:`_ObjectiveEncoder.for_env`; the flat encoder takes none)."""
        spec = env.full_observation_spec[group, "observation"]
        num_objectives = env.full_reward_spec[group, "reward"].shape[-1]
        prefix = len(env.full_observation_spec[group].shape)  # [*B, N]
        if not isinstance(spec, Composite):
            return build_encoder(
                cls, spec.shape[-1], num_objectives, features, hidden, normalisation, **options
            )
        keys = [k for k in spec.keys(True, True)]
        shapes = [spec[k].shape[prefix:] for k in keys]
        size = sum(math.prod(s) for s in shapes)
        return build_encoder(
            cls,
            size,
            num_objectives,
            features,
            hidden,
            normalisation,
            leaf_dims=[len(s) for s in shapes],
            observation_keys=keys,
            **options,
        )

    def forward(self, *leaves: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if len(leaves) != len(self.leaf_dims):
            raise ValueError(
                f"FlatEncoder expects {len(self.leaf_dims)} observation leaves, got {len(leaves)}"
            )
        flat = [x.to(torch.get_default_dtype()) if not x.is_floating_point() else x for x in leaves]
        if len(flat) == 1 and self.leaf_dims == (1,):
            observation = flat[0]
        else:
            observation = torch.cat(
                [
                    x.flatten(x.ndim - d) if d else x.unsqueeze(-1)
                    for x, d in zip(flat, self.leaf_dims, strict=True)
                ],
                -1,
            )
        f = self.body(observation).unflatten(-1, (self.num_objectives, self.features))
        return self._finish([(f, self.score(f).squeeze(-1))])

    def as_module(
        self,
        group: str = "agents",
        features_key: NestedKey | None = None,
        embedding_key: NestedKey | None = None,
        observation_key: NestedKey | None = None,
    ) -> TensorDictModule:
        """As a ``TensorDictModule`` reading ``(group, "observation")`` (or its leaves)."""
        if self.observation_keys:
            return super().as_module(group, features_key, embedding_key, observation_key)
        return TensorDictModule(
            self,
            in_keys=[observation_key or (group, "observation")],
            out_keys=[features_key or (group, "features"), embedding_key or (group, "embedding")],
        )
