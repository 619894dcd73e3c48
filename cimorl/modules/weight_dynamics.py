"""The weight dynamics on tensors: the CIMORL paper's Eq. (7), its attention and one env step.

:class:`OpinionDynamics` is the maths half of :class:`~cimorl.modules.OpinionDynamicsWeights`
(its TensorDict face, the keys and the recurrent state, is ``weights.py``): the attention
matrices ``So_Xi`` and ``So_x``, the right-hand side of Eq. (7), its fixed-step integration over
one env step (with or without exchanges) and the concentration head. Equations, departures from
the paper and stability: ``docs/weights.md``.
"""

from __future__ import annotations

import torch

from cimorl.modules.attention import (
    additive_mask,
    cosine_attention,
    cosine_gram,
    masked_row_softmax,
    unit,
)
from cimorl.modules.ode_stability import Integrator, integrate_fixed_step
from cimorl.modules.weight_parameters import BoundedDynamicsParameters

__all__ = ["OpinionDynamics"]


class OpinionDynamics(BoundedDynamicsParameters):
    """The vector field of Eq. (7), its integration over one env step and the concentration head.

    A mixin of :class:`~cimorl.modules.OpinionDynamicsWeights` (which documents the equations
    and every setting): its methods read the parameters of
    :class:`~cimorl.modules.weight_parameters.BoundedDynamicsParameters` and the settings the
    module's constructor checks and sets: ``mode``, ``dt``, ``substeps``, ``integrator``,
    ``exchanges``, ``temperature``, ``eps`` and ``center_state``.
    """

    mode: str
    dt: float
    substeps: int
    integrator: Integrator
    exchanges: int | None
    temperature: float
    eps: float
    center_state: bool

    def neighbourhood(self, adjacency: torch.Tensor) -> torch.Tensor:
        """``S`` with self-loops: ``[*B, N, N]`` bool."""
        n = adjacency.shape[-1]
        eye = torch.eye(n, dtype=torch.bool, device=adjacency.device)
        return adjacency | eye

    def embedding_attention(self, xi: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``So_Xi`` ``[*B, N, N]`` (rows sum to 1 over the neighbours incl. self).

        Args:
            xi: the (clamped) embedding ``[*B, N, K]``.
            mask: ``S`` with self-loops ``[*B, N, N]`` bool.
        """
        if self.mode == "no_clust":
            return mask.to(xi.dtype) / mask.sum(-1, keepdim=True).to(xi.dtype)
        sim = torch.sigmoid(self.sharpness_xi * (cosine_gram(xi, self.eps) - self.bias_xi))
        return masked_row_softmax(self.sharpness_sigma * sim, mask)

    def state_attention(
        self,
        x2: torch.Tensor,
        mask: torch.Tensor,
        sharpness: torch.Tensor | None = None,
        log_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``So_x`` ``[*B, N, N]`` from the cosine similarity of ``x2`` (rows sum to 1 over ``S``).

        Args:
            x2: weight state ``[*B, N, K]``.
            mask: ``S`` with self-loops ``[*B, N, N]`` bool.
            sharpness: ``W_x`` (defaults to :attr:`sharpness_x`).
            log_mask: ``additive_mask(mask)``, when already computed.
        """
        if self.mode == "no_clust":
            return mask.to(x2.dtype) / mask.sum(-1, keepdim=True).to(x2.dtype)
        if self.center_state:
            # softmax(x2) is shift invariant: compare the part of x2 that sets the weights
            x2 = x2 - x2.mean(-1, keepdim=True)
        sharpness = self.sharpness_x if sharpness is None else sharpness
        log_mask = additive_mask(mask, x2.dtype) if log_mask is None else log_mask
        return cosine_attention(x2, sharpness, log_mask, self.eps)

    def exchange_state_attention(
        self,
        x2: torch.Tensor,
        held_x2: torch.Tensor,
        sharpness: torch.Tensor,
        log_mask: torch.Tensor,
    ) -> torch.Tensor:
        """``So_x`` between exchanges: row ``i`` from ``cos(x2_i, held_x2_j)``, self from ``x2_i``.

        Equal to :meth:`state_attention` (bit for bit) when ``held_x2 == x2``; in ``"no_clust"``
        mode, like it, the fixed row-normalised ``S``.

        Args:
            x2: agents' own current (projected) weight states ``[*B, N, K]``.
            held_x2: the last received (projected) weight states ``[*B, N, K]``.
            sharpness: ``W_x``.
            log_mask: ``additive_mask`` of ``S`` with self-loops.
        """
        if self.mode == "no_clust":
            mask = torch.isfinite(log_mask)
            return mask.to(x2.dtype) / mask.sum(-1, keepdim=True).to(x2.dtype)
        if self.center_state:
            x2 = x2 - x2.mean(-1, keepdim=True)
            held_x2 = held_x2 - held_x2.mean(-1, keepdim=True)
        u, v = unit(x2, self.eps), unit(held_x2, self.eps)
        n, k = u.shape[-2:]
        scaled = u.reshape(-1, n, k) * sharpness
        logits = torch.baddbmm(
            log_mask.reshape(-1, n, n), scaled, v.reshape(-1, n, k).transpose(-1, -2)
        ).reshape(log_mask.shape)  # (i, j): i's current against j's held, as cosine_attention
        scaled = scaled.reshape(u.shape)
        # the diagonal becomes i's current against itself (a zero correction when held == x2)
        own = (scaled * u).sum(-1) - (scaled * v).sum(-1)  # [*B, N]
        return (logits + torch.diag_embed(own)).softmax(dim=-1)

    def vector_field(
        self,
        x1: torch.Tensor,
        x2: torch.Tensor,
        xi: torch.Tensor,
        so_xi: torch.Tensor,
        mask: torch.Tensor,
        coefficients: dict[str, torch.Tensor] | None = None,
        log_mask: torch.Tensor | None = None,
        so_x: torch.Tensor | None = None,
        held: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-hand side of Eq. (7), evaluated at the projected ``x2``.

        Row ``i`` of the result reads only rows ``j`` with ``mask[i, j]``: one communication round.
        With ``held``, row ``i`` reads its own current ``x1_i``, ``x2_i`` and the neighbours'
        held ones instead (no communication: the class docstring's "Exchanges").

        Args:
            x1: auxiliary state ``[*B, N, K]``.
            x2: weight state ``[*B, N, K]`` (projected onto ``[-B, B]`` before use).
            xi: embedding ``[*B, N, K]`` in ``[0, 1]``.
            so_xi: ``So_Xi`` ``[*B, N, N]`` (constant over the env step).
            mask: ``S`` with self-loops ``[*B, N, N]`` bool.
            coefficients: the constrained parameters (recomputed when omitted).
            log_mask: the additive mask of ``mask`` (recomputed when omitted).
            so_x: a fixed ``So_x`` (``"no_clust"``); computed from ``x2`` when omitted.
            held: ``(x1, x2)`` ``[*B, N, K]`` last received from the neighbours (``x2`` projected
                here too); ``None``: the neighbours' current values.

        Returns:
            ``(dx1, dx2)``, each ``[*B, N, K]``.
        """
        c = self._coefficients() if coefficients is None else coefficients
        bound = c["bound"]  # [K]
        x2 = torch.maximum(torch.minimum(x2, bound), -bound)
        k = x2.shape[-1]
        if held is None:  # (the order of the operations of Eq. (7) as ever: same gradients)
            if so_x is None:
                so_x = self.state_attention(x2, mask, c["sharpness_x"], log_mask)  # [*B, N, N]
            states = torch.cat([x1, x2], dim=-1)  # [*B, N, 2K]: one pass over So_Xi for both
            lap_xi = states - so_xi @ states  # (I - So_Xi) [x1, x2]
            lap_xi_x1, lap_xi_x2 = lap_xi[..., :k], lap_xi[..., k:]
            lap_x_x2 = x2 - so_x @ x2  # (I - So_x) x2
        else:
            held_x1, held_x2 = held
            held_x2 = torch.maximum(torch.minimum(held_x2, bound), -bound)
            if so_x is None:
                log_mask = additive_mask(mask, x2.dtype) if log_mask is None else log_mask
                so_x = self.exchange_state_attention(x2, held_x2, c["sharpness_x"], log_mask)
            states = torch.cat([x1, x2], dim=-1)
            lap_xi = _held_laplacian(so_xi, states, torch.cat([held_x1, held_x2], dim=-1))
            lap_xi_x1, lap_xi_x2 = lap_xi[..., :k], lap_xi[..., k:]
            lap_x_x2 = _held_laplacian(so_x, x2, held_x2)
        dx1 = -lap_xi_x2 * c["gain_b"]
        dx2 = -(c["tau"] + xi) * x2 - lap_x_x2 * c["gain_a"] + lap_xi_x1 * c["gain_b"] + xi * bound
        return dx1, dx2

    def integrate(
        self, x1: torch.Tensor, x2: torch.Tensor, xi: torch.Tensor, adjacency: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Advance ``(x1, x2)`` by one env step (``substeps`` steps of size ``dt``).

        ``x2`` is projected onto ``[-B, B]`` after every substep (and the vector field is
        evaluated at the projected ``x2``, so the RK4 stages stay in the box too). With
        :attr:`exchanges` ``E``, the substeps run in ``E`` segments of ``substeps // E``; each
        begins with one exchange (the states at its start become the held values).

        Args:
            x1: ``[*B, N, K]``.
            x2: ``[*B, N, K]``.
            xi: embedding ``[*B, N, K]``, already clamped to ``[0, 1]``.
            adjacency: ``[*B, N, N]`` bool, without or with self-loops.

        Returns:
            The new ``(x1, x2)``.
        """
        mask = self.neighbourhood(adjacency)
        so_xi = self.embedding_attention(xi, mask)
        c = self._coefficients()
        log_mask = None if self.mode == "no_clust" else additive_mask(mask, x2.dtype)
        so_x = so_xi if self.mode == "no_clust" else None  # both row-normalised S

        exchanges = self.exchanges
        if exchanges is None:

            def f(y1: torch.Tensor, y2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                return self.vector_field(y1, y2, xi, so_xi, mask, c, log_mask, so_x)

            return integrate_fixed_step(
                f,
                x1,
                x2,
                dt=self.dt,
                substeps=self.substeps,
                integrator=self.integrator,
                bound=c["bound"],
            )
        if self.substeps % exchanges:  # substeps changed after exchanges was set
            raise ValueError(
                f"exchanges={exchanges!r} must divide substeps={self.substeps} (each exchange "
                "starts an equal segment of substeps)"
            )
        for _ in range(exchanges):
            held = (x1, x2)  # one exchange: every agent hears its neighbours' current values

            def f_held(
                y1: torch.Tensor, y2: torch.Tensor, held: tuple = held
            ) -> tuple[torch.Tensor, torch.Tensor]:
                return self.vector_field(y1, y2, xi, so_xi, mask, c, log_mask, so_x, held=held)

            x1, x2 = integrate_fixed_step(
                f_held,
                x1,
                x2,
                dt=self.dt,
                substeps=self.substeps // exchanges,
                integrator=self.integrator,
                bound=c["bound"],
            )
        return x1, x2

    def concentration(self, logits: torch.Tensor) -> torch.Tensor:
        """``concentration_min + scale * softmax(logits / temperature)`` over the objectives."""
        probs = torch.softmax(logits / self.temperature, dim=-1)
        return self.concentration_min + self.concentration_scale * probs


def _held_laplacian(so: torch.Tensor, own: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
    """``own - (diag(so) own + offdiag(so) held)``: ``(I - So)`` with the neighbours' held rows.

    Written as ``(held - so @ held) + (1 - diag(so)) (own - held)``: bit for bit
    ``own - so @ own`` when ``own == held``, and exactly 0 on an agent without neighbours.
    """
    keep = 1 - so.diagonal(dim1=-2, dim2=-1).unsqueeze(-1)  # [*B, N, 1]
    return (held - so @ held) + keep * (own - held)
