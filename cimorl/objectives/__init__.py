"""Multi-objective learning signals (paper Sec. III, IV-B, V), one file per part as in TorchRL.

* :mod:`cimorl.objectives.scalarisation`: augmented Tchebycheff utility (Eq. (3), Eq. (4)),
  normalised deviation from the utopia (Eq. (8)), linear scalarisation, the worst weighted
  objective ``j_max``;
* :mod:`cimorl.objectives.pareto`: the Pareto archive (front, utopia, fixed weight set ``w*``,
  assignment, projection, regret) and the plain helpers it is built from;
* :mod:`cimorl.objectives.value`: :class:`VectorGAE`, the vector advantage estimator;
* :mod:`cimorl.objectives.ppo`: :class:`MultiObjectivePPOLoss`, the PPO-clip loss the two below
  share (policy, expert, entropy and critic terms), with its keys in
  :mod:`cimorl.objectives.ppo_keys` and its per-sample terms in :mod:`cimorl.objectives.ppo_terms`;
* :mod:`cimorl.objectives.cimorl`: :class:`CIMORLLoss`; :mod:`cimorl.objectives.momappo`:
  :class:`MOMAPPOLoss`;
* :mod:`cimorl.objectives.momix`: :class:`MOMixLoss`, MO-MIX's TD loss on the mixed Q-vector;
* :mod:`cimorl.objectives.utils`: :func:`archive_values` (insert a batch's values into an
  archive) and :func:`keep_out_of_state_dict` (save a loss without the shared archive).

Sign conventions: returns and values are maximised, the Tchebycheff utility is maximised, the
normalised deviation and the regret are minimised (both ``>= 0``). See ``docs/objectives.md``.
"""

from __future__ import annotations

from cimorl.objectives.cimorl import CIMORLLoss
from cimorl.objectives.momappo import MOMAPPOLoss
from cimorl.objectives.momix import MOMixLoss
from cimorl.objectives.pareto import (
    ParetoArchive,
    crowding_distance,
    non_dominated,
    uniform_simplex,
)
from cimorl.objectives.ppo import MultiObjectivePPOLoss
from cimorl.objectives.scalarisation import (
    deviation_scale,
    linear_scalarisation,
    normalised_deviation,
    objective_deviation,
    tchebycheff_scalarisation,
    worst_objective,
)
from cimorl.objectives.utils import archive_values, keep_out_of_state_dict
from cimorl.objectives.value import VectorGAE

__all__ = [
    "CIMORLLoss",
    "MOMAPPOLoss",
    "MOMixLoss",
    "MultiObjectivePPOLoss",
    "ParetoArchive",
    "VectorGAE",
    "archive_values",
    "crowding_distance",
    "deviation_scale",
    "keep_out_of_state_dict",
    "linear_scalarisation",
    "non_dominated",
    "normalised_deviation",
    "objective_deviation",
    "tchebycheff_scalarisation",
    "uniform_simplex",
    "worst_objective",
]
