"""What one agent process listens to: the grid cells near its vehicles, and their leaders.

With every agent subscribed to every state, each of N agents receives N states 20 times
a second, and the router sends N^2 of them.  The law needs far less: the neighbours
within its range, and the leaders each agent follows.  So the state key space is
partitioned (:mod:`columba.gcs.protocol`): a vehicle publishes under the square grid cell
of its position, ``{prefix}/state/{cell}/{sysid}`` (``STATE_CELL_M`` = 8 m, fixed by the
protocol so that every publisher and subscriber agree whatever plan version each flies),
and a process subscribes to

* every cell within ``subscription_radius_m`` (+ a hysteresis) of each vehicle it hosts,
  the union over them: ``{prefix}/state/{cell}/**``;
* each leader its agents follow, wherever it is: ``{prefix}/state/*/{leader}``.

A 2-D grid over the plane, not arc-length cells along the tube: a vehicle before the
start, past the end, on the ground, holding off the tube or rejoining a new one has a
cell like any other, a tube that folds back on itself puts no neighbour out of reach,
and a replan (a new tube) moves nobody's key.

**The radius** (:func:`subscription_radius_m`): a state published at position ``p``
puts points into a listener's view at most ``v_max (max(stale, coast) + 2 / l)`` from
``p`` (carried forward while fresh; the coasting and braking path of a silent vehicle,
:func:`columba.planner.swarm.neighbours.coast_points`); the listener's law reacts to
points within ``reach`` of its filtered position (the law's neighbour range, or the
detour's look-ahead around a standing vehicle), itself within ``v_max / l`` of its
position; plus ``v_max * stale`` for a cell that starts being heard.  With the default
parameters this is 9.25 m; with ``STATE_CELL_M`` of about that size some 13 cells cover
it and its hysteresis (smaller cells fit the disc closer but cost more subscribers and
more re-declarations).  **Hysteresis**: the cells are those within ``radius + HYSTERESIS_M`` of an
anchor, moved to the vehicle when it is ``HYSTERESIS_M`` away, so a vehicle is always
covered to ``radius`` and re-declares only every ``HYSTERESIS_M`` of travel.  New
subscribers are declared before the old ones are undeclared.

**Moving across a boundary**: the ``MOVED_COPIES`` states after a change of cell are
also put under ``{prefix}/state/{old cell}/moved/{sysid}``.  A listener that hears
the old cell but not the new one thus learns that the vehicle moved on (its latest
state lies in a cell it does not listen to) instead of taking its silence for a vehicle
that stopped there.  A listener of both drops the copy (the state arrives on its cell).
The daemon and ``--state-keys all`` subscribe ``{prefix}/state/*/*``: every vehicle,
never a copy.

**Who is out of reach** (:meth:`Interest.far`): under all-to-all, a vehicle not heard
is silent (an obstacle where it comes to rest); here it may simply be somewhere this
process does not listen.  A vehicle is *far* -- no obstacle, not lost, not waited for
-- unless it is located (its latest state; the ground station's telemetry of it while
its agent is silent; its plan start if never heard) in a cell listened to, or it is a
leader followed, and: fresh; or silent after speaking while this process listened there
(a real silence: had it moved on, the copy would have said so); or without an agent
(no liveliness: an obstacle where last known, as before); or seen by the ground station.
A never-heard vehicle with an agent is far (it is not where its plan start is, or it
would be heard), except for the go (``strict``): every live agent whose vehicle starts
in a cell listened to must be heard in offboard before the go.  Far vehicles are beyond
``radius`` of every vehicle here, so the law computes the same commands as with
all-to-all delivery (``tests/gcs/agent/test_interest.py``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from columba.gcs.protocol import STATE_CELL_M, AgentState, Keys, state_cell, state_cell_index
from columba.planner.swarm.neighbours import SEEN_FRESH_S

if TYPE_CHECKING:
    from columba.gcs.protocol import SwarmPlan
    from columba.planner.swarm.control import ControlParams
    from columba.planner.swarm.neighbours import HeardTable

log = logging.getLogger(__name__)

STATE_KEYS = ("cells", "all")  # --state-keys: partitioned (default) or every agent hears every state
HYSTERESIS_M = 2.0  # a vehicle's cells are re-computed after this much travel [m]
MOVED_COPIES = 3  # states copied into the cell just left, after a change of cell (at the control rate: 150 ms)
SETTLE_S = 0.1  # a new subscription counts as listening this long after its declaration [s]
_CODE = 1 << 32  # a cell (ix, iy) as one int64: ix * 2^32 + iy


def subscription_radius_m(params: ControlParams, *, stale_after_s: float, coast_s: float) -> float:
    """How far [m] from a vehicle's position a state's position can matter to its law
    (the module docstring's bound)."""
    from columba.planner.swarm.detour import REACH_M

    reach = max(params.neighbour_range_m, math.hypot(REACH_M, 2.0 * params.r_s + params.r_c))
    lag = 1.0 / params.gain_l
    spread = params.v_max * (max(stale_after_s, coast_s) + 2.0 * lag)
    return reach + params.v_max * lag + spread + params.v_max * stale_after_s


def cell_codes(xy: NDArray[np.float64]) -> NDArray[np.int64]:
    """The grid cell of each position [m; (N, 2)] as one int64 (``state_cell_index``)."""
    ij = np.floor(np.asarray(xy, dtype=float).reshape(-1, 2) / STATE_CELL_M).astype(np.int64)
    return ij[:, 0] * _CODE + ij[:, 1]


def cells_near(points: Iterable[tuple[float, float]], radius_m: float) -> set[tuple[int, int]]:
    """Every grid cell (ix, iy) that comes within ``radius_m`` of one of ``points`` [m]."""
    c = STATE_CELL_M
    out: set[tuple[int, int]] = set()
    for x, y in points:
        for ix in range(math.floor((x - radius_m) / c), math.floor((x + radius_m) / c) + 1):
            dx = max(ix * c - x, 0.0, x - (ix + 1) * c)
            for iy in range(math.floor((y - radius_m) / c), math.floor((y + radius_m) / c) + 1):
                dy = max(iy * c - y, 0.0, y - (iy + 1) * c)
                if dx * dx + dy * dy <= radius_m * radius_m:
                    out.add((ix, iy))
    return out


class StatePublisher:
    """One vehicle's state publisher under the cell of its position (see the module
    docstring); ``put(bytes)`` is what an :class:`~columba.gcs.agent.agent.Agent` publishes
    with.  ``on_move(sysid, p)`` hears every position published (an :class:`Interest`)."""

    def __init__(self, session: Any, keys: Keys, sysid: int, *,
                 on_move: Callable[[int, tuple[float, float]], None] | None = None) -> None:
        self._session = session
        self._keys = keys
        self.sysid = sysid
        self._on_move = on_move
        self._lock = threading.Lock()
        self._pub: Any = None  # the declared publisher of the current cell
        self.cell: str | None = None
        self._moved: Any = None  # the declared publisher of the copies into the cell just left
        self._copies = 0  # copies still to send there

    def put(self, data: bytes) -> None:
        p = AgentState.decode(data).p
        with self._lock:
            cell = state_cell(p)
            if cell != self.cell:
                # publishers are declared once per cell (a put on an undeclared key costs
                # tens of microseconds: it is resolved every time)
                old, self._pub = self._pub, self._session.declare_publisher(self._keys.state(self.sysid, cell))
                if self._moved is not None:
                    self._moved.undeclare()
                self._moved = None
                if old is not None:
                    old.undeclare()
                    self._moved = self._session.declare_publisher(self._keys.state_moved(self.sysid, self.cell))
                    self._copies = MOVED_COPIES
                self.cell = cell
            self._pub.put(data)
            if self._copies > 0:
                self._copies -= 1
                self._moved.put(data)
        if self._on_move is not None:
            self._on_move(self.sysid, p)

    def undeclare(self) -> None:
        with self._lock:
            for pub in (self._pub, self._moved):
                try:
                    if pub is not None:
                        pub.undeclare()
                except Exception:  # a closing session
                    pass
            self._pub = self._moved = None


class _Snapshot:
    """What the process listens to at one instant (replaced whole, read lock-free)."""

    __slots__ = ("codes", "since", "follow_since", "hosted")

    def __init__(self, codes: NDArray[np.int64], since: NDArray[np.float64],
                 follow_since: NDArray[np.float64], hosted: NDArray[np.intp]) -> None:
        self.codes = codes  # watched cells, sorted
        self.since = since  # when each began to count as listened to [wall s]
        self.follow_since = follow_since  # per vid: since when its leader key is heard (inf: not)
        self.hosted = hosted


class Interest:
    """The subscriptions of one process's hearing session (see the module docstring).

    ``heard`` is the process's table (:class:`~columba.gcs.agent.agent.Heard`): samples
    are recorded into it by ``heard.record_bytes(payload, sender)``.  ``moved`` takes
    the hosted vehicles' positions (from their :class:`StatePublisher`), ``follow`` the
    leaders each hosted agent follows now, ``set_plan`` the range; each re-declares
    subscribers only when what is needed changes.  Thread-safe.
    """

    def __init__(self, session: Any, keys: Keys, heard: Any, hosted: Iterable[int], *,
                 wall: Callable[[], float] = time.time, hysteresis_m: float = HYSTERESIS_M) -> None:
        self._session = session
        self._keys = keys
        self._heard = heard
        self.hosted = tuple(sorted(int(i) for i in hosted))
        self._wall = wall
        self.hysteresis_m = hysteresis_m
        self.radius_m: float | None = None  # None until a plan
        self._lock = threading.RLock()
        self._anchors: dict[int, tuple[float, float]] = {}
        # the cells near each anchor and how many anchors want each cell: a move
        # re-computes its own vehicle's cells only (re-computing the union over every
        # hosted vehicle on each move cost O(N^2) a second: 125 vehicles at 3 m/s
        # re-anchor about 190 times a second)
        self._near: dict[int, set[tuple[int, int]]] = {}
        self._wanted: Counter[tuple[int, int]] = Counter()
        self._cells: dict[tuple[int, int], tuple[Any, float]] = {}  # cell -> (subscriber, since)
        self._planned: dict[int, frozenset[int]] = {}  # hosted -> leaders as planned
        self._current: dict[int, frozenset[int]] = {}  # hosted -> leaders followed now
        self._leaders: dict[int, tuple[Any, float]] = {}  # leader -> (subscriber, since)
        self.redeclared = 0  # how many times the set of cells changed
        n = int(getattr(heard, "max_sysid", 255)) + 1
        self._snap = _Snapshot(np.zeros(0, np.int64), np.zeros(0), np.full(n, np.inf),
                               np.array(self.hosted, dtype=np.intp))

    # ------------------------------------------------------------------ inputs
    def set_plan(self, plan: SwarmPlan, *, stale_after_s: float, coast_s: float) -> None:
        params = plan.controller.to_params()
        mine = set(self.hosted)
        with self._lock:
            self.radius_m = subscription_radius_m(params, stale_after_s=stale_after_s, coast_s=coast_s)
            self._planned = {vp.sysid: frozenset(vp.leaders) - mine for vp in plan.vehicles if vp.sysid in mine}
            self._near.clear()
            self._wanted.clear()
            for i, a in self._anchors.items():
                self._anchor(i, a)
            self._refresh()

    def moved(self, sysid: int, p: tuple[float, float]) -> None:
        a = self._anchors.get(sysid)
        if a is not None and math.hypot(p[0] - a[0], p[1] - a[1]) <= self.hysteresis_m:
            return
        with self._lock:
            self._anchors[sysid] = (float(p[0]), float(p[1]))
            self._anchor(sysid, self._anchors[sysid])
            self._refresh()

    def _anchor(self, sysid: int, a: tuple[float, float]) -> None:
        """The cells near vehicle ``sysid``'s anchor ``a`` replace its previous ones."""
        new = cells_near([a], self.radius_m + self.hysteresis_m) if self.radius_m else set()
        self._wanted -= Counter(self._near.pop(sysid, set()))  # (drops the cells no anchor wants)
        self._near[sysid] = new
        self._wanted.update(new)

    def follow(self, sysid: int, leaders: Iterable[int]) -> None:
        """The leaders hosted agent ``sysid`` follows now (a rebuilt hierarchy may add some)."""
        now = frozenset(int(le) for le in leaders)
        if self._current.get(sysid) == now:
            return
        with self._lock:
            self._current[sysid] = now
            self._refresh()

    # ------------------------------------------------------------------ subscriptions
    def _refresh(self) -> None:
        wall = self._wall()
        want = set(self._wanted)
        mine = set(self.hosted)
        leaders = set().union(*self._planned.values(), *self._current.values()) - mine
        added_cells = [c for c in want if c not in self._cells]
        added_leaders = [le for le in leaders if le not in self._leaders]
        # new subscribers first, then the old ones go: no gap while moving
        for c in added_cells:
            sub = self._session.declare_subscriber(self._keys.state_in(f"{c[0]}_{c[1]}"), self._on_cell)
            self._cells[c] = (sub, wall + SETTLE_S)
        for le in added_leaders:
            sub = self._session.declare_subscriber(self._keys.state_of(le), self._on_leader)
            self._leaders[le] = (sub, wall + SETTLE_S)
        gone_cells = [c for c in self._cells if c not in want]
        gone_leaders = [le for le in self._leaders if le not in leaders]
        if added_cells or gone_cells:
            self.redeclared += 1
        for c in gone_cells:
            self._undeclare(self._cells.pop(c)[0])
        for le in gone_leaders:
            self._undeclare(self._leaders.pop(le)[0])
        if added_cells or gone_cells or added_leaders or gone_leaders:
            self._publish_snapshot()

    @staticmethod
    def _undeclare(sub: Any) -> None:
        try:
            sub.undeclare()
        except Exception:  # a closing session
            pass

    def _publish_snapshot(self) -> None:
        cells = sorted(self._cells)
        codes = np.array([ix * _CODE + iy for ix, iy in cells], dtype=np.int64)
        since = np.array([self._cells[c][1] for c in cells], dtype=float)
        follow = np.full(len(self._snap.follow_since), np.inf)
        for le, (_, t) in self._leaders.items():
            if 0 <= le < len(follow):
                follow[le] = t
        self._snap = _Snapshot(codes, since, follow, self._snap.hosted)

    @property
    def cells(self) -> set[tuple[int, int]]:
        return set(self._cells)

    @property
    def leaders(self) -> set[int]:
        return set(self._leaders)

    def watched(self, p: tuple[float, float]) -> bool:
        """Whether the cell of ``p`` [m] is listened to."""
        return state_cell_index(p) in self._cells

    def undeclare(self) -> None:
        with self._lock:
            for sub, _ in [*self._cells.values(), *self._leaders.values()]:
                self._undeclare(sub)
            self._cells.clear()
            self._leaders.clear()

    # ------------------------------------------------------------------ samples (Zenoh's threads)
    def _duplicate(self, payload: bytes, sender: int) -> bool:
        try:
            st = AgentState.decode(payload)
        except ValueError:
            return False  # recorded, and counted as malformed
        stamp = self._heard.stamp
        return 0 <= sender < len(stamp) and st.stamp == stamp[sender]

    def _on_cell(self, sample: Any) -> None:
        key = str(sample.key_expr)
        sender = _sender(key)
        payload = sample.payload.to_bytes()
        if "/moved/" in key:
            # a copy from the cell it left: needed only where its new cell is not heard
            if sender in self._leaders:
                return
            try:
                p = AgentState.decode(payload).p
            except ValueError:
                return
            if self.watched(p) or self._duplicate(payload, sender):
                return
        elif sender in self._leaders and self._duplicate(payload, sender):
            return  # heard on its leader key already
        self._heard.record_bytes(payload, sender)

    def _on_leader(self, sample: Any) -> None:
        sender = _sender(str(sample.key_expr))
        payload = sample.payload.to_bytes()
        if self._duplicate(payload, sender):
            return  # heard on its cell already
        self._heard.record_bytes(payload, sender)

    # ------------------------------------------------------------------ the law's view
    def far(self, table: HeardTable, ids: NDArray[np.intp], starts: NDArray[np.float64], now: float, *,
            stale_after_s: float, strict: bool = False) -> NDArray[np.bool_]:
        """Per vehicle of ``ids`` (plan starts ``starts``): out of this process's reach
        (the module docstring's rules).  ``now``: the stamps' time base [s]."""
        snap = self._snap
        ids = np.asarray(ids, dtype=np.intp)
        stamp = table.stamp[ids]
        ever = np.isfinite(stamp)
        fresh = ever & (now - stamp <= stale_after_s)
        seen = ~fresh & (now - table.seen_stamp[ids] <= SEEN_FRESH_S)
        loc = np.where(ever[:, None], table.p[ids], starts)
        if np.any(seen):
            loc[seen] = table.seen_p[ids[seen]]
        code = cell_codes(loc)
        at = np.searchsorted(snap.codes, code)
        ok = at < len(snap.codes)
        watched = np.zeros(len(ids), dtype=bool)
        watched[ok] = snap.codes[at[ok]] == code[ok]
        since = np.full(len(ids), np.inf)
        since[watched] = snap.since[at[watched]]
        fs = snap.follow_since
        listened = np.minimum(since, np.where(ids < len(fs), fs[np.minimum(ids, len(fs) - 1)], np.inf))
        heard_for = np.isfinite(listened)
        near = heard_for & (fresh | (ever & (stamp >= listened)) | ~table.alive[ids])
        near |= seen & watched
        if strict:
            near |= ~ever & watched
        near |= np.isin(ids, snap.hosted)
        return ~near


def _sender(key: str) -> int:
    """The vehicle id a state key ends in (0: none, recorded and counted as malformed)."""
    try:
        return int(key.rsplit("/", 1)[1])
    except ValueError:
        return 0
