"""One vehicle's MAVLink link through MAVSDK 4.x (the native binding): the real client.

:class:`VehicleLink` owns one ``Mavsdk`` instance listening on
``udpin://127.0.0.1:<base_port + sysid - 1>`` (the PX4 SITL offboard-API port layout:
vehicle ``i`` sends to ``base_port + i - 1``).  It does the lifecycle (health, arm,
take-off, offboard start, hold, land, disarm) with MAVSDK's Action/Offboard plugins and
streams ``SET_POSITION_TARGET_LOCAL_NED`` velocity setpoints with
``Offboard.set_velocity_ned`` (type_mask 0x9C7: velocity and yaw).

Threads: MAVSDK delivers telemetry on its own callback thread, which hands each sample
to the agent directly, without a hop through the asyncio loop (the hop is a large part
of the per-vehicle CPU); setpoints are sent from any thread.  The lifecycle commands (and the round-trip probes)
are MAVSDK's asynchronous calls, awaited on the loop: no thread waits for a COMMAND_ACK.

Sharing: a ``Mavsdk`` instance costs CPU by itself (its I/O thread, timers and
user-callback thread wake up whether or not anything arrives), so one
:class:`MavsdkHub` may serve many links.  A hub is a packaging choice like the agents'
shared Zenoh session: each link still has its own UDP port (its own MAVSDK connection),
its own ``System`` and its own plugin instances, and MAVSDK sends what targets a system
only on the connection that system was heard on.

Frames are said once, here: MAVSDK speaks the vehicle's own local NED, about its EKF
origin (PX4: its first GPS fix), not the mission plane's.  The link learns that origin
from the vehicle (MAVSDK ``Telemetry.get_gps_global_origin``: MAV_CMD_REQUEST_MESSAGE for
GPS_GLOBAL_ORIGIN, asked again every second until answered) and the plan's anchor from
the agent (:meth:`VehicleLink.set_anchor`); :class:`Telemetry` hands the agent the plane
(x = east, y = north) through that vehicle's
:class:`~columba.planner.mission.frames.LocalFrame`, and the altitude up [m] above its
origin.  Until both are known no sample reaches the agent and :meth:`VehicleLink.wait_armable`
does not return (the vehicle is not armed; the log says why).  Velocity setpoints are the
same in every NED frame; a position would go through :meth:`VehicleLink.to_local`.
"""

from __future__ import annotations

import asyncio
import ctypes
import functools
import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from columba.gcs.clock import SYSTEM_CLOCK, Clock
from columba.planner.mission import ids
from columba.planner.mission.ids import NETWORK_SIZE, PORT_STRIDE
from columba.planner.mission.frames import (
    DEFAULT_ANCHOR,
    Geodetic,
    LocalFrame,
    ned_scalars_to_plane,
    plane_scalars_to_ned,
)

log = logging.getLogger(__name__)

DEFAULT_BASE_PORT = 14540


@dataclass(frozen=True, slots=True)
class Telemetry:
    """One position/velocity sample of a vehicle, already in the plane.

    Attributes:
        p_xy: position (east, north) [m; plane].
        v_xy: velocity (east, north) [m/s; plane].
        altitude_m: height above the local origin [m, up] (= -down).
        climb_m_s: vertical speed [m/s, up].
        received_mono: the clock's ``monotonic()`` when the sample reached this process [s].
        queued_s: how long it likely waited on its way in before that (MAVSDK's own
            backlog, a starved process: :class:`ArrivalDelay`) [s]; its age is counted
            from ``received_mono - queued_s``.
    """

    p_xy: tuple[float, float]
    v_xy: tuple[float, float]
    altitude_m: float
    climb_m_s: float
    received_mono: float
    queued_s: float = 0.0

    @classmethod
    def from_ned(
        cls,
        position_ned: tuple[float, float, float],
        velocity_ned: tuple[float, float, float],
        received_mono: float,
        frame: LocalFrame | None = None,
    ) -> "Telemetry":
        """From a local NED position [m] and velocity [m/s] (north, east, down) of a
        vehicle whose local frame is ``frame`` (None: the plane's own NED frame)."""
        if frame is None:
            x, y, up = ned_scalars_to_plane(*position_ned)
        else:
            x, y, up = frame.to_plane(*position_ned)
        vx, vy, climb = ned_scalars_to_plane(*velocity_ned)
        return cls((x, y), (vx, vy), up, climb, received_mono)


class ArrivalDelay:
    """How late a periodic stream's samples arrive, from their arrival times alone.

    MAVSDK hands over LOCAL_POSITION_NED without the vehicle's ``time_boot_ms``, and
    a sample that waited in its backlog (a starved process: MAVSDK's threads or ours
    did not run) is stamped fresh when it finally reaches the agent: hundreds of ms
    old, it would be flown on -- and published to the neighbours -- as now.  The
    vehicle sends on a fixed schedule (PX4 and the simulator: one interval after the
    last due time), so the delay grows by every gap longer than the stream's period
    and shrinks by every shorter one (a backlog delivered in a burst): the Lindley
    recursion ``d = max(0, d + gap - period)``.  The period is the median of the last
    ``PERIOD_GAPS`` gaps of at least ``BURST_GAP_S`` (a burst's gaps, and a single
    stall, say nothing about the sender's schedule: a 3 s pause delivered as 60
    samples at once must not make the period look short).  A lost sample reads as one
    period of delay, which fades over ``FADE_S`` of samples; a silence of a second
    restarts the delay.  Conservative: a late sender reads as a late sample.
    """

    PERIOD_GAPS = 15
    BURST_GAP_S = 0.005
    FADE_S = 2.0

    __slots__ = ("delay_s", "period_s", "_last", "_gaps")

    def __init__(self) -> None:
        self.delay_s = 0.0
        self.period_s = 0.0  # 0: not known yet
        self._last = -math.inf
        self._gaps: deque[float] = deque(maxlen=self.PERIOD_GAPS)

    def restart(self, period_s: float) -> None:
        """The stream was asked for a new period [s]: estimate afresh from it (a changed
        rate would otherwise read as a growing delay until the median caught up)."""
        self.delay_s = 0.0
        self._last = -math.inf
        self._gaps.clear()
        self._gaps.extend([period_s] * self.PERIOD_GAPS)
        self.period_s = period_s

    def arrived(self, now: float) -> float:
        """One sample arrived at ``now`` [s]: its estimated delay [s]."""
        gap = now - self._last
        self._last = now
        if not 0.0 <= gap < 1.0:  # the first sample, or after a silence: nothing to compare
            self.delay_s = 0.0
            return 0.0
        gaps = self._gaps
        if gap >= self.BURST_GAP_S:
            gaps.append(gap)
            if len(gaps) >= 5:
                self.period_s = sorted(gaps)[len(gaps) // 2]
        period = self.period_s
        if period <= 0.0:  # the period not known yet
            return 0.0
        d = self.delay_s + gap - period
        self.delay_s = d * math.exp(-min(gap, period) / self.FADE_S) if d > 0.0 else 0.0
        return self.delay_s


_PV_UNPACK = struct.Struct("6f").unpack  # MAVSDK's PositionVelocityNed: (north, east, down) [m], then [m/s], float32
_THREADS_KEPT: set[int] = set()  # native threads (MAVSDK's) that keep a Python thread state
_KEPT_LOCK = threading.Lock()


def keep_thread_state() -> None:
    """Keep this native thread's Python thread state from one callback to the next.

    ctypes runs a callback from a thread Python did not start (MAVSDK's user-callback
    thread) under ``PyGILState_Ensure``/``Release``: without a thread state of its own
    the thread gets a new one for every call and loses it at the end -- 8 us of a 9 us
    callback (measured here; a sample per vehicle per control step).  One extra
    ``PyGILState_Ensure``, never released, keeps it: every later callback on that thread
    only takes the GIL (0.5 us).  The thread lives as long as its ``Mavsdk`` instance;
    the kept state (a few hundred bytes) is the cost.
    """
    ident = threading.get_ident()
    if ident not in _THREADS_KEPT:
        with _KEPT_LOCK:
            if ident not in _THREADS_KEPT:
                _THREADS_KEPT.add(ident)
                ctypes.pythonapi.PyGILState_Ensure()


class LinkError(RuntimeError):
    """A lifecycle step failed (timeout, denied command); the message says which."""


def vehicle_port(base_port: int, sysid: int, network_size: int = NETWORK_SIZE, stride: int = PORT_STRIDE) -> int:
    """The UDP port vehicle ``sysid`` (its vehicle id) sends its offboard-API stream to:
    ``base_port + sysid - 1`` in a mission of one MAVLink network; network k's block is
    ``k * stride`` higher (:func:`columba.planner.mission.ids.port`)."""
    return ids.port(base_port, sysid, network_size, stride)


def quiet_mavsdk_logs() -> None:
    """Route MAVSDK's C++ log lines into Python logging (warnings and errors only)."""
    from mavsdk import LogLevel, log_subscribe

    mlog = logging.getLogger("mavsdk")

    def handler(level: LogLevel, message: str, file: str | None, line: int) -> bool:
        if level >= LogLevel.WARN:
            mlog.log(logging.WARNING if level == LogLevel.WARN else logging.ERROR, "%s", message)
        return True  # suppress MAVSDK's own printing

    log_subscribe(handler)


def _settle(done: asyncio.Future, value) -> None:
    if not done.done():
        done.set_result(value)


def _release(trampolines: list, mine: list) -> None:
    for t in mine:
        try:
            trampolines.remove(t)
        except ValueError:
            pass


@functools.cache
def _error_classes() -> dict[str, type[Exception]]:
    """Plugin class name -> the error its blocking calls raise (MAVSDK imported on first use)."""
    from mavsdk.plugins.action import ActionError
    from mavsdk.plugins.offboard import OffboardError
    from mavsdk.plugins.telemetry import TelemetryError

    return {"Action": ActionError, "Offboard": OffboardError, "Telemetry": TelemetryError}


class MavsdkHub:
    """One ``Mavsdk`` instance for the links of many vehicles (see the module docstring).

    Create it in the process that runs the links, pass it to every :class:`VehicleLink`
    (``hub=``), and :meth:`close` it after the links are closed.  Vehicles are told apart
    by system id: :meth:`attach` adds the vehicle's connection and waits for a system
    with that id.
    """

    DISCOVERY_PERIOD_S = 0.1

    def __init__(self) -> None:
        self._mavsdk = None
        self._systems: dict[int, object] = {}  # sysid -> mavsdk.asyncio System
        self._listed_mono = -math.inf
        self._closed = False

    def _instance(self):
        if self._closed:
            raise LinkError("MAVSDK hub already closed")
        if self._mavsdk is None:
            from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

            self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        return self._mavsdk

    async def attach(self, url: str, sysid: int, timeout_s: float):
        """Listen on ``url``; the system ``sysid`` once its HEARTBEAT arrived, and the
        connection handle.  Raises :class:`LinkError` on timeout."""
        mavsdk = self._instance()
        handle = await mavsdk.add_any_connection(url)
        deadline = time.monotonic() + timeout_s
        while True:
            system = self._systems.get(sysid)
            if system is None and time.monotonic() - self._listed_mono >= self.DISCOVERY_PERIOD_S:
                # At most one listing per period, whatever the number of links waiting
                # (each listing wraps every system MAVSDK knows).
                self._listed_mono = time.monotonic()
                for found in await mavsdk.get_systems():
                    self._systems.setdefault(found._system.get_system_id(), found)
                system = self._systems.get(sysid)
            if system is not None and system._system.is_connected():
                return system, handle
            if time.monotonic() > deadline:
                mavsdk._mavsdk.remove_connection(handle)
                raise LinkError(f"vehicle {sysid}: no autopilot heartbeat with sysid {sysid} on {url} "
                                f"within {timeout_s:.0f} s")
            await asyncio.sleep(self.DISCOVERY_PERIOD_S)

    def detach(self, handle) -> None:
        """Stop listening on one link's connection (idempotent)."""
        if self._mavsdk is not None and handle is not None:
            try:
                self._mavsdk._mavsdk.remove_connection(handle)
            except Exception:  # pragma: no cover - best effort at shutdown
                log.debug("MAVSDK remove_connection failed", exc_info=True)

    def close(self) -> None:
        """Release the instance (its threads and every port); after the links' close()."""
        if self._closed:
            return
        self._closed = True
        self._systems.clear()
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:  # pragma: no cover - best effort at shutdown
                log.debug("MAVSDK destroy failed", exc_info=True)
            self._mavsdk = None


class VehicleLink:
    """MAVSDK client for one vehicle.  Create, ``await connect()``, then fly.

    ``hub``: share one ``Mavsdk`` instance with other links (see :class:`MavsdkHub`);
    without it the link owns its own instance.  ``clock`` stamps the telemetry samples
    (the agent's clock: it ages them); the lifecycle's own timeouts are real time.
    """

    def __init__(
        self,
        sysid: int,
        *,
        base_port: int = DEFAULT_BASE_PORT,
        host: str = "127.0.0.1",
        hub: MavsdkHub | None = None,
        clock: Clock = SYSTEM_CLOCK,
        network_size: int = NETWORK_SIZE,
        network_stride: int = PORT_STRIDE,
    ) -> None:
        self.sysid = sysid  # the vehicle id; on the wire (its own network) mavlink_sysid
        self.mavlink_sysid = ids.split(sysid, network_size).sysid
        self._clock = clock
        self.url = f"udpin://{host}:{vehicle_port(base_port, sysid, network_size, network_stride)}"
        self._hub = hub
        self._connection = None  # the hub's connection handle
        self._mavsdk = None
        self._system = None
        self._action = None
        self._offboard = None
        self._telemetry = None
        self._param = None
        self._velocity_cls = None
        self._on_telemetry: Callable[[Telemetry], None] | None = None
        self._closed = False
        self.last: Telemetry | None = None
        # frames (see the module docstring): the vehicle's EKF origin, the plan's anchor
        self.origin: Geodetic | None = None
        self._anchor: Geodetic | None = None
        self.frame: LocalFrame | None = None
        self.origin_error: str | None = "not asked yet"  # why the origin is not known (None once it is)
        self.samples_unmapped = 0  # samples dropped while the frame was not known
        self.arrival = ArrivalDelay()  # how late the position samples arrive (Telemetry.queued_s)
        self._requested_rate_hz = 0.0
        self.max_queued_s = 0.0  # the largest such delay seen [s] (benchmarks, logs)
        self._origin_task: asyncio.Task[None] | None = None

    # ------------------------------------------------------------------ plumbing
    PRUNE_AFTER_S = 1.0  # a finished command's callback trampoline is released this much later [s]

    async def _command(self, plugin, name: str, *args) -> float:
        """One acknowledged MAVSDK command without a thread: the plugin's ``<name>_async``
        with a completion callback (on MAVSDK's user-callback thread) that resolves a
        future on this loop.  Returns the monotonic time the acknowledgement was handed
        over (the round trip's end, free of this loop's own latency); raises the
        plugin's error (``ActionError``, ``OffboardError``, ``TelemetryError``) unless
        MAVSDK says SUCCESS.

        Not the blocking call in an executor: with 125 vehicles in a process, a thread
        per command in flight (the round-trip probes, the start's offboard and arm, a
        swarm-wide hold) filled the pool, and a fail-safe hold waited behind probes
        until MAVSDK's own timeout (the 250-vehicle loopback run: 3,215 probe and 120
        hold TIMEOUTs in 3 minutes).
        """
        if plugin is None:
            raise LinkError(f"vehicle {self.sysid}: not connected")
        loop = asyncio.get_running_loop()
        done: asyncio.Future = loop.create_future()
        trampolines = plugin._callbacks  # the binding keeps each call's ctypes trampoline alive here
        before = len(trampolines)

        def finished(result, _ud) -> None:
            stamp = time.monotonic()
            loop.call_soon_threadsafe(_settle, done, (result, stamp))

        getattr(plugin, name + "_async")(*args, finished)
        mine = trampolines[before:]
        try:
            result, stamp = await asyncio.shield(done)
        finally:
            # the C side calls back exactly once; release the trampoline only after it
            # has (and returned): a cancelled wait leaves it until then
            done.add_done_callback(lambda _f: loop.call_later(self.PRUNE_AFTER_S, _release, trampolines, mine))
        if result.name != "SUCCESS":
            raise _error_classes()[type(plugin).__name__](result, f"{name}()", *args)
        return stamp

    async def connect(self, timeout_s: float = 30.0) -> None:
        """Listen on the vehicle's port and wait for its autopilot HEARTBEAT."""
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.offboard.offboard import VelocityNedYawCStruct
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry as MavTelemetry

        if self._hub is not None:
            system, self._connection = await self._hub.attach(self.url, self.mavlink_sysid, timeout_s)
        else:
            from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

            self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            await self._mavsdk.add_any_connection(self.url)
            system = await self._mavsdk.first_autopilot(timeout_s)
            if system is None:
                raise LinkError(f"vehicle {self.sysid}: no autopilot heartbeat on {self.url} within {timeout_s:.0f} s")
            found = await system.get_system_id()
            if found != self.mavlink_sysid:
                raise LinkError(f"vehicle {self.sysid}: the autopilot on {self.url} has sysid {found}")
        self._system = system
        # One plugin instance each, on the underlying native system: offboard start is
        # only accepted by the instance that holds a setpoint, and the hot path must not
        # go through the asyncio wrapper's executor hop.
        raw = system._system
        self._action = Action(raw)
        self._offboard = Offboard(raw)
        self._telemetry = MavTelemetry(raw)
        self._param = Param(raw)
        self._velocity_cls = VelocityNedYawCStruct  # (north, east, down [m/s], yaw [deg])
        self._subscribe_position_velocity()
        log.info("vehicle %d: connected on %s", self.sysid, self.url)
        self._origin_task = asyncio.get_running_loop().create_task(self._learn_origin())

    # ------------------------------------------------------------------ frames
    def set_anchor(self, anchor: Geodetic | tuple[float, float, float] | None) -> None:
        """The mission plane's geodetic origin (a plan's ``anchor``; None: the default)."""
        a = DEFAULT_ANCHOR if anchor is None else anchor if isinstance(anchor, Geodetic) else Geodetic(*anchor)
        if a != self._anchor:
            self._anchor = a
            self._update_frame()

    def set_origin(self, origin: Geodetic) -> None:
        """The vehicle's EKF origin (from GPS_GLOBAL_ORIGIN)."""
        if origin != self.origin:
            if self.origin is not None:
                log.warning("vehicle %d: EKF origin moved from %s to %s", self.sysid, self.origin, origin)
            self.origin = origin
            self.origin_error = None
            self._update_frame()

    def _update_frame(self) -> None:
        if self.origin is not None and self._anchor is not None:
            self.frame = LocalFrame(self.origin, self._anchor)
            n, e = self.frame.offset_ned
            log.info("vehicle %d: EKF origin %.7f, %.7f, %.2f m: %.2f m north, %.2f m east of the mission anchor",
                     self.sysid, self.origin.lat_deg, self.origin.lon_deg, self.origin.alt_m, n, e)

    @property
    def frame_known(self) -> bool:
        """Whether telemetry can be mapped into the plane (origin and anchor known)."""
        return self.frame is not None

    def to_local(self, p_xy: tuple[float, float], up_m: float = 0.0) -> tuple[float, float, float]:
        """A plane point [m] and height [m, up] as this vehicle's local NED (for a position
        setpoint).  Raises :class:`LinkError` while the origin is not known."""
        frame = self.frame
        if frame is None:
            raise LinkError(f"vehicle {self.sysid}: EKF origin not known: no position can be sent")
        return frame.from_plane(p_xy[0], p_xy[1], up_m)

    async def _learn_origin(self, retry_s: float = 1.0) -> None:
        """Ask the vehicle for GPS_GLOBAL_ORIGIN until it answers (PX4 sends it on its own
        only when it changes), then once more every 10 s to notice a reset EKF."""
        loop = asyncio.get_running_loop()
        logged = False
        while not self._closed:
            done: asyncio.Future = loop.create_future()

            def on_origin(result, origin, _ud, done=done) -> None:
                loop.call_soon_threadsafe(lambda: done.done() or done.set_result((result, origin)))

            try:
                self._telemetry.get_gps_global_origin_async(on_origin)
                result, origin = await asyncio.wait_for(done, timeout=5.0)
                if result.name != "SUCCESS":
                    raise LinkError(f"GPS_GLOBAL_ORIGIN request: {result.name}")
                self.set_origin(Geodetic(float(origin.latitude_deg), float(origin.longitude_deg),
                                         float(origin.altitude_m)))
                await asyncio.sleep(10.0)
                continue
            except asyncio.CancelledError:
                raise
            except Exception as err:  # a timeout, no answer, an invalid origin (NaN: no GPS fix yet)
                if self.origin is None:
                    self.origin_error = f"no GPS_GLOBAL_ORIGIN from the vehicle ({err or type(err).__name__})"
                    if not logged:
                        log.warning("vehicle %d: EKF origin not known yet: %s; not arming until it is "
                                    "(asking again every %.0f s)", self.sysid, self.origin_error, retry_s)
                        logged = True
            await asyncio.sleep(retry_s)

    async def request_telemetry_rate(self, rate_hz: float) -> float | None:
        """Ask for LOCAL_POSITION_NED at ``rate_hz`` (SET_MESSAGE_INTERVAL): the round trip
        to its acknowledgement [s], or None if refused (or unanswered).

        One sample per control step is the cheapest stream that still lets every
        setpoint be computed from a sample that is only milliseconds old.
        """
        try:
            if rate_hz != self._requested_rate_hz and rate_hz > 0:
                self._requested_rate_hz = rate_hz
                self.arrival.restart(1.0 / rate_hz)
            t0 = time.monotonic()
            return await self._command(self._telemetry, "set_rate_position_velocity_ned", float(rate_hz)) - t0
        except asyncio.CancelledError:
            raise
        except Exception as err:  # the vehicle may not support message intervals
            log.info("vehicle %d: telemetry rate request refused: %s", self.sysid, err)
            return None

    def on_telemetry(self, callback: Callable[[Telemetry], None] | None) -> None:
        """Call ``callback(sample)`` on MAVSDK's thread for every position/velocity sample."""
        self._on_telemetry = callback

    def _subscribe_position_velocity(self) -> None:
        """MAVSDK's position/velocity subscription, with a lean callback of our own.

        The binding's own (``Telemetry.subscribe_position_velocity_ned``) builds three
        Python objects and makes one more native call per sample; this one reads the
        struct MAVSDK hands over in one unpack, on a thread that keeps its Python
        thread state (:func:`keep_thread_state`).  The subscription is registered with
        the plugin like the binding's own, so ``destroy()`` unsubscribes it and keeps
        the trampoline alive until then.
        """
        from mavsdk.plugins.telemetry.telemetry import PositionVelocityNedCallback

        plugin = self._telemetry
        lib = plugin._lib
        trampoline = PositionVelocityNedCallback(self._on_position_velocity_raw)
        handle = lib.mavsdk_telemetry_subscribe_position_velocity_ned(plugin._require_handle(), trampoline, None)
        plugin._subscriptions[handle] = (trampoline, lib.mavsdk_telemetry_unsubscribe_position_velocity_ned)

    def _on_position_velocity_raw(self, c_data, _user_data) -> None:
        try:
            keep_thread_state()
            self._on_position_velocity(*_PV_UNPACK(c_data))
        except Exception:  # nothing may escape into MAVSDK's thread
            log.exception("vehicle %d: telemetry sample not handled", self.sysid)

    def _on_position_velocity(self, north_m: float, east_m: float, down_m: float,
                              north_m_s: float, east_m_s: float, down_m_s: float) -> None:
        """One LOCAL_POSITION_NED sample (the vehicle's local NED) into the plane."""
        now = self._clock.monotonic()
        queued = self.arrival.arrived(now)
        frame = self.frame
        if frame is None:  # local NED means nothing in the plane without the vehicle's origin
            self.samples_unmapped += 1
            return
        if queued > self.max_queued_s:
            self.max_queued_s = queued
        x, y, up = frame.to_plane(north_m, east_m, down_m)
        sample = Telemetry((x, y), (east_m_s, north_m_s), up, -down_m_s, now, queued)
        self.last = sample
        callback = self._on_telemetry
        if callback is not None and not self._closed:
            try:
                callback(sample)
            except Exception:  # a bug in the agent must not kill MAVSDK's thread
                log.exception("vehicle %d: telemetry handler failed", self.sysid)

    # ------------------------------------------------------------------ status
    def is_armable(self) -> bool:
        return bool(self._telemetry.health().is_armable)

    def is_armed(self) -> bool:
        return bool(self._telemetry.armed())

    def in_air(self) -> bool:
        return bool(self._telemetry.in_air())

    def flight_mode(self) -> str:
        return self._telemetry.flight_mode().name

    def is_offboard(self) -> bool:
        return self.flight_mode() == "OFFBOARD"

    # ------------------------------------------------------------------ lifecycle
    async def wait_armable(self, timeout_s: float = 30.0) -> None:
        """Until the pre-arm checks pass and the vehicle's frame is known (an EKF origin:
        without it the agent cannot tell where the vehicle is in the mission plane)."""
        deadline = time.monotonic() + timeout_s
        logged = False
        while not (self.frame_known and self.is_armable()):
            if time.monotonic() > deadline:
                if not self.frame_known:
                    raise LinkError(f"vehicle {self.sysid}: not arming: EKF origin not known after {timeout_s:.0f} s "
                                    f"({self.origin_error or 'no mission anchor'})")
                raise LinkError(f"vehicle {self.sysid}: not armable after {timeout_s:.0f} s (pre-arm checks)")
            if not self.frame_known and not logged:
                log.warning("vehicle %d: not arming until its EKF origin is known (%s)", self.sysid,
                            self.origin_error or "no mission anchor")
                logged = True
            await asyncio.sleep(0.1)

    async def arm(self) -> None:
        if self.is_armed():
            return
        await self._command(self._action, "arm")

    async def take_off(self, altitude_m: float, timeout_s: float = 20.0) -> None:
        """Take off towards ``altitude_m`` and wait until in the air.

        The take-off height is set with MIS_TAKEOFF_ALT when the vehicle has the
        parameter protocol; either way the agent's vertical loop holds the mission
        altitude in offboard, so a vehicle without it still gets there.
        """
        if self.in_air():
            return
        try:  # MIS_TAKEOFF_ALT through the parameter protocol, if the vehicle has it
            await self._command(self._action, "set_takeoff_altitude", float(altitude_m))
        except Exception as err:
            log.info("vehicle %d: take-off altitude not set (%s); climbing in offboard", self.sysid, err)
        await self._command(self._action, "takeoff")
        deadline = time.monotonic() + timeout_s
        while not self.in_air():
            if time.monotonic() > deadline:
                raise LinkError(f"vehicle {self.sysid}: not in the air {timeout_s:.0f} s after take-off")
            await asyncio.sleep(0.05)

    async def set_offboard_loss_timeout(self, seconds: float) -> float:
        """Set the vehicle's offboard-loss failsafe time COM_OF_LOSS_T [s] (the parameter
        protocol) and return the value it then reports (read back: a vehicle may keep
        its own).  MAVSDK's parameter calls block, so they run in the loop's executor."""
        param = self._param
        if param is None:
            raise LinkError(f"vehicle {self.sysid}: not connected")

        def write_and_read() -> float:
            param.set_param_float("COM_OF_LOSS_T", float(seconds))
            return float(param.get_param_float("COM_OF_LOSS_T"))

        return await asyncio.get_running_loop().run_in_executor(None, write_and_read)

    def send_velocity(self, v_xy: tuple[float, float], climb_m_s: float = 0.0) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED velocity setpoint (plane velocity, climb up).

        Thread-safe and non-blocking (MAVSDK only queues the packet).  A non-finite
        number is refused (ValueError, nothing sent): MAVSDK would re-send it.
        """
        x, y, up = float(v_xy[0]), float(v_xy[1]), float(climb_m_s)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(up)):
            raise ValueError(f"vehicle {self.sysid}: non-finite velocity setpoint ({x}, {y}, {up}) not sent")
        north, east, down = plane_scalars_to_ned(x, y, up)
        # Offboard.set_velocity_ned's own native call, without its two wrapper objects
        # and result enum per setpoint (the hot path: one per vehicle per control step)
        plugin = self._offboard
        code = plugin._lib.mavsdk_offboard_set_velocity_ned(plugin._require_handle(),
                                                            self._velocity_cls(north, east, down, 0.0))
        if code != 1:  # OffboardResult.SUCCESS
            from mavsdk.plugins.offboard import OffboardError, OffboardResult

            raise OffboardError(OffboardResult(code), "set_velocity_ned()", (north, east, down, 0.0))

    async def start_offboard(self, prime: Callable[[], None], *, rate_hz: float = 20.0, prime_s: float = 0.5) -> None:
        """Stream ``prime()`` setpoints for ``prime_s`` then switch to OFFBOARD.

        PX4 refuses the switch unless setpoints already stream (it re-checks at 10 Hz).
        """
        if self.is_offboard():
            return
        period = 1.0 / rate_hz
        end = time.monotonic() + prime_s
        while time.monotonic() < end:
            prime()
            await asyncio.sleep(period)
        await self._command(self._offboard, "start")

    async def hold(self) -> None:
        await self._command(self._action, "hold")

    async def land(self) -> None:
        await self._command(self._action, "land")

    async def wait_landed(self, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.in_air():
            if time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.1)
        return True

    async def disarm(self) -> None:
        if self.is_armed():
            await self._command(self._action, "disarm")

    def close(self) -> None:
        """Stop callbacks and release MAVSDK (its threads and the UDP port)."""
        if self._closed:
            return
        self._closed = True
        self._on_telemetry = None
        if self._origin_task is not None:
            self._origin_task.cancel()
            self._origin_task = None
        # Plugins hold handles into the Mavsdk instance: release them first (the
        # binding does not track them, and freeing them afterwards corrupts the heap).
        for plugin in (self._param, self._telemetry, self._offboard, self._action):
            if plugin is not None:
                try:
                    plugin.destroy()
                except Exception:  # pragma: no cover - best effort at shutdown
                    log.debug("vehicle %d: plugin destroy failed", self.sysid, exc_info=True)
        self._param = self._telemetry = self._offboard = self._action = None
        if self._hub is not None:
            self._hub.detach(self._connection)
            self._connection = None
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:  # pragma: no cover - best effort at shutdown
                log.debug("vehicle %d: MAVSDK destroy failed", self.sysid, exc_info=True)
