"""TensorDict modules of CIMORL: encoders, the weight predictor, policy, critic and builders."""

from cimorl.modules.builders import (
    ENCODER_KINDS,
    LEAN_ENCODERS,
    AgentNetworks,
    CIMORLModules,
    encoder_class,
    encoder_variant,
    make_attack_defend_modules,
    make_cimorl_modules,
    make_flat_modules,
    make_modules,
    make_resource_modules,
)
from cimorl.modules.encoders import (
    AttackDefendEncoder,
    DeepSet,
    FlatEncoder,
    LeanAttackDefendEncoder,
    LeanResourceEncoder,
    ResourceEncoder,
    normalise_embedding,
)
from cimorl.modules.policy import VectorValueHead, WeightConditionedHead, make_actor, make_critic
from cimorl.modules.sampler import make_weight_sampler
from cimorl.modules.weights import OpinionDynamicsWeights

__all__ = [
    "ENCODER_KINDS",
    "LEAN_ENCODERS",
    "AgentNetworks",
    "AttackDefendEncoder",
    "CIMORLModules",
    "DeepSet",
    "FlatEncoder",
    "LeanAttackDefendEncoder",
    "LeanResourceEncoder",
    "OpinionDynamicsWeights",
    "ResourceEncoder",
    "VectorValueHead",
    "WeightConditionedHead",
    "encoder_class",
    "encoder_variant",
    "make_actor",
    "make_attack_defend_modules",
    "make_cimorl_modules",
    "make_critic",
    "make_flat_modules",
    "make_modules",
    "make_resource_modules",
    "make_weight_sampler",
    "normalise_embedding",
]
