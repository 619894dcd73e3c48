"""Pareto archive, utopia, the fixed weight set ``w*`` and the regret of a sampled weight.

Paper Sec. IV-B ("Weight Distribution Training"). Objective vectors are **maximised**; an archive
entry is one ``K``-vector (a per-agent value vector ``V_j`` or any other point in objective
space: the caller decides what it inserts). Dominance is the paper's Definition (Dominated
solution): ``a`` dominates ``b`` iff ``a >= b`` in every objective and ``a > b`` in at least one.

Everything is batched tensor work: pairwise dominance matrices, one sort per objective for the
crowding distance, ``[M, C]`` deviation matrices between the ``M`` weights and the ``C`` archive
entries. The only Python loops run over the ``K`` objectives.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from cimorl.objectives.dominance import crowding_distance, non_dominated, uniform_simplex
from cimorl.objectives.scalarisation import (
    DeviationNormalisation,
    deviation_scale,
    normalised_deviation,
)

__all__ = ["ParetoArchive", "crowding_distance", "non_dominated", "uniform_simplex"]

RegretKind = Literal["selection", "paper"]


class ParetoArchive(nn.Module):
    """Archive of non-dominated value vectors, utopia ``v*``, fixed weights ``w*`` and regret.

    The estimated Pareto front ``PF`` of paper Sec. IV-B. Everything it holds is a buffer, so
    ``state_dict()`` / ``load_state_dict()`` save and restore it exactly, and ``.to(device)`` moves
    it:

    * ``values`` ``[capacity, K]``: the front, compacted: rows ``[:size]`` are the entries, in no
      particular order; ``stamps`` ``[capacity]`` the insertion number of each row;
    * ``size``, ``num_inserted``, ``num_evicted``: scalar ``long`` counters;
    * ``utopia`` ``[K]``: ``v*``, ``-inf`` until the first insertion;
    * ``nadir`` ``[K]``: ``z^nad``, the per-objective minimum of every vector inserted (front or
      not), ``+inf`` until the first insertion; it never increases (the utopia's monotone rule,
      mirrored), so the utopia-nadir range that normalises every deviation only widens;
    * ``weights`` ``[M, K]``: the fixed set ``w*`` (default 500 points uniform on the simplex,
      drawn once from ``seed``).

    **Insertion and eviction.** The new vectors are merged with the entries and the merged set is
    filtered with a pairwise dominance matrix (equal vectors are stored once, the older copy
    wins). If more than ``capacity`` vectors survive, they are ranked by four keys, most
    significant first, and the first ``capacity`` are kept:

    1. extremes first: the vectors with an infinite NSGA-II crowding distance (the lowest and the
       highest of each objective), so the per-objective maxima always survive
       (``capacity >= 2 K`` is required);
    2. then the vectors with more ``w*`` assigned to them (each ``w*_m`` votes for
       ``argmin L_{w*_m}`` over the merged set, with the utopia updated by the merged set): with
       ``capacity >= M + 2 K`` every voted vector survives, so eviction never changes the optimal
       deviation ``min_{V in PF} L_{w*_m}(V)`` of any ``w*_m``, i.e. it never touches what the
       assignment and the regret need;
    3. then by crowding distance (computed once over the merged set, as NSGA-II truncates its
       last front), which spreads the rest of the front;
    4. ties go to the most recent vector.

    What holds after any sequence of insertions:

    1. no entry is dominated by, or equal to, another entry;
    2. ``size <= capacity``, and ``num_evicted`` counts the non-dominated vectors dropped;
    3. while ``num_evicted == 0`` (no truncation yet), the entries are exactly the distinct
       non-dominated vectors of everything inserted, so every inserted vector equals or is
       dominated by an entry; after a truncation an inserted vector can be dropped while no entry
       dominates it (it was evicted, or it arrived after the entry dominating it was evicted),
       but every entry is still non-dominated within the archive and the extremes are exact;
    4. with the default ``update_utopia=True``, ``utopia`` never decreases and equals the
       per-objective maximum of all inserted vectors, which the front also holds.

    **Utopia and nadir.** The paper's monotone rule ``v*_i <- max(v*_i, max_{V in PF} V_i)``,
    applied at the end of every :meth:`insert` (one insertion per rollout iteration reproduces the
    paper's schedule) or by hand with :meth:`update_utopia`; the nadir follows
    ``z^nad_i <- min(z^nad_i, min_V V_i)`` over the inserted vectors. Every deviation (assignment,
    eviction votes, regret, and the losses and experts that read ``utopia``/``nadir``) is
    :func:`~cimorl.objectives.objective_deviation` with ``normalisation`` (``"range"``:
    ``(v* - V)_+ / (v* - z^nad + eps)``; ``"paper"``: Eq. (8)'s ``|V - v*| / (|v*| + eps)``).

    **Assignment, projection, regret.** Each ``w*_m`` is assigned the entry
    ``V*_m = argmin_{V in PF} L_{w*_m}(V)`` (:meth:`assignment`, with ``L`` the normalised
    deviation of :func:`~cimorl.objectives.normalised_deviation` for one vector). A value ``V^pi``
    is projected to its Euclidean-nearest entry (:meth:`project`). See :meth:`regret` for the
    regret ``r(w_hat | w*)`` and its sign convention.

    Args:
        num_objectives: ``K``.
        capacity: maximum number of entries, ``>= 2 K``.
        num_weights: ``M``, the size of ``w*`` when ``weights`` is not given.
        seed: seed of the ``torch.Generator`` that draws ``w*``.
        weights: optional explicit ``[M, K]`` set ``w*`` (rows on the simplex).
        eps: the ``epsilon`` of the normalised deviation.
        normalisation: ``"range"`` (default) or ``"paper"`` (Eq. (8) as printed), see
            :func:`~cimorl.objectives.deviation_scale`.
        range_floor: ``[K]`` (or a scalar) smallest utopia-nadir range a ``"range"`` deviation
            divides by: an objective whose values barely vary (connectivity that is never
            broken: range ~0.03 of critic noise) would otherwise turn noise into deviations
            of ~1 and hold ``j_max``. Default 0 (no floor).
        dtype: floating dtype of the stored values.
        device: device of the buffers.

    Examples:
        >>> import torch
        >>> archive = ParetoArchive(num_objectives=2, capacity=8, num_weights=16)
        >>> kept = archive.insert(torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.6], [0.5, 0.5]]))
        >>> kept, len(archive), archive.utopia
        (tensor([ True,  True,  True, False]), 3, tensor([1., 1.]))
        >>> index, v_star = archive.assignment()  # [M], [M, K]
        >>> archive.regret(archive.weights, v_star).abs().max()  # w_hat = w*: no regret
        tensor(0.)
        >>> restored = ParetoArchive(num_objectives=2, capacity=8, num_weights=16)
        >>> _ = restored.load_state_dict(archive.state_dict())
        >>> bool(torch.equal(restored.front, archive.front))
        True
    """

    values: torch.Tensor
    stamps: torch.Tensor
    size: torch.Tensor
    num_inserted: torch.Tensor
    num_evicted: torch.Tensor
    utopia: torch.Tensor
    nadir: torch.Tensor
    weights: torch.Tensor

    def __init__(
        self,
        num_objectives: int,
        capacity: int = 1024,
        num_weights: int = 500,
        *,
        seed: int = 0,
        weights: torch.Tensor | None = None,
        eps: float = 1e-6,
        normalisation: DeviationNormalisation = "range",
        range_floor: torch.Tensor | float | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if normalisation not in ("range", "paper"):
            raise ValueError(f"normalisation must be 'range' or 'paper', got {normalisation!r}")
        k = int(num_objectives)
        if k < 1:
            raise ValueError(f"num_objectives must be >= 1, got num_objectives={num_objectives}")
        if capacity < 2 * k:
            raise ValueError(
                f"capacity must be >= 2 * num_objectives = {2 * k} so that the extremes of the "
                f"front are always kept, got capacity={capacity}"
            )
        if eps <= 0:
            raise ValueError(f"eps must be > 0, got eps={eps}")
        if weights is None:
            if num_weights < 1:
                raise ValueError(f"num_weights must be >= 1, got num_weights={num_weights}")
            gen = torch.Generator().manual_seed(seed)
            weights = uniform_simplex(num_weights, k, gen, dtype=dtype)
        elif weights.dim() != 2 or weights.shape[-1] != k:
            raise ValueError(
                f"weights must have shape [M, num_objectives={k}], got weights of shape "
                f"{tuple(weights.shape)}"
            )
        elif (weights < 0).any() or not torch.allclose(
            weights.sum(-1), torch.ones((), dtype=weights.dtype, device=weights.device), atol=1e-4
        ):
            raise ValueError(
                "weights must be non-negative rows that sum to 1 (points of the simplex)"
            )
        self.num_objectives = k
        self.capacity = int(capacity)
        self.eps = float(eps)
        self.normalisation = normalisation
        long = {"dtype": torch.long, "device": device}
        self.register_buffer("values", torch.zeros(capacity, k, dtype=dtype, device=device))
        self.register_buffer("stamps", torch.zeros(capacity, **long))
        self.register_buffer("size", torch.zeros((), **long))
        self.register_buffer("num_inserted", torch.zeros((), **long))
        self.register_buffer("num_evicted", torch.zeros((), **long))
        self.register_buffer("utopia", torch.full((k,), float("-inf"), dtype=dtype, device=device))
        self.register_buffer("nadir", torch.full((k,), float("inf"), dtype=dtype, device=device))
        floor = torch.zeros(k) if range_floor is None else torch.as_tensor(range_floor).float()
        if floor.shape not in ((), (k,)):
            raise ValueError(f"range_floor must be a scalar or [{k}], got {list(floor.shape)}")
        floor = floor.expand(k)
        if not (torch.isfinite(floor).all() and (floor >= 0).all()):
            raise ValueError(f"range_floor must be finite and >= 0, got {floor.tolist()}")
        self.register_buffer("range_floor", floor.to(dtype=dtype, device=device).clone())
        self.register_buffer("weights", weights.detach().to(dtype=dtype, device=device).clone())

    # ------------------------------------------------------------------ state
    def __len__(self) -> int:
        return int(self.size)

    @property
    def front(self) -> torch.Tensor:
        """``[size, K]``: the entries (a view of the ``values`` buffer)."""
        return self.values[: int(self.size)]

    def extra_repr(self) -> str:
        return (
            f"num_objectives={self.num_objectives}, capacity={self.capacity}, size={len(self)}, "
            f"num_weights={self.weights.shape[0]}"
        )

    def _check_values(self, name: str, values: torch.Tensor) -> torch.Tensor:
        if values.dim() < 1 or values.shape[-1] != self.num_objectives:
            raise ValueError(
                f"{name} must have shape [..., K={self.num_objectives}], got {name} of shape "
                f"{tuple(values.shape)}"
            )
        return values.to(dtype=self.values.dtype, device=self.values.device)

    def _require_entries(self) -> int:
        n = len(self)
        if n == 0:
            raise ValueError("the ParetoArchive is empty: insert value vectors first")
        return n

    # --------------------------------------------------------------- updates
    @torch.no_grad()
    def insert(self, values: torch.Tensor, *, update_utopia: bool = True) -> torch.Tensor:
        """Merge value vectors into the front (and update the utopia).

        Args:
            values: ``[..., K]`` finite value vectors (any leading shape, flattened).
            update_utopia: apply the monotone utopia (and nadir) update afterwards.

        Returns:
            ``[...]`` bool: which of the given vectors are entries after the insertion (a vector
            equal to an existing entry, or to an earlier vector of the same batch, is ``False``).
        """
        values = self._check_values("values", values)
        if not torch.isfinite(values).all():
            raise ValueError("values inserted in a ParetoArchive must be finite (no nan / inf)")
        batch_shape = values.shape[:-1]
        new = values.reshape(-1, self.num_objectives)  # [P, K]
        n_new, n_old = new.shape[0], len(self)
        start = int(self.num_inserted)
        new_stamps = torch.arange(start, start + n_new, device=new.device)
        merged = torch.cat([self.front, new])  # [n_old + P, K]; entries first: they win ties
        merged_stamps = torch.cat([self.stamps[:n_old], new_stamps])
        survivors = non_dominated(merged, unique=True).nonzero().squeeze(-1)  # [S]
        if survivors.numel() > self.capacity:
            survivors = survivors[self._eviction_order(merged[survivors], merged_stamps[survivors])]
            self.num_evicted += survivors.numel() - self.capacity
            survivors = survivors[: self.capacity]
        s = survivors.numel()
        self.values[:s] = merged[survivors]
        self.stamps[:s] = merged_stamps[survivors]
        self.size.fill_(s)
        self.num_inserted += n_new
        if update_utopia:
            self.update_utopia()
            if n_new:
                self.nadir.copy_(torch.minimum(self.nadir, new.amin(0)))
        kept = torch.zeros(n_old + n_new, dtype=torch.bool, device=new.device)
        kept[survivors] = True
        return kept[n_old:].reshape(batch_shape)

    def _eviction_order(self, points: torch.Tensor, stamps: torch.Tensor) -> torch.Tensor:
        """Order ``[S]`` of non-dominated ``points`` [S, K], keep-first (see the class docstring)."""
        utopia = torch.maximum(self.utopia, points.amax(0))  # the bounds after this insertion
        nadir = torch.minimum(self.nadir, points.amin(0))
        lmat = self._deviation(self.weights.unsqueeze(-2), points, utopia, nadir)
        votes = torch.bincount(lmat.argmin(-1), minlength=points.shape[0])  # [S]
        crowd = crowding_distance(points)  # [S]
        order = stamps.argsort(descending=True)  # least significant key first, stable sorts
        for key in (crowd, votes, torch.isinf(crowd).to(torch.long)):
            order = order[key[order].argsort(descending=True, stable=True)]
        return order

    @torch.no_grad()
    def update_utopia(self, values: torch.Tensor | None = None) -> torch.Tensor:
        """Monotone utopia update ``v*_i <- max(v*_i, max_V V_i)`` (paper Sec. IV-B).

        Args:
            values: optional ``[..., K]`` vectors to take the maximum over; default: the front.

        Returns:
            ``[K]``: the updated ``utopia`` buffer.
        """
        if values is None:
            values = self.front
        values = self._check_values("values", values).reshape(-1, self.num_objectives)
        if values.shape[0] > 0:
            self.utopia.copy_(torch.maximum(self.utopia, values.amax(0)))
        return self.utopia

    # ---------------------------------------------------------------- queries
    def deviation_nadir(self, nadir: torch.Tensor | None = None) -> torch.Tensor:
        """``[K]``: the nadir the deviations divide by, lowered so that ``v* - z >= range_floor``."""
        nadir = self.nadir if nadir is None else nadir
        return torch.minimum(nadir, self.utopia - self.range_floor)

    def scale(self) -> torch.Tensor:
        """``[K]``: each objective's deviation denominator (:func:`deviation_scale`), e.g. to scale
        advantages the way the deviations are scaled."""
        return deviation_scale(
            self.utopia, self.deviation_nadir(), normalisation=self.normalisation, eps=self.eps
        )

    def _deviation(
        self,
        weights: torch.Tensor,
        values: torch.Tensor,
        utopia: torch.Tensor | None = None,
        nadir: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``L_w(V)`` of one vector per row, with the archive's bounds and normalisation."""
        utopia = self.utopia if utopia is None else utopia
        nadir = torch.minimum(self.nadir if nadir is None else nadir, utopia - self.range_floor)
        return normalised_deviation(
            weights, values, utopia, nadir=nadir, normalisation=self.normalisation, eps=self.eps
        )

    def deviation_matrix(self, weights: torch.Tensor | None = None) -> torch.Tensor:
        """``L_w(V)`` for every weight and every entry: ``max_i w_i |V_i - v*_i| / (|v*_i| + eps)``.

        Eq. (8) for one value vector (the archive's entries are single ``K``-vectors).

        Args:
            weights: ``[..., K]``; default the fixed set ``w*`` ``[M, K]``.

        Returns:
            ``[..., size]``.
        """
        self._require_entries()
        w = self.weights if weights is None else self._check_values("weights", weights)
        return self._deviation(w.unsqueeze(-2), self.front)

    def select(self, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Entry minimising ``L_w`` for each weight: ``argmin_{V in PF} L_w(V)``.

        Ties go to the lowest row. Memory ``O(prod(...) * size * K)``: call it on minibatches.

        Args:
            weights: ``[..., K]`` on the simplex.

        Returns:
            ``(index [...] long, values [..., K])``.
        """
        index = self.deviation_matrix(weights).argmin(-1)  # [...]
        return index, self.values[index]

    def assignment(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The assignment ``w*_m -> V*_m = argmin_{V in PF} L_{w*_m}(V)`` (paper Sec. IV-B).

        Returns:
            ``(index [M] long, values [M, K])``: row of the front assigned to each ``w*_m``, and
            the assigned value vectors.
        """
        return self.select(self.weights)

    def supported(self) -> torch.Tensor:
        """``[size]`` bool: the entries that some ``w*_m`` is assigned to."""
        index, _ = self.assignment()
        mask = torch.zeros(len(self), dtype=torch.bool, device=index.device)
        mask[index] = True
        return mask

    def project(
        self, values: torch.Tensor, *, supported_only: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Euclidean projection onto the front: ``V^{*pi} = argmin_{V in PF} ||V - V^pi||``.

        Args:
            values: ``[..., K]`` value vectors ``V^pi`` (e.g. the critic's per-agent output).
            supported_only: project onto the entries that some ``w*_m`` is assigned to only.

        Returns:
            ``(index [...] long, projected [..., K])``; no gradient flows through the projection.
        """
        self._require_entries()
        values = self._check_values("values", values)
        return self._project(values, self.supported() if supported_only else None)

    def _project(
        self, values: torch.Tensor, mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        flat = values.detach().reshape(-1, self.num_objectives)  # [P, K]
        dist = torch.cdist(flat, self.front, compute_mode="donot_use_mm_for_euclid_dist")  # [P, n]
        if mask is not None:
            dist = dist.masked_fill(~mask, float("inf"))
        index = dist.argmin(-1).reshape(values.shape[:-1])
        return index, self.values[index]

    def regret(
        self,
        weights: torch.Tensor,
        values: torch.Tensor,
        *,
        kind: RegretKind = "selection",
    ) -> torch.Tensor:
        """Regret of a sampled weight (paper Sec. IV-B, the regret ``r(ŵ|w*)``).

        ``V^pi`` is projected onto the front, onto the entries that have an optimal weight
        (``V^{*pi}``, :meth:`project` with ``supported_only=True``; an entry that no ``w*_m`` is
        assigned to has no optimal weight to compare with). ``W*(V^{*pi})`` is the set of the
        ``w*_m`` assigned to it, the "optimal counterparts" of ``w_hat``; the minimum over them
        implements "a sampled weight is only penalised for its distance to its nearest optimal
        counterpart".

        * ``kind="selection"`` (default, the sign convention of this library)::

              r = min_{w* in W*(V^{*pi})} [ L_{w*}(V_hat) - L_{w*}(V^{*pi}) ],
              V_hat = argmin_{V in PF} L_{w_hat}(V)

          the loss, measured by an optimal counterpart ``w*``, of the front point that ``w_hat``
          selects. Always ``>= 0`` (``V^{*pi}`` minimises ``L_{w*}`` over the front), and ``0``
          whenever ``w_hat`` selects ``V^{*pi}``, in particular when ``w_hat`` is one of its
          optimal ``w*``.
        * ``kind="paper"``, the formula as printed::

              r = min_{w* in W*(V^{*pi})} [ L_{w*}(V^{*pi}) - L_{w_hat}(V^{*pi}) ]

          kept for ablations. It is ``0`` at the optimal ``w*`` with the smallest ``L_{w*}``, but
          not sign-definite: a ``w_hat`` that puts more weight on an objective where
          ``V^{*pi}`` is already at the utopia has ``L_{w_hat} < L_{w*}`` and a positive value,
          a ``w_hat`` far from every ``w*`` a negative one.

        The result is piecewise constant in ``w_hat`` and ``V^pi`` and carries no gradient: use it
        as the per-sample coefficient of ``log W(w_hat | p_w)``.

        Args:
            weights: ``[..., K]`` sampled weights ``w_hat``.
            values: ``[..., K]`` value vectors ``V^pi``, broadcast against ``weights``.
            kind: ``"selection"`` or ``"paper"``.

        Returns:
            ``[...]``.
        """
        if kind not in ("selection", "paper"):
            raise ValueError(f"kind must be 'selection' or 'paper', got kind={kind!r}")
        n = self._require_entries()
        weights = self._check_values("weights", weights).detach()
        values = self._check_values("values", values).detach()
        try:
            shape = torch.broadcast_shapes(weights.shape, values.shape)
        except RuntimeError as err:
            raise ValueError(
                f"weights of shape {tuple(weights.shape)} and values of shape "
                f"{tuple(values.shape)} do not broadcast"
            ) from err
        weights, values = weights.expand(shape), values.expand(shape)
        with torch.no_grad():
            lmat = self.deviation_matrix()  # [M, n]: L_{w*_m}(V_c)
            assign = lmat.argmin(-1)  # [M]
            supported = torch.zeros(n, dtype=torch.bool, device=assign.device)
            supported[assign] = True
            target, _ = self._project(values, supported)  # [...]
            owner = assign.unsqueeze(-1)  # [M, 1]: the entry each w*_m is optimal for
            if kind == "selection":
                gap = lmat - lmat.gather(-1, owner)  # [M, n] >= 0
                # table[c*, c] = min over w*_m assigned to c* of gap[m, c]
                table = torch.full((n, n), float("inf"), dtype=gap.dtype, device=gap.device)
                table.scatter_reduce_(0, owner.expand(-1, n), gap, "amin", include_self=True)
                chosen, _ = self.select(weights)  # [...]
                return table[target, chosen]
            best = torch.full((n,), float("inf"), dtype=lmat.dtype, device=lmat.device)
            best.scatter_reduce_(0, assign, lmat.gather(-1, owner).squeeze(-1), "amin")
            own = self._deviation(weights, self.values[target])
            return best[target] - own
