"""Hierarchical leadership networks: Table 1, automatic trees, loss of a vehicle."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from columba.planner.mission.schema import HierarchyEdge, SwarmSpec
from columba.planner.swarm.hierarchy import Hierarchy


def _transitive(h: Hierarchy) -> bool:
    return all(set(h.leaders[le]) <= set(h.leaders[v]) for v in h.ids for le in h.leaders[v])


def test_table1_is_the_papers_network() -> None:
    h = Hierarchy.table1()
    assert h.leaders[1] == ()
    assert {v: set(h.leaders[v]) for v in (2, 3, 4)} == {2: {1}, 3: {1}, 4: {1}}
    assert set(h.leaders[5]) == {1, 2} and set(h.leaders[6]) == {1, 3} and set(h.leaders[7]) == {1, 4}
    assert set(h.leaders[8]) == {1, 2, 5} and set(h.leaders[9]) == {1, 3, 6} and set(h.leaders[10]) == {1, 4, 7}
    assert [h.level[v] for v in range(1, 11)] == [0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert _transitive(h)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 400), st.integers(1, 5))
def test_auto_hierarchy_is_a_transitive_tree_with_one_top(n: int, b: int) -> None:
    ids = list(range(1, n + 1))
    h = Hierarchy.auto(ids, branching=b)
    assert h.ids == tuple(ids) and h.top == (1,)
    assert _transitive(h)
    for v in ids[1:]:
        assert 1 in h.leaders[v]
        assert h.level[v] == len(h.leaders[v])  # a chain of ancestors
        assert all(h.level[le] < h.level[v] for le in h.leaders[v])
    if b > 1:
        assert max(h.level.values()) <= n.bit_length()  # logarithmic depth


def test_auto_starts_like_table1() -> None:
    h = Hierarchy.auto(range(1, 11))
    assert all(h.leaders[v] == (1,) for v in (2, 3, 4))


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 60), st.data())
def test_losing_any_vehicle_keeps_a_transitive_network_with_one_top(n: int, data: st.DataObject) -> None:
    h = Hierarchy.auto(range(1, n + 1))
    lost = data.draw(st.integers(1, n))
    g = h.without(lost)
    assert lost not in g.ids and len(g.ids) == n - 1
    assert all(lost not in ls for ls in g.leaders.values())
    assert _transitive(g) and len(g.top) == 1
    # a follower of a surviving leader still follows it
    for v in g.ids:
        assert set(h.leaders[v]) - {lost} <= set(g.leaders[v])


def test_losing_the_top_leader_promotes_a_first_level_follower() -> None:
    g = Hierarchy.table1().without(1)
    assert g.top == (2,)
    assert set(g.leaders[3]) == {2} and set(g.leaders[9]) == {2, 3, 6}
    assert set(g.leaders[5]) == {2} and g.level[5] == 1
    g2 = g.without(2).without(3)
    assert len(g2.top) == 1 and _transitive(g2)


def test_from_spec_presets_and_explicit_edges() -> None:
    assert Hierarchy.from_spec(SwarmSpec(count=10, hierarchy="table1")) == Hierarchy.table1()
    assert Hierarchy.from_spec(SwarmSpec(count=5, hierarchy="none")).top == (1, 2, 3, 4, 5)
    assert Hierarchy.from_spec(SwarmSpec(count=7)) == Hierarchy.auto(range(1, 8))
    edges = [HierarchyEdge(vehicle=2, leaders=[1]), HierarchyEdge(vehicle=3, leaders=[2])]
    h = Hierarchy.from_spec(SwarmSpec(count=3, hierarchy=edges))
    assert set(h.leaders[3]) == {1, 2} and h.level[3] == 2


def test_a_cycle_is_rejected() -> None:
    edges = [HierarchyEdge(vehicle=1, leaders=[2]), HierarchyEdge(vehicle=2, leaders=[1])]
    with pytest.raises(ValueError, match="cycle"):
        Hierarchy.from_spec(SwarmSpec(count=2, hierarchy=edges))


@settings(max_examples=80, deadline=None)
@given(st.integers(2, 60), st.integers(1, 4), st.data())
def test_losing_many_at_once_is_losing_them_one_by_one(n: int, branching: int, data) -> None:
    ids = list(range(1, n + 1))
    h = Hierarchy.table1() if n == 10 and branching == 3 else Hierarchy.auto(ids, branching=branching)
    lost = data.draw(st.sets(st.sampled_from(ids), max_size=n - 1))
    chained = h
    for j in sorted(lost):
        chained = chained.without(j)
    once = h.without_all(lost | {n + 100})  # a vehicle not in the network is ignored
    assert once.leaders == chained.leaders and once.level == chained.level
