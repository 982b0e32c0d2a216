"""The tube as every vehicle's geofence: built from the plan, uploaded before start.

What is uploaded (MAVLink fence protocol: a mission of type MAV_MISSION_TYPE_FENCE), two
inclusion polygons, which PX4 ANDs (a vehicle must be inside both):

1. **The tube and its finish area**: the tube's two boundary curves from the start
   terminal to the finishing line, closed :data:`APRON_M` behind the start terminal (a
   wall the control law keeps off; the fence only backs it up), and past the finishing
   line a box that reaches beyond the grown bounds (so there polygon 2 is the limit).
   Past the line the tube no longer applies (a finished vehicle migrates on for the
   run-out, then only avoids its neighbours, pushed on by each arrival: Table 2's swarm
   spreads 6.6 m past its line before the last vehicle is through; the monitor judges no
   tube exit there either).  The start grid is inside the tube
   (``planner/swarm/formation.py``), take-off and landing are vertical and the fence is
   horizontal, so the vehicles are inside from arming to landing and PX4 keeps the
   polygon (it drops an area that does not contain a vehicle's home).  Each boundary
   curve is simplified (Douglas-Peucker, within :data:`SIMPLIFY_M`) and pushed out by the
   same, so the polygon never cuts into the tube and is small (tens of vertices, at most
   :data:`MAX_TUBE_VERTICES`): every item is a round trip, and at 20 % loss each lost one
   costs a retry.
2. **The mission bounds**, grown by :func:`finish_allowance_m` (the run-out, the swarm's
   extent, :data:`APRON_M`: the finishing line may be near the edge of the bounds, as
   Table 2's is, 2 m from it), so a vehicle that leaves the workspace is stopped.

Plane (x, y) goes to geodetic through the plan's anchor with PX4's map projection
(:mod:`columba.planner.mission.frames`: plane x -> east, y -> north), so the fence is
independent of each vehicle's EKF origin.

The upload (:class:`FenceUploader`, pymavlink on its own UDP socket, to each vehicle's
address as the daemon's monitor pinned it) starts in the background as soon as a vehicle
of a planned mission is heard (its first SYS_STATUS; :class:`FenceBook`), so the fence is
normally in place while the agents come up.  The transfer: MISSION_COUNT, answered by
MISSION_REQUEST_INT (or MISSION_REQUEST) for each item, MISSION_ACK at the end;
MISSION_COUNT is repeated while nothing answers (every :data:`RETRY_S`); during the
transfer the vehicle repeats its own requests (PX4 every 250 ms) and the daemon re-sends
an item not followed by the next request within its retransmission timeout (TCP's rule,
RFC 6298: the smoothed round trip plus four of its deviations, at least :data:`RESEND_S`;
a fixed 0.1 s under an 80 +/- 40 ms link sent every item twice, and a duplicate arriving
after the last item is answered by PX4 with MISSION_ACK ERROR, "No transfer").  An ERROR
acknowledgement that may answer such a duplicate (an item was sent more than once) is
not taken as the verdict at once: the transfer listens :data:`LINGER_RTO` timeouts
longer for the ACCEPTED one that answers the real last item; a silence of
:data:`STALL_RETRIES` retry periods restarts it; :data:`ATTEMPTS` transfers within
:data:`TIMEOUT_S` per vehicle.

The policy (:func:`start_gate`): a mission starts only when every vehicle has accepted
its fence.  A vehicle that refuses (a MISSION_ACK error), does not answer (no item
requested within :data:`GATE_WAIT_S` of the start command, or none ever), or is not heard
while others are, keeps the mission from starting: the start is refused naming the vehicle and the reason, the
log says it, and ``mission status --json`` shows every vehicle's outcome under
``geofence``.  The fence is the autopilot's own last line of defence, independent of the
agents; a swarm that flies without it on some vehicle is not the flight that was
planned.  Two exceptions: a vehicle that is answering but not done yet (20 % loss makes
50 items take 5-7 s; agents can be ready sooner) does not hold the start -- it takes off
vertically over the start area, which the fence covers, while the last items arrive; the
log warns and the status lists it under ``in_progress`` until its outcome is in (a
later failure is logged as an error and shown).  And a daemon that hears *none* of the vehicles on MAVLink has no
link to fence them over (an agents-only setup); it starts, logs a warning, and the status
says ``uploaded: false``.

Breaches: the daemon's monitor forwards SYS_STATUS; :class:`FenceBook` counts each fall
of a vehicle's MAV_SYS_STATUS_GEOFENCE health bit (the simulator, like PX4's component
rule, clears it while the vehicle is in breach) and reports the counts in the status.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from columba.planner.mission.ids import NETWORK_SIZE, split

log = logging.getLogger("columba.gcs.geofence")

MAV_MISSION_TYPE_FENCE = 1
CMD_FENCE_POLYGON_INCLUSION = 5001
MAV_FRAME_GLOBAL_INT = 5
MAV_SYS_STATUS_GEOFENCE = 0x100000
MISSION_RESULTS = {
    0: "ACCEPTED", 1: "ERROR", 2: "UNSUPPORTED_FRAME", 3: "UNSUPPORTED", 4: "NO_SPACE", 5: "INVALID",
    6: "INVALID_PARAM1", 7: "INVALID_PARAM2", 8: "INVALID_PARAM3", 9: "INVALID_PARAM4",
    10: "INVALID_PARAM5_X", 11: "INVALID_PARAM6_Y", 12: "INVALID_PARAM7", 13: "INVALID_SEQUENCE",
    14: "DENIED", 15: "OPERATION_CANCELLED",
}

APRON_M = 2.0  # beyond the run-out, and on each side of the finish [m]
MAX_TUBE_VERTICES = 200  # the tube polygon's vertex budget (plus 4 for the bounds)
SIMPLIFY_M = 0.05  # boundary simplification tolerance [m] (the polygon is pushed out by it)
RETRY_S = 0.5  # MISSION_COUNT again after this silence; a stalled transfer restarts
ATTEMPTS = 3  # transfers per vehicle
STALL_RETRIES = 3  # a transfer silent this many RETRY_S (the vehicle re-asks itself) restarts
TIMEOUT_S = 10.0  # per vehicle, all attempts together
RESEND_S = 0.1  # the least retransmission timeout of an item not followed by the next request
LINGER_RTO = 3.0  # an ERROR ack after duplicates waits this many timeouts for the ACCEPTED one
MAX_PARALLEL = 254  # uploads at once: every vehicle of a network (each waits on its own socket)


# ---------------------------------------------------------------------------- geometry


def tube_polygon_xy(tube: Any, *, past_m: float, apron_m: float = APRON_M,
                    max_vertices: int = MAX_TUBE_VERTICES) -> np.ndarray:
    """The tube-and-finish-area inclusion polygon in the plane [m; (K, 2), not closed]:
    the tube, ``apron_m`` behind its start, and past its finishing line a box reaching
    ``past_m`` ahead and aside (aside less where the tube itself lies ahead of the line,
    so the polygon never crosses itself); see the module docstring."""
    left, right = tube.boundaries()
    # each side simplified to within SIMPLIFY_M (Douglas-Peucker), then pushed out by as
    # much, so no chord cuts into the tube; a looser tolerance if the budget demands it
    per_side = max(2, (max_vertices - 6) // 2)
    tol = SIMPLIFY_M
    while True:
        keep_l, keep_r = _simplify(left, tol), _simplify(right, tol)
        if max(len(keep_l), len(keep_r)) <= per_side:
            break
        tol *= 1.5
    out = tube.normal * tol
    left, right = left + out, right - out
    t = np.asarray(tube.tangent_at(tube.length), dtype=float).reshape(2)
    t = t / np.linalg.norm(t)
    n = np.asarray(tube.normal[-1], dtype=float)  # boundaries(): left = centre + normal * radius
    end = np.asarray(tube.end, dtype=float)
    r_end = float(tube.radius[-1])
    # how far aside the finish box may reach on each side: short of any part of the
    # tube (before the finish) that lies ahead of the finishing line
    aside = {1.0: r_end + past_m, -1.0: r_end + past_m}
    ahead = np.vstack([left[:-5], right[:-5]]) - end
    for lateral in (ahead @ n)[(ahead @ t) > -apron_m]:
        side = 1.0 if lateral > 0 else -1.0
        if abs(lateral) > r_end + 0.1:
            aside[side] = max(r_end + tol, min(aside[side], abs(lateral) - 0.5))
    apron = np.array([
        end + n * aside[1.0],
        end + t * past_m + n * aside[1.0],
        end + t * past_m - n * aside[-1.0],
        end - n * aside[-1.0],
    ])
    t0 = np.asarray(tube.tangent_at(0.0), dtype=float).reshape(2)
    t0 = t0 / np.linalg.norm(t0)
    n0 = np.asarray(tube.normal[0], dtype=float)
    start, r0 = np.asarray(tube.start, dtype=float), float(tube.radius[0])
    behind = np.array([start - t0 * apron_m - n0 * r0, start - t0 * apron_m + n0 * r0])  # right, then left
    return np.vstack([left[keep_l], apron, right[keep_r][::-1], behind])


def _simplify(points: np.ndarray, tol: float) -> np.ndarray:
    """Indices of a Douglas-Peucker simplification of a polyline (ends kept)."""
    keep = np.zeros(len(points), dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, len(points) - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        seg = points[b] - points[a]
        rel = points[a + 1:b] - points[a]
        length = float(np.hypot(*seg))
        if length > 0.0:
            d = np.abs(seg[0] * rel[:, 1] - seg[1] * rel[:, 0]) / length
        else:
            d = np.hypot(rel[:, 0], rel[:, 1])
        k = int(np.argmax(d))
        if d[k] > tol:
            m = a + 1 + k
            keep[m] = True
            stack.extend(((a, m), (m, b)))
    return np.flatnonzero(keep)


def bounds_polygon_xy(bounds: Sequence[float], grow_m: float) -> np.ndarray:
    """The mission bounds [xmin, xmax, ymin, ymax] grown by ``grow_m``, as 4 corners."""
    xmin, xmax, ymin, ymax = (float(b) for b in bounds)
    g = float(grow_m)
    return np.array([[xmin - g, ymin - g], [xmax + g, ymin - g], [xmax + g, ymax + g], [xmin - g, ymax + g]])


@dataclass(frozen=True)
class FenceItem:
    """One MISSION_ITEM_INT of the fence (lat/lon degE7)."""

    command: int
    param1: float
    lat_e7: int
    lon_e7: int


def fence_items(polygons_xy: Sequence[np.ndarray], anchor: Sequence[float] | None) -> list[FenceItem]:
    """Inclusion polygons in the plane -> fence items through the plan's ``anchor``."""
    from columba.planner.mission.frames import DEFAULT_ANCHOR, Geodetic, Projection

    proj = Projection(Geodetic(*anchor) if anchor is not None else DEFAULT_ANCHOR)
    items: list[FenceItem] = []
    for poly in polygons_xy:
        for x, y in np.asarray(poly, dtype=float):
            lat, lon, _ = proj.to_geodetic(float(y), float(x))  # plane x -> east, y -> north
            items.append(FenceItem(CMD_FENCE_POLYGON_INCLUSION, float(len(poly)), round(lat * 1e7), round(lon * 1e7)))
    return items


def plan_fence(plan: Any, bounds: Sequence[float] | None) -> list[FenceItem]:
    """The fence of a :class:`~columba.gcs.protocol.SwarmPlan` (and its mission's bounds)."""
    tube = plan.tube.to_tube()
    grow = finish_allowance_m(plan)
    past = grow
    if bounds is not None:
        past += math.hypot(bounds[1] - bounds[0], bounds[3] - bounds[2])  # the grown bounds end it
    polygons = [tube_polygon_xy(tube, past_m=past)]
    if bounds is not None:
        polygons.append(bounds_polygon_xy(bounds, grow))
    return fence_items(polygons, plan.anchor)


def finish_allowance_m(plan: Any) -> float:
    """How far past the finishing line (and the bounds) the swarm may spread [m]: the
    controller's run-out, the swarm's own extent at the start (it packs again past the
    line, each arrival pushing the ones ahead), and :data:`APRON_M`."""
    run_out = float(getattr(plan.controller, "exit_distance_m", 0.0) or 0.0)
    starts = np.array([v.start_xy for v in plan.vehicles], dtype=float).reshape(-1, 2)
    extent = float(np.hypot(*(starts.max(axis=0) - starts.min(axis=0)))) if len(starts) else 0.0
    return run_out + extent + APRON_M


# ---------------------------------------------------------------------------- upload


@dataclass
class FenceOutcome:
    """What one vehicle said to its fence upload."""

    sysid: int
    ok: bool
    items: int
    error: str | None = None
    attempts: int = 0
    seconds: float = 0.0
    at: float = 0.0  # Unix time of the outcome


class FenceUploader:
    """Uploads one fence to many vehicles, each from its own UDP socket (see the module
    docstring); ``bind`` is the local address the sockets bind."""

    def __init__(self, *, bind: str = "127.0.0.1", signing_key: bytes | None = None, retry_s: float = RETRY_S,
                 attempts: int = ATTEMPTS, timeout_s: float = TIMEOUT_S) -> None:
        self.bind = bind
        self.signing_key = signing_key
        self.retry_s = retry_s
        self.attempts = attempts
        self.timeout_s = timeout_s

    def upload_all(self, addresses: Mapping[int, tuple[str, int] | None],
                   items: Sequence[FenceItem]) -> dict[int, FenceOutcome]:
        """Upload ``items`` to every vehicle at once; ``None`` address: not heard yet."""
        out: dict[int, FenceOutcome] = {}
        todo = {s: a for s, a in addresses.items() if a is not None}
        for sysid, address in addresses.items():
            if address is None:
                out[sysid] = FenceOutcome(sysid, False, len(items), "not heard on MAVLink yet (no address)",
                                          at=time.time())
        if todo:
            with ThreadPoolExecutor(max_workers=min(MAX_PARALLEL, len(todo)), thread_name_prefix="gcs-fence") as pool:
                futures = {s: pool.submit(self.upload, s, a, items) for s, a in todo.items()}
                for sysid, fut in futures.items():
                    out[sysid] = fut.result()
        return dict(sorted(out.items()))

    def upload(self, sysid: int, address: tuple[str, int], items: Sequence[FenceItem],
               progress: dict[int, int] | None = None, mavlink_sysid: int | None = None) -> FenceOutcome:
        """One vehicle's fence transfer, with retries; never raises for what the link does.
        ``progress[sysid]``: how many items the vehicle has asked for so far (updated live).
        ``sysid`` is the vehicle id; ``mavlink_sysid`` its sysid in its own MAVLink network
        (default: the same, a mission of one network)."""
        target = sysid if mavlink_sysid is None else mavlink_sysid
        from pymavlink.dialects.v20 import common as mavlink

        t0 = time.monotonic()
        deadline = t0 + self.timeout_s
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        error = "no answer"
        attempt = 0
        try:
            sock.bind((self.bind, 0))
            mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            mav.robust_parsing = True
            if self.signing_key is not None:
                mav.signing.secret_key = self.signing_key
                mav.signing.sign_outgoing = True
                mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            while attempt < self.attempts and time.monotonic() < deadline:
                attempt += 1
                result = self._transfer(sock, mav, mavlink, sysid, address, items, deadline, progress, target)
                if result == 0:
                    return FenceOutcome(sysid, True, len(items), None, attempt, time.monotonic() - t0, time.time())
                if isinstance(result, int):
                    error = f"refused: MISSION_ACK {MISSION_RESULTS.get(result, result)}"
                    break  # a refusal is an answer: the same fence would be refused again
                error = result
        except OSError as err:
            error = f"socket error: {err}"
        finally:
            sock.close()
        return FenceOutcome(sysid, False, len(items), error, attempt, time.monotonic() - t0, time.time())

    def _transfer(self, sock: socket.socket, mav: Any, mavlink: Any, sysid: int, address: tuple[str, int],
                  items: Sequence[FenceItem], deadline: float, progress: dict[int, int] | None,
                  target: int) -> int | str:
        """One transfer: the MISSION_ACK result, or why it stalled (``target``: the vehicle's
        MAVLink sysid in its network; ``sysid``: its vehicle id)."""
        def send(msg: Any) -> None:
            sock.sendto(msg.pack(mav), address)

        count_msg = mavlink.MAVLink_mission_count_message(target, 1, len(items), MAV_MISSION_TYPE_FENCE)
        send(count_msg)
        requested = False
        last_progress = last_item_t = time.monotonic()
        last_seq = -1
        first_sent: dict[int, float] = {}  # item -> when it was first sent (for the round trip)
        sends: dict[int, int] = {}  # item -> times sent
        srtt: float | None = None
        rttvar = 0.0
        error_ack: tuple[int, float] | None = None  # (result, listen until)

        def send_item(seq: int) -> None:
            it = items[seq]
            first_sent.setdefault(seq, time.monotonic())
            sends[seq] = sends.get(seq, 0) + 1
            send(mavlink.MAVLink_mission_item_int_message(
                target, 1, seq, MAV_FRAME_GLOBAL_INT, it.command, 0, 0, it.param1, 0.0, 0.0, 0.0,
                it.lat_e7, it.lon_e7, 0.0, MAV_MISSION_TYPE_FENCE))

        while True:
            now = time.monotonic()
            if error_ack is not None and now >= error_ack[1]:
                return error_ack[0]
            if now >= deadline:
                if error_ack is not None:
                    return error_ack[0]
                return "no answer" if not requested else "transfer stalled (timeout)"
            if requested and now - last_progress > STALL_RETRIES * self.retry_s:
                return "transfer stalled"  # the vehicle stopped asking (or its ACK was lost): again
            if not requested and now - last_progress > self.retry_s:
                send(count_msg)
                last_progress = now
            rto = RESEND_S if srtt is None else max(RESEND_S, srtt + 4.0 * rttvar)
            if requested and error_ack is None and now - last_item_t > rto:
                send_item(last_seq)  # lost on the way? the vehicle ignores a duplicate
                last_item_t = now
            sock.settimeout(max(0.01, min(rto if requested else self.retry_s, deadline - now)))
            try:
                data, _ = sock.recvfrom(65535)
            except (TimeoutError, socket.timeout):
                continue
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # pymavlink's MAVError and friends: a damaged datagram
                continue
            for m in msgs:
                if m.get_srcSystem() != target or getattr(m, "mission_type", None) != MAV_MISSION_TYPE_FENCE:
                    continue
                kind = m.get_type()
                if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and 0 <= m.seq < len(items):
                    t = time.monotonic()
                    if m.seq == last_seq + 1 and sends.get(last_seq) == 1:
                        # the round trip of an item sent once (Karn's rule: never of a re-sent one)
                        sample = t - first_sent[last_seq]
                        if srtt is None:
                            srtt, rttvar = sample, sample / 2.0
                        else:
                            rttvar = 0.75 * rttvar + 0.25 * abs(srtt - sample)
                            srtt = 0.875 * srtt + 0.125 * sample
                    requested = True
                    last_progress = last_item_t = t
                    last_seq = m.seq
                    if progress is not None:
                        progress[sysid] = max(progress.get(sysid, 0), m.seq + 1)
                    send_item(m.seq)
                elif kind == "MISSION_ACK":
                    result = int(m.type)
                    if result == 0:
                        return 0
                    if any(n > 1 for n in sends.values()):
                        # may answer a late duplicate, the real verdict still on its way
                        if error_ack is None:
                            error_ack = (result, time.monotonic() + LINGER_RTO * rto)
                        continue
                    return result


# ---------------------------------------------------------------------------- the daemon's book


class FenceBook:
    """The daemon's record of the fence: each vehicle's upload (done in the background as
    soon as the vehicle is heard while the mission is planned), outcome and breach count."""

    def __init__(self, network_size: int = NETWORK_SIZE) -> None:
        self._lock = threading.Lock()
        self.network_size = network_size  # a vehicle id's sysid in its MAVLink network (planner/mission/ids.py)
        self.name: Callable[[int], str] = str  # how logs name a vehicle (the daemon's VehicleBook.name)
        self.mission_id: str | None = None
        self.key: tuple[str, int] | None = None  # (mission id, plan version) of the outcomes
        self.outcomes: dict[int, FenceOutcome] = {}
        self.breaches: dict[int, int] = {}
        self._healthy: dict[int, bool] = {}
        self._present: set[int] = set()  # vehicles whose SYS_STATUS reports a geofence
        self._pending: dict[int, Future[FenceOutcome]] = {}
        self._progress: dict[int, int] = {}  # items each vehicle has asked for in its upload under way
        self._items: list[FenceItem] = []
        self._pool: ThreadPoolExecutor | None = None

    # ---- uploads
    def ensure(self, daemon: Any, sysids: Sequence[int] | None = None, *, retry_failed: bool = False) -> None:
        """Start the upload to each heard vehicle (of ``sysids``, default all) of the
        daemon's active mission while it is planned, unless one is done or under way
        (or failed, unless ``retry_failed``)."""
        active = daemon._active
        if active is None or active.phase != "planned":
            return
        started: list[tuple[int, Future[FenceOutcome]]] = []
        with self._lock:
            key = (active.id, int(active.plan.version))
            if key != self.key:
                if active.id != self.mission_id:
                    self.mission_id, self.breaches, self._healthy, self._present = active.id, {}, {}, set()
                self.key, self.outcomes, self._pending, self._progress = key, {}, {}, {}
                self._items = plan_fence(active.plan, _mission_bounds(active.record.toml))
            for sysid in active.sysids if sysids is None else sysids:
                done = self.outcomes.get(sysid)
                if sysid in self._pending or (done is not None and (done.ok or not retry_failed)):
                    continue
                self._submit(daemon, sysid, started)
        self._watch(key, started)

    def _submit(self, daemon: Any, sysid: int, started: list[tuple[int, Future[FenceOutcome]]]) -> None:
        """Start vehicle ``sysid``'s upload of ``self._items`` if it is heard (under the lock)."""
        address = daemon.vehicles.address_of(sysid)
        if address is None:
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=MAX_PARALLEL, thread_name_prefix="gcs-fence")
        uploader = FenceUploader(bind=daemon.config.mavlink.bind, signing_key=daemon.vehicles.signing_key)
        self._progress[sysid] = 0
        target = split(sysid, self.network_size).sysid  # the address is its network's; this is its sysid there
        future = self._pool.submit(uploader.upload, sysid, address, list(self._items), self._progress, target)
        self._pending[sysid] = future
        started.append((sysid, future))

    def _watch(self, key: tuple[str, int], started: list[tuple[int, Future[FenceOutcome]]]) -> None:
        """Record each started upload's outcome when it ends.  Called outside the lock: a
        transfer already done (an immediate socket error; 4 items on loopback take a
        millisecond) runs its callback here and now, and _done takes the lock."""
        for sysid, future in started:
            future.add_done_callback(lambda f, k=key, s=sysid: self._done(k, s, f))

    def _done(self, key: tuple[str, int], sysid: int, future: Future[FenceOutcome]) -> None:
        try:
            o = future.result()
        except Exception as err:  # a bug must not leave the vehicle "in progress" for ever
            log.exception("geofence: upload to vehicle %d failed", sysid)
            o = FenceOutcome(sysid, False, len(self._items), f"internal error: {err}", at=time.time())
        if o.ok:
            log.info("geofence: vehicle %s accepted %d items (%d attempt(s), %.2f s)", self.name(sysid), o.items,
                     o.attempts,
                     o.seconds)
        else:
            log.error("geofence: vehicle %s: %s (%d attempt(s), %.2f s)", self.name(sysid), o.error, o.attempts,
                      o.seconds)
        with self._lock:
            if key == self.key:
                self.outcomes[sysid] = o
                self._pending.pop(sysid, None)

    def replan(self, daemon: Any) -> None:
        """A new plan version in flight (a replan, :mod:`columba.gcs.daemon.replan`): every
        heard vehicle gets the grown mission bounds alone as its fence, now.  The new tube
        begins where the swarm is, not around the vehicles' homes, and PX4 drops an
        inclusion area that contains neither a vehicle's home nor (with a breach action)
        where it flies, while the old tube's polygon would hold the vehicles where the new
        route leaves it; the law and the daemon's monitor keep the new tube."""
        active = daemon._active
        bounds = None if active is None else _mission_bounds(active.record.toml)
        if bounds is None:
            return
        started: list[tuple[int, Future[FenceOutcome]]] = []
        with self._lock:
            key = self.key = (active.id, int(active.plan.version))
            self.outcomes, self._pending, self._progress = {}, {}, {}
            self._items = fence_items([bounds_polygon_xy(bounds, finish_allowance_m(active.plan))], active.plan.anchor)
            for sysid in active.sysids:
                self._submit(daemon, sysid, started)
        self._watch(key, started)

    def asked(self, sysid: int) -> bool:
        """Has vehicle ``sysid`` asked for an item of its upload under way?"""
        with self._lock:
            return self._progress.get(sysid, 0) > 0

    def wait(self, timeout_s: float) -> None:
        """Until no upload is under way, or ``timeout_s``."""
        with self._lock:
            pending = list(self._pending.values())
        if pending:
            futures_wait(pending, timeout=timeout_s)
            time.sleep(0.01)  # let the done callbacks record the outcomes

    # ---- breaches
    def observe_sys_status(self, sysid: int, msg: Any, daemon: Any = None) -> None:
        """A SYS_STATUS from ``sysid``: count a fall of the geofence health bit (of a
        vehicle that reports a geofence present); with ``daemon``, a heard vehicle of a
        planned mission gets its fence now (:meth:`ensure`)."""
        present = bool(msg.onboard_control_sensors_present & MAV_SYS_STATUS_GEOFENCE)
        healthy = bool(msg.onboard_control_sensors_health & MAV_SYS_STATUS_GEOFENCE) or not present
        with self._lock:
            if present:
                self._present.add(sysid)
            else:
                self._present.discard(sysid)
            was = self._healthy.get(sysid, True)
            self._healthy[sysid] = healthy
            if was and not healthy:
                self.breaches[sysid] = self.breaches.get(sysid, 0) + 1
                log.warning("geofence: vehicle %s reports a breach (%d so far)", self.name(sysid), self.breaches[sysid])
        if daemon is not None:
            self.ensure(daemon, [sysid])

    def report(self) -> dict[str, Any]:
        """JSON-ready: per-vehicle upload outcome, breaches (total and by vehicle), and the
        vehicles whose SYS_STATUS reports a geofence present (enforced)."""
        with self._lock:
            return {
                "mission_id": self.mission_id,
                "plan_version": None if self.key is None else self.key[1],
                "uploaded": bool(self.outcomes) and not self._pending and all(o.ok for o in self.outcomes.values()),
                "vehicles": {str(s): asdict(o) for s, o in sorted(self.outcomes.items())},
                "in_progress": {str(s): f"{self._progress.get(s, 0)}/{len(self._items)}" for s in sorted(self._pending)},
                "breaches": sum(self.breaches.values()),
                "breaches_by_vehicle": {str(s): n for s, n in sorted(self.breaches.items())},
                "breached_now": sorted(s for s, ok in self._healthy.items() if not ok),
                "reported_by": sorted(self._present),  # SYS_STATUS says a geofence is loaded
            }


def _mission_bounds(toml_text: str) -> tuple[float, float, float, float] | None:
    """``environment.bounds`` of a stored (already validated) mission text."""
    import tomllib

    try:
        bounds = tomllib.loads(toml_text).get("environment", {}).get("bounds")
    except tomllib.TOMLDecodeError:
        return None
    return None if bounds is None else (float(bounds[0]), float(bounds[1]), float(bounds[2]), float(bounds[3]))


GATE_WAIT_S = 3.0  # a start waits this long for uploads under way (clients wait 5 s for an answer)


def start_gate(daemon: Any, mission_id: str | None) -> dict[str, Any] | None:
    """Called by ``GcsDaemon.command`` before a start: on the first start of the active
    mission (phase ``planned``) every vehicle must have accepted its fence; the refusal to
    return instead of starting, or None to go on (see the module docstring).

    Uploads normally happened in the background while the agents came up; the gate starts
    any missing (and retries failed) ones and waits up to :data:`GATE_WAIT_S` for them.
    A vehicle that refuses, does not answer, or is not heard while others are, refuses
    the start; one answering but not done goes on uploading during the take-off; a daemon
    that hears none of the plan's vehicles on MAVLink starts without a fence (logged,
    ``geofence.uploaded`` false).  Runs outside the daemon's lock; the phase is checked
    again by the command itself.
    """
    with daemon._lock:
        active = daemon._active
        if active is None or active.phase != "planned" or mission_id not in (None, active.id):
            return None  # nothing to fence, a resume, or a refusal command() gives itself
        record, sysids = active.record, list(active.sysids)
    book: FenceBook = daemon.fence
    book.ensure(daemon, retry_failed=True)
    book.wait(GATE_WAIT_S)
    addresses = {s: daemon.vehicles.address_of(s) for s in sysids}
    if all(a is None for a in addresses.values()):
        log.warning("geofence: no vehicle of mission %s heard on MAVLink; starting without a geofence", record.id)
        return None
    report = book.report()
    problems, uploading = [], []
    for sysid in sysids:
        outcome = report["vehicles"].get(str(sysid))
        if str(sysid) in report["in_progress"]:
            if book.asked(sysid):
                uploading.append(sysid)  # answering, slowly (a lossy link): done during the take-off
            else:
                problems.append(f"vehicle {sysid}: no answer to the fence upload within {GATE_WAIT_S:g} s")
        elif outcome is None:
            problems.append(f"vehicle {sysid}: not heard on MAVLink")
        elif not outcome["ok"]:
            problems.append(f"vehicle {sysid}: {outcome['error']}")
    if not problems:
        if uploading:
            log.warning("geofence: mission %s starts with the fence still uploading to vehicle(s) %s (answering; "
                        "the take-off is vertical, over the start area the fence covers)", record.id,
                        ", ".join(map(str, uploading)))
        return None
    reason = "geofence not on every vehicle: " + "; ".join(problems)
    log.error("start of mission %s refused: %s", record.id, reason)
    return {"ok": False, "command": "start", "mission_id": record.id, "phase": "planned", "error": reason}
