"""Distributed weight prediction: the opinion-dynamics graph ODE (the CIMORL paper, Eq. (7)).

:class:`OpinionDynamicsWeights` integrates Eq. (7) for one env step and turns the weight state
``x2`` into the Dirichlet concentration ``p_w``. This file is its TensorDict face (keys, the
recurrent state, ``rekeyed``); its parts: ``weight_dynamics.py`` (the vector field, the
integration of one env step, the concentration head), ``attention.py`` (``So_Xi``, ``So_x``),
``ode_stability.py`` (solver, step-size check, :func:`max_stable_dt`), ``weight_parameters.py``
(bounded parameters), ``sampler.py`` (:func:`make_weight_sampler`, re-exported here). Equations,
departures from the paper and stability: ``docs/weights.md``.
"""

from __future__ import annotations

import numbers
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import TensorDictPrimer

from cimorl._utils import as_tuple, check_shape, group_key, require
from cimorl.modules.ode_stability import (
    INTEGRATORS,
    XI_MAX,
    Integrator,
    check_step_size,
    max_stable_dt,
)
from cimorl.modules.recurrent import state_primer
from cimorl.modules.sampler import make_weight_sampler
from cimorl.modules.weight_dynamics import OpinionDynamics
from cimorl.modules.weight_parameters import PARAMETER_ARGS

__all__ = ["OpinionDynamicsWeights", "make_weight_sampler", "max_stable_dt"]

Mode = Literal["full", "no_sync", "no_clust"]

_MODES = ("full", "no_sync", "no_clust")
# constructor arguments that name per-agent keys: ``rekeyed`` moves them to the new group
_KEY_ARGS = ("embedding_key", "adjacency_key", "x1_key", "x2_key", "concentration_key")


class OpinionDynamicsWeights(TensorDictModuleBase, OpinionDynamics):
    r"""Distributed weight predictor: the opinion-dynamics graph ODE of the paper's Eq. (7).

    Per env step, with the embedding :math:`\Xi \ge 0` and the adjacency :math:`S` (self-loops
    added here), the module integrates for ``substeps`` fixed steps of size ``dt``

    .. math::

        \sigma_\Xi &= \mathrm{sigmoid}(W_\Xi(\cos(\Xi_i, \Xi_j) - b_\Xi)), \quad
        So_\Xi = S \circ \mathrm{softmax}_j(W_\sigma \sigma_\Xi), \quad
        So_x = S \circ \mathrm{softmax}_j(W_x \cos(x_{2,i}, x_{2,j})) \\
        \dot x_1 &= -(I - So_\Xi)\, x_2 W_B \\
        \dot x_2 &= -(\tau + \Xi) \circ x_2 - (I - So_x)\, x_2 W_A + (I - So_\Xi)\, x_1 W_B
                    + \Xi \circ B

    and projects :math:`x_2` onto :math:`[-B, B]` after every substep (the paper's Lemma 3 by
    construction). The output is the Dirichlet concentration
    ``concentration_min + scale * softmax(x2 / temperature)``. ``W_A``, ``W_B`` are diagonal
    positive gains; ``tau``, ``B`` are ``[K]`` vectors shared by all agents, ``b_Xi`` and the
    three attention sharpnesses are scalars; all are learnable, within the bounds of
    :class:`~cimorl.modules.weight_parameters.BoundedDynamicsParameters`. Gradients flow through
    the integration of one env step (truncated BPTT: the incoming states are data).

    Each evaluation of the vector field reads only agent ``i``'s own data and that of its
    neighbours ``j`` with ``S[i, j]``: one communication round (``substeps`` rounds per env step
    with Euler, ``4 * substeps`` with RK4), so by default a teammate ``h`` hops away changes
    agent ``i``'s weights within one env step for every ``h`` up to that number of rounds.

    **Exchanges** (``exchanges=E``, for links that carry fewer messages per env step, e.g. one
    radio message per control step): the step's ``substeps`` are split into ``E`` equal segments.
    One exchange is one message per agent, its current ``(Xi_i, x1_i, x2_i)`` (the field reads
    the neighbours' ``x1`` through ``So_Xi [x1, x2]`` as well as their ``x2``), received by all its
    neighbours at the start of each segment. Within a segment agent ``i`` integrates with its
    *own* current (stage) values for its own row and the *held* (last received) values
    ``x^h_j`` of its neighbours ``j != i``: ``So_Xi [x1, x2]`` becomes
    ``diag(So_Xi) [x1, x2]_i + offdiag(So_Xi) [x1^h, x2^h]``, ``So_x`` is the attention of
    ``cos(x2_i, x2^h_j)`` (self-similarity from ``i``'s own current ``x2_i``) and ``So_x x2``
    likewise diagonal-current plus off-diagonal-held. ``Xi`` is constant over the step, so
    ``So_Xi`` is unchanged. Influence then travels at most ``E`` hops per env step. With Euler,
    ``exchanges=substeps`` reproduces ``exchanges=None`` exactly (every evaluation starts a
    segment); RK4's default (one round per stage) has no ``E`` equivalent.

    Recurrent state, the TorchRL way (like :class:`torchrl.modules.LSTMModule`): ``x1``/``x2`` are
    read from the input (zeros when absent), zeroed where ``is_init`` is set, and written under
    ``("next", ...)``; :meth:`make_tensordict_primer` registers them with an env (together with
    :class:`torchrl.envs.InitTracker`). Keys (``group`` defaults to ``"agents"``):

    * in: ``(group, "embedding")`` ``[*B, N, K]`` float, >= 0 (clamped to [0, 1]);
      ``(group, "adjacency")`` ``[*B, N, N]`` bool, row ``i`` = who agent ``i`` hears (not read in
      ``"no_sync"`` mode); ``(group, "x1")``, ``(group, "x2")`` ``[*B, N, K]`` (optional);
      ``"is_init"`` ``[*B, 1]`` or ``[*B, N, 1]`` bool (optional);
    * out: ``(group, "concentration")`` ``[*B, N, K]`` > 0; ``("next", group, "x1")``,
      ``("next", group, "x2")`` ``[*B, N, K]``.

    Args:
        num_objectives: ``K``, the size of every per-objective parameter.
        mode: ``"full"`` (the dynamics above), ``"no_sync"`` (``Xi`` mapped straight to the
            concentration through ``B (2 Xi - 1)``, the box of ``x2``, so that both modes reach
            the same weights; no dynamics, the states pass through) or ``"no_clust"``
            (``So_Xi = So_x =`` row-normalised ``S``: one consensus per connected component).
        dt: substep size of the fixed-step integrator (ODE time units), checked against
            :func:`max_stable_dt`.
        substeps: integrator substeps per env step (one env step = ``dt * substeps`` ODE time).
        integrator: ``"rk4"`` (classic Runge–Kutta) or ``"euler"`` (explicit Euler).
        exchanges: ``None`` (default): neighbours' current values at every vector-field
            evaluation, as above; an int ``E >= 1`` dividing ``substeps``: ``E`` exchanges per
            env step, neighbours' values held in between (see "Exchanges" above). Settable after
            construction (``module.exchanges = 2``); it is no parameter and no buffer, so the
            ``state_dict`` does not change. Ignored in ``"no_sync"`` mode (no dynamics).
        gain_max: upper bound of the diagonal gains ``W_A``, ``W_B``.
        gain_a: initial ``W_A`` (x2 attention coupling), in ``(0, gain_max)``.
        gain_b: initial ``W_B`` (x1 integrator coupling), in ``(0, gain_max)``.
        tau: initial damping bias, in ``(tau_min, tau_max)``.
        tau_min, tau_max: lower and upper bound of ``tau``.
        input_gain, input_gain_min: initial ``B`` (input gain and half-width of the box of
            ``x2``) and its lower bound.
        sharpness_xi: initial ``W_Xi`` (slope of the similarity sigmoid).
        sharpness_sigma: initial ``W_sigma`` (contrast of the ``Xi`` attention).
        sharpness_x: initial ``W_x`` (contrast of the ``x2`` attention).
        sharpness_max: upper bound of the three sharpnesses.
        bias_xi: initial ``b_Xi``, the similarity threshold (unconstrained).
        concentration_min: floor added to the concentration (keeps it > 0 and the log-prob finite).
        concentration_scale: initial scale of ``softmax(x2)``; default ``K`` (a flat Dirichlet
            when ``x2`` is uniform).
        learn_concentration_scale: make the scale a parameter (else a buffer).
        temperature: softmax temperature of the concentration head (fixed).
        eps: smoothing of the norms in the cosine similarities.
        center_state: compare ``x2 - mean_k(x2)`` in ``So_x`` (the part of ``x2`` that the
            shift-invariant softmax turns into weights); ``False`` is the paper's literal
            ``x2 x2^T / ||x2||^2`` (docs/weights.md, D3).
        n_agents: ``N``, only needed by :meth:`make_tensordict_primer` (it can be passed there).
        group: key prefix of every per-agent entry (a string or a tuple of strings).
        embedding_key, adjacency_key, x1_key, x2_key, concentration_key: override the default
            ``(group, name)`` keys.
        is_init_key: the episode-start flag written by :class:`torchrl.envs.InitTracker`.

    Raises:
        ValueError: on an unknown mode/integrator, a parameter outside its bounds, a ``dt`` too
            large for the gain bounds (the message gives the largest accepted ``dt``), or
            ``exchanges`` not ``None`` nor an int ``>= 1`` dividing ``substeps``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from cimorl.modules import OpinionDynamicsWeights
        >>> module = OpinionDynamicsWeights(num_objectives=3)
        >>> adjacency = ~torch.eye(4, dtype=torch.bool).expand(2, 4, 4)
        >>> td = TensorDict(
        ...     {"agents": TensorDict({"embedding": torch.rand(2, 4, 3), "adjacency": adjacency}, [2, 4])},
        ...     batch_size=[2],
        ... )
        >>> td = module(td)
        >>> td["agents", "concentration"].shape, td["next", "agents", "x2"].shape
        (torch.Size([2, 4, 3]), torch.Size([2, 4, 3]))
        >>> bool((td["agents", "concentration"] > 0).all())
        True
    """

    def __init__(
        self,
        num_objectives: int,
        *,
        mode: Mode = "full",
        dt: float = 0.25,
        substeps: int = 4,
        integrator: Integrator = "rk4",
        exchanges: int | None = None,
        gain_max: float = 4.0,
        gain_a: float = 2.0,
        gain_b: float = 2.0,
        tau: float = 0.2,
        tau_min: float = 0.05,
        tau_max: float = 1.0,
        input_gain: float = 1.0,
        input_gain_min: float = 1e-3,
        sharpness_xi: float = 10.0,
        sharpness_sigma: float = 20.0,
        sharpness_x: float = 20.0,
        sharpness_max: float = 50.0,
        bias_xi: float = 0.5,
        concentration_min: float = 1e-2,
        concentration_scale: float | None = None,
        learn_concentration_scale: bool = True,
        temperature: float = 1.0,
        eps: float = 1e-4,
        center_state: bool = True,
        n_agents: int | None = None,
        group: NestedKey = "agents",
        embedding_key: NestedKey | None = None,
        adjacency_key: NestedKey | None = None,
        x1_key: NestedKey | None = None,
        x2_key: NestedKey | None = None,
        concentration_key: NestedKey | None = None,
        is_init_key: NestedKey = "is_init",
    ) -> None:
        init_kwargs = dict(locals())  # the constructor's arguments, for ``rekeyed``
        super().__init__()
        if num_objectives < 1:
            raise ValueError(f"num_objectives must be >= 1, got {num_objectives}")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if not 0 < tau_min < tau_max:
            raise ValueError(
                f"need 0 < tau_min < tau_max, got tau_min={tau_min}, tau_max={tau_max}"
            )
        if gain_max <= 0 or sharpness_max <= 0:
            raise ValueError(
                f"gain_max and sharpness_max must be > 0, got {gain_max} and {sharpness_max}"
            )
        if concentration_min <= 0:
            raise ValueError(f"concentration_min must be > 0, got {concentration_min}")
        if temperature <= 0 or eps <= 0 or input_gain_min <= 0:
            raise ValueError(
                "temperature, eps and input_gain_min must be > 0, got "
                f"{temperature}, {eps} and {input_gain_min}"
            )
        if n_agents is not None and n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}")
        if mode != "no_sync":
            check_step_size(dt, integrator, gain_max=gain_max, tau_min=tau_min, tau_max=tau_max)

        k = num_objectives
        self.num_objectives = k
        self.mode = mode
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.integrator = integrator
        self.temperature = float(temperature)
        self.eps = float(eps)
        self.center_state = bool(center_state)
        self.n_agents = n_agents

        self._init_parameters(k, **{name: init_kwargs[name] for name in PARAMETER_ARGS})
        self._init_kwargs: dict[str, Any] = {
            name: value for name, value in init_kwargs.items() if name not in ("self", "__class__")
        }
        self.exchanges = exchanges  # validated (and kept in _init_kwargs) by the setter

        self.embedding_key = embedding_key or group_key(group, "embedding")
        self.adjacency_key = adjacency_key or group_key(group, "adjacency")
        self.x1_key = x1_key or group_key(group, "x1")
        self.x2_key = x2_key or group_key(group, "x2")
        self.concentration_key = concentration_key or group_key(group, "concentration")
        self.is_init_key = is_init_key
        self.next_x1_key = ("next", *as_tuple(self.x1_key))
        self.next_x2_key = ("next", *as_tuple(self.x2_key))
        in_keys: list[NestedKey] = [self.embedding_key]
        if mode != "no_sync":
            in_keys.append(self.adjacency_key)
        in_keys += [self.x1_key, self.x2_key, self.is_init_key]
        self.in_keys = in_keys
        self.out_keys = [self.concentration_key, self.next_x1_key, self.next_x2_key]

    @property
    def exchanges(self) -> int | None:
        """Exchanges of ``(Xi, x1, x2)`` with the neighbours per env step (``None``: every evaluation)."""
        return self._exchanges

    @exchanges.setter
    def exchanges(self, value: int | None) -> None:
        if value is not None:
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"exchanges must be None or an int >= 1, got {value!r}")
            value = int(value)
            if self.substeps % value:
                raise ValueError(
                    f"exchanges={value!r} must divide substeps={self.substeps} (each exchange "
                    "starts an equal segment of substeps)"
                )
        self._exchanges = value
        self._init_kwargs["exchanges"] = value  # rekeyed twins keep it

    # ------------------------------------------------------------------ TensorDict face
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Integrate one env step and write the concentration and the next states.

        Args:
            tensordict: holds the in_keys (states and ``is_init`` optional).

        Returns:
            The same tensordict with the out_keys set.
        """
        xi = require(tensordict, self.embedding_key, type(self).__name__)
        k = self.num_objectives
        if xi.ndim < 2 or xi.shape[-1] != k:
            raise ValueError(
                f"{type(self).__name__}: {self.embedding_key!r} must have shape [*B, N, {k}], "
                f"got {list(xi.shape)}"
            )
        if not xi.is_floating_point():
            raise ValueError(
                f"{type(self).__name__}: {self.embedding_key!r} must be floating point, got {xi.dtype}"
            )
        shape = xi.shape  # [*B, N, K]
        n = shape[-2]
        x1 = tensordict.get(self.x1_key, None)
        x2 = tensordict.get(self.x2_key, None)
        x1 = torch.zeros_like(xi) if x1 is None else x1
        x2 = torch.zeros_like(xi) if x2 is None else x2
        check_shape(type(self).__name__, self.x1_key, x1, shape)
        check_shape(type(self).__name__, self.x2_key, x2, shape)
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is not None:
            if is_init.dtype != torch.bool:
                raise ValueError(
                    f"{type(self).__name__}: {self.is_init_key!r} must be bool, got {is_init.dtype}"
                )
            if tuple(is_init.shape) == (*shape[:-2], 1):  # [*B, 1]
                reset = is_init.unsqueeze(-1)  # [*B, 1, 1]
            elif tuple(is_init.shape) == (*shape[:-1], 1):  # [*B, N, 1]
                reset = is_init
            else:
                raise ValueError(
                    f"{type(self).__name__}: {self.is_init_key!r} must have shape "
                    f"{[*shape[:-2], 1]} or {[*shape[:-1], 1]}, got {list(is_init.shape)}"
                )
            x1 = torch.where(reset, torch.zeros_like(x1), x1)
            x2 = torch.where(reset, torch.zeros_like(x2), x2)

        xi = xi.clamp(0.0, XI_MAX)
        if self.mode == "no_sync":
            # Ξ in [0, 1] mapped onto x2's box [-B, B]: the same expressive range as the full
            # model, whose x2 the concentration reads (a bare softmax(Ξ) caps w at e/(e+K-1))
            concentration = self.concentration(self.input_gain * (2.0 * xi - 1.0))
        else:
            adjacency = require(tensordict, self.adjacency_key, type(self).__name__)
            check_shape(type(self).__name__, self.adjacency_key, adjacency, (*shape[:-1], n))
            if adjacency.dtype != torch.bool:
                raise ValueError(
                    f"{type(self).__name__}: {self.adjacency_key!r} must be bool, got {adjacency.dtype}"
                )
            x1, x2 = self.integrate(x1, x2, xi, adjacency)
            concentration = self.concentration(x2)
        tensordict.set(self.concentration_key, concentration)
        tensordict.set(self.next_x1_key, x1)
        tensordict.set(self.next_x2_key, x2)
        return tensordict

    def make_tensordict_primer(self, n_agents: int | None = None) -> TensorDictPrimer:
        """The :class:`~torchrl.envs.TensorDictPrimer` that registers ``x1``/``x2`` with an env.

        The states are primed with zeros at reset; the module also zeroes them where ``is_init``
        is set, so pair the primer with :class:`~torchrl.envs.InitTracker`.

        Args:
            n_agents: number of agents ``N`` of the group (defaults to the constructor's).

        Returns:
            A ``TensorDictPrimer`` whose specs are ``[N, K]`` per env (expanded to the env batch).

        Examples:
            >>> from torchrl.envs import Compose, InitTracker, TransformedEnv
            >>> from cimorl.envs import ResourceAssignmentEnv
            >>> from cimorl.modules import OpinionDynamicsWeights
            >>> module = OpinionDynamicsWeights(num_objectives=6)
            >>> env = ResourceAssignmentEnv(num_envs=4, seed=0)
            >>> env = TransformedEnv(env, Compose(InitTracker(), module.make_tensordict_primer(5)))
            >>> env.reset()["agents", "x2"].shape
            torch.Size([4, 5, 6])
        """
        n = self.n_agents if n_agents is None else n_agents
        if n is None or n < 1:
            raise ValueError(
                "make_tensordict_primer needs the number of agents: pass n_agents here or to the "
                f"constructor (got {n})"
            )
        return state_primer([self.x1_key, self.x2_key], n, self.num_objectives)

    def rekeyed(self, group: NestedKey, **overrides: Any) -> OpinionDynamicsWeights:
        """This module under ``group``'s keys, sharing its parameters (parameter sharing across teams).

        The new module is built from this module's constructor arguments with its keys moved
        under ``group`` (keys under this module's group move, others such as ``is_init_key``
        stay), then given the very same ``Parameter`` and buffer objects: it computes the same
        function, and an optimiser step through either module changes both.

        Args:
            group: key prefix of the new module.
            **overrides: keys (``embedding_key=...``, ``is_init_key=...``; ``None`` restores the
                ``(group, name)`` default) or ``n_agents`` to set explicitly.

        Examples:
            >>> module = OpinionDynamicsWeights(num_objectives=3)
            >>> red = module.rekeyed("team_1")
            >>> red.in_keys[:2]
            [('team_1', 'embedding'), ('team_1', 'adjacency')]
            >>> all(p is q for p, q in zip(red.parameters(), module.parameters(), strict=True))
            True
        """
        allowed = (*_KEY_ARGS, "is_init_key", "n_agents")
        unknown = sorted(set(overrides) - set(allowed))
        if unknown:
            raise ValueError(f"rekeyed can only change {', '.join(allowed)}; got {unknown}")
        old, new_prefix = as_tuple(self._init_kwargs["group"]), as_tuple(group)

        def move(key: NestedKey) -> NestedKey:
            path = as_tuple(key)
            return (*new_prefix, *path[len(old) :]) if path[: len(old)] == old else key

        keys = {name: move(getattr(self, name)) for name in _KEY_ARGS}
        twin = type(self)(**{**self._init_kwargs, **keys, "group": group, **overrides})
        for name, param in self.named_parameters(recurse=False):
            setattr(twin, name, param)
        for name, buffer in self.named_buffers(recurse=False):
            setattr(twin, name, buffer)
        return twin
