"""The running simulator: every vehicle's sockets, physics and telemetry in one loop.

``SimServer(config)`` is usable in-process (tests, other helpers, benchmarks)::

    with SimServer(SimConfig(count=3, base_port=free_port)) as sim:
        sim.local_address(1)     # where vehicle 1's socket is bound
        sim.vehicle_state(1)     # armed, mode, position ...

and by the CLI through :meth:`SimServer.run_forever`.  One thread runs a selector over
all vehicle sockets, steps the vectorised physics at ``physics_rate_hz``, runs the
vehicles' state machines at ``supervisor_rate_hz`` and sends whatever telemetry is due
(a per-vehicle, per-message schedule held in numpy arrays).  Nothing a peer sends can
stop the loop: every frame is split, CRC-checked, signature-checked and dispatched
defensively, and every oddity is counted (:meth:`SimServer.counters`).

A vehicle with an impaired link (``SimConfig.link``, ``vehicle_links``, ``blackouts``)
has its datagrams passed through :class:`~columba.vehicle_sim.impairment.ImpairedLink`
both ways: what it loses is never sent or never processed, what it delays waits in the
network's delay line, which this loop serves between physics ticks (its earliest due
time bounds the selector timeout).  What the links did is in :meth:`SimServer.link_stats`.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import columba.vehicle_sim.fence as gf
from columba.gcs.mavlink.codec import FrameEncoder, LinkCounters, MessageCodec, RawFrame, split_frames
from columba.gcs.mavlink.modes import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FlightMode, mode_from_px4
from columba.gcs.mavlink.signing import SignatureVerifier, Signer, Verdict
from columba.vehicle_sim.config import DEFAULT_RATES_HZ, SimConfig, default_grid_ned
from columba.vehicle_sim.fleet import Fleet
from columba.vehicle_sim.impairment import DIRECTIONS, DOWN, UP, DirectionCounters, ImpairedLink
from columba.vehicle_sim.network import Address, Network, UdpEndpoint
from columba.vehicle_sim.telemetry import Snapshot, TelemetryBuilder
from columba.vehicle_sim.vehicle import (
    FORCE_DISARM_MAGIC,
    MavResult,
    SetpointRejected,
    Vehicle,
    parse_setpoint,
)

log = logging.getLogger("columba.sim")

STREAMS: tuple[str, ...] = tuple(DEFAULT_RATES_HZ)

# MAV_CMD numbers the simulator understands
CMD_NAV_LOITER_UNLIM = 17
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_DO_CHANGE_SPEED = 178
CMD_DO_SET_HOME = 179
CMD_DO_REPOSITION = 192
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

_LATENCY_LOG = 10_000
_MAX_CATCH_UP_S = 0.25  # longest single physics step after a stall (longer stalls lose time)
_MAX_LOCAL_M = 100_000.0  # geodetic targets further than this from the origin are refused
# held datagrams due within this of each other leave on one wake-up of the loop (250
# vehicles' delayed telemetry would otherwise wake it ~15 000 times a second)
_HOLD_SLACK_S = 0.001

# fence transfers, as PX4's mission manager (mavlink_mission.cpp) runs them
FENCE_MAX_ITEMS = 256  # PX4's dataman fence capacity is board-dependent; this simulator's
_FENCE_RETRY_S = 0.25  # an unanswered MISSION_REQUEST_INT is sent again after this
_FENCE_TIMEOUT_S = 5.0  # a transfer silent this long is dropped
_MISSION_MESSAGES = frozenset((
    "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT",
    "MISSION_REQUEST", "MISSION_CLEAR_ALL", "MISSION_ACK",
))


@dataclass
class _FenceUpload:
    """A fence upload in progress to one vehicle, from one peer."""

    address: Address
    sysid: int  # the uploader's system and component (the targets of our requests)
    compid: int
    count: int
    items: list[gf.FenceItem]
    last_rx_s: float
    last_request_s: float


@dataclass(frozen=True)
class VehicleState:
    """A consistent snapshot of one vehicle (local NED [m], [m/s])."""

    sysid: int
    armed: bool
    mode: FlightMode
    custom_mode: int
    landed: bool
    landed_state: int
    failsafe: bool
    position_ned: tuple[float, float, float]
    velocity_ned: tuple[float, float, float]
    yaw_rad: float
    offboard_available: bool
    last_setpoint_rejection: str | None = None  # why the latest refused setpoint was refused


class SimServer:
    """Many simulated PX4 multicopters behind one selector (see the module docstring)."""

    def __init__(
        self,
        config: SimConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.clock = clock
        self.wall_clock = wall_clock
        n = config.count
        initial = config.initial_positions_ned or default_grid_ned(n, config.grid_spacing_m)
        self.fleet = Fleet(initial, [config.limits_of(i + 1) for i in range(n)], config.conditions)
        self.vehicles = [Vehicle(i + 1, config, tuple(initial[i])) for i in range(n)]
        self._guidance_seen = [-1] * n
        self.codec = MessageCodec()
        signers = [config.signing_key_of(i + 1) for i in range(n)]
        self.encoders = [FrameEncoder(i + 1, 1, Signer(k) if k else None) for i, k in enumerate(signers)]
        self._keys = signers
        self.verifiers: list[SignatureVerifier | None] = [None] * n
        self.link_counters = [LinkCounters() for _ in range(n)]
        self.links: list[ImpairedLink | None] = [None] * n  # impaired links (kept after close, for stats)
        self.snapshot = Snapshot()
        self.network: Network | None = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._running = False
        self.boot_time_s = self.clock()
        self.telemetry = TelemetryBuilder(
            self.codec, self.encoders, self.vehicles, self.snapshot, config.origin, self.boot_time_s, wall_clock
        )
        m = len(STREAMS)
        default = np.array([_interval(config.rate_hz(name)) for name in STREAMS])
        self._default_interval = default
        self.interval_s = np.tile(default, (n, 1))
        self.due_s = np.full((n, m), np.inf)
        self._stream_builders = [self.telemetry.builders[name] for name in STREAMS]
        self._lpn_col = STREAMS.index("LOCAL_POSITION_NED")
        # not sent during a field dropout (config.conditions; vehicle_sim/fleet.py)
        self._estimate_cols = frozenset(STREAMS.index(m) for m in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"))
        self._hb_col = STREAMS.index("HEARTBEAT")
        self._ess_col = STREAMS.index("EXTENDED_SYS_STATE")
        self._status_seen: list[tuple[object, ...] | None] = [None] * n
        self._pending_setpoint = [math.nan] * n
        self._last_rejection: list[str | None] = [None] * n
        self.latencies_s: list[deque[float]] = [deque(maxlen=_LATENCY_LOG) for _ in range(n)]
        self._fence_uploads: list[_FenceUpload | None] = [None] * n
        self._fence_done: list[tuple[Address, int, int] | None] = [None] * n  # the last upload: peer, count, result
        self._breaches_seen = [0] * n
        self._sys_col = STREAMS.index("SYS_STATUS")
        self.tx_by_message = np.zeros((n, m), dtype=np.int64)
        self.cpu_seconds = 0.0  # CPU time of the loop thread
        self.loop_overruns = 0  # times the loop fell behind and integrated a longer step
        self.handler_errors = 0
        self.error: BaseException | None = None

    # ---- lifecycle -----------------------------------------------------------------

    def open(self) -> SimServer:
        """Bind every vehicle's socket (idempotent).  Raises OSError if a bind fails."""
        if self.network is not None:
            return self
        cfg = self.config
        # numeric, so a peer's source address and a destination compare equal
        host = socket.gethostbyname(cfg.target_host)
        net = Network()
        try:
            for i in range(cfg.count):
                sysid = i + 1
                port = cfg.local_base_port + i if cfg.local_base_port else 0
                dests: list[Address] = [(host, cfg.offboard_port(sysid))]
                if cfg.gcs_port is not None:
                    dests.append((host, cfg.gcs_port))
                net.add(UdpEndpoint(i, (cfg.bind_address, port), dests))
        except OSError:
            net.close()
            raise
        now_wall = self.wall_clock()
        self.verifiers = [SignatureVerifier(k, now_wall) if k else None for k in self._keys]
        self.network = net
        now = self.clock()
        self.boot_time_s = self.telemetry.boot_time_s = now
        for ep in net.endpoints:
            sysid = ep.index + 1
            link, blackouts = cfg.link_of(sysid), cfg.blackouts_of(sysid)
            if link.active or blackouts:
                ep.link = self.links[ep.index] = ImpairedLink(sysid, link, blackouts, cfg.link_seed, now)
        # spread each stream's phase over its interval, so 250 heartbeats do not leave at once
        rng = np.random.default_rng(12345)
        phase = rng.random(self.interval_s.shape)
        with np.errstate(invalid="ignore"):
            self.due_s = np.where(np.isfinite(self.interval_s), now + phase * self.interval_s, np.inf)
        self.due_s[:, STREAMS.index("HEARTBEAT")] = now + phase[:, 0] * 0.2  # heartbeat soon
        for i, v in enumerate(self.vehicles):
            self._status_seen[i] = (v.mode, v.armed, v.landed, v.failsafe)  # keep the phases spread
            self._sync_vehicle(i, now)
        self.snapshot.refresh(self.fleet, now)
        return self

    def start(self) -> SimServer:
        """Open the sockets and run the loop in a background thread."""
        self.open()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run_guarded, name="columba-sim", daemon=True)
            self._thread.start()
        return self

    def run_forever(self) -> None:
        """Open and run the loop in the calling thread until :meth:`request_stop`.

        A stop requested before the loop starts (a signal right after the ready line)
        is honoured: a server runs once.
        """
        self.open()
        try:
            self._loop()
        finally:
            self.close()

    def request_stop(self) -> None:
        """Ask the loop to end (safe from signal handlers and other threads)."""
        self._stop.set()
        if self.network is not None:
            self.network.wake()

    def stop(self) -> None:
        """Stop the loop thread and close every socket."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.close()

    def close(self) -> None:
        with self._lock:
            if self.network is not None:
                self.network.close()
                self.network = None

    def __enter__(self) -> SimServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._running

    # ---- public queries (thread-safe) ------------------------------------------------

    def local_address(self, sysid: int) -> Address:
        """The (host, port) vehicle ``sysid``'s socket is bound to."""
        if self.network is None:
            raise RuntimeError("simulator not open")
        return self.network.endpoints[sysid - 1].local_address

    def vehicle_state(self, sysid: int) -> VehicleState:
        with self._lock:
            i = sysid - 1
            v = self.vehicles[i]
            p = self.fleet.position_ned[i]
            vel = self.fleet.velocity_ned[i]
            return VehicleState(
                sysid=sysid, armed=v.armed, mode=v.mode, custom_mode=v.mode.custom_mode, landed=v.landed,
                landed_state=int(v.landed_state()), failsafe=v.failsafe,
                position_ned=(float(p[0]), float(p[1]), float(p[2])),
                velocity_ned=(float(vel[0]), float(vel[1]), float(vel[2])),
                yaw_rad=float(self.fleet.yaw_rad[i]), offboard_available=v.offboard_available(self.clock()),
                last_setpoint_rejection=self._last_rejection[i],
            )

    def counters(self, sysid: int | None = None) -> dict[str, int]:
        """Link counters of one vehicle, or summed over the fleet."""
        with self._lock:
            if sysid is not None:
                return self.link_counters[sysid - 1].as_dict()
            total = LinkCounters()
            for c in self.link_counters:
                total.add(c)
            out = total.as_dict()
            out["handler_errors"] = self.handler_errors
            out["loop_overruns"] = self.loop_overruns
            return out

    def link_stats(self, sysid: int | None = None) -> dict[str, dict[str, int]]:
        """What the link impairments did, ``{"up": {...}, "down": {...}}`` with keys
        dropped, dropped_blackout, duplicated, delayed (datagrams): one vehicle's, or
        summed over the fleet.  All zero for a perfect link."""
        with self._lock:
            links = self.links if sysid is None else self.links[sysid - 1:sysid]
            total = (DirectionCounters(), DirectionCounters())
            for link in links:
                if link is not None:
                    for d in (UP, DOWN):
                        total[d].add(link.counters[d])
            return {name: total[d].as_dict() for d, name in enumerate(DIRECTIONS)}

    def setpoint_times(self, sysid: int) -> list[float]:
        """Arrival times [s, this server's monotonic clock] of accepted setpoints."""
        with self._lock:
            return list(self.vehicles[sysid - 1].setpoint_times)

    def setpoint_gap_stats(self, sysid: int) -> dict[str, float | None]:
        """Gaps between consecutive accepted setpoints [s]: count, p50, p99, max."""
        return _gap_stats(self.setpoint_times(sysid))

    def latency_stats(self, sysid: int) -> dict[str, float | None]:
        """Setpoint arrival to the next LOCAL_POSITION_NED sent [s]: count, p50, p99, max."""
        with self._lock:
            values = list(self.latencies_s[sysid - 1])
        return _summary(values)

    def stats(self) -> dict[str, Any]:
        """Everything a benchmark wants, JSON-ready."""
        with self._lock:
            per_vehicle = {}
            for i, v in enumerate(self.vehicles):
                times = list(v.setpoint_times)
                local = self.network.endpoints[i].local_address if self.network is not None else None
                per_vehicle[str(v.sysid)] = {
                    "local_address": None if local is None else f"{local[0]}:{local[1]}",
                    "setpoints": len(times),
                    "setpoint_gap_s": _gap_stats(times),
                    "setpoint_to_telemetry_s": _summary(list(self.latencies_s[i])),
                    "counters": self.link_counters[i].as_dict(),
                    "tx_by_message": {name: int(self.tx_by_message[i, j]) for j, name in enumerate(STREAMS)},
                    "link": self.link_stats(v.sysid),
                }
            return {
                "count": self.config.count,
                "uptime_s": self.clock() - self.boot_time_s,
                "cpu_s": self.cpu_seconds,
                "counters": self.counters(),
                "link": self.link_stats(),
                "vehicles": per_vehicle,
            }

    def write_stats(self, path: str | Path, include_times: bool = True) -> None:
        data = self.stats()
        if include_times:
            with self._lock:
                for v in self.vehicles:
                    data["vehicles"][str(v.sysid)]["setpoint_times_s"] = list(v.setpoint_times)
        Path(path).write_text(json.dumps(data, indent=1))

    def set_message_rate(self, sysid: int, message: str, rate_hz: float | None) -> None:
        """Change one stream's rate (None = the configured default, 0 = off)."""
        with self._lock:
            self._set_interval(sysid - 1, STREAMS.index(message), None if rate_hz is None else _interval(rate_hz))

    # ---- the loop ----------------------------------------------------------------------

    def _run_guarded(self) -> None:
        try:
            self._loop()
        except BaseException as err:  # pragma: no cover - reported, not swallowed
            self.error = err
            log.exception("simulator loop died")
            raise

    def _loop(self) -> None:
        cfg = self.config
        net = self.network
        assert net is not None
        dt = 1.0 / cfg.physics_rate_hz
        supervise_every = max(1, round(cfg.physics_rate_hz / cfg.supervisor_rate_hz))
        tick = 0
        physics_t = self.clock()  # the time the fleet's state describes
        next_peer_expiry = physics_t + 1.0
        cpu0 = time.thread_time()
        self._running = True
        try:
            while not self._stop.is_set():
                deadline = physics_t + dt
                held_due = net.next_due_s
                if held_due is not None and held_due + _HOLD_SLACK_S < deadline:
                    deadline = held_due + _HOLD_SLACK_S
                ready = net.poll(deadline - self.clock())
                with self._lock:
                    if ready:
                        now = self.clock()
                        for ep in ready:
                            for data, address in ep.receive(1):  # see UdpEndpoint.receive
                                if ep.link is None:
                                    self._on_datagram(ep, data, address, now)
                                else:
                                    self._on_impaired_datagram(ep, ep.link, data, address, now)
                    if held_due is not None or net.next_due_s is not None:
                        self._release_held(self.clock())
                    now = self.clock()
                    if now < physics_t + dt:
                        continue
                    steps = 0
                    while now >= physics_t + dt and steps < 4:
                        self.fleet.step(dt)
                        physics_t += dt
                        steps += 1
                        tick += 1
                        if tick % supervise_every == 0:
                            self._supervise(now)
                    if now >= physics_t + dt:
                        # starved (a busy machine): integrate the lost time in one step --
                        # the model is exact for any dt -- so simulated time keeps up with
                        # the clock and telemetry stays consistent with its timestamps
                        lag = now - physics_t
                        self.loop_overruns += 1
                        self.fleet.step(min(lag, _MAX_CATCH_UP_S))
                        physics_t = now
                        self._supervise(now)
                    self.snapshot.refresh(self.fleet, physics_t)
                    self._send_due(now)
                    if now >= next_peer_expiry:
                        next_peer_expiry = now + 1.0
                        for ep in net.endpoints:
                            ep.expire_peers(now, cfg.peer_timeout_s)
                        wall = self.wall_clock()
                        for ver in self.verifiers:
                            if ver is not None:
                                ver.advance_clock(wall)
                    self.cpu_seconds = time.thread_time() - cpu0
        finally:
            self._running = False
            self.cpu_seconds = time.thread_time() - cpu0

    def _supervise(self, now: float) -> None:
        pos = self.fleet.position_ned.tolist()
        vel = self.fleet.velocity_ned.tolist()
        for i, v in enumerate(self.vehicles):
            try:
                v.update(now, pos[i], vel[i])
            except Exception:
                self.handler_errors += 1
                log.exception("vehicle %d: state machine error", i + 1)
            self._sync_vehicle(i, now)

    def _sync_vehicle(self, i: int, now: float) -> None:
        """Copy changed guidance into the fleet; announce a changed status at once."""
        v = self.vehicles[i]
        if v.outbox and self.network is not None:
            ep = self.network.endpoints[i]
            while v.outbox:
                severity, text = v.outbox.popleft()
                log.info("vehicle %d: %s", v.sysid, text)
                self._broadcast(ep, self._pack(i, "STATUSTEXT", (severity, text[:50], 0, 0)), now)
        if v.fence_breaches != self._breaches_seen[i]:
            # a breach shows in SYS_STATUS (geofence health) at once, not at the next 1 Hz one
            self._breaches_seen[i] = v.fence_breaches
            self.due_s[i, self._sys_col] = min(self.due_s[i, self._sys_col], now)
        upload = self._fence_uploads[i]
        if upload is not None:
            self._fence_upload_timers(i, upload, now)
        if v.guidance_version != self._guidance_seen[i]:
            self.fleet.set_guidance(i, v.guidance)
            self._guidance_seen[i] = v.guidance_version
        status = (v.mode, v.armed, v.landed, v.failsafe)
        if status != self._status_seen[i]:
            # like PX4, a mode or arming change goes out now, not at the next 1 Hz beat
            # (MAVSDK gives up on offboard if the heartbeat is slow to show it)
            self._status_seen[i] = status
            link = self.links[i]
            if link is not None and v.mode is FlightMode.OFFBOARD:
                link.note_offboard(now)  # blackouts counted from offboard entry start now
            self.due_s[i, self._hb_col] = min(self.due_s[i, self._hb_col], now)
            self.due_s[i, self._ess_col] = min(self.due_s[i, self._ess_col], now)

    def _send_due(self, now: float) -> None:
        rows, cols = np.nonzero(self.due_s <= now)
        if rows.size == 0:
            return
        net = self.network
        assert net is not None
        builders = self._stream_builders
        lpn = self._lpn_col
        endpoints = net.endpoints
        dropped = self.fleet.position_dropped
        for i, m in zip(rows.tolist(), cols.tolist()):
            if dropped[i] and m in self._estimate_cols:
                continue  # the vehicle's position estimate is in a dropout
            try:
                frame = builders[m](i, now)
            except Exception:  # a bug must cost one message, not the fleet
                self.handler_errors += 1
                log.exception("vehicle %d: cannot build %s", i + 1, STREAMS[m])
                continue
            self._broadcast(endpoints[i], frame, now)
            if m == lpn:
                t = self._pending_setpoint[i]
                if t == t:  # not NaN
                    self.latencies_s[i].append(now - t)
                    self._pending_setpoint[i] = math.nan
        np.add.at(self.tx_by_message, (rows, cols), 1)
        due = self.due_s[rows, cols] + self.interval_s[rows, cols]
        # never burst to catch up: a late message moves the schedule
        self.due_s[rows, cols] = np.where(due < now, now + self.interval_s[rows, cols], due)

    def _broadcast(self, ep: UdpEndpoint, frame: bytes, now: float) -> None:
        self.link_counters[ep.index].tx_messages += 1
        if ep.link is None:
            for address in ep.targets:
                self._send(ep, frame, address)
        else:
            self._send_impaired(ep, ep.link, frame, ep.targets, now)

    def _reply(self, ep: UdpEndpoint, frame: bytes, address: Address, now: float) -> None:
        self.link_counters[ep.index].tx_messages += 1
        if ep.link is None:
            self._send(ep, frame, address)
        else:
            self._send_impaired(ep, ep.link, frame, (address,), now)

    def _send(self, ep: UdpEndpoint, frame: bytes, address: Address) -> None:
        c = self.link_counters[ep.index]
        if ep.send(frame, address):
            c.tx_datagrams += 1
            c.tx_bytes += len(frame)
        else:
            c.tx_errors += 1

    def _send_impaired(self, ep: UdpEndpoint, link: ImpairedLink, frame: bytes,
                       addresses: tuple[Address, ...], now: float) -> None:
        """One transmission to ``addresses``: lost, sent now, or held, as the link says."""
        if not addresses:
            return
        for delay in link.admit(UP, now, len(addresses)):
            if delay > 0.0:
                assert self.network is not None
                self.network.hold(now + delay, ep, False, frame, addresses)
            else:
                for address in addresses:
                    self._send(ep, frame, address)

    def _on_impaired_datagram(self, ep: UdpEndpoint, link: ImpairedLink, data: bytes, address: Address,
                              now: float) -> None:
        """A datagram arrived on an impaired link: lost, processed now, or held."""
        for delay in link.admit(DOWN, now):
            if delay > 0.0:
                assert self.network is not None
                self.network.hold(now + delay, ep, True, data, (address,))
            else:
                self._on_datagram(ep, data, address, now)

    def _release_held(self, now: float) -> None:
        """Send, or process, the held datagrams now due (unless a blackout has begun)."""
        assert self.network is not None
        for _, _, ep, incoming, data, addresses in self.network.pop_due(now):
            link = ep.link
            assert link is not None
            if incoming:
                if link.deliverable(DOWN, now):
                    self._on_datagram(ep, data, addresses[0], now)
            elif link.deliverable(UP, now, len(addresses)):
                for address in addresses:
                    self._send(ep, data, address)

    # ---- input ---------------------------------------------------------------------------

    def _on_datagram(self, ep: UdpEndpoint, data: bytes, address: Address, now: float) -> None:
        i = ep.index
        c = self.link_counters[i]
        c.rx_datagrams += 1
        c.rx_bytes += len(data)
        verifier = self.verifiers[i]
        for raw in split_frames(data, c):  # CRC-checked; garbage, bad and unknown frames counted
            try:
                msg = self.codec.decode(raw.data)
            except Exception:  # a payload pymavlink refuses: MAVError, struct.error, UnicodeError ...
                c.rx_bad_crc += 1
                continue
            if verifier is not None:
                verdict = verifier.check(raw.data)
                if verdict is not Verdict.OK:
                    if verdict is Verdict.UNSIGNED:
                        c.rx_unsigned_rejected += 1
                    elif verdict is Verdict.REPLAY or verdict is Verdict.STALE:
                        c.rx_replay += 1
                    else:
                        c.rx_bad_signature += 1
                    continue
            c.rx_frames += 1
            ep.note_peer(address, now)
            try:
                self._dispatch(ep, msg, raw, address, now)
            except Exception:
                self.handler_errors += 1
                log.exception("vehicle %d: error handling %s", i + 1, msg.get_type())
            self._sync_vehicle(i, now)

    def _dispatch(self, ep: UdpEndpoint, msg: Any, raw: RawFrame, address: Address, now: float) -> None:
        i = ep.index
        sysid = i + 1
        c = self.link_counters[i]
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system != sysid or msg.target_component not in (0, 1):
                c.rx_wrong_target += 1
                return
            try:
                sp = parse_setpoint(  # positions are about the vehicle's EKF origin: to the world frame
                    msg.coordinate_frame, msg.type_mask, self.telemetry.to_world(i, msg.x, msg.y, msg.z),
                    (msg.vx, msg.vy, msg.vz),
                    (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate,
                )
            except SetpointRejected as err:
                c.setpoints_rejected += 1
                self._last_rejection[i] = str(err)
                if c.setpoints_rejected in (1, 10, 100) or c.setpoints_rejected % 1000 == 0:
                    log.info("vehicle %d: SET_POSITION_TARGET_LOCAL_NED from %s:%d rejected (%d so far): %s",
                             sysid, address[0], address[1], c.setpoints_rejected, err)
                return
            c.setpoints_accepted += 1
            self.vehicles[i].on_setpoint(sp, now)
            if self._pending_setpoint[i] != self._pending_setpoint[i]:
                self._pending_setpoint[i] = now
        elif kind == "COMMAND_LONG" or kind == "COMMAND_INT":
            if msg.target_system not in (0, sysid) or msg.target_component not in (0, 1):
                c.rx_wrong_target += 1
                return
            c.commands += 1
            if kind == "COMMAND_LONG":
                params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            else:
                z = msg.z
                if msg.frame in (3, 6):  # MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT): height above home
                    z = z + self.config.origin[2]
                params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, z]
            result, follow_up = self._command(i, msg.command, params, now)
            self._reply(ep, self.telemetry.command_ack(i, msg.command, int(result), raw.sysid, raw.compid), address,
                        now)
            if follow_up is not None:
                self._reply(ep, follow_up, address, now)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                self._reply(ep, self.telemetry.timesync(i, int(self.wall_clock() * 1e9), msg.ts1), address, now)
        elif kind == "PARAM_REQUEST_LIST":
            if msg.target_system in (0, sysid):
                params = self._params(i)
                for index, (name, value) in enumerate(params):
                    self._reply(ep, self.telemetry.param_value(i, name, value, index, len(params)), address, now)
        elif kind == "PARAM_REQUEST_READ" or kind == "PARAM_SET":
            if msg.target_system in (0, sysid):
                if kind == "PARAM_SET":
                    self._set_param(i, msg.param_id, msg.param_value)
                params = self._params(i)
                names = [n for n, _ in params]
                index = msg.param_index if kind == "PARAM_REQUEST_READ" else -1
                if not (0 <= index < len(params)):
                    index = names.index(msg.param_id) if msg.param_id in names else -1
                if index >= 0:
                    name, value = params[index]
                    self._reply(ep, self.telemetry.param_value(i, name, value, index, len(params)), address, now)
        elif kind in _MISSION_MESSAGES:
            if msg.target_system in (0, sysid):
                self._on_mission(ep, kind, msg, raw, address, now)
        elif kind != "HEARTBEAT":
            c.rx_ignored += 1

    # ---- the fence (mission protocol, mission_type FENCE) --------------------------------

    def _pack(self, i: int, name: str, values: tuple[Any, ...]) -> bytes:
        enc = self.encoders[i]
        return enc.encode(self.codec.spec(name), values, self.wall_clock() if enc.signer else 0.0)

    def _mission_ack(self, i: int, sysid: int, compid: int, result: int, mission_type: int) -> bytes:
        return self._pack(i, "MISSION_ACK", (sysid, compid, result, mission_type))

    def _fence_request(self, i: int, upload: _FenceUpload, now: float) -> None:
        assert self.network is not None
        upload.last_request_s = now
        frame = self._pack(i, "MISSION_REQUEST_INT",
                           (upload.sysid, upload.compid, len(upload.items), gf.MAV_MISSION_TYPE_FENCE))
        self._reply(self.network.endpoints[i], frame, upload.address, now)

    def _fence_upload_timers(self, i: int, upload: _FenceUpload, now: float) -> None:
        if now - upload.last_rx_s > _FENCE_TIMEOUT_S:
            self._fence_uploads[i] = None
            self.vehicles[i].outbox.append((2, "Operation timeout"))
        elif now - upload.last_request_s > _FENCE_RETRY_S:
            self._fence_request(i, upload, now)

    def _on_mission(self, ep: UdpEndpoint, kind: str, msg: Any, raw: RawFrame, address: Address, now: float) -> None:
        """The mission protocol: fences stored and served; other mission types have none."""
        i = ep.index
        v = self.vehicles[i]
        mtype = getattr(msg, "mission_type", 0)
        fence_type = mtype == gf.MAV_MISSION_TYPE_FENCE
        if kind == "MISSION_REQUEST_LIST":
            count = len(v.fence_items) if fence_type else 0
            self._reply(ep, self._pack(i, "MISSION_COUNT", (raw.sysid, raw.compid, count, mtype)), address, now)
        elif kind == "MISSION_CLEAR_ALL":
            if fence_type or mtype == gf.MAV_MISSION_TYPE_ALL:
                self._fence_uploads[i] = None
                self._load_fence(i, ())
            self._reply(ep, self._mission_ack(i, raw.sysid, raw.compid, gf.MISSION_ACCEPTED, mtype), address, now)
        elif kind == "MISSION_COUNT":
            if not fence_type:
                self._reply(ep, self._mission_ack(i, raw.sysid, raw.compid, gf.MISSION_UNSUPPORTED, mtype),
                            address, now)
            elif msg.count > FENCE_MAX_ITEMS:
                self._reply(ep, self._mission_ack(i, raw.sysid, raw.compid, gf.MISSION_NO_SPACE, mtype), address, now)
            elif msg.count == 0:
                self._fence_uploads[i] = None
                self._load_fence(i, ())
                self._reply(ep, self._mission_ack(i, raw.sysid, raw.compid, gf.MISSION_ACCEPTED, mtype), address, now)
            else:
                upload = _FenceUpload(address, raw.sysid, raw.compid, msg.count, [], now, now)
                self._fence_uploads[i] = upload
                self._fence_request(i, upload, now)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            upload = self._fence_uploads[i]
            if not fence_type:
                return
            if upload is None or address != upload.address:
                # PX4 (mavlink_mission.cpp): the last item again after a completed upload is
                # a lost ACK, answered again; any other item outside a transfer is an error
                done = self._fence_done[i]
                repeat = done is not None and done[0] == address and msg.seq == done[1] - 1
                if not repeat:
                    v.outbox.append((2, "IGN MISSION_ITEM: No transfer"))
                self._reply(ep, self._mission_ack(i, raw.sysid, raw.compid, done[2] if repeat else gf.MISSION_ERROR,
                                                  mtype), address, now)
                return
            upload.last_rx_s = now
            if msg.seq != len(upload.items):
                return  # a duplicate or out of order: the pending request is re-sent by the timer
            scale = 1e-7 if kind == "MISSION_ITEM_INT" else 1.0
            upload.items.append(gf.FenceItem(
                msg.seq, msg.frame, msg.command, msg.param1, msg.param2, msg.param3, msg.param4,
                msg.x * scale, msg.y * scale, msg.z,
            ))
            if len(upload.items) < upload.count:
                self._fence_request(i, upload, now)
                return
            self._fence_uploads[i] = None
            result = self._load_fence(i, upload.items)
            self._fence_done[i] = (address, upload.count, result)
            self._reply(ep, self._mission_ack(i, raw.sysid, raw.compid, result, mtype), address, now)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            items = v.fence_items if fence_type else ()
            if not 0 <= msg.seq < len(items):
                self._reply(ep, self._mission_ack(i, raw.sysid, raw.compid, gf.MISSION_INVALID_SEQUENCE, mtype),
                            address, now)
                return
            it = items[msg.seq]
            if kind == "MISSION_REQUEST_INT":
                name, x, y = "MISSION_ITEM_INT", int(round(it.lat_deg * 1e7)), int(round(it.lon_deg * 1e7))
            else:
                name, x, y = "MISSION_ITEM", it.lat_deg, it.lon_deg
            self._reply(ep, self._pack(i, name, (
                raw.sysid, raw.compid, it.seq, it.frame, it.command, 0, 0, it.param1, it.param2, it.param3,
                it.param4, x, y, it.alt_m, mtype,
            )), address, now)
        # MISSION_ACK: the end of a download; nothing to do

    def _load_fence(self, i: int, items: Sequence[gf.FenceItem]) -> int:
        """Store and enforce a fence on vehicle index ``i``; the MAV_MISSION_RESULT."""
        v = self.vehicles[i]
        try:
            fence = gf.Geofence.build(items, self.telemetry.local)
        except gf.FenceRejected as err:
            log.info("vehicle %d: fence refused: %s", v.sysid, err)
            return err.result
        v.fence_items = tuple(fence.items)
        kept = v.load_fence(fence, tuple(self.fleet.position_ned[i].tolist()))
        log.info("vehicle %d: fence of %d items stored, %d areas enforced", v.sysid, len(items), len(kept.areas))
        return gf.MISSION_ACCEPTED

    def fence_items(self, sysid: int) -> tuple[gf.FenceItem, ...]:
        """The fence items vehicle ``sysid`` stores (what a download returns)."""
        with self._lock:
            return self.vehicles[sysid - 1].fence_items

    def fence_status(self, sysid: int) -> dict[str, Any]:
        """Vehicle ``sysid``'s geofence: areas enforced, GF_ACTION, breached now, breaches so far."""
        with self._lock:
            v = self.vehicles[sysid - 1]
            return {"items": len(v.fence_items), "areas": len(v.fence.areas), "action": v.fence_action,
                    "margin_m": v.fence_margin_m, "breached": v.fence_breached, "breaches": v.fence_breaches}

    def _params(self, i: int) -> list[tuple[str, float]]:
        """The PX4 parameters the simulator reports (all REAL32)."""
        cfg = self.config
        v = self.vehicles[i]
        lim = v.limits
        return [
            ("COM_OF_LOSS_T", v.offboard_loss_timeout_s),
            ("MIS_TAKEOFF_ALT", v.takeoff_altitude_m),
            ("MPC_XY_VEL_MAX", lim.v_max_m_s),
            ("MPC_Z_VEL_MAX_UP", lim.climb_max_m_s),
            ("MPC_Z_VEL_MAX_DN", lim.descent_max_m_s),
            ("MPC_LAND_SPEED", lim.land_speed_m_s),
            ("MPC_TKO_SPEED", lim.takeoff_speed_m_s),
            ("COM_DISARM_LAND", -1.0 if cfg.disarm_after_land_s is None else cfg.disarm_after_land_s),
            ("COM_DISARM_PRFLT", -1.0 if cfg.disarm_preflight_s is None else cfg.disarm_preflight_s),
            ("GF_ACTION", float(v.fence_action)),
        ]

    def _set_param(self, i: int, name: str, value: float) -> None:
        """PARAM_SET: MIS_TAKEOFF_ALT and COM_OF_LOSS_T are writable; the rest are read-only
        (the reply then carries the unchanged value, which tells the client so)."""
        v = self.vehicles[i]
        if not math.isfinite(value):
            return
        if name == "MIS_TAKEOFF_ALT" and 0.1 <= value <= 1000.0:
            v.takeoff_altitude_m = float(value)
        elif name == "COM_OF_LOSS_T" and 0.05 <= value <= 60.0:
            v.offboard_loss_timeout_s = float(value)
        elif name == "GF_ACTION" and value == int(value):
            v.set_fence_action(int(value))  # 4 (terminate) and unknown values: refused

    def _command(self, i: int, command: int, p: list[float], now: float) -> tuple[MavResult, bytes | None]:
        v = self.vehicles[i]
        pos = tuple(self.fleet.position_ned[i].tolist())
        vel = tuple(self.fleet.velocity_ned[i].tolist())
        if command == CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                return MavResult.DENIED, None
            return v.arm(p[0] >= 0.5, round(p[1]) == FORCE_DISARM_MAGIC if math.isfinite(p[1]) else False, now), None
        if command == CMD_NAV_TAKEOFF:
            altitude = None
            if math.isfinite(p[6]):
                altitude = p[6] - self.config.origin[2]  # param 7 is AMSL, as in PX4
                if altitude < 0.1:
                    # at or below the ground (MAVProxy's `takeoff 3` sends 3 m AMSL): PX4
                    # raises it to MIS_TAKEOFF_ALT above home and says so (Takeoff::
                    # set_takeoff_position); it does not refuse the command
                    altitude = None
                    v.outbox.append((2, f"Using minimum takeoff altitude: {v.takeoff_altitude_m:.2f} m"))
            return v.takeoff(altitude, now, pos), None
        if command == CMD_NAV_LAND:
            return v.set_mode(FlightMode.LAND, now, pos, vel), None
        if command == CMD_NAV_RETURN_TO_LAUNCH:
            return v.set_mode(FlightMode.RTL, now, pos, vel), None
        if command == CMD_NAV_LOITER_UNLIM:
            return v.set_mode(FlightMode.HOLD, now, pos, vel), None
        if command == CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]) or not (int(p[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return MavResult.UNSUPPORTED, None
            mode = mode_from_px4(int(p[1]), int(p[2]))
            if mode is None:
                return MavResult.UNSUPPORTED, None
            return v.set_mode(mode, now, pos, vel), None
        if command == CMD_DO_REPOSITION:
            north, east = pos[0], pos[1]
            if math.isfinite(p[4]) and math.isfinite(p[5]):
                local = self._local_or_none(p[4], p[5])
                if local is None:
                    return MavResult.DENIED, None
                north, east = local
            down = pos[2]
            if math.isfinite(p[6]):
                down = -(p[6] - self.config.origin[2])
                if not -_MAX_LOCAL_M < down <= 0.0:
                    return MavResult.DENIED, None
            return v.goto((north, east, down)), None
        if command == CMD_DO_CHANGE_SPEED:
            speed = p[1]
            if not math.isfinite(speed) or speed == -1.0:
                return MavResult.ACCEPTED, None
            return v.set_speed_cap(None if speed == -2.0 else speed), None
        if command == CMD_DO_SET_HOME:
            if p[0] >= 0.5:
                v.home_ned = (pos[0], pos[1], 0.0)
            elif (local := self._local_or_none(p[4], p[5])) is not None:
                v.home_ned = (local[0], local[1], 0.0)
            else:
                return MavResult.DENIED, None
            return MavResult.ACCEPTED, None
        if command == CMD_SET_MESSAGE_INTERVAL:
            return self._message_interval(i, p), None
        if command == CMD_REQUEST_MESSAGE:
            if not math.isfinite(p[0]):
                return MavResult.DENIED, None
            return self._request_message(i, int(p[0]), now)
        if command == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return MavResult.ACCEPTED, self.telemetry.autopilot_version(i, now)
        if command == CMD_GET_HOME_POSITION:
            return MavResult.ACCEPTED, self.telemetry.home_position(i, now)
        return MavResult.UNSUPPORTED, None

    def _local_or_none(self, lat_deg: float, lon_deg: float) -> tuple[float, float] | None:
        """Local (north, east) [m] of a geodetic point near the origin, else None."""
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and abs(lat_deg) < 90 and abs(lon_deg) <= 180):
            return None
        north, east = self.telemetry.local(lat_deg, lon_deg)
        if abs(north) > _MAX_LOCAL_M or abs(east) > _MAX_LOCAL_M:
            return None  # the flat-earth frame (and a multicopter) does not reach that far
        return north, east

    def _message_interval(self, i: int, p: list[float]) -> MavResult:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return MavResult.DENIED
        spec = self.codec.spec_by_id(int(p[0]))
        if spec is None or spec.name not in STREAMS:
            return MavResult.UNSUPPORTED
        if spec.name == "HEARTBEAT":
            return MavResult.DENIED  # the link's liveness signal is not negotiable
        interval_us = p[1]
        if interval_us == 0:
            interval = None  # default rate
        elif interval_us < 0:
            interval = math.inf  # off
        else:
            interval = max(interval_us / 1e6, 1.0 / self.config.physics_rate_hz)
        self._set_interval(i, STREAMS.index(spec.name), interval)
        return MavResult.ACCEPTED

    def _set_interval(self, i: int, col: int, interval: float | None) -> None:
        value = self._default_interval[col] if interval is None else interval
        self.interval_s[i, col] = value
        # the first message at the new rate goes out on the next tick
        self.due_s[i, col] = self.clock() if math.isfinite(value) else math.inf

    def _request_message(self, i: int, msgid: int, now: float) -> tuple[MavResult, bytes | None]:
        spec = self.codec.spec_by_id(msgid)
        if spec is None or spec.name not in self.telemetry.builders:
            return MavResult.UNSUPPORTED, None
        return MavResult.ACCEPTED, self.telemetry.builders[spec.name](i, now)


def _interval(rate_hz: float) -> float:
    return math.inf if rate_hz <= 0 else 1.0 / rate_hz


def _summary(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"count": 0, "p50": None, "p99": None, "max": None}
    a = np.asarray(values)
    return {"count": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def _gap_stats(times: list[float]) -> dict[str, float | None]:
    return _summary(np.diff(np.asarray(times)).tolist() if len(times) > 1 else [])
