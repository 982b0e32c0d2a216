"""One vehicle's MAVLink link through MAVSDK 4.x (the native binding): the real client.

:class:`VehicleLink` owns one ``Mavsdk`` instance listening on
``udpin://127.0.0.1:<base_port + sysid - 1>`` (the PX4 SITL offboard-API port layout:
vehicle ``i`` sends to ``base_port + i - 1``).  It does the lifecycle (health, arm,
take-off, offboard start, hold, land, disarm) with MAVSDK's Action/Offboard plugins and
streams ``SET_POSITION_TARGET_LOCAL_NED`` velocity setpoints with
``Offboard.set_velocity_ned`` (type_mask 0x9C7: velocity and yaw).

Threads: MAVSDK delivers telemetry on its own callback thread, which hands each sample
to the agent directly, without a hop through the asyncio loop (the hop is a large part
of the per-vehicle CPU); setpoints are sent from any thread.  The lifecycle calls block
for a COMMAND_ACK, so they run in an executor and are awaited.

Sharing: a ``Mavsdk`` instance costs CPU by itself (its I/O thread, timers and
user-callback thread wake up whether or not anything arrives), so one
:class:`MavsdkHub` may serve many links.  A hub is a packaging choice like the agents'
shared Zenoh session: each link still has its own UDP port (its own MAVSDK connection),
its own ``System`` and its own plugin instances, and MAVSDK sends what targets a system
only on the connection that system was heard on.

Frames are said once, here: MAVSDK speaks NED; :class:`Telemetry` hands the agent the
plane (x = east, y = north) and the altitude up [m], and setpoints go back the same way,
both through :mod:`columba.planner.mission.frames`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass

from columba.gcs.clock import SYSTEM_CLOCK, Clock
from columba.planner.mission.frames import ned_scalars_to_plane, plane_scalars_to_ned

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
    """

    p_xy: tuple[float, float]
    v_xy: tuple[float, float]
    altitude_m: float
    climb_m_s: float
    received_mono: float

    @classmethod
    def from_ned(
        cls,
        position_ned: tuple[float, float, float],
        velocity_ned: tuple[float, float, float],
        received_mono: float,
    ) -> "Telemetry":
        """From a NED position [m] and velocity [m/s] (north, east, down)."""
        x, y, up = ned_scalars_to_plane(*position_ned)
        vx, vy, climb = ned_scalars_to_plane(*velocity_ned)
        return cls((x, y), (vx, vy), up, climb, received_mono)


class LinkError(RuntimeError):
    """A lifecycle step failed (timeout, denied command); the message says which."""


def vehicle_port(base_port: int, sysid: int) -> int:
    """The UDP port vehicle ``sysid`` sends its offboard-API stream to."""
    return base_port + sysid - 1


def quiet_mavsdk_logs() -> None:
    """Route MAVSDK's C++ log lines into Python logging (warnings and errors only)."""
    from mavsdk import LogLevel, log_subscribe

    mlog = logging.getLogger("mavsdk")

    def handler(level: LogLevel, message: str, file: str | None, line: int) -> bool:
        if level >= LogLevel.WARN:
            mlog.log(logging.WARNING if level == LogLevel.WARN else logging.ERROR, "%s", message)
        return True  # suppress MAVSDK's own printing

    log_subscribe(handler)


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
        executor: Executor | None = None,
        hub: MavsdkHub | None = None,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        self.sysid = sysid
        self._clock = clock
        self.url = f"udpin://{host}:{vehicle_port(base_port, sysid)}"
        self._executor = executor
        self._hub = hub
        self._connection = None  # the hub's connection handle
        self._mavsdk = None
        self._system = None
        self._action = None
        self._offboard = None
        self._telemetry = None
        self._velocity_cls = None
        self._on_telemetry: Callable[[Telemetry], None] | None = None
        self._closed = False
        self.last: Telemetry | None = None

    # ------------------------------------------------------------------ plumbing
    async def _call(self, fn: Callable, *args):
        """Run a blocking MAVSDK call (it waits for a COMMAND_ACK) off the loop."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, fn, *args)

    async def connect(self, timeout_s: float = 30.0) -> None:
        """Listen on the vehicle's port and wait for its autopilot HEARTBEAT."""
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
        from mavsdk.plugins.telemetry import Telemetry as MavTelemetry

        if self._hub is not None:
            system, self._connection = await self._hub.attach(self.url, self.sysid, timeout_s)
        else:
            from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

            self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            await self._mavsdk.add_any_connection(self.url)
            system = await self._mavsdk.first_autopilot(timeout_s)
            if system is None:
                raise LinkError(f"vehicle {self.sysid}: no autopilot heartbeat on {self.url} within {timeout_s:.0f} s")
            found = await system.get_system_id()
            if found != self.sysid:
                raise LinkError(f"vehicle {self.sysid}: the autopilot on {self.url} has sysid {found}")
        self._system = system
        # One plugin instance each, on the underlying native system: offboard start is
        # only accepted by the instance that holds a setpoint, and the hot path must not
        # go through the asyncio wrapper's executor hop.
        raw = system._system
        self._action = Action(raw)
        self._offboard = Offboard(raw)
        self._telemetry = MavTelemetry(raw)
        self._velocity_cls = VelocityNedYaw
        self._telemetry.subscribe_position_velocity_ned(self._on_position_velocity)
        log.info("vehicle %d: connected on %s", self.sysid, self.url)

    async def request_telemetry_rate(self, rate_hz: float) -> bool:
        """Ask for LOCAL_POSITION_NED at ``rate_hz`` (SET_MESSAGE_INTERVAL); False if refused.

        One sample per control step is the cheapest stream that still lets every
        setpoint be computed from a sample that is only milliseconds old.
        """
        try:
            await self._call(self._telemetry.set_rate_position_velocity_ned, float(rate_hz))
            return True
        except Exception as err:  # the vehicle may not support message intervals
            log.info("vehicle %d: telemetry rate request refused: %s", self.sysid, err)
            return False

    def on_telemetry(self, callback: Callable[[Telemetry], None] | None) -> None:
        """Call ``callback(sample)`` on MAVSDK's thread for every position/velocity sample."""
        self._on_telemetry = callback

    def _on_position_velocity(self, pv, _user_data) -> None:
        now = self._clock.monotonic()
        pos, vel = pv.position, pv.velocity
        sample = Telemetry.from_ned(
            (pos.north_m, pos.east_m, pos.down_m), (vel.north_m_s, vel.east_m_s, vel.down_m_s), now
        )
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
        deadline = time.monotonic() + timeout_s
        while not self.is_armable():
            if time.monotonic() > deadline:
                raise LinkError(f"vehicle {self.sysid}: not armable after {timeout_s:.0f} s (pre-arm checks)")
            await asyncio.sleep(0.1)

    async def arm(self) -> None:
        if self.is_armed():
            return
        await self._call(self._action.arm)

    async def take_off(self, altitude_m: float, timeout_s: float = 20.0) -> None:
        """Take off towards ``altitude_m`` and wait until in the air.

        The take-off height is set with MIS_TAKEOFF_ALT when the vehicle has the
        parameter protocol; either way the agent's vertical loop holds the mission
        altitude in offboard, so a vehicle without it still gets there.
        """
        if self.in_air():
            return
        try:  # MIS_TAKEOFF_ALT through the parameter protocol, if the vehicle has it
            await self._call(self._action.set_takeoff_altitude, float(altitude_m))
        except Exception as err:
            log.info("vehicle %d: take-off altitude not set (%s); climbing in offboard", self.sysid, err)
        await self._call(self._action.takeoff)
        deadline = time.monotonic() + timeout_s
        while not self.in_air():
            if time.monotonic() > deadline:
                raise LinkError(f"vehicle {self.sysid}: not in the air {timeout_s:.0f} s after take-off")
            await asyncio.sleep(0.05)

    def send_velocity(self, v_xy: tuple[float, float], climb_m_s: float = 0.0) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED velocity setpoint (plane velocity, climb up).

        Thread-safe and non-blocking (MAVSDK only queues the packet).  A non-finite
        number is refused (ValueError, nothing sent): MAVSDK would re-send it.
        """
        x, y, up = float(v_xy[0]), float(v_xy[1]), float(climb_m_s)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(up)):
            raise ValueError(f"vehicle {self.sysid}: non-finite velocity setpoint ({x}, {y}, {up}) not sent")
        north, east, down = plane_scalars_to_ned(x, y, up)
        self._offboard.set_velocity_ned(self._velocity_cls(north, east, down, 0.0))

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
        await self._call(self._offboard.start)

    async def hold(self) -> None:
        await self._call(self._action.hold)

    async def land(self) -> None:
        await self._call(self._action.land)

    async def wait_landed(self, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.in_air():
            if time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.1)
        return True

    async def disarm(self) -> None:
        if self.is_armed():
            await self._call(self._action.disarm)

    def close(self) -> None:
        """Stop callbacks and release MAVSDK (its threads and the UDP port)."""
        if self._closed:
            return
        self._closed = True
        self._on_telemetry = None
        # Plugins hold handles into the Mavsdk instance: release them first (the
        # binding does not track them, and freeing them afterwards corrupts the heap).
        for plugin in (self._telemetry, self._offboard, self._action):
            if plugin is not None:
                try:
                    plugin.destroy()
                except Exception:  # pragma: no cover - best effort at shutdown
                    log.debug("vehicle %d: plugin destroy failed", self.sysid, exc_info=True)
        self._telemetry = self._offboard = self._action = None
        if self._hub is not None:
            self._hub.detach(self._connection)
            self._connection = None
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:  # pragma: no cover - best effort at shutdown
                log.debug("vehicle %d: MAVSDK destroy failed", self.sysid, exc_info=True)
