"""Hierarchical leadership networks of pigeon flocks (paper section 4.1, Table 1).

A :class:`Hierarchy` maps every vehicle (MAVLink sysid) to its *transitive* leader set:
a follower also follows its leaders' leaders.  ``level`` is 0 for a vehicle without
leaders (the top leader) and ``1 + max(level of its leaders)`` otherwise.

Presets:

* :meth:`Hierarchy.table1` -- the paper's 10-vehicle network: 1 leads everyone; 2, 3, 4
  are first-level followers; 5, 6, 7 follow 2, 3, 4; 8, 9, 10 follow 5, 6, 7.
* :meth:`Hierarchy.auto` -- any swarm size: a complete ``branching``-ary tree over the
  vehicles in ascending sysid order (breadth first).  Vehicle ``k`` (0-based position)
  has parent ``(k - 1) // branching``; its leader set is the chain of ancestors up to the
  root, so leader sets have ``ceil(log_b N)`` members at most and levels grow as
  ``log_b N``.  With ``branching = 3`` the first four vehicles of any swarm look like
  Table 1's top (1 leads 2, 3, 4).
* :meth:`Hierarchy.none` -- no leaders at all (every vehicle is level 0).

:meth:`Hierarchy.without` rebuilds the network when a vehicle is lost: the lost vehicle
is removed from every leader set (its followers keep its own leaders, so they are
re-attached one level up); if it was a top leader, the orphaned vehicle with the lowest
level (then lowest sysid) is promoted and the other orphans -- with all their followers
-- are placed under it.  Transitivity is preserved.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from columba.planner.mission.schema import SwarmSpec


def _closure(direct: Mapping[int, Iterable[int]]) -> dict[int, frozenset[int]]:
    """Transitive closure of ``direct`` leader relations; raises on a cycle."""
    direct = {v: frozenset(ls) for v, ls in direct.items()}
    result: dict[int, frozenset[int]] = {}
    visiting: set[int] = set()

    def visit(v: int) -> frozenset[int]:
        if v in result:
            return result[v]
        if v in visiting:
            raise ValueError(f"hierarchy has a cycle through vehicle {v}")
        visiting.add(v)
        acc: set[int] = set()
        for le in direct.get(v, frozenset()):
            if le == v:
                raise ValueError(f"vehicle {v} cannot lead itself")
            acc.add(le)
            acc |= visit(le)
        visiting.discard(v)
        result[v] = frozenset(acc)
        return result[v]

    for v in list(direct):
        visit(v)
    return result


@dataclass(frozen=True)
class Hierarchy:
    """Transitive leader sets and levels, keyed by sysid."""

    leaders: dict[int, tuple[int, ...]]
    level: dict[int, int]

    # ------------------------------------------------------------ building
    @classmethod
    def from_leaders(cls, leaders: Mapping[int, Iterable[int]]) -> "Hierarchy":
        """From (possibly non-transitive) leader lists; every named vehicle is included."""
        ids = set(leaders)
        for ls in leaders.values():
            ids |= set(ls)
        full = _closure({v: leaders.get(v, ()) for v in ids})
        level: dict[int, int] = {}

        def lvl(v: int) -> int:
            if v not in level:
                level[v] = 0 if not full[v] else 1 + max(lvl(le) for le in full[v])
            return level[v]

        for v in sorted(ids):
            lvl(v)
        ordered = {v: tuple(sorted(full[v], key=lambda le: (level[le], le))) for v in sorted(ids)}
        return cls(ordered, {v: level[v] for v in sorted(ids)})

    @classmethod
    def table1(cls) -> "Hierarchy":
        """The paper's Table 1 (10 vehicles)."""
        return cls.from_leaders(
            {1: (), 2: (1,), 3: (1,), 4: (1,), 5: (1, 2), 6: (1, 3), 7: (1, 4),
             8: (1, 2, 5), 9: (1, 3, 6), 10: (1, 4, 7)}
        )

    @classmethod
    def auto(cls, ids: Iterable[int], branching: int = 3) -> "Hierarchy":
        """A breadth-first ``branching``-ary tree over ``ids`` (ascending)."""
        if branching < 1:
            raise ValueError("branching must be at least 1")
        order = sorted(int(i) for i in ids)
        parent = {order[k]: (order[(k - 1) // branching],) for k in range(1, len(order))}
        if order:
            parent[order[0]] = ()
        return cls.from_leaders(parent)

    @classmethod
    def none(cls, ids: Iterable[int]) -> "Hierarchy":
        return cls.from_leaders({int(i): () for i in ids})

    @classmethod
    def from_spec(cls, swarm: "SwarmSpec", ids: Iterable[int] | None = None) -> "Hierarchy":
        """The hierarchy a mission's ``[swarm]`` asks for, over ``ids`` (default 1..count).

        An explicit edge list names direct leaders; vehicles it does not mention have
        no leaders.
        """
        ids = list(range(1, swarm.count + 1)) if ids is None else sorted(int(i) for i in ids)
        kind = swarm.hierarchy
        if kind == "auto":
            return cls.auto(ids)
        if kind == "none":
            return cls.none(ids)
        if kind == "table1":
            if ids != list(range(1, 11)):
                raise ValueError("hierarchy 'table1' needs vehicles 1..10")
            return cls.table1()
        direct: dict[int, tuple[int, ...]] = {i: () for i in ids}
        for edge in kind:
            direct[edge.vehicle] = tuple(edge.leaders)
        unknown = sorted({le for ls in direct.values() for le in ls} - set(ids))
        if unknown:
            raise ValueError(f"hierarchy names vehicle {unknown[0]} which is not in the swarm")
        return cls.from_leaders(direct)

    # ------------------------------------------------------------ queries
    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(sorted(self.leaders))

    @property
    def top(self) -> tuple[int, ...]:
        """Vehicles without leaders."""
        return tuple(v for v in self.ids if not self.leaders[v])

    def followers(self, sysid: int) -> tuple[int, ...]:
        """Vehicles that (transitively) follow ``sysid``."""
        return tuple(v for v in self.ids if sysid in self.leaders[v])

    # ------------------------------------------------------------ loss
    def without(self, sysid: int) -> "Hierarchy":
        """The network after losing ``sysid`` (see the module docstring)."""
        if sysid not in self.leaders:
            raise KeyError(f"vehicle {sysid} is not in the hierarchy")
        orphans = [v for v in self.ids if v != sysid and self.leaders[v] == (sysid,)]
        sets = {v: set(ls) - {sysid} for v, ls in self.leaders.items() if v != sysid}
        if not self.leaders[sysid] and orphans:
            new_top = min(orphans, key=lambda v: (self.level[v], v))
            for o in orphans:
                if o == new_top:
                    continue
                for v in (o, *self.followers(o)):
                    if v in sets:
                        sets[v].add(new_top)
        return Hierarchy.from_leaders(sets)

    def without_all(self, lost: Iterable[int]) -> "Hierarchy":
        """The network after losing every vehicle of ``lost`` (those in it), one after
        the other in ascending sysid order: the same network as chaining
        :meth:`without`, built once (a swarm that loses many vehicles at once -- a
        whole agent process gone silent -- must not rebuild it once per vehicle)."""
        gone = sorted(set(int(j) for j in lost) & set(self.leaders))
        if not gone:
            return self
        sets = {v: set(ls) for v, ls in self.leaders.items()}
        for j in gone:
            # orphans had j as their only leader: level 1 under a top leader j
            orphans = sorted(v for v, ls in sets.items() if v != j and ls == {j})
            was_top = not sets[j]
            del sets[j]
            for ls in sets.values():
                ls.discard(j)
            if was_top and orphans:
                new_top = orphans[0]
                for o in orphans[1:]:
                    for v, ls in sets.items():
                        if v == o or o in ls:
                            ls.add(new_top)
        return Hierarchy.from_leaders(sets)

    def to_dict(self) -> dict[str, list[int]]:
        return {str(v): list(ls) for v, ls in self.leaders.items()}
