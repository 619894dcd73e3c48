"""Closed-loop stability certificate of Sec. VI (Theorem 2) for the model this library implements.

The closed loop is two subsystems: the agents (double integrators under the PD law of the
Appendix, driven by the policy's position reference) and the weight dynamics (the ``x2`` state of
Eq. (7), driven by the embedding Ξ of the agents' observations). Theorem 2 calls the loop
contracting when the product of the two contraction rates exceeds the product of the two coupling
gains. :func:`certify` computes every factor from the current parameters of a
:class:`~cimorl.modules.CIMORLModules` and returns a :class:`StabilityCertificate`.

What is certified, in which norms, and where it departs from the printed theorem (the ``x2``
rate is the ∞-norm rate ``min_k tau_k``, ``x1`` and the state attention ``So_x`` are inputs, the
PD rate is measured in the metric ``M`` and the policy's own feedback through the observations
is charged to the agents): ``docs/stability.md``.
"""

from __future__ import annotations

from cimorl.stability.certificate import (
    Region,
    StabilityCertificate,
    certify,
    encoder_scores,
    measure_region,
)
from cimorl.stability.lipschitz import (
    EncoderBound,
    deepset_lipschitz,
    encoder_lipschitz,
    leaf_motion,
    mlp_lipschitz,
    normalisation_lipschitz,
    observation_lipschitz,
    policy_feature_lipschitz,
    policy_weight_lipschitz,
    spectral_norm,
)
from cimorl.stability.rates import (
    EPSILON,
    PDRate,
    contraction_metric,
    embedding_coupling,
    pd_contraction_rate,
    pd_system_matrix,
    small_gain_rate,
    weight_contraction_rate,
    weight_output_lipschitz,
)

__all__ = [
    "EPSILON",
    "EncoderBound",
    "PDRate",
    "Region",
    "StabilityCertificate",
    "certify",
    "contraction_metric",
    "deepset_lipschitz",
    "embedding_coupling",
    "encoder_lipschitz",
    "encoder_scores",
    "leaf_motion",
    "measure_region",
    "mlp_lipschitz",
    "normalisation_lipschitz",
    "observation_lipschitz",
    "pd_contraction_rate",
    "pd_system_matrix",
    "policy_feature_lipschitz",
    "policy_weight_lipschitz",
    "small_gain_rate",
    "spectral_norm",
    "weight_contraction_rate",
    "weight_output_lipschitz",
]
