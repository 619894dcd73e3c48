"""The search tree of MONTS: every per-node tensor of a batched search in one named type.

Laid out like DeepMind's mctx ``Tree``: preallocated tensors batched over envs, nodes addressed
by an integer index, the root at :data:`ROOT_INDEX`, and the quantities of the edge *into* a node
(its reward, the action that created it) stored on that node. The operations of the search
(expanding, reading children, backing up) are small methods, so that :class:`~cimorl.experts.MONTS`
reads as Alg. 1 of the CIMORL paper and loops only over simulations and depth.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase, tensorclass

__all__ = ["NO_CHILD", "ROOT_INDEX", "SearchTree"]

#: index of the root of every tree (each simulation starts there)
ROOT_INDEX = 0
#: what an unused child slot holds: the root's index, since the root is nobody's child (slots at
#: and beyond ``num_children`` are never read as children)
NO_CHILD = ROOT_INDEX


@tensorclass
class SearchTree:
    """One search tree per env, batch ``[E]``, of ``M`` preallocated nodes with ``b`` child slots.

    Per group ``g`` of ``N`` agents, ``K`` objectives and actions of size ``dim``:

    Attributes:
        state: the scenario state of every node, a TensorDict ``[E, M]`` (node ``ROOT_INDEX``:
            the root state; unused nodes hold copies of it).
        visits: ``N(n)`` ``[E, M]`` float, walks through node ``n`` (the root: one per
            simulation).
        children: ``[E, M, b]`` long, the indices of each node's children in creation order;
            slots ``>= num_children`` hold :data:`NO_CHILD`.
        num_children: ``[E, M]`` long, children created so far (``<= b``).
        terminal: ``[E, M]`` bool, whether the node's state is terminal (walks stop counting
            rewards and values after it).
        value_sum: ``V(n)``, TensorDict ``{g: [E, M, N, K]}``, the sum of the discounted vector
            returns backed up through the edge into ``n`` (``V(n) / N(n)`` is its mean ``Q(n)``).
        edge_reward: TensorDict ``{g: [E, M, N, K]}``, the reward of the transition into ``n``.
        edge_action: TensorDict ``{g: [E, M, N, dim]}``, the (joint) action that created ``n``.
        next_node: ``[E]`` long, the first unused node index.

    ``tree["visits"]`` reads a field by name (as the per-field mapping MONTS exposed before);
    any other index selects trees along the env batch.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> root = TensorDict({"pos": torch.zeros(2, 3, 2)}, batch_size=[2])
        >>> tree = SearchTree.from_root(root, ["agents"], num_nodes=5, branching=2, agents=3,
        ...                         objectives=2, action_dim=2)
        >>> tree.children.shape, tree.value_sum["agents"].shape
        (torch.Size([2, 5, 2]), torch.Size([2, 5, 3, 2]))
        >>> tree.expandable(torch.zeros(2, dtype=torch.long))
        tensor([True, True])
    """

    state: TensorDict
    visits: torch.Tensor
    children: torch.Tensor
    num_children: torch.Tensor
    terminal: torch.Tensor
    value_sum: TensorDict
    edge_reward: TensorDict
    edge_action: TensorDict
    next_node: torch.Tensor

    @classmethod
    def from_root(
        cls,
        root: TensorDictBase,
        groups: Sequence[str],
        *,
        num_nodes: int,
        branching: int,
        agents: int,
        objectives: int,
        action_dim: int,
    ) -> SearchTree:
        """Trees holding only their root ``root[e]`` (batch ``[E]``), every other node unused."""
        e, m, dev = root.shape[0], num_nodes, root.device

        def per_group(*feature: int) -> TensorDict:
            return TensorDict(
                {g: torch.zeros(e, m, *feature, device=dev) for g in groups},
                batch_size=[e, m],
                device=dev,
            )

        return cls(
            state=root.unsqueeze(1).expand(e, m).clone(),
            visits=torch.zeros(e, m, device=dev),
            children=torch.full((e, m, branching), NO_CHILD, dtype=torch.long, device=dev),
            num_children=torch.zeros(e, m, dtype=torch.long, device=dev),
            terminal=torch.zeros(e, m, dtype=torch.bool, device=dev),
            value_sum=per_group(agents, objectives),
            edge_reward=per_group(agents, objectives),
            edge_action=per_group(agents, action_dim),
            next_node=torch.full((e,), ROOT_INDEX + 1, dtype=torch.long, device=dev),
            batch_size=[e],
            device=dev,
        )

    def __getitem__(
        self, index: str | int | slice | torch.Tensor | tuple
    ) -> torch.Tensor | TensorDict | SearchTree:
        """A field by name (``tree["visits"]``), else the trees at ``index`` of the env batch."""
        if isinstance(index, str):
            return self.get(index)
        return type(self).from_tensordict(self.to_tensordict()[index])

    @property
    def branching(self) -> int:
        """``b``, the child slots of a node."""
        return self.children.shape[-1]

    def node_state(self, node: torch.Tensor) -> TensorDictBase:
        """The state of node ``node[e]`` of every tree ``[E]``."""
        return self.state[_envs(node), node]

    def expandable(self, node: torch.Tensor) -> torch.Tensor:
        """``[E]`` bool: whether node ``node[e]`` has fewer than ``b`` children."""
        return self.num_children[_envs(node), node] < self.branching

    def add_child(
        self,
        parent: torch.Tensor,
        where: torch.Tensor,
        state: TensorDictBase,
        terminal: torch.Tensor,
        reward: Mapping[str, torch.Tensor],
        action: Mapping[str, torch.Tensor],
    ) -> torch.Tensor:
        """Expand: in the trees where ``where`` ``[E]``, a new child of ``parent[e]`` holding
        ``state``, ``terminal``, the edge's ``reward`` and ``action`` (all ``[E, ...]``, read where
        ``where``).

        Returns:
            ``[E]`` the new nodes' indices (the next unused node where not ``where``).
        """
        new = self.next_node
        ex, slot = _envs(new)[where], new[where]
        self.state[ex, slot] = state[where]
        self.terminal[ex, slot] = terminal[where]
        edge_reward, edge_action, num_children = (
            self.edge_reward,
            self.edge_action,
            self.num_children,
        )
        for g in edge_reward.keys():
            edge_reward[g][ex, slot] = reward[g][where]
            edge_action[g][ex, slot] = action[g][where]
        owner = parent[where]
        self.children[ex, owner, num_children[ex, owner]] = slot
        num_children[ex, owner] += 1
        self.next_node = new + where.long()
        return new

    def children_of(self, node: torch.Tensor) -> torch.Tensor:
        """``[E, b]`` the child slots of node ``node[e]`` (real children where it is full)."""
        return self.children[_envs(node), node]

    def visits_of(self, nodes: torch.Tensor) -> torch.Tensor:
        """``N`` of ``nodes`` ``[E, ...]`` (indices into each env's tree)."""
        envs = _envs(nodes).view(-1, *(1,) * (nodes.ndim - 1))
        return self.visits[envs, nodes]

    def mean_values(self, nodes: torch.Tensor, visits: torch.Tensor) -> dict[str, torch.Tensor]:
        """``Q = V / N`` ``{g: [E, c, N, K]}`` of ``nodes`` ``[E, c]``, given their (floored)
        ``visits`` ``[E, c]``."""
        envs = _envs(nodes).unsqueeze(-1)
        return {
            g: self.value_sum[g][envs, nodes] / visits[..., None, None]
            for g in self.value_sum.keys()
        }

    def enter(
        self, node: torch.Tensor, alive: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """A walk's step into ``node`` ``[E]``: the edge rewards (zero where the walk ended at a
        terminal node, ``alive`` false) and whether the walk is alive after the step."""
        envs, edge_reward = _envs(node), self.edge_reward
        live = alive.view(-1, 1, 1).to(self.visits.dtype)
        rewards = {g: edge_reward[g][envs, node] * live for g in edge_reward.keys()}
        return rewards, alive & ~self.terminal[envs, node]

    def backup(
        self,
        path: Sequence[torch.Tensor],
        rewards: Sequence[Mapping[str, torch.Tensor]],
        leaf: Mapping[str, torch.Tensor],
        alive: torch.Tensor,
        gamma: float,
    ) -> None:
        """Back up one walk: every node ``path[d]`` ``[E]`` (below the root) adds the discounted
        return through its incoming edge, ``Σ_{i≥d} γ^{i-d} rw_i + γ^{D-d} V(leaf)`` (the leaf
        value zero where the walk ended at a terminal node), and a visit; the root a visit.

        Args:
            path: the nodes entered at depths ``0 .. D-1``.
            rewards: the edge rewards ``{g: [E, N, K]}`` of those steps (:meth:`enter`).
            leaf: the critic's values ``{g: [E, N, K]}`` at the last node.
            alive: ``[E]`` whether the walk reached the leaf without a terminal node.
            gamma: the discount.
        """
        visits, value_sum = self.visits, self.value_sum
        envs, live = _envs(alive), alive.view(-1, 1, 1).to(visits.dtype)
        ret = {g: v * live for g, v in leaf.items()}
        for depth in reversed(range(len(path))):
            through = path[depth]
            for g in ret:
                ret[g] = rewards[depth][g] + gamma * ret[g]
                value_sum[g][envs, through] += ret[g]
            visits[envs, through] += 1.0
        visits[:, ROOT_INDEX] += 1.0

    def root_policy(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """GetDistribution's inputs: the root children's visit shares ``omega`` ``[E, b]`` (zero
        on empty slots) and the actions that created them ``{g: [E, b, N, dim]}``."""
        kids = self.children[:, ROOT_INDEX]  # [E, b]
        envs = _envs(kids).unsqueeze(-1)
        real = (
            torch.arange(self.branching, device=kids.device)
            < self.num_children[:, ROOT_INDEX, None]
        )
        counts = torch.where(
            real, self.visits[envs, kids], torch.zeros_like(kids, dtype=self.visits.dtype)
        )
        omega = counts / counts.sum(-1, keepdim=True).clamp_min(1.0)
        return omega, {g: a[envs, kids] for g, a in self.edge_action.items()}


def _envs(like: torch.Tensor) -> torch.Tensor:
    """``0 .. E-1`` on ``like``'s device, ``like`` a per-env tensor ``[E, ...]``: the env half of
    every advanced index into the trees."""
    return torch.arange(like.shape[0], device=like.device)
