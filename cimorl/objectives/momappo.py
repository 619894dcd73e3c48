"""MOMAPPO (MOMAland's baseline) and MOMAPPO-TS: MAPPO on the linear scalarisation.

:class:`MOMAPPOLoss` is :class:`~cimorl.objectives.ppo.MultiObjectivePPOLoss` whose scalarisation
hook is the linear sum of the weighted vector advantage; the expert term of the paper's Eq. (12) turns it into
MOMAPPO-TS. There is no weight distribution and no archive: an app that keeps a front of the
training values calls :func:`~cimorl.objectives.archive_values` itself.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor

from cimorl.objectives.ppo import MultiObjectivePPOLoss
from cimorl.objectives.scalarisation import linear_scalarisation

__all__ = ["MOMAPPOLoss"]


class MOMAPPOLoss(MultiObjectivePPOLoss):
    """MOMAPPO (MOMAland's baseline): MAPPO on the linear scalarisation of the vector advantage.

    The weights ``w`` are an input: the caller writes them into ``(g, "weights")`` from a fixed set
    (one weight per env and episode, e.g. the rows of ``ParetoArchive.weights`` or equally spaced
    points), and the actor and critic are conditioned on them. The team advantage is::

        A_team = sum_j sum_i w_ji A_ji = linear_scalarisation(w, A, agents=True)

    which, for weights constant over an episode, is exactly the GAE of the linearised team reward
    ``sum_j w_j . r_j`` with the linearised critic (GAE is linear in rewards and values). Every
    other entry (``loss_policy``, the optional ``loss_expert`` that makes MOMAPPO-TS,
    ``loss_entropy``, ``loss_critic`` on all ``K`` objectives) is that of
    :class:`MultiObjectivePPOLoss`, and so are the constructor's arguments (``actor_network``,
    ``critic_network``, ``encoder``, ``group``, ``clip_epsilon``, ``entropy_coeff``,
    ``critic_coeff``, ``expert_coeff``, ``alpha``, ``use_expert``, ``normalize_advantage``,
    ``loss_critic_type``, ``reduction``); there is no weight distribution and no
    ``loss_weights``.

    Examples:
        >>> import torch
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.modules import make_resource_modules
        >>> from cimorl.objectives import MOMAPPOLoss, uniform_simplex
        >>> from torchrl.envs import TransformedEnv
        >>> _ = torch.manual_seed(0)
        >>> env = ResourceAssignmentEnv(num_envs=2, seed=0, max_steps=4)
        >>> m = make_resource_modules(env)
        >>> env = TransformedEnv(env, m.env_transforms())
        >>> fixed = uniform_simplex(2, 6, torch.Generator().manual_seed(0))  # one w per env
        >>> def policy(td):  # encoder -> fixed weights -> actor
        ...     td = m.encoder(td)
        ...     td["agents", "weights"] = fixed[:, None].expand(2, 5, 6)
        ...     return m.actor(td)
        >>> with torch.no_grad():
        ...     rollout = env.rollout(4, policy)
        >>> loss = MOMAPPOLoss.from_modules(m)
        >>> out = loss(rollout)  # computes the vector GAE itself (the rollout is [*B, T])
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_critic', 'loss_entropy', 'loss_policy']
        >>> loss.tensor_keys.value  # the keys the app reads, under the group
        ('agents', 'state_value')
    """

    @classmethod
    def from_modules(cls, modules: Any, **kwargs: Any) -> MOMAPPOLoss:
        """Build the loss from a :class:`~cimorl.modules.CIMORLModules` (its actor, critic, encoder).

        Args:
            modules: has ``actor``, ``critic``, ``encoder`` and ``group``.
            **kwargs: further options of :class:`MOMAPPOLoss`.
        """
        kwargs.setdefault("group", modules.group)
        return cls(modules.actor, modules.critic, encoder=modules.encoder, **kwargs)

    def _scalarise(
        self, advantage: Tensor, value: Tensor, weights: Tensor, mask: Tensor | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        if mask is not None:
            weights = weights * mask.unsqueeze(-1)
        return linear_scalarisation(weights, advantage, agents=True), {}
