"""PettingZoo face of a scenario, and the TorchRL wrapper that keeps vector rewards."""

from __future__ import annotations

import secrets
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from cimorl.envs.scenario import LeafSpec, Scenario
from cimorl.envs.torchrl_env import check_env_seed, check_state_keys
from cimorl.errors import ConfigError

__all__ = ["MOPettingZooWrapper", "ScenarioParallelEnv"]


def _leaf_space(leaf: LeafSpec, flat_bool_as_float: bool) -> spaces.Space:
    if leaf.dtype == torch.bool:
        if flat_bool_as_float:
            return spaces.Box(0.0, 1.0, leaf.shape, np.float32)
        # a 0/1 Box rather than MultiBinary: TorchRL cannot convert multi-dim MultiBinary spaces
        return spaces.Box(0, 1, leaf.shape, np.int8)
    low = -np.inf if leaf.low is None else leaf.low
    high = np.inf if leaf.high is None else leaf.high
    return spaces.Box(low, high, leaf.shape, np.float32)


class ScenarioParallelEnv(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` over a scenario core (a batch of one, numpy out).

    Agents are named ``f"{group}_{i}"`` (``agents_0`` ... in cooperative scenarios,
    ``team_0_0`` ... in attacker-defender), so TorchRL's ``PettingZooWrapper`` groups them into the
    same groups as the TorchRL face. Rewards are ``float32`` vectors of length K with
    ``reward_space(agent)`` / ``reward_spaces`` as in MOMAland.

    Observations are a flat ``Box`` per agent by default: the leaves of the scenario's observation
    in the order of ``observation_layout()`` (a ``name -> slice`` map), each flattened C-order,
    booleans as 0/1. ``flatten=False`` gives the structured ``Dict`` form instead.

    Agents that drop out (destroyed in attacker-defender) are terminated and leave ``agents``
    (PettingZoo's rule; ``parallel_api_test`` passes). Wrappers that index every possible agent
    at every step (MOMAland's ``NormalizeReward``, ``CentraliseAgent``,
    ``RecordEpisodeStatistics``) fail on that; ``keep_inactive=True`` keeps destroyed agents in
    play instead, until the episode ends: they stay in ``agents`` and in every returned dict, not
    terminated, with a frozen observation (the last one they had in play: the scenario itself
    zeroes a destroyed agent's observation), zero rewards, and their actions ignored (not even
    checked). :attr:`active_agents` says who is still in play. The episode, the state and every
    active agent's outputs are those of the default; ``parallel_api_test`` passes too. For TorchRL
    keep the default (``MOPettingZooWrapper(..., use_mask=True)`` masks removed agents).

    ``reset(options={"state": td})`` continues from a given privileged state (batch ``[1]``),
    checked by :meth:`~cimorl.envs.scenario.Scenario.validate_state` (and for unknown keys).
    Observations are built by :meth:`~cimorl.envs.scenario.Scenario.observation_from_state`, as
    in the TorchRL face. Actions are numpy arrays cast to ``float32`` (gymnasium's ``Box`` convention).

    With ``local_state=True`` (scenarios that have one) every agent's ``infos`` holds
    ``"local_state"``: what the vehicle knows of the world
    (:meth:`~cimorl.envs.scenario.Scenario.local_state`, for decentralised experts), one flat
    ``float32`` vector laid out by ``local_state_layout()`` (leaves flattened C-order, booleans and
    counts as numbers; a flat vector because TorchRL's wrapper turns each info entry into one
    tensor); :meth:`local_state_from_info` turns stacked vectors back into the TensorDict.

    Args:
        scenario: the scenario core.
        flatten: flat ``Box`` observations (``True``) or the structured ``Dict``.
        device: where the core computes.
        keep_inactive: keep destroyed agents in play, frozen, with zero rewards (above).
        local_state: put each agent's local state in its ``infos`` (above).
    """

    metadata: dict[str, Any] = {"render_modes": [], "name": "cimorl_scenario_v0"}

    def __init__(
        self,
        scenario: Scenario,
        flatten: bool = True,
        device: str = "cpu",
        keep_inactive: bool = False,
        local_state: bool = False,
    ) -> None:
        super().__init__()
        self.scenario = scenario
        self.local_state = bool(local_state) and bool(scenario.local_state_leaves)
        self.flatten = flatten
        self.keep_inactive = keep_inactive
        self.device = torch.device(device)
        self._generator = torch.Generator(device=self.device)
        # OS entropy, not torch's global RNG: building an env must not change other draws;
        # reset(seed=...) makes it reproducible, as in PettingZoo
        self._generator.manual_seed(secrets.randbits(62))
        n = scenario.group_size
        self._agent_index = {f"{g}_{i}": (g, i) for g in scenario.group_names for i in range(n)}
        self.possible_agents = list(self._agent_index)
        self.agents: list[str] = []
        leaves = scenario.observation_leaves
        self._layout: dict[str, slice] = {}
        start = 0
        for name, leaf in leaves.items():
            size = int(np.prod(leaf.shape)) if leaf.shape else 1
            self._layout[name] = slice(start, start + size)
            start += size
        self._local_layout = _layout(scenario.local_state_leaves)
        if flatten:
            low = np.concatenate(
                [
                    np.broadcast_to(_leaf_space(leaf, True).low, leaf.shape).ravel()
                    for leaf in leaves.values()
                ]
            )
            high = np.concatenate(
                [
                    np.broadcast_to(_leaf_space(leaf, True).high, leaf.shape).ravel()
                    for leaf in leaves.values()
                ]
            )
            obs_space: spaces.Space = spaces.Box(low, high, (start,), np.float32)
        else:
            obs_space = _nested_dict_space(leaves)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (scenario.dim,), np.float32) for a in self.possible_agents
        }
        low, high = scenario.reward_bounds()
        reward_space = spaces.Box(
            np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32
        )
        self.reward_spaces = {a: reward_space for a in self.possible_agents}
        self._state: TensorDict | None = None
        self._active: set[str] = set()
        self._last_obs: dict[str, Any] = {}  # each agent's last observation in play

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def reward_space(self, agent: str) -> spaces.Box:
        """The Box of agent's vector reward (MOMAland's API)."""
        return self.reward_spaces[agent]

    def observation_layout(self) -> dict[str, slice]:
        """Which slice of the flat observation holds which leaf (shapes in ``observation_leaves``)."""
        return dict(self._layout)

    def local_state_layout(self) -> dict[str, slice]:
        """Which slice of ``infos[agent]["local_state"]`` holds which leaf (``local_state_leaves``)."""
        return dict(self._local_layout)

    def local_state_from_info(self, flat: Any) -> TensorDict:
        """The local-state TensorDict ``[*B]`` (leaves of their own dtypes) of flat vectors
        ``[*B, L]`` (``infos[agent]["local_state"]`` stacked, e.g. a group's ``[n, L]``)."""
        flat = torch.as_tensor(np.asarray(flat), device=self.device)
        leaves = self.scenario.local_state_leaves
        size = sum(sl.stop - sl.start for sl in self._local_layout.values())
        if flat.ndim < 1 or flat.shape[-1] != size:
            raise ValueError(
                f"local_state_from_info: expected vectors [..., {size}] (local_state_layout()), "
                f"got shape {tuple(flat.shape)}"
            )
        batch = flat.shape[:-1]
        out = TensorDict({}, batch_size=batch, device=self.device)
        for name, sl in self._local_layout.items():
            leaf = leaves[name]
            value = flat[..., sl].reshape(*batch, *leaf.shape)
            value = value.round().to(leaf.dtype) if not leaf.dtype.is_floating_point else value
            out.set(tuple(name.split("/")), value.to(leaf.dtype))
        return out

    @property
    def core_state(self) -> TensorDict | None:
        """The privileged simulator state, batch ``[1]`` (what the TorchRL face calls ``"state"``)."""
        return self._state

    @property
    def active_agents(self) -> list[str]:
        """The agents still in play (not destroyed), in ``possible_agents`` order."""
        return [a for a in self.possible_agents if a in self._active]

    @property
    def generator(self) -> torch.Generator:
        """The env's own generator (``reset(seed=...)`` re-seeds it)."""
        return self._generator

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        where = f"{type(self).__name__}.reset"
        if seed is not None:
            self._generator.manual_seed(check_env_seed(seed, where))
        given = (options or {}).get("state")
        if given is not None:
            self.scenario.validate_state(given, where)
            check_state_keys(given, self.scenario, where)
            if tuple(given.batch_size) != (1,):
                raise ValueError(
                    f"reset: options['state'] has batch size {tuple(given.batch_size)}, expected (1,)"
                )
            state = given.to(self.device).clone()
        else:
            state = self.scenario.reset((1,), self._generator, self.device)
        self._state = state
        view = self.scenario.observation_from_state(state)
        self._active = set(self._alive_agents(view))
        self.agents = list(self.possible_agents) if self.keep_inactive else self._alive_agents(view)
        obs = self._observations(view)
        self._last_obs = dict(obs)  # an agent out of play from the start keeps the scenario's
        infos = self._infos(state, view, self.agents)
        return obs, infos

    def step(self, actions: dict[str, Any]):
        if self._state is None:
            raise RuntimeError("step() called before reset()")
        sc = self.scenario
        unknown = set(actions) - set(self.possible_agents)
        if unknown:
            raise ValueError(f"actions for unknown agent(s) {sorted(unknown)}")
        act = {g: torch.zeros(1, sc.group_size, sc.dim, device=self.device) for g in sc.group_names}
        for agent, a in actions.items():
            if self.keep_inactive and agent not in self._active:
                continue  # an inactive agent's action is ignored
            g, i = self._agent_index[agent]
            a = torch.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)
            if a.shape != (sc.dim,):
                raise ValueError(
                    f"action of {agent!r} has shape {tuple(a.shape)}, expected ({sc.dim},)"
                )
            act[g][0, i] = a
        act = sc.validate_actions(act, torch.Size([1]))
        state, obs_g, adj_g, rew_g = sc.transition(self._state, act)
        self._state = state
        view = sc.observation_from_state(state, computed=(obs_g, adj_g))
        rewards = {g: r[0].cpu().numpy() for g, r in rew_g.items()}
        acting = self.agents
        ended = bool(view["done"][0, 0])
        truncated = bool(view["truncated"][0, 0])
        alive = set(self._alive_agents(view))
        obs = self._observations(view)
        obs = {a: obs[a] for a in acting}
        rew = {a: rewards[self._agent_index[a][0]][self._agent_index[a][1]] for a in acting}
        if self.keep_inactive:  # out of play: frozen observation (a copy), zero reward
            self._last_obs.update({a: _copied(o) for a, o in obs.items() if a in alive})
            obs = {a: o if a in alive else _copied(self._last_obs[a]) for a, o in obs.items()}
            rew = {a: r if a in alive else np.zeros_like(r) for a, r in rew.items()}
            terminations = {a: ended and not truncated for a in acting}
        else:
            terminations = {a: (ended and not truncated) or a not in alive for a in acting}
        truncations = {a: truncated for a in acting}
        infos = self._infos(state, view, acting)
        self._active = alive
        if ended:
            self.agents = []
        elif not self.keep_inactive:
            self.agents = [a for a in acting if a in alive]
        return obs, rew, terminations, truncations, infos

    def render(self) -> None:
        """Rendering is done by :mod:`cimorl.apps.env_demo` from recorded states; nothing here."""
        return None

    def close(self) -> None:
        return None

    # ------------------------------------------------------------------ helpers
    def _infos(self, state: TensorDict, view: TensorDict, agents: list[str]) -> dict[str, dict]:
        """Each agent's ``infos``: ``{}``, or ``{"local_state": flat vector}`` with ``local_state``."""
        if not self.local_state:
            return {a: {} for a in agents}
        sc = self.scenario
        local = sc.local_state(state, {g: view[g, "observation"] for g in sc.group_names})
        flat = {
            g: torch.cat(
                [
                    local[g].get(tuple(k.split("/")))[0].reshape(sc.group_size, -1).float()
                    for k in self._local_layout
                ],
                -1,
            )
            .cpu()
            .numpy()
            for g in sc.group_names
        }
        return {
            a: {"local_state": flat[self._agent_index[a][0]][self._agent_index[a][1]]}
            for a in agents
        }

    def _alive_agents(self, view: TensorDict) -> list[str]:
        """Agents in play in ``view`` (an ``observation_from_state`` output, batch ``[1]``)."""
        groups = self.scenario.group_names
        if (groups[0], "mask") not in view.keys(include_nested=True):
            return list(self.possible_agents)
        mask = {g: view[g, "mask"][0].cpu() for g in groups}
        return [a for a, (g, i) in self._agent_index.items() if bool(mask[g][i])]

    def _observations(self, view: TensorDict) -> dict[str, Any]:
        out = {}
        for g in self.scenario.group_names:
            group = view[g, "observation"][0]  # [n, ...]
            if self.flatten:
                flat = (
                    torch.cat(
                        [group.get(tuple(k.split("/"))).flatten(1).float() for k in self._layout],
                        -1,
                    )
                    .cpu()
                    .numpy()
                )
                for i in range(self.scenario.group_size):
                    out[f"{g}_{i}"] = flat[i]
            else:
                arrays = {k: group.get(tuple(k.split("/"))).cpu().numpy() for k in self._layout}
                for i in range(self.scenario.group_size):
                    out[f"{g}_{i}"] = _nest(
                        {
                            k: (v[i].astype(np.int8) if v.dtype == bool else v[i])
                            for k, v in arrays.items()
                        }
                    )
        return out


def _layout(leaves: dict[str, LeafSpec]) -> dict[str, slice]:
    """``name -> slice`` of each leaf in a flat vector of ``leaves`` (C-order, in spec order)."""
    out, start = {}, 0
    for name, leaf in leaves.items():
        size = int(np.prod(leaf.shape)) if leaf.shape else 1
        out[name] = slice(start, start + size)
        start += size
    return out


def _copied(obs: Any) -> Any:
    """A copy of an observation (flat array or nested dict of arrays): wrappers may write into it."""
    if isinstance(obs, dict):
        return {k: _copied(v) for k, v in obs.items()}
    return np.copy(obs)


def _nested_dict_space(leaves: dict[str, LeafSpec]) -> spaces.Dict:
    tree: dict[str, Any] = {}
    for name, leaf in leaves.items():
        *parents, last = name.split("/")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = _leaf_space(leaf, False)
    return _to_dict_space(tree)


def _to_dict_space(tree: dict[str, Any]) -> spaces.Dict:
    return spaces.Dict(
        {k: _to_dict_space(v) if isinstance(v, dict) else v for k, v in tree.items()}
    )


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in flat.items():
        *parents, last = name.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return out


class MOPettingZooWrapper(PettingZooWrapper):
    """TorchRL's ``PettingZooWrapper`` that keeps multi-objective (vector) rewards.

    TorchRL 0.15 hard-codes each group's reward spec to ``(n_agents, 1)``. This subclass takes the
    shape from ``env.reward_space(agent)`` (MOMAland's API) so that a group's reward is
    ``[n_agents, K]``; an env without ``reward_space`` keeps the ``(n_agents, 1)`` reward, so
    single-objective PettingZoo envs work unchanged.

    Two more differences from ``PettingZooWrapper``:

    * every reward received is checked against ``reward_space(agent).shape``: a reward of another
      shape (e.g. a scalar from a wrapper in front of a K-objective env, which TorchRL would
      silently broadcast into all K entries, or 6 objectives from an env whose ``reward_space``
      says 3) raises a :class:`~cimorl.errors.ConfigError` (a ``ValueError``: the entry points
      print it as one paragraph) naming the agent and both shapes. Envs without
      ``reward_space`` may return a scalar or a ``(1,)`` reward.
    * ``done_on_any`` defaults to ``False`` when ``use_mask=True``: envs that remove agents (an
      agent destroyed in attacker-defender is terminated) end the TorchRL episode when every agent
      is done, as the env itself does, not when the first one is removed (TorchRL's default for
      parallel envs). Without ``use_mask`` TorchRL's default (``True`` for parallel envs) stays;
      an explicit ``done_on_any`` always wins.

    Args:
        env: the PettingZoo env.
        use_mask: write ``(group, "mask")`` for agents out of play (needed when agents leave).
        done_on_any: end the episode when any agent is done (``True``) or when all are
            (``False``); ``None``: ``not use_mask`` for parallel envs (above).
        **kwargs: the other arguments of ``PettingZooWrapper`` (``seed``, ``group_map``, ...).

    Examples:
        >>> from cimorl.envs import ResourceAssignmentParallelEnv
        >>> env = MOPettingZooWrapper(ResourceAssignmentParallelEnv())
        >>> env.reward_spec["agents", "reward"].shape
        torch.Size([5, 6])
    """

    def __init__(
        self,
        env: Any = None,
        *,
        use_mask: bool = False,
        done_on_any: bool | None = None,
        **kwargs: Any,
    ) -> None:
        if done_on_any is None and use_mask:
            done_on_any = False
        self._reward_shapes: dict[str, tuple[int, ...]] = {}
        super().__init__(env, use_mask=use_mask, done_on_any=done_on_any, **kwargs)

    def _make_group_specs(self, group_name: str, agent_names: list[str]):
        obs, act, reward, done = super()._make_group_specs(group_name, agent_names)
        shapes = {tuple(self._reward_shape(a)) for a in agent_names}
        if len(shapes) != 1:
            raise ValueError(
                f"agents of group {group_name!r} have different reward shapes {sorted(shapes)}; "
                "give them separate groups with `group_map`"
            )
        (shape,) = shapes
        reward["reward"] = Unbounded(
            shape=torch.Size((len(agent_names), *shape)), device=self.device, dtype=torch.float32
        )
        return obs, act, reward, done

    def _step_parallel(self, tensordict: TensorDictBase) -> tuple[dict, dict, dict, dict, dict]:
        out = super()._step_parallel(tensordict)
        self._check_rewards(out[1])
        return out

    def _check_rewards(self, rewards: dict[str, Any]) -> None:
        """Raise on a reward whose shape is not its agent's reward shape.

        A ``ConfigError`` (a ``ValueError``): the env given by the user breaks its own
        ``reward_space``, so the entry points print the message as one paragraph, exit code 2.
        """
        for agent, value in rewards.items():
            got = tuple(np.shape(value))
            want = self._reward_shapes.get(agent)
            if want is None:
                want = self._reward_shapes[agent] = self._declared_reward_shape(agent)
            if got == want or (want == () and got in ((), (1,))):
                continue
            env = type(self._env).__name__
            where = f"{env}.reward_space({agent!r}).shape" if want else "a scalar or (1,)"
            raise ConfigError(
                f"{type(self).__name__}: the reward of agent {agent!r} has shape {got}, expected "
                f"{want or (1,)} ({where}): the env's rewards must match its reward_space, and a "
                "wrapper in front of a multi-objective env must keep its vector rewards"
            )

    def _declared_reward_shape(self, agent: str) -> tuple[int, ...]:
        """``reward_space(agent).shape``, or ``()`` for envs without a vector reward space."""
        reward_space = getattr(self._env, "reward_space", None)
        if reward_space is None:
            return ()
        return tuple(getattr(reward_space(agent), "shape", None) or ())

    def _reward_shape(self, agent: str) -> tuple[int, ...]:
        reward_space = getattr(self._env, "reward_space", None)
        if reward_space is None:
            return (1,)
        space = reward_space(agent)
        shape = getattr(space, "shape", None)
        if not shape:
            return (1,)
        return tuple(shape)
