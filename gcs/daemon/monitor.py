"""The independent safety monitor: separation and tube keeping from the vehicles' telemetry.

The daemon never trusts what agents claim about safety.  It listens to the vehicles'
own MAVLink stream on the GCS port (PX4 sends its GCS link to 14550), decodes frames
with pymavlink, and from each ``LOCAL_POSITION_NED`` (north/east/down [m] about *that
vehicle's* EKF origin) takes the vehicle's position in the paper's plane through the
vehicle's own GPS_GLOBAL_ORIGIN and the mission's anchor
(:class:`columba.planner.mission.frames.LocalFrame`); a vehicle whose origin has not been
heard yet is not judged (its samples are counted in ``unmapped_samples`` and not used;
``awaiting_origin`` in the metrics lists it).

Three pieces, one per concern:

* :class:`VehicleBook`: who may speak on the monitor port and where each one's frame is.
  Admission (issue 11): only the system ids of the active plan, each pinned to the UDP
  address it was first heard from (a frame with that sysid from anywhere else is dropped,
  unless a MAVLink 2 signing key is configured and the frame is signed with it); nothing
  else is recorded, judged or given a ``.tlog``; every drop is counted by reason
  (``unknown_sysid``, ``wrong_address``, ``undecodable``).  Origins: the latest
  GPS_GLOBAL_ORIGIN of each vehicle.  PX4 sends that message only when its origin
  changes or when asked, so the listener asks (MAV_CMD_REQUEST_MESSAGE, once a second)
  every admitted vehicle whose origin it does not know, at its pinned address.

* :class:`SafetyMonitor` (no sockets, no clock): the latest position of every mission
  vehicle; :meth:`SafetyMonitor.evaluate` (called at the monitor rate) feeds them to
  :class:`columba.planner.swarm.metrics.PassageMetrics`, the model the offline simulator
  is judged by, so the monitor's numbers, a simulated run and a replay of the tlogs
  agree.  Its definitions: ``min_separation_m`` (smallest distance between two
  vehicles), ``conflicts`` (pairs coming closer than ``2 r_p``, once per approach),
  ``min_boundary_clearance_m`` and ``tube_exits`` (the tube keeping of the vehicles'
  centres until they pass the finishing line), the same for their discs of radius
  ``r_p`` (``min_disc_boundary_clearance_m``, ``disc_exits``), the discs against the
  mission's obstacles (``min_disc_obstacle_gap_m``, ``obstacle_contacts``), and the
  latched pass of each vehicle.  What the monitor adds:

  - separation in 3-D: in flight every vehicle is at the mission altitude, so this is
    the paper's planar distance; a vehicle that landed (e.g. after an offboard-loss
    failsafe) is not a conflict for the ones flying over it; two vehicles both standing on
    the ground are not
    judged against each other (:data:`GROUND_M` above its own EKF origin, which PX4 sets
    where the vehicle was switched on): parked vehicles do not collide, and under sensor noise
    their telemetry would say they do; a pair with one off the ground is judged;
  - one instant: the vehicles' latest samples are taken at slightly different times
    (30 Hz streams, decoded at the monitor rate, over links of their own delays); each is
    stamped with the instant the vehicle took it (the daemon maps its ``time_boot_ms``
    through :class:`columba.gcs.mavlink.boot_clock.BootClock`; a sample older than its
    vehicle's latest, reordered on the link, is ignored) and :meth:`evaluate` brings each
    to the evaluation time with its own reported velocity (at most
    ``MAX_EXTRAPOLATION_S``);
  - the active window: metrics accumulate only while the monitor is ``active`` (the
    daemon activates it at the start command), so vehicles parked in the start
    formation are not judged; progress along the tube is tracked throughout;
  - a sample with a NaN or infinite number is dropped and counted (``dropped_samples``);
  - a vehicle whose telemetry had a gap of more than ``MAX_GAP_S`` and that is first
    seen again past the finishing line (a restarted daemon, a link that came back) is
    latched passed but not judged there: the crossing was not seen (see
    :mod:`columba.planner.swarm.metrics`);
  - an events list (every tube exit, disc exit, obstacle contact and conflict), a
    :meth:`snapshot` with every count and approach state, and :meth:`restore`.

* :class:`MavlinkListener`: a UDP socket and a thread; cuts each datagram into frames
  with the simulator's splitter (:func:`columba.gcs.mavlink.codec.split_frames`), lets
  its :class:`VehicleBook` admit them, hands every admitted frame's raw bytes to a
  :class:`~columba.gcs.daemon.tlog.TlogRecorder` and positions, heartbeats and origins to
  a callback; it also sends to a vehicle's pinned address (:meth:`MavlinkListener.send_to`).

* :class:`MavlinkNetworks`: more than 254 vehicles are several MAVLink networks
  (:mod:`columba.planner.mission.ids`), each on its own GCS port (network 0's port + k
  * stride); one listener per network, and a frame's network is the port it came in on.
  Each listener turns the frame's (network, sysid) into the vehicle id (vid) at once, so
  the book, the tlogs, the monitor and the daemon see vids only (sysids repeat across
  networks); what is sent to a vehicle goes out of its network's socket addressed to its
  sysid.  A frame whose sysid is beyond the network size is ``unknown_sysid``.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from columba.gcs.daemon.tlog import TlogRecorder
from columba.planner.mission.frames import DEFAULT_ANCHOR, Geodetic, LocalFrame
from columba.planner.mission.geometry import Obstacles
from columba.planner.mission.ids import NETWORK_SIZE, PORT_STRIDE, network_port, networks, split
from columba.planner.swarm.metrics import PassageMetrics
from columba.planner.tube import Tube

log = logging.getLogger(__name__)

MAX_EVENTS = 200  # events kept for the status reply; counters keep counting past it
MAX_EXTRAPOLATION_S = 0.3  # older samples are judged where they were last seen (a link's
# delay plus a monitor period: 80 +/- 40 ms links have samples 0.2 s old)
MAX_GAP_S = 0.5  # a vehicle unseen this long that reappears past the finishing line: crossing not seen
# a vehicle lower than this above its own EKF origin (PX4 sets it at the first fix, on the
# ground where the vehicle was switched on) stands on the ground: a pair of two such is not
# judged (parked vehicles do not collide; under RTK noise a parked 0.55 m pack once
# measured 0.493 m on the ground before the take-off); one off the ground is [m]
GROUND_M = 0.2


Address = tuple[str, int]
DROP_REASONS = ("unknown_sysid", "wrong_address", "undecodable")


class VehicleBook:
    """Admission and EKF origins of the mission's vehicles (see the module docstring).

    Thread-safe: the listener thread admits and pins, the monitor tick reads origins,
    other parts of the daemon read :meth:`address_of` (to send to a vehicle).
    """

    def __init__(self, *, signing_key: bytes | None = None, network_size: int = NETWORK_SIZE) -> None:
        self._lock = threading.Lock()
        self.network_size = network_size  # vids <-> (network, sysid) (planner/mission/ids.py)
        self._admitted: frozenset[int] = frozenset()
        self._pinned: dict[int, Address] = {}
        self._origins: dict[int, Geodetic] = {}
        self.signing_key = signing_key
        self._verifier = None
        if signing_key is not None:
            from columba.gcs.mavlink.signing import SignatureVerifier

            self._verifier = SignatureVerifier(signing_key, time.time())
        self.dropped: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.dropped_sysids: set[int] = set()  # unknown sysids seen (bounded below)

    def admit(self, sysids: Iterable[int]) -> None:
        """The vehicles that may speak from now on (the active plan's); a sysid that
        leaves the set loses its pinned address (idempotent, cheap when unchanged)."""
        ids = frozenset(int(i) for i in sysids)
        if ids == self._admitted:
            return
        with self._lock:
            self._admitted = ids
            for sysid in [i for i in self._pinned if i not in ids]:
                del self._pinned[sysid]

    @property
    def admitted(self) -> frozenset[int]:
        return self._admitted

    def check(self, sysid: int, address: Address | None, frame: bytes) -> str | None:
        """Why a CRC-valid frame from ``address`` claiming ``sysid`` is dropped, or None
        (pinning the address on the first one)."""
        if sysid not in self._admitted:
            self._drop("unknown_sysid", sysid)
            return "unknown_sysid"
        if address is None:
            return None
        pinned = self._pinned.get(sysid)
        if pinned is None:
            with self._lock:
                pinned = self._pinned.setdefault(sysid, address)
            if pinned == address:
                log.info("MAVLink monitor: vehicle %s pinned to %s:%d", self.name(sysid), *address)
        if pinned == address:
            return None
        if self._verifier is not None:
            from columba.gcs.mavlink.signing import Verdict

            self._verifier.advance_clock(time.time())
            if self._verifier.check(frame) is Verdict.OK:
                return None
        self._drop("wrong_address", sysid)
        return "wrong_address"

    def _drop(self, reason: str, sysid: int | None = None) -> None:
        self.dropped[reason] += 1
        if reason == "unknown_sysid" and sysid is not None and len(self.dropped_sysids) < 256:
            self.dropped_sysids.add(sysid)

    def undecodable(self, count: int = 1) -> None:
        self.dropped["undecodable"] += count

    def name(self, vid: int) -> str:
        """How logs name vehicle ``vid``: ``"17"``, or ``"300 (1:46)"`` (network 1, sysid
        46) when the admitted vehicles span more than one MAVLink network."""
        if max(self._admitted, default=0) <= self.network_size:
            return str(vid)
        n, s = split(vid, self.network_size)
        return f"{vid} ({n}:{s})"

    def mavlink_id(self, vid: int) -> tuple[int, int]:
        """Vehicle ``vid``'s (network, sysid) on the wire."""
        return split(vid, self.network_size)

    def address_of(self, sysid: int) -> Address | None:
        """The UDP address vehicle ``sysid`` was first heard from (None: not yet, or not
        a vehicle of the active plan)."""
        return self._pinned.get(sysid)

    def set_origin(self, sysid: int, origin: Geodetic) -> None:
        with self._lock:
            old = self._origins.get(sysid)
            self._origins[sysid] = origin
        if old != origin:
            log.info("MAVLink monitor: vehicle %s EKF origin %.7f, %.7f, %.2f m%s", self.name(sysid), origin.lat_deg,
                     origin.lon_deg, origin.alt_m, "" if old is None else f" (was {old})")

    def origin_of(self, sysid: int) -> Geodetic | None:
        return self._origins.get(sysid)

    def report(self) -> dict[str, Any]:
        """JSON-ready: admitted sysids, pinned addresses, drops by reason, origins."""
        with self._lock:
            return {
                "admitted": sorted(self._admitted),
                "pinned": {str(i): f"{a[0]}:{a[1]}" for i, a in sorted(self._pinned.items())},
                "dropped": dict(self.dropped),
                "unknown_sysids": sorted(self.dropped_sysids)[:20],
                "signing": self.signing_key is not None,
            }


@dataclass
class VehicleTrack:
    """The latest telemetry of one vehicle and where it is along the tube."""

    sysid: int
    xy: tuple[float, float] = (math.nan, math.nan)  # plane [m]
    altitude_m: float = math.nan  # up [m]
    height_m: float = math.nan  # above its own EKF origin (set on the ground where it booted) [m, up]
    v_xy: tuple[float, float] = (0.0, 0.0)  # plane [m/s]
    stamp_s: float = -math.inf  # when the vehicle took the sample [Unix s]
    along_m: float = math.nan
    boundary_distance_m: float = math.nan

    @property
    def known(self) -> bool:
        return math.isfinite(self.xy[0])


NOISY_SMOOTHING_S = 0.15  # the monitor's position filter [s] for a plan that declares sensor noise


class SafetyMonitor:
    """Separation, conflicts, tube keeping and progress of one mission's vehicles.

    The metrics are a :class:`~columba.planner.swarm.metrics.PassageMetrics` (``passage``)
    fed at each :meth:`evaluate` while active; the monitor adds the telemetry intake, the
    evaluation instant, the events and the snapshot.
    """

    def __init__(self, tube: Tube, *, r_p: float, sysids: Iterable[int], obstacles: Obstacles | None = None,
                 anchor: Geodetic | tuple[float, float, float] | None = None,
                 book: VehicleBook | None = None, smoothing_s: float = 0.0) -> None:
        """``anchor``: the plan's (None: the default); ``book``: where each vehicle's EKF
        origin comes from.  Without a book every local frame is the plane's own (a
        motion-capture setup; the pure tests).

        ``smoothing_s`` > 0 (the daemon sets :data:`NOISY_SMOOTHING_S` for a plan that
        declares sensor noise): each vehicle's position is judged through a
        velocity-aided first-order filter of that time constant -- predicted with the
        vehicle's own reported velocity, then pulled towards the measurement by
        ``1 - exp(-dt / smoothing_s)`` -- so white position noise shrinks (to 0.4 of its
        std at 0.15 s and 20 Hz) without lag at constant velocity, and a conflict is a
        conflict of the vehicles, not of the noise.  0: the raw telemetry."""
        self.smoothing_s = float(smoothing_s)
        self.tube = tube
        self.anchor = DEFAULT_ANCHOR if anchor is None else anchor if isinstance(anchor, Geodetic) else Geodetic(*anchor)
        self.book = book
        self._frames: dict[int, LocalFrame] = {}
        self.r_p = float(r_p)
        self.conflict_distance_m = 2.0 * self.r_p
        self.obstacles = obstacles
        self.tracks: dict[int, VehicleTrack] = {int(i): VehicleTrack(int(i)) for i in sysids}
        self.passage = PassageMetrics(tube, tuple(self.tracks), self.r_p, obstacles, max_gap_s=MAX_GAP_S)
        self._row = {sysid: k for k, sysid in enumerate(self.tracks)}
        self.active = False
        self.samples = 0
        self.dropped_samples = 0  # telemetry with NaN / infinite numbers
        self.unmapped_samples = 0  # telemetry of a vehicle whose EKF origin is not known yet
        self.events: list[dict[str, Any]] = []
        self.plan_version: int | None = None  # the plan version judged against (switch_plan)
        # latest raw NED sample per vehicle since the last evaluate
        self._ned: dict[int, tuple[float, float, float, float, float, float]] = {}
        self._lock = threading.Lock()

    # the metrics the daemon reads, from the shared model
    @property
    def min_separation_m(self) -> float:
        return self.passage.min_separation_m

    @property
    def min_boundary_clearance_m(self) -> float:
        return self.passage.min_boundary_clearance_m

    @property
    def conflicts(self) -> int:
        return self.passage.conflicts

    @property
    def exited(self) -> set[int]:
        return self.passage.exited

    @property
    def tube_exits(self) -> int:
        return len(self.passage.exited)

    @property
    def obstacle_contacts(self) -> int:
        return self.passage.obstacle_contacts

    @property
    def disc_exits(self) -> int:
        return self.passage.disc_exits

    # ------------------------------------------------------------------ input
    def observe(
        self,
        sysid: int,
        stamp_s: float,
        north_m: float,
        east_m: float,
        down_m: float,
        v_north_m_s: float = 0.0,
        v_east_m_s: float = 0.0,
    ) -> None:
        """One LOCAL_POSITION_NED of ``sysid`` (ignored if not a mission vehicle).

        Kept in the vehicle's local NED as received (this runs per frame); :meth:`evaluate`
        maps them to the plane through each vehicle's :meth:`frame`.
        """
        if sysid in self.tracks:
            with self._lock:
                self._ned[sysid] = (stamp_s, north_m, east_m, down_m, v_north_m_s, v_east_m_s)

    def _absorb(self) -> None:
        """Move the positions received since the last call into the tracks (under the lock)."""
        if not self._ned:
            return
        pending, self._ned = self._ned, {}
        ids = list(pending)
        rows = np.array([pending[i] for i in ids], dtype=float)
        good = np.isfinite(rows).all(axis=1)
        if not good.all():  # dropped, not fatal: the track keeps its last good sample
            self.dropped_samples += int(np.count_nonzero(~good))
            ids = [i for i, ok in zip(ids, good.tolist()) if ok]
            rows = rows[good]
            if not ids:
                return
        for k, sysid in enumerate(ids):
            frame = self.frame(sysid)
            if frame is None:  # where it is in the plane is unknown: not judged
                self.unmapped_samples += 1
                continue
            stamp, north, east, down, v_north, v_east = rows[k].tolist()
            x, y, up = frame.to_plane(north, east, down)
            track = self.tracks[sysid]
            dt = stamp - track.stamp_s
            if dt < 0.0:  # reordered on the link: the track has a newer sample
                continue
            if self.smoothing_s > 0.0 and track.known and 0.0 < dt <= MAX_GAP_S:
                vx, vy = 0.5 * (track.v_xy[0] + v_east), 0.5 * (track.v_xy[1] + v_north)
                px, py = track.xy[0] + vx * dt, track.xy[1] + vy * dt
                gain = 1.0 - math.exp(-dt / self.smoothing_s)
                x, y = px + gain * (x - px), py + gain * (y - py)
            track.stamp_s = stamp
            track.xy = (x, y)
            track.altitude_m = up
            track.height_m = -down
            track.v_xy = (v_east, v_north)

    def frame(self, sysid: int) -> LocalFrame | None:
        """Vehicle ``sysid``'s local frame in the plane (None while its origin is unknown)."""
        if self.book is None:
            return self._frames.setdefault(sysid, LocalFrame(self.anchor, self.anchor))
        origin = self.book.origin_of(sysid)
        if origin is None:
            return None
        frame = self._frames.get(sysid)
        if frame is None or frame.origin != origin:
            frame = self._frames[sysid] = LocalFrame(origin, self.anchor)
        return frame

    def awaiting_origin(self) -> list[int]:
        """Mission vehicles whose EKF origin the monitor has not heard (not judged yet)."""
        if self.book is None:
            return []
        return [i for i in self.tracks if self.book.origin_of(i) is None]

    def activate(self) -> None:
        with self._lock:
            self.active = True

    def deactivate(self) -> None:
        with self._lock:
            self.active = False

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, now_s: float) -> None:
        """Measure the current positions; accumulate the metrics if active."""
        with self._lock:
            self._absorb()
            tracks = [t for t in self.tracks.values() if t.known]
            if not tracks:
                return
            stamps = np.array([t.stamp_s for t in tracks])
            age = np.clip(now_s - stamps, 0.0, MAX_EXTRAPOLATION_S)
            pts = np.array([t.xy for t in tracks]) + np.array([t.v_xy for t in tracks]) * age[:, None]
            step = None
            if self.active:
                rows = np.array([self._row[t.sysid] for t in tracks], dtype=np.intp)
                height = np.array([t.height_m for t in tracks])
                pts3 = np.column_stack([pts, [t.altitude_m for t in tracks]])
                step = self.passage.observe(now_s, pts, rows=rows, points=pts3, stamps=stamps,
                                            grounded=height < GROUND_M)
                proj = step.projection
            else:
                proj = self.tube.project(pts)
            for k, track in enumerate(tracks):
                track.along_m = float(proj.along[k])
                track.boundary_distance_m = float(proj.boundary_distance[k])
            if step is None:
                return
            self.samples += 1
            ids = self.passage.ids
            for row in step.exits.tolist():
                track = self.tracks[ids[row]]
                self._event("tube_exit", now_s, sysid=track.sysid, along_m=round(track.along_m, 3),
                            boundary_distance_m=round(track.boundary_distance_m, 3))
            for row in step.disc_exits.tolist():
                track = self.tracks[ids[row]]
                self._event("disc_exit", now_s, sysid=track.sysid, along_m=round(track.along_m, 3),
                            disc_clearance_m=round(track.boundary_distance_m - self.r_p, 3))
            if step.contacts:
                where = {int(r): k for k, r in enumerate(rows.tolist())}
                for row, obstacle in step.contacts:
                    gap = float(self.obstacles.distances_each(pts[where[row]])[0, obstacle]) - self.r_p  # type: ignore[union-attr]
                    self._event("obstacle_contact", now_s, sysid=ids[row], obstacle=obstacle + 1,
                                what=self.obstacles.describe(obstacle), gap_m=round(gap, 3))  # type: ignore[union-attr]
            for pair in sorted((min(ids[a], ids[b]), max(ids[a], ids[b])) for a, b in step.conflicts):
                a, b = self.tracks[pair[0]], self.tracks[pair[1]]
                d = math.dist((*a.xy, a.altitude_m), (*b.xy, b.altitude_m))  # as measured
                self._event("conflict", now_s, sysids=list(pair), distance_m=round(d, 3))

    def switch_plan(self, tube: Tube, obstacles: Obstacles | None, *, version: int, now_s: float) -> list[int]:
        """Judge every moment from now on against a new plan version (a replan in flight):
        its tube (tube keeping, progress, the finishing line) and its mission's obstacles.

        What is so at the switch is not an event of the flight: a vehicle the new tube
        finds outside it (the world changed around it; its agent holds, then steps back
        in) starts as outside, so it counts as an exit only if it comes in and leaves
        again, and a disc already touching an obstacle counts only on a later approach
        (a new obstacle dropped onto a vehicle is the operator's doing; the update reply
        lists such vehicles under ``hold``).  Counts, minima, the passed latch and the
        events so far are kept; a ``plan_switch`` event says when and which vehicles
        started outside.  Returns those vehicles."""
        with self._lock:
            self._absorb()
            self.tube = tube
            self.obstacles = obstacles if obstacles is not None and obstacles.count else None
            m = self.passage
            m.tube, m.obstacles = tube, self.obstacles
            tracks = [t for t in self.tracks.values() if t.known]
            outside: list[int] = []
            m._in_contact = set()
            if tracks:
                rows = np.array([self._row[t.sysid] for t in tracks], dtype=np.intp)
                pts = np.array([t.xy for t in tracks])
                proj = tube.project(pts)
                bd = proj.boundary_distance
                judged = ~m.passed[rows]
                m.outside[rows] = judged & (bd < 0.0)
                m.disc_outside[rows] = judged & (bd < self.r_p)
                outside = sorted(self.tracks_ids(rows[m.disc_outside[rows]]))
                if self.obstacles is not None:
                    r, o = np.nonzero(self.obstacles.distances_each(pts) - self.r_p < 0.0)
                    m._in_contact = {(int(rows[a]), int(b)) for a, b in zip(r.tolist(), o.tolist())}
                for k, track in enumerate(tracks):
                    track.along_m = float(proj.along[k])
                    track.boundary_distance_m = float(bd[k])
            self.plan_version = int(version)
            self._event("plan_switch", now_s, version=int(version), outside=outside)
            return outside

    def tracks_ids(self, rows: Iterable[int]) -> list[int]:
        """The sysids of passage rows."""
        ids = self.passage.ids
        return [int(ids[int(r)]) for r in rows]

    def _event(self, kind: str, now_s: float, **data: Any) -> None:
        if len(self.events) < MAX_EVENTS:
            self.events.append({"kind": kind, "t": round(now_s, 3), **data})

    # ------------------------------------------------------------------ queries
    def _passed(self, sysid: int) -> bool:
        return bool(self.passage.passed[self._row[sysid]])

    def finished(self, sysids: Iterable[int] | None = None) -> bool:
        """Whether every listed (default: every) vehicle is past the finishing line."""
        with self._lock:
            ids = list(self.tracks) if sysids is None else list(sysids)
            return bool(ids) and all(self._passed(i) for i in ids if i in self.tracks)

    def finish_time(self, sysids: Iterable[int]) -> float | None:
        """When the last of ``sysids`` crossed the finishing line (None if unknown)."""
        with self._lock:
            times = [float(self.passage.passed_at[self._row[i]]) for i in sysids if i in self.tracks]
            return None if not times or any(math.isnan(t) for t in times) else max(times)

    def telemetry_stamp(self, sysid: int) -> float:
        pending = self._ned.get(sysid)
        if pending is not None:
            return pending[0]
        track = self.tracks.get(sysid)
        return track.stamp_s if track is not None else -math.inf

    def progress(self, sysid: int) -> dict[str, Any]:
        with self._lock:
            self._absorb()
            t = self.tracks[sysid]
            length = self.tube.length
            along = t.along_m if math.isfinite(t.along_m) else None
            origin = self.book.origin_of(sysid) if self.book is not None else self.anchor
            return {
                "origin": None if origin is None else [origin.lat_deg, origin.lon_deg, origin.alt_m],
                "not_judged": None if origin is not None else "EKF origin not known (no GPS_GLOBAL_ORIGIN heard yet)",
                "xy": [round(t.xy[0], 3), round(t.xy[1], 3)] if t.known else None,
                "altitude_m": round(t.altitude_m, 3) if t.known else None,
                "along_m": round(along, 3) if along is not None else None,
                "progress": round(min(max(along / length, 0.0), 1.0), 4) if along is not None else None,
                "boundary_distance_m": (
                    round(t.boundary_distance_m, 3) if math.isfinite(t.boundary_distance_m) else None
                ),
                "finished": self._passed(sysid),
            }

    def metrics(self) -> dict[str, Any]:
        """The metrics so far (JSON-ready; ``None`` where nothing was measured yet)."""
        with self._lock:
            return self._metrics()

    def _metrics(self) -> dict[str, Any]:
        m = self.passage
        return {
            "min_separation_m": _finite_or_none(m.min_separation_m),
            "conflicts": m.conflicts,
            "conflict_distance_m": self.conflict_distance_m,
            "min_boundary_clearance_m": _finite_or_none(m.min_boundary_clearance_m),
            "tube_exits": len(m.exited),
            "min_disc_boundary_clearance_m": _finite_or_none(m.min_disc_boundary_clearance_m),
            "disc_exits": m.disc_exits,
            "min_disc_obstacle_gap_m": _finite_or_none(m.min_disc_obstacle_gap_m),
            "obstacle_contacts": m.obstacle_contacts,
            "finished": int(m.passed.sum()),
            "count": len(self.tracks),
            "samples": self.samples,
            "dropped_samples": self.dropped_samples,
            "unmapped_samples": self.unmapped_samples,
            "awaiting_origin": self.awaiting_origin(),
            "admission": self.book.report() if self.book is not None else None,
            "events": list(self.events),
            "finished_sysids": sorted(i for i in self.tracks if self._passed(i)),
            "exited_sysids": sorted(m.exited),
            "disc_exited_sysids": sorted(m.disc_exited),
            "contact_sysids": sorted(m.contact_vehicles),
            "plan_version": self.plan_version,  # judged against (a replan switches it)
        }

    def snapshot(self) -> dict[str, Any]:
        """:meth:`metrics` plus the passage's full state (``passage``): what the daemon
        stores so that a restart continues without counting anything twice or judging
        what it did not see."""
        with self._lock:
            return {**self._metrics(), "passage": self.passage.snapshot()}

    def restore(self, metrics: dict[str, Any]) -> None:
        """Continue from a :meth:`snapshot` (a daemon restarted mid-mission); an older
        snapshot without ``passage`` restores the counts it has."""
        with self._lock:
            self.samples = int(metrics.get("samples", 0))
            self.dropped_samples = int(metrics.get("dropped_samples", 0))
            self.events = list(metrics.get("events", []))[:MAX_EVENTS]
            if isinstance(metrics.get("passage"), dict):
                self.passage.restore(metrics["passage"])
                return
            m = self.passage
            if metrics.get("min_separation_m") is not None:
                m.min_separation_m = float(metrics["min_separation_m"])
            if metrics.get("min_boundary_clearance_m") is not None:
                m.min_boundary_clearance_m = float(metrics["min_boundary_clearance_m"])
            m.conflicts = int(metrics.get("conflicts", 0))
            m.exited = {int(i) for i in metrics.get("exited_sysids", [])}
            for sysid in metrics.get("finished_sysids", []):
                if sysid in self.tracks:
                    m.passed[self._row[sysid]] = True  # when is not in the snapshot


def _finite_or_none(value: float) -> float | None:
    return round(value, 4) if math.isfinite(value) else None


# ---------------------------------------------------------------------- MAVLink edge
PositionCallback = Callable[[int, float, Any], None]

MSGID_HEARTBEAT = 0
MSGID_SYS_STATUS = 1
MSGID_LOCAL_POSITION_NED = 32
MSGID_GPS_GLOBAL_ORIGIN = 49
ORIGIN_REQUEST_PERIOD_S = 1.0  # how often a vehicle whose origin is unknown is asked for it


class MavlinkListener:
    """Receives the vehicles' MAVLink on a UDP port; records everything, keeps the latest.

    On the listener thread each datagram is cut into CRC-checked frames by
    :func:`columba.gcs.mavlink.codec.split_frames` (the simulator's vehicles use the same
    splitter, rules and ``counters``); every such frame is appended to ``recorder`` (raw
    bytes, one ``.tlog`` per sysid) and counted in ``last_seen``; of ``HEARTBEAT`` and
    ``LOCAL_POSITION_NED`` only the newest raw frame per vehicle is kept.  :meth:`drain`
    (the daemon calls it at the monitor rate, just before evaluating) decodes those with
    pymavlink and passes them to ``on_message(sysid, stamp_s, msg)``.  Decoding at the
    monitor rate instead of the telemetry rate is what lets one thread take 250 vehicles'
    streams (see ``benchmarks/gcs_monitor.py``); the monitor only ever used the latest
    position of each vehicle anyway.
    """

    # SYS_STATUS: its geofence health bit counts breaches (gcs/daemon/geofence.py FenceBook)
    FORWARDED = frozenset({MSGID_HEARTBEAT, MSGID_SYS_STATUS, MSGID_LOCAL_POSITION_NED, MSGID_GPS_GLOBAL_ORIGIN})

    def __init__(
        self,
        bind: str,
        port: int,
        *,
        on_message: PositionCallback,
        recorder: TlogRecorder | None = None,
        clock: Callable[[], float] = time.time,
        book: VehicleBook | None = None,
        network: int = 0,
        network_size: int = NETWORK_SIZE,
        last_seen: dict[int, float] | None = None,
    ) -> None:
        """``book``: admission and origins (:class:`VehicleBook`); without one every
        sender is taken (the framing tests, a benchmark) and no origin is asked for.

        ``network`` (0..) of ``network_size`` vehicles: a frame's sysid ``s`` is vehicle
        ``network * network_size + s`` from here on (see :class:`MavlinkNetworks`);
        ``last_seen``: a dict shared with the other networks' listeners."""
        from columba.gcs.mavlink.codec import FrameEncoder, LinkCounters, MessageCodec, split_frames

        self._bind = bind
        self._requested_port = port
        self._on_message = on_message
        self._recorder = recorder
        self._clock = clock
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._codec = MessageCodec()
        self._split = split_frames
        self._latest: dict[tuple[int, int], tuple[float, bytes]] = {}
        self._latest_lock = threading.Lock()
        self.counters = LinkCounters()
        self.last_seen: dict[int, float] = {} if last_seen is None else last_seen  # vid -> receive stamp
        self.book = book
        self.network = int(network)
        self.network_size = int(network_size)
        self._vid_offset = self.network * self.network_size
        # the GCS's own MAVLink identity for what it sends (255: a ground station, 190:
        # MAV_COMP_ID_MISSIONPLANNER)
        self._encoder = FrameEncoder(255, 190, None)
        self._origin_asked: dict[int, float] = {}

    @property
    def frames(self) -> int:
        """CRC-valid frames received (each recorded)."""
        return self.counters.rx_frames

    @property
    def bad_frames(self) -> int:
        """Frames dropped as damaged: bad CRC or flags, truncated, or refused by pymavlink."""
        return self.counters.rx_bad_crc + self.counters.rx_truncated

    @property
    def unknown_frames(self) -> int:
        """Frames of message ids the dialect does not define (not recorded)."""
        return self.counters.rx_unknown_msgid

    @property
    def port(self) -> int:
        if self._sock is None:
            raise RuntimeError("listener not started")
        return int(self._sock.getsockname()[1])

    def start(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 * 1024 * 1024)
        sock.bind((self._bind, self._requested_port))
        self._sock = sock  # blocking: one syscall per datagram; stop() wakes it up
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="gcs-mavlink", daemon=True)
        self._thread.start()
        log.info("monitoring MAVLink on udp://%s:%d", self._bind, self.port)

    def stop(self) -> None:
        self._stop.set()
        if self._sock is not None and self._thread is not None:
            host = "127.0.0.1" if self._bind in ("0.0.0.0", "") else self._bind
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as wake:
                wake.sendto(b"", (host, self.port))
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _run(self) -> None:
        assert self._sock is not None
        recv = self._sock.recvfrom
        while True:
            try:
                data, address = recv(65535)
            except OSError:
                if self._stop.is_set():
                    return
                raise
            if self._stop.is_set():
                return
            if data:
                self.handle_datagram(data, self._clock(), address)

    def handle_datagram(self, data: bytes, stamp: float, address: Address | None = None) -> None:
        """Split, check, admit, record and keep one datagram's frames (public for benchmarks)."""
        counters = self.counters
        counters.rx_datagrams += 1
        counters.rx_bytes += len(data)
        recorder = self._recorder
        book = self.book
        if book is not None:
            bad_before = counters.rx_bad_crc + counters.rx_truncated + counters.rx_unknown_msgid
            frames = 0
        offset, size = self._vid_offset, self.network_size
        for raw in self._split(data, counters):
            vid = raw.sysid + offset  # the vehicle id: (network, sysid) -> vid
            if book is not None:
                frames += 1
                if raw.sysid > size:  # not a vehicle of this network (255: a ground station)
                    book._drop("unknown_sysid", vid)  # noqa: SLF001 - the book counts its drops
                    continue
                if book.check(vid, address, raw.data) is not None:
                    continue
            counters.rx_frames += 1
            self.last_seen[vid] = stamp
            if recorder is not None:
                recorder.record(vid, raw.data, stamp)
            if raw.msgid in self.FORWARDED:
                with self._latest_lock:
                    self._latest[(vid, raw.msgid)] = (stamp, raw.data)
        if book is not None:
            bad = counters.rx_bad_crc + counters.rx_truncated + counters.rx_unknown_msgid - bad_before
            if bad or not frames:  # damaged frames, or a datagram with none at all
                book.undecodable(max(bad, 1))

    def drain(self) -> int:
        """Decode the newest HEARTBEAT/LOCAL_POSITION_NED/GPS_GLOBAL_ORIGIN per vehicle
        since the last call and hand them to ``on_message`` (origins also to the book);
        ask the vehicles whose origin is unknown for it; returns how many."""
        with self._latest_lock:
            pending, self._latest = self._latest, {}
        for (sysid, msgid), (stamp, frame) in pending.items():
            try:
                msg = self._codec.decode(frame)
                if msgid == MSGID_GPS_GLOBAL_ORIGIN and self.book is not None:
                    self.book.set_origin(sysid, Geodetic.from_mavlink(msg.latitude, msg.longitude, msg.altitude))
            except Exception:  # a payload pymavlink refuses (or an impossible origin) must not stop the monitor
                self.counters.rx_bad_crc += 1
                if self.book is not None:
                    self.book.undecodable()
                continue
            try:
                self._on_message(sysid, stamp, msg)
            except Exception:  # nor the callback's bug
                log.exception("monitor callback failed for %s from %d", msg.get_type(), sysid)
        self._ask_origins()
        return len(pending)

    # ------------------------------------------------------------------ to the vehicles
    def address_of(self, sysid: int) -> Address | None:
        """Where vehicle ``sysid`` is (its pinned address; see :meth:`VehicleBook.address_of`)."""
        return self.book.address_of(sysid) if self.book is not None else None

    def send_to(self, sysid: int, frame: bytes) -> bool:
        """Send one packed MAVLink frame to vehicle ``sysid`` from the monitor's socket (the
        vehicle answers to it); False if the vehicle has no pinned address or the send failed."""
        address = self.address_of(sysid)
        sock = self._sock
        if address is None or sock is None:
            return False
        try:
            sock.sendto(frame, address)
            return True
        except OSError:
            return False

    def command_long(self, sysid: int, command: int, params: tuple[float, ...] = ()) -> bool:
        """Send COMMAND_LONG ``command`` (up to 7 params) to vehicle ``sysid``'s autopilot."""
        p = (list(params) + [0.0] * 7)[:7]
        spec = self._codec.spec("COMMAND_LONG")
        target = sysid - self._vid_offset  # ``sysid`` is the vid; on the wire its network's sysid
        frame = self._encoder.encode(spec, (target, 1, command, 0, *p), 0.0)
        return self.send_to(sysid, frame)

    def _ask_origins(self) -> None:
        book = self.book
        if book is None:
            return
        now = time.monotonic()
        first, last = self._vid_offset + 1, self._vid_offset + self.network_size
        for sysid in book.admitted:
            if first <= sysid <= last and book.origin_of(sysid) is None and book.address_of(sysid) is not None \
                    and now - self._origin_asked.get(sysid, -math.inf) >= ORIGIN_REQUEST_PERIOD_S:
                self._origin_asked[sysid] = now
                self.command_long(sysid, 512, (float(MSGID_GPS_GLOBAL_ORIGIN),))  # MAV_CMD_REQUEST_MESSAGE


class MavlinkNetworks:
    """The daemon's MAVLink input: one :class:`MavlinkListener` per MAVLink network.

    Network ``k`` listens on ``port + k * stride`` (``port`` 0: a free port each, for
    tests); every listener shares the book, the recorder, the callback and ``last_seen``,
    and speaks vids (see the module docstring).  Networks 0..``count - 1`` open at
    :meth:`start`; :meth:`cover` opens the ones a plan needs beyond them.  It offers what
    the daemon used of a single listener (``port`` is network 0's).
    """

    def __init__(self, bind: str, port: int, *, on_message: PositionCallback, recorder: TlogRecorder | None = None,
                 clock: Callable[[], float] = time.time, book: VehicleBook | None = None,
                 network_size: int = NETWORK_SIZE, stride: int = PORT_STRIDE, count: int = 1) -> None:
        self._bind, self._port, self._stride = bind, int(port), int(stride)
        self._kw: dict[str, Any] = {"on_message": on_message, "recorder": recorder, "clock": clock, "book": book}
        self.network_size = int(network_size)
        self.book = book
        self.last_seen: dict[int, float] = {}
        self.listeners: list[MavlinkListener] = []
        self._initial = max(1, int(count))
        self._lock = threading.Lock()
        self.failed: dict[int, str] = {}  # network -> why its port could not be opened

    def requested_port(self, network: int) -> int:
        return network_port(self._port, network, self._stride) if self._port else 0

    def start(self) -> None:
        self._open(self._initial, raise_errors=True)

    def _open(self, count: int, *, raise_errors: bool) -> None:
        with self._lock:
            for k in range(len(self.listeners), count):
                listener = MavlinkListener(self._bind, self.requested_port(k), network=k,
                                           network_size=self.network_size, last_seen=self.last_seen, **self._kw)
                try:
                    listener.start()
                except OSError as err:
                    if raise_errors:
                        raise
                    reason = f"cannot bind udp://{self._bind}:{self.requested_port(k)}: {err.strerror or err}"
                    if self.failed.get(k) != reason:
                        log.error("MAVLink network %d: %s", k, reason)
                    self.failed[k] = reason
                    return
                self.failed.pop(k, None)
                self.listeners.append(listener)

    def cover(self, vids: Iterable[int]) -> None:
        """Listen on every network the vehicles ``vids`` are in (cheap when already so)."""
        top = max(vids, default=0)
        if top > len(self.listeners) * self.network_size:
            self._open(networks(top, self.network_size), raise_errors=False)

    def stop(self) -> None:
        with self._lock:
            for listener in self.listeners:
                listener.stop()
            self.listeners = []

    @property
    def port(self) -> int:
        """Network 0's port."""
        if not self.listeners:
            raise RuntimeError("listener not started")
        return self.listeners[0].port

    @property
    def ports(self) -> list[int]:
        """Each open network's port, network 0 first."""
        return [listener.port for listener in self.listeners]

    @property
    def frames(self) -> int:
        return sum(listener.frames for listener in self.listeners)

    def listener_of(self, vid: int) -> MavlinkListener | None:
        network = split(vid, self.network_size).network
        listeners = self.listeners
        return listeners[network] if network < len(listeners) else None

    def drain(self) -> int:
        return sum(listener.drain() for listener in list(self.listeners))

    def address_of(self, vid: int) -> Address | None:
        return self.book.address_of(vid) if self.book is not None else None

    def send_to(self, vid: int, frame: bytes) -> bool:
        listener = self.listener_of(vid)
        return listener is not None and listener.send_to(vid, frame)

    def command_long(self, vid: int, command: int, params: tuple[float, ...] = ()) -> bool:
        listener = self.listener_of(vid)
        return listener is not None and listener.command_long(vid, command, params)

    def report(self) -> dict[str, Any]:
        """JSON-ready: the network size and stride, each network's port, ports that failed."""
        return {"network_size": self.network_size, "stride": self._stride, "ports": self.ports,
                "failed": {str(k): v for k, v in self.failed.items()}}
