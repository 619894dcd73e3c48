"""TorchRL face of a :class:`~cimorl.envs.scenario.Scenario`: a batched, device-aware ``EnvBase``."""

from __future__ import annotations

import operator
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cimorl.envs.scenario import LeafSpec, Scenario

__all__ = ["ScenarioEnv", "check_env_count", "check_env_seed", "check_state_keys", "scenario_specs"]

#: the seeds ``torch.Generator.manual_seed`` takes
_MAX_SEED = 2**64 - 1


def _integer(value: Any) -> int | None:
    """``value`` as an ``int`` if it is an integer (numpy's included, ``bool`` not), else ``None``."""
    if isinstance(value, bool):
        return None
    try:
        return operator.index(value)
    except TypeError:
        return None


def check_env_count(num_envs: Any, owner: str) -> int:
    """``num_envs`` as an ``int`` >= 1, or a ``ValueError`` naming it and the value received."""
    n = _integer(num_envs)
    if n is None or n < 1:
        raise ValueError(
            f"{owner}: num_envs must be an integer >= 1 (the batch size), got {num_envs!r}"
        )
    return n


def check_env_seed(seed: Any, owner: str) -> int | None:
    """``seed`` as an ``int`` in ``[0, 2**64 - 1]`` (or ``None``), else a ``ValueError``."""
    if seed is None:
        return None
    n = _integer(seed)
    if n is None or not 0 <= n <= _MAX_SEED:
        raise ValueError(
            f"{owner}: seed must be None or an integer in [0, 2**64 - 1] (a torch generator "
            f"seed), got {seed!r}"
        )
    return n


def check_state_keys(state: Any, scenario: Scenario, where: str) -> None:
    """Raise a ``ValueError`` naming the keys of a given ``state`` that the scenario has no use for.

    A state is exactly :attr:`~cimorl.envs.scenario.Scenario.state_leaves`; an extra key (a typo of
    a leaf, a state of another scenario) would otherwise be carried along and silently ignored.
    """
    if not isinstance(state, TensorDictBase):
        return  # validate_state says what a state must be
    known = {name.split("/")[0] for name in scenario.state_leaves}
    unknown = sorted(set(state.keys()) - known)
    if unknown:
        raise ValueError(
            f"{where}: state has unknown key(s) {unknown}; a {type(scenario).__name__} state "
            f"holds exactly {sorted(known)}"
        )


def _leaf_spec(leaf: LeafSpec, shape: tuple[int, ...], device) -> Bounded | Unbounded | Binary:
    """The TorchRL spec of one leaf with the given full shape."""
    if leaf.dtype == torch.bool:
        return Binary(n=shape[-1] if shape else 1, shape=shape, dtype=torch.bool, device=device)
    if leaf.low is not None and leaf.high is not None:
        return Bounded(leaf.low, leaf.high, shape=shape, dtype=leaf.dtype, device=device)
    return Unbounded(shape=shape, dtype=leaf.dtype, device=device)


def _nested_spec(leaves: dict[str, LeafSpec], prefix: tuple[int, ...], device) -> Composite:
    """A ``Composite`` for '/'-joined leaf names, each of shape ``prefix + leaf.shape``."""
    spec = Composite(shape=prefix, device=device)
    for name, leaf in leaves.items():
        key = tuple(name.split("/"))
        for depth in range(1, len(key)):
            if key[:depth] not in spec.keys(include_nested=True):
                spec[key[:depth]] = Composite(shape=prefix, device=device)
        spec[key] = _leaf_spec(leaf, (*prefix, *leaf.shape), device)
    return spec


def scenario_specs(
    scenario: Scenario, batch: tuple[int, ...], device, local_state: bool = False
) -> tuple[Composite, Composite, Composite, Composite]:
    """The observation, action, reward and done specs of ``scenario``'s faces with batch ``batch``.

    Shared by every TorchRL face of a scenario (batched simulation ``[num_envs]``, a MAVLink swarm
    ``[]``), so that a policy trained on one runs on the other. With ``local_state`` (and a
    scenario that has one) each group's observation spec holds ``(g, "local_state", ...)``.
    """
    sc, b, dev = scenario, tuple(batch), device
    n, k, d = sc.group_size, sc.num_objectives, sc.dim
    obs, act, rew = (
        Composite(shape=b, device=dev),
        Composite(shape=b, device=dev),
        Composite(shape=b, device=dev),
    )
    # a throwaway generator: building an env must not draw from torch's global RNG
    probe = sc.reset((1,), torch.Generator(device=dev).manual_seed(0), device=dev)
    has_mask = sc.agent_mask(probe) is not None
    for g in sc.group_names:
        group_obs = Composite(
            observation=_nested_spec(sc.observation_leaves, (*b, n), dev),
            adjacency=Binary(n=n, shape=(*b, n, n), dtype=torch.bool, device=dev),
            shape=(*b, n),
            device=dev,
        )
        if has_mask:
            group_obs["mask"] = Binary(n=n, shape=(*b, n), dtype=torch.bool, device=dev)
        if local_state and sc.local_state_leaves:
            group_obs["local_state"] = _nested_spec(sc.local_state_leaves, (*b, n), dev)
        obs[g] = group_obs
        act[g] = Composite(
            action=Bounded(-1.0, 1.0, shape=(*b, n, d), dtype=torch.float32, device=dev),
            shape=(*b, n),
            device=dev,
        )
        rew[g] = Composite(
            reward=Unbounded(shape=(*b, n, k), device=dev), shape=(*b, n), device=dev
        )
    obs["state"] = _nested_spec(sc.state_leaves, b, dev)
    done = Composite(
        {
            key: Categorical(2, shape=(*b, 1), dtype=torch.bool, device=dev)
            for key in ("done", "terminated", "truncated")
        },
        shape=b,
        device=dev,
    )
    return obs, act, rew, done


class ScenarioEnv(EnvBase):
    """Batched TorchRL env over a scenario's pure functions.

    Keys (``docs/envs.md``, "Keys"), for each group ``g`` of ``n`` agents and ``K`` objectives:
    ``(g, "observation", ...)`` ``[num_envs, n, ...]``, ``(g, "adjacency")`` ``[num_envs, n, n]``
    bool, ``(g, "action")`` ``[num_envs, n, dim]`` ``float32`` in [-1, 1] (outside values are
    clipped; NaN, a wrong shape or another dtype, ``float64`` and integers included, raise a
    ``ValueError``: actions are never cast), ``(g, "reward")`` ``[num_envs, n, K]``; ``"state"``
    the privileged simulator state (for experts only); ``"done"``/``"terminated"``/``"truncated"``
    ``[num_envs, 1]``. Scenarios where agents can drop out also write ``(g, "mask")``
    ``[num_envs, n]``. Every output but the rewards and the local states is
    :meth:`~cimorl.envs.scenario.Scenario.observation_from_state` of the new state. With
    ``local_state`` (scenarios that have one) every group also gets ``(g, "local_state", ...)``
    ``[num_envs, n, ...]``, :meth:`~cimorl.envs.scenario.Scenario.local_state`: what each vehicle
    knows of the world, for decentralised experts only (never a policy's input).

    ``reset`` accepts a TensorDict holding a ``"state"`` and continues from it exactly (planners
    branch this way) after :meth:`~cimorl.envs.scenario.Scenario.validate_state` (keys, shapes,
    dtypes, finite values, bounds, no unknown key: a ``ValueError`` names the leaf and the rule);
    envs whose given state has already ended (terminated or truncated) start a new episode
    instead, which is what a collector's reset after ``done`` needs. With ``"_reset"``, only the
    flagged envs are touched.

    Args:
        scenario: the scenario core.
        num_envs: number of parallel environments (the batch size), an integer >= 1.
        device: where every tensor lives.
        seed: optional seed of the env's own generator (:attr:`generator`), in
            ``[0, 2**64 - 1]``; another value raises a ``ValueError`` naming ``seed``.
        validate_actions: check action shapes, dtypes and NaN at every step (one host sync on
            GPU); with ``False`` nothing is checked.
        local_state: write ``(g, "local_state")`` (ignored by a scenario without one). Off by
            default: it costs 10-90 % of a step (``docs/benchmarks.md``, "Decentralised
            experts"); a decentralised expert's env turns it on.
    """

    def __init__(
        self,
        scenario: Scenario,
        num_envs: int = 1,
        device: torch.device | str | None = "cpu",
        seed: int | None = None,
        validate_actions: bool = True,
        local_state: bool = False,
    ) -> None:
        owner = type(self).__name__
        num_envs = check_env_count(num_envs, owner)
        seed = check_env_seed(seed, owner)
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.scenario = scenario
        self.num_envs = num_envs
        self.validate_actions = validate_actions
        self.local_state = bool(local_state) and bool(scenario.local_state_leaves)
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(_fresh_seed() if seed is None else seed)
        self._state: TensorDict | None = None
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        specs = scenario_specs(self.scenario, (self.num_envs,), self.device, self.local_state)
        self.observation_spec, self.action_spec, self.reward_spec, self.done_spec = specs

    @property
    def group_map(self) -> dict[str, list[str]]:
        """TorchRL's ``group -> agent names`` map, as ``PettingZooWrapper`` exposes it."""
        n = self.scenario.group_size
        return {g: [f"{g}_{i}" for i in range(n)] for g in self.scenario.group_names}

    @property
    def generator(self) -> torch.Generator:
        """The env's own generator: every reset draw comes from it (checkpoints save its state)."""
        return self._generator

    # ------------------------------------------------------------------ core
    def _set_seed(self, seed: int | None) -> None:
        seed = check_env_seed(seed, f"{type(self).__name__}.set_seed")
        self._generator.manual_seed(_fresh_seed() if seed is None else seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        sc = self.scenario
        given = tensordict.get("state", None) if tensordict is not None else None
        if given is not None:
            sc.validate_state(given, f"{type(self).__name__}.reset")
            check_state_keys(given, sc, f"{type(self).__name__}.reset")
            if given.batch_size != self.batch_size:
                raise ValueError(
                    f"reset: 'state' has batch size {tuple(given.batch_size)}, expected "
                    f"{tuple(self.batch_size)} (num_envs)"
                )
            fresh = given.to(self.device).clone()
            # a finished state cannot be continued: those envs start a new episode (this is what
            # a collector's reset after ``done`` carries along)
            ended = sc.terminated(fresh) | sc.truncated(fresh)
            if ended.any():
                new = sc.reset(self.batch_size, self._generator, self.device)
                fresh = new.apply(lambda n, o: torch.where(_bcast(ended, n), n, o), fresh)
        else:
            fresh = sc.reset(self.batch_size, self._generator, self.device)
        reset_mask = tensordict.get("_reset", None) if tensordict is not None else None
        if reset_mask is not None and self._state is not None:
            keep = ~reset_mask.reshape(self.batch_size)
            fresh = self._state.apply(
                lambda old, new: torch.where(_bcast(keep, old), old, new), fresh
            )
        self._state = fresh
        out = sc.observation_from_state(fresh)
        if self.local_state:
            self._write_local_state(out, fresh, {g: out[g, "observation"] for g in sc.group_names})
        return self._on_device(out)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        sc = self.scenario
        actions = {g: tensordict.get((g, "action")) for g in sc.group_names}
        if self.validate_actions:
            actions = sc.validate_actions(actions, self.batch_size)
        prev = self._state
        if prev is None:
            raise RuntimeError("step() called before reset()")
        state, obs, adj, rew = sc.transition(prev, actions)
        self._state = state
        out = sc.observation_from_state(state, computed=(obs, adj))
        for g in sc.group_names:
            out.set((g, "reward"), rew[g])
        if self.local_state:
            self._write_local_state(out, state, obs)
        return self._on_device(out)

    def _write_local_state(self, out: TensorDict, state: TensorDictBase, obs) -> None:
        """``(g, "local_state")`` of ``state`` into ``out``, reusing the observation's masks."""
        for g, local in self.scenario.local_state(state, obs).items():
            out.set((g, "local_state"), local)

    def _on_device(self, out: TensorDict) -> TensorDict:
        """``out`` on the env's device (a scenario may build device-less TensorDicts)."""
        return out if out.device == self.device else out.to(self.device)

    @property
    def state(self) -> TensorDict | None:
        """The current privileged state (a copy is in every output under ``"state"``)."""
        return self._state


def _fresh_seed() -> int:
    """A seed drawn from torch's global RNG (``torch.seed()`` would re-seed that RNG itself)."""
    return int(torch.randint(0, 2**62, ()))


def _bcast(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Reshape a ``[*B]`` mask so that it broadcasts over ``like`` [*B, ...]."""
    return mask.reshape(*mask.shape, *([1] * (like.ndim - mask.ndim)))
