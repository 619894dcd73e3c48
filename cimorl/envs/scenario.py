"""The public base of a scenario: :class:`Scenario`, its leaf specs and the input checks it runs.

Subclass :class:`Scenario` to add a scenario (``docs/architecture.md``, "How to add a scenario"):
pure batched tensor functions over a state TensorDict, which the TorchRL, PettingZoo and MAVLink
faces and the planners all call.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["LEAF_MOTIONS", "LeafSpec", "Scenario", "check_action", "check_single", "check_state"]


#: how an observation leaf moves with the agents' positions and velocities (``LeafSpec.motion``)
LEAF_MOTIONS = ("own", "fixed", "agents", "none")


@dataclass(frozen=True)
class LeafSpec:
    """Shape (after the batch and agent dims), dtype and bounds of one observation or state leaf.

    Attributes:
        shape: the leaf's shape after the batch (and, for observations, the agent) dims.
        dtype: its dtype.
        low, high: bounds of its values (``None``: unbounded on that side).
        motion: for an observation leaf, how it moves with the agents' states, which the
            stability certificate's observation bound needs (``docs/stability.md``): ``"own"``
            (the agent's own position or velocity), ``"fixed"`` (positions relative to fixed
            points, ``[..., points, dim]``), ``"agents"`` (positions relative to other agents),
            ``"none"`` (does not move with the motion: masks, quantities that change at events).
            ``None``: inferred from the name (``velocity`` / ``position``: own, ``.../mask``:
            none, ``teammates/rel_pos`` / ``opponents/rel_pos``: agents, other
            ``.../rel_pos``: fixed).
    """

    shape: tuple[int, ...]
    dtype: torch.dtype = torch.float32
    low: float | None = None
    high: float | None = None
    motion: str | None = None

    def __post_init__(self) -> None:
        if self.motion is not None and self.motion not in LEAF_MOTIONS:
            raise ValueError(
                f"LeafSpec.motion must be one of {LEAF_MOTIONS} or None, got {self.motion!r}"
            )


def check_action(
    name: str, action: torch.Tensor, expected: torch.Size, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Raise a ``ValueError`` naming group ``name`` on a wrong type, shape or dtype, or on NaN.

    The dtype must be the action spec's (``float32``): a ``float64`` action would silently turn the
    state, observations and rewards into ``float64``, an integer one is a bug; neither is cast.
    Returns the action clipped to [-1, 1] (the documented behaviour for out-of-range references).
    """
    key = (name, "action")
    if not isinstance(action, torch.Tensor):
        raise ValueError(f"action {key!r} must be a torch.Tensor, got {type(action).__name__}")
    if action.shape != expected:
        raise ValueError(
            f"action {key!r} has shape {tuple(action.shape)}, expected {tuple(expected)} "
            "(batch..., agents, dim)"
        )
    if action.dtype != dtype:
        raise ValueError(
            f"action {key!r} has dtype {action.dtype}, expected {dtype} (the action spec's "
            f"dtype; actions are not cast): convert it with .to({dtype})"
        )
    if torch.isnan(action).any():
        raise ValueError(f"action {key!r} contains NaN")
    return action.clamp(-1.0, 1.0)


def check_state(state: TensorDictBase, required: Mapping[str, LeafSpec], where: str) -> None:
    """Raise a ``ValueError`` naming the leaf and the rule when a given ``state`` is not valid.

    Rules, from each leaf's :class:`LeafSpec`: the key is present, the shape is ``batch + shape``,
    the dtype is the spec's, floats are finite, and values lie in ``[low, high]`` where the spec
    has bounds. The value rules cost one host sync for all leaves together.
    """
    if not isinstance(state, TensorDictBase):
        raise ValueError(f"{where}: 'state' must be a TensorDict, got {type(state).__name__}")
    missing = [k for k in required if k not in state.keys()]
    if missing:
        raise ValueError(
            f"{where}: state is missing key(s) {missing}; a state needs {sorted(required)}"
        )
    batch = state.batch_size
    rules: list[tuple[str, str, torch.Tensor]] = []
    for key, leaf in required.items():
        value = state.get(key)
        if not isinstance(value, torch.Tensor):
            raise ValueError(
                f"{where}: state[{key!r}] must be a tensor, got {type(value).__name__}"
            )
        shape = tuple(value.shape)
        want = (*batch, *leaf.shape)
        if shape != want:
            raise ValueError(
                f"{where}: state[{key!r}] has shape {shape}, expected {want} "
                f"(batch {tuple(batch)} + {leaf.shape})"
            )
        if value.dtype != leaf.dtype:
            raise ValueError(
                f"{where}: state[{key!r}] must have dtype {leaf.dtype}, got {value.dtype}"
            )
        if value.is_floating_point():
            rules.append((key, "must be finite (no NaN / inf)", ~torch.isfinite(value)))
        if leaf.low is not None:
            rules.append((key, f"must be >= {leaf.low}", value < leaf.low))
        if leaf.high is not None:
            rules.append((key, f"must be <= {leaf.high}", value > leaf.high))
    if not rules:
        return
    device = rules[0][2].device
    flags = torch.stack([bad.any().to(device) for *_, bad in rules]).tolist()
    for (key, rule, bad), flag in zip(rules, flags, strict=True):
        if flag:
            first = state.get(key)[bad].flatten()[0].item()
            raise ValueError(
                f"{where}: state[{key!r}] {rule}, got {first} ({int(bad.sum())} bad entries)"
            )


def check_single(state: TensorDictBase, where: str) -> None:
    """Raise a ``ValueError`` unless ``state`` is one state (batch shape ``[]``)."""
    if tuple(state.batch_size) != ():
        raise ValueError(
            f"{where}: needs ONE state (batch shape []), got batch shape "
            f"{tuple(state.batch_size)}; index a single env first (state[0])"
        )


class Scenario(abc.ABC):
    """A scenario written once as pure batched tensor functions over a state TensorDict.

    Every method takes and returns tensors of any leading batch shape ``*B`` and holds no mutable
    state, so the TorchRL face, the PettingZoo face and the planners (which branch a batch of
    ``num_envs x samples`` states) all run the same arithmetic. Groups are TorchRL groups: one per
    team, each of ``group_size`` agents.

    A step is split in two seams: :meth:`dynamics` (the motion: PD double integrator, step count)
    and :meth:`events` (what the task makes of the motion: deliveries, destructions), with
    ``step(state, actions) == events(state, dynamics(state, actions))``. A face that measures real
    positions (a MAVLink swarm) calls :meth:`events` alone, which never needs the actions.
    """

    #: names of the TorchRL groups, in order
    group_names: tuple[str, ...]
    #: number of agents in each group
    group_size: int
    #: number of objectives (size of the reward vector)
    num_objectives: int
    #: spatial dimension (2 or 3)
    dim: int
    #: episode length (truncation)
    max_steps: int
    #: import path of the modules-layer encoder a trained policy should use (a string: the envs
    #: layer never imports cimorl.modules); ``None``: a flat encoder over all observation leaves
    encoder: ClassVar[str | None] = None

    @property
    def objective_names(self) -> tuple[str, ...]:
        """One display name per objective, in reward order (generic ``"objective k"`` here)."""
        return tuple(f"objective {k + 1}" for k in range(self.num_objectives))

    def regions(self, state: TensorDictBase) -> list[dict[str, Any]]:
        """What a trajectory plot draws under the paths for ONE state (batch shape ``[]``).

        Each region is a dict with ``center`` (a ``[dim]`` tensor), ``radius`` (float),
        ``label`` (str) and ``kind`` (str). None by default.
        """
        check_single(state, f"{type(self).__name__}.regions")
        return []

    @property
    @abc.abstractmethod
    def state_leaves(self) -> dict[str, LeafSpec]:
        """Leaves of the privileged state (shapes after the batch dims)."""

    @property
    @abc.abstractmethod
    def observation_leaves(self) -> dict[str, LeafSpec]:
        """Leaves of one agent's observation (nested keys joined by '/'; shapes after ``[*B, n]``)."""

    @abc.abstractmethod
    def reset(
        self,
        batch_shape: torch.Size | tuple[int, ...],
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ) -> TensorDict:
        """A batch of initial states."""

    @abc.abstractmethod
    def dynamics(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]) -> TensorDict:
        """The motion of one step: ``{"pos", "vel", "step_count"}`` after following the references.

        ``actions`` holds each group's position references ``[*B, n, dim]`` (clipped to [-1, 1]).
        """

    def guard(
        self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]
    ) -> Mapping[str, torch.Tensor]:
        """The references each vehicle's own controller flies to: ``actions`` here.

        A scenario with a safety layer in the vehicles (the resource scenario's ``keep_range``)
        returns them corrected from each vehicle's own sensing; :meth:`dynamics` and the MAVLink
        face both fly the guarded references.
        """
        return actions

    @property
    def guarded(self) -> bool:
        """Whether :meth:`guard` can change an action (``False``: the identity, skipped)."""
        return False

    @abc.abstractmethod
    def events(self, state: TensorDictBase, moved: TensorDictBase) -> TensorDict:
        """The next full state, from ``state`` and its motion ``moved`` (``pos``, ``vel``,
        ``step_count``, as :meth:`dynamics` returns or a vehicle measures); no actions needed."""

    def step(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]) -> TensorDict:
        """The next state: ``events(state, dynamics(state, actions))``."""
        return self.events(state, self.dynamics(state, actions))

    @abc.abstractmethod
    def observe(self, state: TensorDictBase) -> dict[str, TensorDict]:
        """Each group's local observations, a TensorDict of batch ``[*B, n]``."""

    @abc.abstractmethod
    def adjacency(self, state: TensorDictBase) -> dict[str, torch.Tensor]:
        """Each group's communication graph ``[*B, n, n]`` bool, no self-loops (row i: who i hears)."""

    @abc.abstractmethod
    def reward(self, prev: TensorDictBase, state: TensorDictBase) -> dict[str, torch.Tensor]:
        """Each group's vector reward ``[*B, n, K]`` for the transition ``prev -> state``."""

    @abc.abstractmethod
    def terminated(self, state: TensorDictBase) -> torch.Tensor:
        """``[*B]`` bool: the episode ended by the task's own rule."""

    def outputs(
        self, prev: TensorDictBase, state: TensorDictBase
    ) -> tuple[dict[str, TensorDict], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """``observe(state)``, ``adjacency(state)``, ``reward(prev, state)`` (scenarios share work)."""
        return self.observe(state), self.adjacency(state), self.reward(prev, state)

    def transition(
        self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]
    ) -> tuple[TensorDict, dict[str, TensorDict], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """``step`` then ``outputs``: the next state with its observations, adjacency and rewards."""
        new = self.step(state, actions)
        return (new, *self.outputs(state, new))

    def observation_from_state(
        self,
        state: TensorDictBase,
        *,
        computed: tuple[Mapping[str, TensorDict], Mapping[str, torch.Tensor]] | None = None,
    ) -> TensorDict:
        """Everything a face writes for ``state`` except rewards, batch ``state.batch_size``.

        Layout: ``{g: {"observation": ..., "adjacency": [*B, n, n], "mask": [*B, n] (scenarios
        with an agent mask only)}}`` for each group ``g``, ``"state"`` (``state`` itself) and
        ``"terminated"``, ``"truncated"``, ``"done"`` ``[*B, 1]``. The TorchRL face builds its
        reset and step outputs with it, the PettingZoo face its observations, planners call it on
        imagined states.

        Args:
            state: a state of any batch shape.
            computed: ``(observe(state), adjacency(state))`` when the caller already has them
                (the fused :meth:`transition`), so that nothing is computed twice.
        """
        obs, adj = computed if computed is not None else self.outputs(state, state)[:2]
        mask = self.agent_mask(state)
        batch = state.batch_size
        out: dict[str, Any] = {}
        for g in self.group_names:
            group = {"observation": obs[g], "adjacency": adj[g]}
            if mask is not None:
                group["mask"] = mask[g]
            out[g] = TensorDict(group, batch_size=(*batch, self.group_size))
        terminated = self.terminated(state).unsqueeze(-1)
        truncated = self.truncated(state).unsqueeze(-1)
        out["state"] = state
        out["terminated"] = terminated
        out["truncated"] = truncated
        out["done"] = terminated | truncated
        return TensorDict(out, batch_size=batch, device=state.device)

    @property
    def local_state_leaves(self) -> dict[str, LeafSpec]:
        """Leaves of one agent's ``(group, "local_state")`` (shapes after ``[*B, n]``); ``{}``: none.

        What a vehicle knows of the world besides its observation features (its own state, what
        it senses, with masks), from which :meth:`state_from_observation` builds the partial
        world it plans in. Never an input of a policy or critic.
        """
        return {}

    def local_state(
        self, state: TensorDictBase, observation: Mapping[str, TensorDictBase] | None = None
    ) -> dict[str, TensorDict] | None:
        """Each group's local states, a TensorDict ``[*B, n]`` of :attr:`local_state_leaves`.

        ``observation`` is :meth:`observe` of ``state`` when the caller has it (its sensing masks
        are reused). ``None`` (the default): the scenario has no local state.
        """
        return None

    def state_from_observation(self, local_state: Mapping[str, TensorDictBase]) -> TensorDict:
        """For every agent, the partial state it plans in, batch ``[*B, G n]`` (world ``g n + i``:
        agent i of group g), from each group's ``local_state`` ``[*B, n]``.

        Unsensed agents are absent (a scenario-specific presence rule that the reward, adjacency
        and termination code honours); the worlds are accepted by :meth:`transition`,
        :meth:`step` and :meth:`observe` unchanged.
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no local state: a decentralised planner needs a scenario "
            "with local_state_leaves and state_from_observation"
        )

    def check_local_state(
        self, local_state: Mapping[str, TensorDictBase], where: str
    ) -> torch.Size:
        """Raise a ``ValueError`` naming the group, leaf and shape unless every group's local state
        is a TensorDict ``[*B, n]`` of :attr:`local_state_leaves` (one ``*B`` for all); returns ``*B``."""
        if not self.local_state_leaves:
            raise ValueError(f"{where}: {type(self).__name__} has no local state")
        n, batch = self.group_size, None
        for g in self.group_names:
            td = local_state.get(g, None) if g in local_state.keys() else None
            if td is None:
                raise ValueError(
                    f"{where}: missing ({g!r}, 'local_state'); groups: {list(self.group_names)}"
                )
            if not isinstance(td, TensorDictBase):
                raise ValueError(
                    f"{where}: ({g!r}, 'local_state') must be a TensorDict, got {type(td).__name__}"
                )
            shape = tuple(td.batch_size)
            if not shape or shape[-1] != n:
                raise ValueError(
                    f"{where}: ({g!r}, 'local_state') has batch shape {shape}, expected "
                    f"(*B, {n}) (batch..., agents)"
                )
            if batch is None:
                batch = shape[:-1]
            elif shape[:-1] != batch:
                raise ValueError(
                    f"{where}: ({g!r}, 'local_state') has batch shape {shape}, the other groups "
                    f"{(*batch, n)}"
                )
            flat = td.flatten_keys("/")  # leaf names are '/'-joined
            check_state(flat, self.local_state_leaves, f"{where}: ({g!r}, 'local_state')")
        return torch.Size(batch)

    def truncated(self, state: TensorDictBase) -> torch.Tensor:
        """``[*B]`` bool: the episode reached ``max_steps``."""
        return state.get("step_count") >= self.max_steps

    def agent_mask(self, state: TensorDictBase) -> dict[str, torch.Tensor] | None:
        """Each group's ``[*B, n]`` bool mask of agents still in play, or ``None`` if all always are."""
        return None

    def reward_bounds(self) -> tuple[list[float], list[float]]:
        """Per-objective (low, high) bounds of one step's reward, for ``reward_space``."""
        inf = float("inf")
        return [-inf] * self.num_objectives, [inf] * self.num_objectives

    def scripted_policy(self) -> TensorDictModuleBase | None:
        """The scenario's scripted reference controller (``None``: it has none).

        A decentralised module that writes every group's ``(group, "action")`` from the agents'
        own observations: the second reference, above the random policy, that every run and
        evaluation is measured against (``bounds.json``'s ``scripted``).
        """
        return None

    def return_upper_bound(self, state: TensorDictBase, max_steps: int) -> torch.Tensor | None:
        """An analytic upper bound ``[*B, K]`` of the team-mean episode return from ``state``.

        The best an episode of ``max_steps`` steps starting at ``state`` can pay each objective
        (each objective on its own: the bound of one need not be reachable together with the
        others'). Metrics normalise returns between a reference policy and this bound. ``None``
        (the default): no analytic bound; the per-step reward bound times ``max_steps`` is used
        where finite.
        """
        return None

    def validate_state(self, state: TensorDictBase, where: str = "state") -> None:
        """Raise a ``ValueError`` naming the leaf and the rule if ``state`` is not a valid state.

        The faces call it on every given ``"state"``. The base rules come from
        :attr:`state_leaves` (:func:`check_state`); a scenario adds its own by overriding.
        """
        check_state(state, self.state_leaves, where)

    def validate_actions(
        self, actions: Mapping[str, torch.Tensor], batch_shape: torch.Size
    ) -> dict[str, torch.Tensor]:
        """Check every group's action (type, shape, ``float32`` dtype, NaN); clip it to [-1, 1]."""
        expected = torch.Size((*batch_shape, self.group_size, self.dim))
        out = {}
        for name in self.group_names:
            if name not in actions:
                raise ValueError(f"missing action for group {name!r}; groups: {self.group_names}")
            out[name] = check_action(name, actions[name], expected)
        return out
