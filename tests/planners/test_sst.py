"""SST's tree and witness set: selection, pruning of inactive leaves, witnesses, growth past capacity."""

from __future__ import annotations

import numpy as np

from handplan.planners.sst import METRIC_DIM, SearchTree, Witnesses


def pose(x: float, y: float = 0.0) -> np.ndarray:
    return np.array([x, y] + [0.0] * (METRIC_DIM - 2))


def chain_tree() -> SearchTree:
    """0 -> 1 -> 2 -> 3 and 1 -> 4: node 1 has two children, 3 and 4 are leaves."""
    tree = SearchTree(pose(0.0))
    tree.add(pose(1.0), key=11, cost=1.0, parent=0, edge=("c1", 5))
    tree.add(pose(2.0), key=12, cost=2.0, parent=1, edge=("c2", 5))
    tree.add(pose(3.0), key=13, cost=3.0, parent=2, edge=("c3", 5))
    tree.add(pose(1.0, 1.0), key=14, cost=0.5, parent=1, edge=("c4", 5))
    return tree


def test_select_takes_the_cheapest_active_node_near_the_target_else_the_nearest():
    tree = chain_tree()
    # nodes 1 (cost 1.0) and 4 (cost 0.5) are within 0.6 of (1, 0.5), the start is not: the cheaper wins
    assert tree.select(pose(1.0, 0.5), radius2=0.6 ** 2) == 4
    # the start (cost 0) is within 1.2 too
    assert tree.select(pose(1.0, 0.5), radius2=1.2 ** 2) == 0
    # nothing within the radius: the nearest node
    assert tree.select(pose(3.4), radius2=0.01) == 3
    tree.active[3] = False
    assert tree.select(pose(3.4), radius2=0.01) == 2


def test_deactivating_a_leaf_removes_it_and_its_inactive_leaf_ancestors_only():
    tree = chain_tree()
    tree.active[2] = False  # an inactive inner node: it goes once its last child does
    tree.deactivate(3)
    assert not tree.is_live(3) and not tree.is_live(2)
    assert tree.is_live(1) and tree.children[1] == 1  # still holds node 4
    assert tree.live_count() == 3
    # an inactive node with children stays in the tree
    tree.deactivate(1)
    assert tree.is_live(1) and not tree.active[1]
    tree.deactivate(4)
    assert not tree.is_live(4) and not tree.is_live(1)
    # the start is never removed
    assert tree.is_live(0) and tree.live_count() == 1
    assert not tree.is_live(-1)


def test_branch_runs_from_the_start_and_edges_follow_the_nodes():
    tree = chain_tree()
    assert tree.branch(3) == [0, 1, 2, 3]
    assert tree.branch(4) == [0, 1, 4]
    assert [tree.edge[v] for v in tree.branch(3)[1:]] == [("c1", 5), ("c2", 5), ("c3", 5)]
    assert list(tree.key[tree.branch(4)]) == [0, 11, 14]


def test_witness_of_reuses_a_near_witness_and_adds_a_far_one_unrepresented():
    w = Witnesses(pose(0.0))
    assert w.representative[0] == 0
    assert w.witness_of(pose(0.05), radius2=0.1 ** 2) == 0
    far = w.witness_of(pose(5.0), radius2=0.1 ** 2)
    assert far == 1 and w.size == 2 and w.representative[far] == -1
    assert np.array_equal(w.pose[far], pose(5.0))


def test_tree_and_witnesses_grow_past_their_capacity_keeping_every_node():
    tree, witnesses = SearchTree(pose(0.0), capacity=2), Witnesses(pose(0.0), capacity=2)
    for i in range(1, 9):
        tree.add(pose(float(i)), key=i, cost=float(i), parent=i - 1, edge=(i, 1))
        witnesses.represent(witnesses.witness_of(pose(float(i)), radius2=0.25), i)
    assert tree.size == 9 and len(tree.pose) >= 9 and witnesses.size == 9
    assert tree.branch(8) == list(range(9))
    assert list(tree.cost[:9]) == [float(i) for i in range(9)]
    assert list(witnesses.representative[:9]) == list(range(9))
    assert tree.live_count() == 9 and all(tree.children[:8] == 1)
