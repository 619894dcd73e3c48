"""SearchTree (MONTS's tree): expansion bookkeeping, the backed-up returns, the root's policy."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from cimorl.experts.tree import NO_CHILD, ROOT_INDEX, SearchTree

E, M, B, N, K, DIM = 2, 5, 2, 1, 2, 3


def make_tree() -> SearchTree:
    root = TensorDict({"pos": torch.tensor([[0.0], [10.0]])}, batch_size=[E])
    return SearchTree.from_root(
        root, ["agents"], num_nodes=M, branching=B, agents=N, objectives=K, action_dim=DIM
    )


def expand(tree, parent, where, value):
    """A child of ``parent`` holding ``pos = value`` and reward/action filled with ``value``."""
    state = TensorDict({"pos": value.view(E, 1)}, batch_size=[E])
    reward = {"agents": value.view(E, 1, 1).expand(E, N, K).clone()}
    action = {"agents": value.view(E, 1, 1).expand(E, N, DIM).clone()}
    return tree.add_child(parent, where, state, torch.zeros(E, dtype=torch.bool), reward, action)


def test_a_new_tree_holds_only_its_root():
    tree = make_tree()
    assert tree.batch_size == (E,) and tree.state.batch_size == (E, M)
    assert (tree.children == NO_CHILD).all() and (tree.num_children == 0).all()
    assert (tree.next_node == ROOT_INDEX + 1).all() and (tree.visits == 0).all()
    assert (tree.state["pos"][1] == 10.0).all()  # every node starts as a copy of the root
    assert tree["visits"] is tree.visits  # a field by name
    assert tree[1].batch_size == () and tree[1].visits.shape == (M,)  # else the env batch


def test_children_fill_the_slots_in_order_and_only_where_asked():
    tree = make_tree()
    root = torch.full((E,), ROOT_INDEX)
    first = expand(tree, root, torch.tensor([True, True]), torch.tensor([1.0, 2.0]))
    second = expand(tree, root, torch.tensor([True, False]), torch.tensor([3.0, 4.0]))
    assert first.tolist() == [1, 1] and second.tolist() == [2, 2]
    assert tree.next_node.tolist() == [3, 2]  # env 1 did not expand the second time
    assert tree.children[:, ROOT_INDEX].tolist() == [[1, 2], [1, NO_CHILD]]
    assert tree.num_children[:, ROOT_INDEX].tolist() == [2, 1]
    assert tree.expandable(root).tolist() == [False, True]
    assert tree.state["pos"][:, 1:3, 0].tolist() == [[1.0, 3.0], [2.0, 10.0]]
    assert tree.node_state(first)["pos"].squeeze(-1).tolist() == [1.0, 2.0]
    assert tree.edge_action["agents"][0, 2].eq(3.0).all()


def test_backup_adds_the_discounted_return_through_each_edge():
    tree = make_tree()
    root = torch.full((E,), ROOT_INDEX)
    everywhere = torch.ones(E, dtype=torch.bool)
    one = expand(tree, root, everywhere, torch.tensor([1.0, 1.0]))
    two = expand(tree, one, everywhere, torch.tensor([2.0, 2.0]))
    alive = torch.ones(E, dtype=torch.bool)
    rewards = []
    for node in (one, two):
        step, alive = tree.enter(node, alive)
        rewards.append(step)
    leaf = {"agents": torch.full((E, N, K), 4.0)}
    tree.backup([one, two], rewards, leaf, alive, 0.5)
    # node two: 2 + 0.5 * 4 = 4; node one: 1 + 0.5 * 4 = 3; the root gets a visit only
    assert tree.value_sum["agents"][:, 2].eq(4.0).all()
    assert tree.value_sum["agents"][:, 1].eq(3.0).all()
    assert tree.value_sum["agents"][:, ROOT_INDEX].eq(0.0).all()
    assert tree.visits[0, :3].tolist() == [1.0, 1.0, 1.0]


def test_a_terminal_node_ends_the_walks_rewards_and_leaf_value():
    tree = make_tree()
    root = torch.full((E,), ROOT_INDEX)
    state = TensorDict({"pos": torch.zeros(E, 1)}, batch_size=[E])
    reward = {"agents": torch.ones(E, N, K)}
    action = {"agents": torch.zeros(E, N, DIM)}
    everywhere = torch.ones(E, dtype=torch.bool)
    one = tree.add_child(root, everywhere, state, torch.tensor([True, False]), reward, action)
    two = tree.add_child(one, everywhere, state, torch.zeros(E, dtype=torch.bool), reward, action)
    alive = torch.ones(E, dtype=torch.bool)
    rewards = []
    for node in (one, two):
        step, alive = tree.enter(node, alive)
        rewards.append(step)
    assert alive.tolist() == [False, True]
    tree.backup([one, two], rewards, {"agents": torch.full((E, N, K), 10.0)}, alive, 1.0)
    # env 0 entered a terminal node first: its reward counts, nothing after it does
    assert tree.value_sum["agents"][:, 1, 0, 0].tolist() == [1.0, 12.0]


def test_the_root_policy_weighs_real_children_by_their_visits():
    tree = make_tree()
    root = torch.full((E,), ROOT_INDEX)
    expand(tree, root, torch.tensor([True, True]), torch.tensor([1.0, 2.0]))
    expand(tree, root, torch.tensor([True, False]), torch.tensor([3.0, 4.0]))
    tree.visits[:, 1:3] = torch.tensor([[1.0, 3.0], [2.0, 5.0]])  # env 1's slot 2 is no child
    omega, actions = tree.root_policy()
    torch.testing.assert_close(omega, torch.tensor([[0.25, 0.75], [1.0, 0.0]]))
    assert actions["agents"].shape == (E, B, N, DIM) and actions["agents"][0, 1].eq(3.0).all()


def test_mean_values_divide_by_the_given_visits():
    tree = make_tree()
    tree.value_sum["agents"][:, 1] = 6.0
    kids = torch.tensor([[1, 1], [1, 1]])
    q = tree.mean_values(kids, torch.tensor([[2.0, 3.0], [1.0, 6.0]]))["agents"]
    assert q[..., 0, 0].tolist() == [[3.0, 2.0], [6.0, 1.0]]
    assert tree.visits_of(kids).shape == (E, B)
