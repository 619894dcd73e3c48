"""Small envs and helpers for tests and examples: third-party-style PettingZoo envs, seeded
actions from an action spec, exact TensorDict comparison."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded
from torchrl.envs import EnvBase

__all__ = ["ChaseParallelEnv", "assert_tensordicts_equal", "seeded_actions"]


def seeded_actions(env: EnvBase, generator: torch.Generator) -> TensorDict:
    """Uniform actions for every leaf of ``env.full_action_spec``, drawn from ``generator``.

    Bounded leaves are uniform between their bounds (with the spec's dtype); other leaves are the
    spec's zero. Unlike ``spec.rand()`` this never touches torch's global RNG, so two envs stepped
    with the same generator seed get the same actions.
    """
    spec = env.full_action_spec
    out = spec.zero()
    for key in spec.keys(True, True):
        leaf = spec[key]
        if isinstance(leaf, Bounded):
            u = torch.rand(leaf.shape, generator=generator).to(leaf.device, leaf.dtype)
            out.set(key, leaf.space.low + u * (leaf.space.high - leaf.space.low))
    return out


def assert_tensordicts_equal(a: TensorDictBase, b: TensorDictBase, what: str = "") -> None:
    """Same keys and bit-for-bit equal leaves (``torch.equal``), else an ``AssertionError``."""
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    assert keys_a == keys_b, f"{what}: keys differ: {sorted(map(str, keys_a ^ keys_b))}"
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and torch.equal(x, y), f"{what}: {key!r} differs"


class ChaseParallelEnv(ParallelEnv):
    """A toy PettingZoo env that is not built on cimorl's scenarios: agents chase a target on a line.

    Each agent moves by its action in [-1, 1] x ``speed`` and observes ``[position, target]``.
    With ``num_objectives=2`` (MOMAland style) the reward is ``[-distance to target, -|action|]``
    with ``reward_space``/``reward_spaces``; with ``num_objectives=None`` it is a plain scalar
    PettingZoo env (no ``reward_space``). The episode lasts ``max_steps``; with
    ``crash_probability`` every live agent crashes at each step with that probability (it is
    terminated and leaves ``agents``, as CrazyRL's drones do), so episodes end early, at random
    steps, when every agent has crashed.
    """

    metadata: dict[str, Any] = {"render_modes": [], "name": "chase_v0"}

    def __init__(
        self,
        n_agents: int = 3,
        num_objectives: int | None = 2,
        max_steps: int = 20,
        crash_probability: float = 0.0,
    ):
        super().__init__()
        if not 0.0 <= crash_probability <= 1.0:
            raise ValueError(f"crash_probability must lie in [0, 1], got {crash_probability}")
        self.crash_probability = crash_probability
        self.possible_agents = [f"chaser_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.num_objectives = num_objectives
        self.max_steps = max_steps
        self._obs_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self._act_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        if num_objectives is not None:
            box = spaces.Box(-np.inf, 0.0, (num_objectives,), np.float32)
            self.reward_spaces = {a: box for a in self.possible_agents}
            self.reward_space = self.reward_spaces.__getitem__
        self._rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self._pos = self._rng.uniform(-1, 1, len(self.agents)).astype(np.float32)
        self._target = np.float32(self._rng.uniform(-1, 1))
        self._t = 0
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        self._t += 1
        live = [self.possible_agents.index(a) for a in self.agents]
        act = np.array([np.clip(actions[a], -1, 1)[0] for a in self.agents], np.float32)
        self._pos[live] = self._pos[live] + 0.1 * act
        dist = np.abs(self._pos[live] - self._target)
        if self.num_objectives is None:
            rewards = {a: float(-dist[i]) for i, a in enumerate(self.agents)}
        else:
            vec = np.zeros((len(self.agents), self.num_objectives), np.float32)
            vec[:, 0] = -dist
            vec[:, 1:] = -np.abs(act)[:, None]
            rewards = {a: vec[i] for i, a in enumerate(self.agents)}
        crashed = self._rng.random(len(self.agents)) < self.crash_probability
        truncated = self._t >= self.max_steps
        obs = self._obs(self.agents)
        term = {a: bool(c) for a, c in zip(self.agents, crashed, strict=True)}
        trunc = {a: truncated for a in self.agents}
        infos = {a: {} for a in self.agents}
        self.agents = [] if truncated else [a for a in self.agents if not term[a]]
        return obs, rewards, term, trunc, infos

    def _obs(self, agents: list[str] | None = None) -> dict[str, np.ndarray]:
        agents = self.possible_agents if agents is None else agents
        return {
            a: np.array([self._pos[self.possible_agents.index(a)], self._target], np.float32)
            for a in agents
        }
