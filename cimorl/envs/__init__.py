"""Scenarios as pure batched tensor functions, with TorchRL and PettingZoo faces."""

from cimorl.envs.attack_defend import (
    AttackDefendConfig,
    AttackDefendEnv,
    AttackDefendParallelEnv,
    AttackDefendScenario,
)
from cimorl.envs.discrete import (
    CompassActions,
    CompassReference,
    compass_directions,
    compass_reference,
)
from cimorl.envs.heuristics import AttackDefendHeuristic, ResourceHeuristic
from cimorl.envs.mavlink import ArenaBox, MAVLinkConfig, MAVLinkStartupError, MAVLinkSwarmEnv
from cimorl.envs.opponents import ScriptedOpponents
from cimorl.envs.pettingzoo_env import MOPettingZooWrapper, ScenarioParallelEnv
from cimorl.envs.pettingzoo_factory import make_pettingzoo_env
from cimorl.envs.resource import (
    ResourceAssignmentConfig,
    ResourceAssignmentEnv,
    ResourceAssignmentParallelEnv,
    ResourceAssignmentScenario,
)
from cimorl.envs.scenario import LEAF_MOTIONS, LeafSpec, Scenario
from cimorl.envs.torchrl_env import ScenarioEnv
from cimorl.envs.transforms import EpisodeWeights, FixedWeights, FullAdjacency
from cimorl.sim.dynamics import PDDynamics

__all__ = [
    "LEAF_MOTIONS",
    "ArenaBox",
    "AttackDefendConfig",
    "AttackDefendEnv",
    "AttackDefendHeuristic",
    "AttackDefendParallelEnv",
    "AttackDefendScenario",
    "CompassActions",
    "CompassReference",
    "EpisodeWeights",
    "FixedWeights",
    "FullAdjacency",
    "LeafSpec",
    "MAVLinkConfig",
    "MAVLinkStartupError",
    "MAVLinkSwarmEnv",
    "MOPettingZooWrapper",
    "PDDynamics",
    "ResourceAssignmentConfig",
    "ResourceAssignmentEnv",
    "ResourceAssignmentParallelEnv",
    "ResourceAssignmentScenario",
    "ResourceHeuristic",
    "Scenario",
    "ScenarioEnv",
    "ScenarioParallelEnv",
    "ScriptedOpponents",
    "compass_directions",
    "compass_reference",
    "make_pettingzoo_env",
]
