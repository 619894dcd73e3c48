"""A scenario defined outside ``cimorl/``: two beacons, one objective each (the "one file" of a new env).

Agents move by their action (a single integrator) in the box; objective k pays how much closer an
agent got to beacon k this step. Its YAML is ``apps/conf/env/toy.yaml``; it joins the
face-generic env suite (``envs/test_faces.py``) with one line. :class:`BeaconEncoder` shows that
a scenario's own encoder lives in the same file: the scenario names it by import path
(``Scenario.encoder``) and the modules layer finds it there.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from cimorl.envs import LeafSpec, Scenario, ScenarioEnv
from cimorl.modules import FlatEncoder

BEACONS = torch.tensor([[-0.5, 0.0], [0.5, 0.0]])


class BeaconScenario(Scenario):
    """N agents, two beacons; no encoder of its own, so a trained policy uses the flat encoder."""

    group_names = ("agents",)
    num_objectives = 2
    dim = 2
    objective_names = ("beacon west", "beacon east")

    def __init__(self, n_agents: int = 3, max_steps: int = 20, speed: float = 0.1) -> None:
        self.group_size, self.max_steps, self.speed = n_agents, max_steps, speed

    @property
    def state_leaves(self) -> dict[str, LeafSpec]:
        return {
            "pos": LeafSpec((self.group_size, 2), low=-1.0, high=1.0),
            "step_count": LeafSpec((), torch.int64, low=0),
        }

    @property
    def observation_leaves(self) -> dict[str, LeafSpec]:
        return {
            "position": LeafSpec((2,), low=-1.0, high=1.0),
            "beacons/rel_pos": LeafSpec((2, 2), low=-2.0, high=2.0),
        }

    def reset(self, batch_shape, generator=None, device=None) -> TensorDict:
        pos = torch.rand(*batch_shape, self.group_size, 2, generator=generator, device=device)
        return TensorDict(
            {
                "pos": pos * 2 - 1,
                "step_count": torch.zeros(batch_shape, dtype=torch.int64, device=device),
            },
            batch_size=batch_shape,
            device=device,
        )

    def dynamics(self, state: TensorDictBase, actions: Mapping[str, torch.Tensor]) -> TensorDict:
        pos = (state["pos"] + self.speed * actions["agents"].clamp(-1, 1)).clamp(-1, 1)
        return TensorDict(
            {"pos": pos, "step_count": state["step_count"] + 1}, batch_size=state.batch_size
        )

    def events(self, state: TensorDictBase, moved: TensorDictBase) -> TensorDict:
        return moved.clone()

    def _distance(self, state: TensorDictBase) -> torch.Tensor:
        return (state["pos"].unsqueeze(-2) - BEACONS.to(state["pos"].device)).norm(dim=-1)

    def observe(self, state: TensorDictBase) -> dict[str, TensorDict]:
        rel = state["pos"].unsqueeze(-2) - BEACONS.to(state["pos"].device)  # [*B, N, 2, 2]
        obs = TensorDict(
            {"position": state["pos"], "beacons": {"rel_pos": rel}},
            batch_size=(*state.batch_size, self.group_size),
        )
        return {"agents": obs}

    def adjacency(self, state: TensorDictBase) -> dict[str, torch.Tensor]:
        n = self.group_size
        eye = torch.eye(n, dtype=torch.bool, device=state["pos"].device)
        return {"agents": (~eye).expand(*state.batch_size, n, n)}

    def reward(self, prev: TensorDictBase, state: TensorDictBase) -> dict[str, torch.Tensor]:
        return {"agents": self._distance(prev) - self._distance(state)}  # [*B, N, 2]

    def terminated(self, state: TensorDictBase) -> torch.Tensor:
        return torch.zeros(state.batch_size, dtype=torch.bool, device=state["pos"].device)

    def reward_bounds(self) -> tuple[list[float], list[float]]:
        step = self.speed * 2**0.5
        return [-step, -step], [step, step]


class BeaconEnv(ScenarioEnv):
    """The TorchRL face, with the signature ``env._target_`` is called with."""

    def __init__(self, num_envs=1, device="cpu", seed=None, max_steps=20, **options) -> None:
        super().__init__(BeaconScenario(max_steps=max_steps, **options), num_envs, device, seed)


class BeaconEncoder(FlatEncoder):
    """The toy's own encoder: the flat MLP over the beacon offsets alone (not the position).

    It inherits :class:`~cimorl.modules.FlatEncoder`'s forward pass, raw scores and Lipschitz
    bound (``cimorl.stability.encoder_lipschitz`` dispatches on the class), so nothing else needs
    registering.
    """

    @classmethod
    def for_env(
        cls, env: EnvBase, group: str, *, features=32, hidden=(32, 32), normalisation="minmax"
    ) -> BeaconEncoder:
        """Sized from the env's reward spec; reads ``(group, "observation", "beacons", "rel_pos")``."""
        k = env.full_reward_spec[group, "reward"].shape[-1]
        return cls(
            2 * 2,
            k,
            features,
            hidden,
            normalisation,
            leaf_dims=[2],
            observation_keys=[("beacons", "rel_pos")],
        )


class EncodedBeaconScenario(BeaconScenario):
    """The beacons, with a policy encoder of their own (named by import path, as a YAML would)."""

    encoder = "toy_scenario:BeaconEncoder"
