"""Multi-objective Neural Tree Search: the expert's Gaussian from a tree.

The CIMORL paper's Sec. V and Alg. 1: Neural Tree Expansion (Rivière et al.) with the paper's
multi-objective node score (its Eq. (11)). From a privileged state, ``T`` simulations each walk
``D`` levels down a search tree. At a node with fewer than ``branching`` children a new child is
**expanded** by sampling an action from
``π(z, w)`` and stepping the scenario's pure dynamics; at a fully expanded node the walk
**selects** the child maximising ``-V_max(Q(n')) + c1 N(n)^c3 / N(n')^c2``. The leaf gets the
critic's value, and the discounted vector return is **backed up** along the path. The root's
children, weighted by their visit counts, give the mean and standard deviation of the actions
that created them: ``expert_loc``, ``expert_scale``.

The trees of a batch of envs are one :class:`~cimorl.experts.tree.SearchTree` (laid out like
DeepMind's mctx ``Tree``: preallocated per-node tensors batched over envs, each field's shape in
its docstring; ``M = 1 + T D`` nodes). The Python loops run over simulations and depth, never
over envs, nodes or children.

Readings of Alg. 1 where it cannot be implemented as printed (``docs/experts.md``):

(a) the selection maximises ``V_max(n') / N(n')`` plus the bonus, but ``V_max`` is a deviation to
    minimise (Sec. V): the walk maximises ``-V_max`` of the child's *mean* value
    ``Q(n') = V(n') / N(n')`` (the deviation of a sum of returns is not a mean of deviations);
(b) ``W(c)`` of GetDistribution is undefined: it is the (joint) action that created root child c;
(c) Backup adds ``γ^d rw[d]`` for ``i = d..D``: each node on the path accumulates the discounted
    return through its incoming edge, ``Σ_{i≥d} γ^{i-d} rw_i + γ^{D-d+1} V_φ(leaf)``;
(d) ``n_i ← n_0`` stands before the simulation loop: every simulation starts at the root;
(e) TreePolicy returns ``Expand(n)`` after a selection (two levels in one call): the walk moves
    one level per step — to the selected existing child, whose edge reward is stored — and
    expands only where a node has fewer than ``branching`` children (a fixed branching factor
    in place of NTE's progressive widening).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cimorl.experts._base import ExpertPolicy, Planner
from cimorl.experts.momppi import weighted_gaussian
from cimorl.experts.tree import ROOT_INDEX, SearchTree
from cimorl.objectives.pareto import ParetoArchive

__all__ = ["MONTS"]


class MONTS(Planner):
    """Multi-objective Neural Tree Search on a scenario's pure batched dynamics (Alg. 1).

    Args:
        scenario: the scenario core (:class:`~cimorl.envs.Scenario`).
        policies: one :class:`ExpertPolicy` per TorchRL group; with several groups the tree is
            joint (all groups act at every node) and a child's score sums the groups' ``V_max``.
        archive: the Pareto archive whose utopia, nadir and normalisation score the nodes.

    Keyword Args:
        simulations: ``T``, walks from the root per state.
        horizon: ``D``, levels per walk.
        branching: children a node may have before it is fully expanded.
        gamma: discount of the backed-up returns and of the leaf value.
        c: ``(c1, c2, c3)`` of the bonus ``c1 N(n)^c3 / N(n')^c2`` (the paper: 1.5, 0.5, 0.75).
        std_floor: smallest ``expert_scale``.
        max_states: at most this many tree nodes in memory (envs are chunked).
        risk: ``p`` of the risk-sensitive score with several groups (:meth:`Planner.team_scores`):
            each group's part of a child's score adds it.

    Examples:
        >>> import torch
        >>> from cimorl.envs import ResourceAssignmentEnv
        >>> from cimorl.modules import make_resource_modules
        >>> from cimorl.objectives import ParetoArchive
        >>> _ = torch.manual_seed(0)
        >>> env = ResourceAssignmentEnv(num_envs=2, seed=0)
        >>> m = make_resource_modules(env)
        >>> archive = ParetoArchive(6)
        >>> _ = archive.insert(torch.randn(8, 6))
        >>> expert = MONTS(env.scenario, {"agents": ExpertPolicy.from_modules(m)}, archive,
        ...                simulations=6, horizon=2, branching=2)
        >>> out = expert(env.reset()["state"], {"agents": torch.full((2, 5, 6), 1 / 6)})
        >>> out["agents", "expert_loc"].shape
        torch.Size([2, 5, 2])
        >>> expert.last_tree.visits[:, 0]  # the root: one visit per simulation
        tensor([6., 6.])
    """

    name = "MONTS"

    def __init__(
        self,
        scenario,
        policies: Mapping[str, ExpertPolicy],
        archive: ParetoArchive,
        *,
        simulations: int = 16,
        horizon: int = 5,
        branching: int = 4,
        gamma: float = 0.99,
        c: Sequence[float] = (1.5, 0.5, 0.75),
        std_floor: float = 0.05,
        max_states: int = 1 << 17,
        risk: float = 0.5,
    ) -> None:
        super().__init__(scenario, policies, archive, gamma, risk)
        self.simulations = self._check_int("simulations", simulations)
        self.horizon = self._check_int("horizon", horizon)
        self.branching = self._check_int("branching", branching)
        if len(c) != 3 or not all(float(x) >= 0.0 for x in c):
            raise ValueError(f"MONTS: c must be three numbers >= 0 (c1, c2, c3), got {c!r}")
        if not std_floor >= 0.0:
            raise ValueError(f"MONTS: std_floor must be >= 0, got {std_floor}")
        self.c1, self.c2, self.c3 = (float(x) for x in c)
        self.std_floor = float(std_floor)
        self.num_nodes = 1 + self.simulations * self.horizon
        if max_states < self.num_nodes:
            raise ValueError(
                f"MONTS: max_states ({max_states}) must hold one tree of "
                f"1 + simulations x horizon = {self.num_nodes} nodes"
            )
        self.max_states = int(max_states)
        self.per_env = self.num_nodes
        #: the last chunk's search tree, for inspection and tests (``None`` before a search)
        self.last_tree: SearchTree | None = None

    def _plan(self, state: TensorDictBase, weights: dict[str, torch.Tensor]) -> TensorDict:
        """The search from a flat batch of root states ``[E]``."""
        sc, groups = self.scenario, self.groups
        e, dev = state.shape[0], state.device
        tree = SearchTree.from_root(
            state,
            groups,
            num_nodes=self.num_nodes,
            branching=self.branching,
            agents=sc.group_size,
            objectives=sc.num_objectives,
            action_dim=sc.dim,
        )
        root_obs = sc.observation_from_state(state)
        mask = self.masks(root_obs, groups)  # agents in play at the root
        nominal = self.values(root_obs, weights) if self.adversarial else None  # v0 per group

        with set_exploration_type(ExplorationType.RANDOM):
            for _ in range(self.simulations):
                node = torch.full((e,), ROOT_INDEX, dtype=torch.long, device=dev)
                alive = torch.ones(e, dtype=torch.bool, device=dev)
                path, rewards = [], []
                for _ in range(self.horizon):
                    here = tree.node_state(node)  # [E]
                    obs = sc.observation_from_state(here)
                    # both moves for every env, kept where they apply (no branch per env)
                    actions = self.act(obs, weights)
                    new, _, _, reward = sc.transition(here, actions)
                    expand = tree.expandable(node)
                    chosen = self._select(tree, node, weights, mask, nominal)
                    created = tree.add_child(node, expand, new, sc.terminated(new), reward, actions)
                    node = torch.where(expand, created, chosen)
                    step_rewards, alive = tree.enter(node, alive)
                    rewards.append(step_rewards)
                    path.append(node)
                leaf = self.values(sc.observation_from_state(tree.node_state(node)), weights)
                tree.backup(path, rewards, leaf, alive, self.gamma)

        self.last_tree = tree
        return self._distribution(tree)

    def _select(
        self,
        tree: SearchTree,
        node: torch.Tensor,
        weights: dict[str, torch.Tensor],
        mask: dict[str, torch.Tensor],
        nominal: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``argmax_{n'} -V_max(Q(n')) + c1 N(n)^c3 / N(n')^c2`` over ``node``'s children ``[E]``.

        ``V_max`` sums the groups' :meth:`Planner.team_scores`. Only meaningful where ``node`` is
        fully expanded (every child slot is then a real child).
        """
        kids = tree.children_of(node)  # [E, b]
        n_kid = tree.visits_of(kids).clamp_min(1.0)  # [E, b]
        q = tree.mean_values(kids, n_kid)  # [E, b, N, K]
        scores = self.team_scores(
            {g: w.unsqueeze(1) for g, w in weights.items()},  # [E, 1, N, K]
            q,
            None if nominal is None else {g: v.unsqueeze(1) for g, v in nominal.items()},
            {g: mk.unsqueeze(1) for g, mk in mask.items()},
        )
        deviation = sum(scores.values())  # [E, b]
        n_here = tree.visits_of(node).clamp_min(1.0).unsqueeze(-1)  # [E, 1]
        bonus = self.c1 * n_here.pow(self.c3) / n_kid.pow(self.c2)
        best = (bonus - deviation).argmax(-1, keepdim=True)
        return kids.gather(-1, best).squeeze(-1)

    def _distribution(self, tree: SearchTree) -> TensorDict:
        """GetDistribution: the root children's actions weighted by their visit counts."""
        omega, actions = tree.root_policy()  # [E, b], {g: [E, b, N, dim]}
        e = omega.shape[0]
        out = {}
        for g in self.groups:
            loc, scale = weighted_gaussian(actions[g], omega, self.std_floor)
            out[g] = TensorDict(
                {"expert_loc": loc, "expert_scale": scale}, batch_size=(e, loc.shape[1])
            )
        return TensorDict(out, batch_size=(e,), device=omega.device)
