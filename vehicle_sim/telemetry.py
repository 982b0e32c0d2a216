"""What each simulated vehicle says: MAVLink message contents, as PX4 fills them.

One :class:`TelemetryBuilder` serves the whole fleet.  It reads the fleet's state from a
per-tick snapshot (plain Python lists, so hundreds of vehicles can be encoded without
per-element numpy access) and the vehicles' state machines, and returns packed frames.
Frames, as PX4 has them: the physics runs in the simulator's world NED frame (the
mission plane's, about the configured geodetic ``origin``, the mission anchor); each
vehicle's EKF has its own origin (``SimConfig.ekf_origins_ned``: by default its start
position), reported in GPS_GLOBAL_ORIGIN and HOME_POSITION, and its LOCAL_POSITION_NED,
POSITION_TARGET_LOCAL_NED and HOME_POSITION x/y/z are about that origin
(:meth:`TelemetryBuilder.to_local`; incoming local setpoints go the other way,
:meth:`TelemetryBuilder.to_world`).  GLOBAL_POSITION_INT and GPS_RAW_INT are the true
geodetic position.  Geodetic coordinates come from PX4's own map projection
(:class:`columba.planner.mission.frames.Projection`).  An EKF frame is the world frame
shifted to its origin (the world is one tangent plane): within a kilometre this differs
from PX4's per-origin projection by well under a millimetre.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from columba.gcs.mavlink.codec import FrameEncoder, MessageCodec
from columba.gcs.mavlink.modes import FlightMode
from columba.planner.mission.frames import Geodetic, Projection
from columba.vehicle_sim.fleet import Fleet
from columba.vehicle_sim.vehicle import Vehicle

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
MAV_FRAME_LOCAL_NED = 1

# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, AHRS, battery, and the pre-arm check
# MAVSDK's is_armable reads (MAV_SYS_STATUS_PREARM_CHECK).
_SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x200000 | 0x2000000 | 0x10000000

# AUTOPILOT_VERSION capabilities: PARAM_FLOAT, MISSION_INT, COMMAND_INT,
# SET_POSITION_TARGET_LOCAL_NED, MAVLINK2
_CAPABILITIES = 0x2 | 0x4 | 0x8 | 0x80 | 0x2000
_PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0 official

# PX4 type_mask for a position target and the one MAVSDK uses for velocity+yaw
_MASK_POSITION = 0x0DF8
_MASK_IGNORE_ALL = 0x0DFF


class Snapshot:
    """The fleet's state as lists, refreshed once per physics tick."""

    def __init__(self) -> None:
        self.position: list[list[float]] = []
        self.velocity: list[list[float]] = []
        self.roll: list[float] = []
        self.pitch: list[float] = []
        self.yaw: list[float] = []
        self.yaw_rate: list[float] = []
        self.time_s = 0.0  # the clock time the state describes

    def refresh(self, fleet: Fleet, time_s: float) -> None:
        self.time_s = time_s
        # what the estimators report: the truth with the field's noise (vehicle_sim/fleet.py)
        self.position = fleet.measured_position_ned.tolist()
        self.velocity = fleet.measured_velocity_ned.tolist()
        self.roll = fleet.roll_rad.tolist()
        self.pitch = fleet.pitch_rad.tolist()
        self.yaw = fleet.yaw_rad.tolist()
        self.yaw_rate = fleet.yaw_rate_rad_s.tolist()


class TelemetryBuilder:
    """Packs every message the simulator sends, for vehicle index ``i`` (0-based)."""

    def __init__(
        self,
        codec: MessageCodec,
        encoders: Sequence[FrameEncoder],
        vehicles: Sequence[Vehicle],
        snapshot: Snapshot,
        origin: tuple[float, float, float],
        boot_time_s: float,
        wall_clock: Callable[[], float],
    ) -> None:
        self.codec = codec
        self.encoders = encoders
        self.vehicles = vehicles
        self.snap = snapshot
        self.lat0, self.lon0, self.alt0 = origin
        self._world = Projection(Geodetic(*origin))
        # each vehicle's EKF origin [m, world NED]; a vehicle's home is its start here
        self.ekf_origin_ned: list[tuple[float, float, float]] = (
            vehicles[0].config.ekf_origins_ned([v.home_ned for v in vehicles]) if vehicles else []
        )
        # as MAVLink carries them (degE7, mm), and the world point of exactly that origin,
        # so a client mapping through GPS_GLOBAL_ORIGIN finds the true position
        self.ekf_origin = [Geodetic.from_mavlink(*Geodetic(*self._world.to_geodetic(*o)).to_mavlink())
                           for o in self.ekf_origin_ned]
        self.ekf_origin_ned = [self._world.to_ned(*g.as_tuple()) for g in self.ekf_origin]
        self.boot_time_s = boot_time_s
        self.wall_clock = wall_clock
        self._spec = {name: codec.spec(name) for name in (
            "HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
            "ATTITUDE", "POSITION_TARGET_LOCAL_NED", "HOME_POSITION", "GPS_RAW_INT", "VFR_HUD",
            "AUTOPILOT_VERSION", "COMMAND_ACK", "TIMESYNC", "PARAM_VALUE", "MISSION_COUNT", "GPS_GLOBAL_ORIGIN",
        )}
        self.builders: dict[str, Callable[[int, float], bytes]] = {
            "HEARTBEAT": self.heartbeat,
            "SYS_STATUS": self.sys_status,
            "EXTENDED_SYS_STATE": self.extended_sys_state,
            "LOCAL_POSITION_NED": self.local_position_ned,
            "GLOBAL_POSITION_INT": self.global_position_int,
            "ATTITUDE": self.attitude,
            "POSITION_TARGET_LOCAL_NED": self.position_target_local_ned,
            "HOME_POSITION": self.home_position,
            "GPS_RAW_INT": self.gps_raw_int,
            "VFR_HUD": self.vfr_hud,
            "AUTOPILOT_VERSION": self.autopilot_version,
            "GPS_GLOBAL_ORIGIN": self.gps_global_origin,
        }

    # ---- helpers -------------------------------------------------------------------

    def _pack(self, name: str, i: int, values: Sequence[object]) -> bytes:
        enc = self.encoders[i]
        return enc.encode(self._spec[name], values, self.wall_clock() if enc.signer else 0.0)

    def _boot_ms(self, now: float) -> int:
        """time_boot_ms of the state being reported (not of the send)."""
        return int((self.snap.time_s - self.boot_time_s) * 1000.0) & 0xFFFFFFFF

    def geodetic(self, north_m: float, east_m: float) -> tuple[float, float]:
        """(lat, lon) [deg] of a world NED point."""
        lat, lon, _ = self._world.to_geodetic(north_m, east_m)
        return lat, lon

    def local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north, east) [m, world NED] of a geodetic point."""
        north, east, _ = self._world.to_ned(lat_deg, lon_deg)
        return north, east

    def to_local(self, i: int, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """A world NED point [m] in vehicle ``i``'s EKF frame (NaN stays NaN)."""
        o = self.ekf_origin_ned[i]
        return north_m - o[0], east_m - o[1], down_m - o[2]

    def to_world(self, i: int, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """A point [m] of vehicle ``i``'s EKF frame (a local setpoint) in world NED."""
        o = self.ekf_origin_ned[i]
        return north_m + o[0], east_m + o[1], down_m + o[2]

    # ---- messages ------------------------------------------------------------------

    def heartbeat(self, i: int, now: float) -> bytes:
        v = self.vehicles[i]
        status = MAV_STATE_CRITICAL if v.failsafe else (MAV_STATE_ACTIVE if v.armed else MAV_STATE_STANDBY)
        return self._pack("HEARTBEAT", i, (
            MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, v.mode.base_mode(v.armed), v.mode.custom_mode, status, 3,
        ))

    def sys_status(self, i: int, now: float) -> bytes:
        present, enabled, health = self.vehicles[i].geofence_sensor_bits()  # see Vehicle.geofence_sensor_bits
        return self._pack("SYS_STATUS", i, (
            _SENSORS | present, _SENSORS | enabled, _SENSORS | health, 150, 16_200, -1, 100, 0, 0, 0, 0, 0, 0, 0, 0, 0,
        ))

    def extended_sys_state(self, i: int, now: float) -> bytes:
        return self._pack("EXTENDED_SYS_STATE", i, (0, int(self.vehicles[i].landed_state())))

    def local_position_ned(self, i: int, now: float) -> bytes:
        p, v = self.snap.position[i], self.snap.velocity[i]
        o = self.ekf_origin_ned[i]
        return self._pack("LOCAL_POSITION_NED", i, (
            self._boot_ms(now), p[0] - o[0], p[1] - o[1], p[2] - o[2], v[0], v[1], v[2],
        ))

    def global_position_int(self, i: int, now: float) -> bytes:
        p, v = self.snap.position[i], self.snap.velocity[i]
        lat, lon = self.geodetic(p[0], p[1])
        alt = -p[2]
        hdg = int(math.degrees(self.snap.yaw[i]) % 360.0 * 100.0) % 36000
        return self._pack("GLOBAL_POSITION_INT", i, (
            self._boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((self.alt0 + alt) * 1000.0)), int(round(alt * 1000.0)),
            _i16(v[0] * 100.0), _i16(v[1] * 100.0), _i16(v[2] * 100.0), hdg,
        ))

    def attitude(self, i: int, now: float) -> bytes:
        s = self.snap
        return self._pack("ATTITUDE", i, (
            self._boot_ms(now), s.roll[i], s.pitch[i], s.yaw[i], 0.0, 0.0, s.yaw_rate[i],
        ))

    def position_target_local_ned(self, i: int, now: float) -> bytes:
        v = self.vehicles[i]
        nan = math.nan
        if v.mode is FlightMode.OFFBOARD and v.setpoint is not None:
            sp = v.setpoint
            pos = (*(sp.ne_position_m or (nan, nan)), nan if sp.down_position_m is None else sp.down_position_m)
            vel = (*sp.ne_velocity_m_s, sp.down_velocity_m_s)
            mask = sp.type_mask
            yaw = nan if sp.yaw_rad is None else sp.yaw_rad
            yaw_rate = nan if sp.yaw_rate_rad_s is None else sp.yaw_rate_rad_s
        else:
            g = v.guidance
            if g.pinned:
                pos, vel, mask = (nan, nan, nan), (0.0, 0.0, 0.0), _MASK_IGNORE_ALL
            else:
                ne = g.ne_position_m or (nan, nan)
                pos = (ne[0], ne[1], nan if g.down_position_m is None else g.down_position_m)
                vel = (*g.ne_velocity_m_s, g.down_velocity_m_s)
                mask = 0x0DC0 | (0 if g.ne_position_m else 3) | (0 if g.down_position_m is not None else 4)
            yaw, yaw_rate = nan, nan
        return self._pack("POSITION_TARGET_LOCAL_NED", i, (
            self._boot_ms(now), MAV_FRAME_LOCAL_NED, mask, *self.to_local(i, *pos), *vel, 0.0, 0.0, 0.0, yaw,
            yaw_rate,
        ))

    def home_position(self, i: int, now: float) -> bytes:
        h = self.vehicles[i].home_ned
        lat, lon = self.geodetic(h[0], h[1])
        return self._pack("HOME_POSITION", i, (
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((self.alt0 - h[2]) * 1000.0)),
            *self.to_local(i, h[0], h[1], h[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.wall_clock() * 1e6),
        ))

    def gps_global_origin(self, i: int, now: float) -> bytes:
        """GPS_GLOBAL_ORIGIN (49): the vehicle's EKF origin (set at boot: time_usec 0)."""
        lat, lon, alt = self.ekf_origin[i].to_mavlink()
        return self._pack("GPS_GLOBAL_ORIGIN", i, (lat, lon, alt, 0))

    def gps_raw_int(self, i: int, now: float) -> bytes:
        p, v = self.snap.position[i], self.snap.velocity[i]
        lat, lon = self.geodetic(p[0], p[1])
        speed = math.hypot(v[0], v[1])
        cog = int(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100.0) % 36000 if speed > 0.1 else 65535
        return self._pack("GPS_RAW_INT", i, (
            int(self.wall_clock() * 1e6), 3, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((self.alt0 - p[2]) * 1000.0)), 80, 120, min(int(speed * 100.0), 65534), cog, 12,
            0, 500, 800, 200, 0, 0,
        ))

    def vfr_hud(self, i: int, now: float) -> bytes:
        p, v = self.snap.position[i], self.snap.velocity[i]
        speed = math.hypot(v[0], v[1])
        heading = int(math.degrees(self.snap.yaw[i]) % 360.0)
        throttle = 50 if self.vehicles[i].armed and not self.vehicles[i].landed else 0
        return self._pack("VFR_HUD", i, (speed, speed, heading, throttle, self.alt0 - p[2], -v[2]))

    def autopilot_version(self, i: int, now: float) -> bytes:
        sysid = self.vehicles[i].sysid
        return self._pack("AUTOPILOT_VERSION", i, (
            _CAPABILITIES, _PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x1001,
            0xC01B_A000_0000 + sysid, [0] * 18,
        ))

    def command_ack(self, i: int, command: int, result: int, target_system: int, target_component: int) -> bytes:
        return self._pack("COMMAND_ACK", i, (command, result, 0, 0, target_system, target_component))

    def timesync(self, i: int, tc1: int, ts1: int) -> bytes:
        return self._pack("TIMESYNC", i, (tc1, ts1))

    def param_value(self, i: int, name: str, value: float, index: int, count: int) -> bytes:
        return self._pack("PARAM_VALUE", i, (name, value, 9, count, index))  # 9 = REAL32

    def mission_count(self, i: int, target_system: int, target_component: int, mission_type: int) -> bytes:
        return self._pack("MISSION_COUNT", i, (target_system, target_component, 0, mission_type))


def _i16(value: float) -> int:
    return max(-32768, min(32767, int(round(value))))
