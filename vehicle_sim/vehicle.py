"""One simulated autopilot's rules, as PX4 applies them: a pure state machine.

No sockets and no clock: every call gets ``now`` [s, monotonic] and the vehicle's current
physical state (local NED [m], [m/s]) from :mod:`columba.vehicle_sim.fleet`.  The output is a
:class:`Guidance` -- what the physics should track -- plus the HEARTBEAT /
EXTENDED_SYS_STATE facts (armed, mode, landed state).

Rules reproduced from PX4: arming only on the ground; NAV_TAKEOFF climbs to the takeoff
altitude and then holds (AUTO.LOITER); offboard is entered only while setpoints stream
(more than 2 Hz over the last second); losing the stream for COM_OF_LOSS_T brakes and
holds, then lands after a configurable delay; after landing the vehicle disarms
(COM_DISARM_LAND), and an armed vehicle that never takes off disarms (COM_DISARM_PRFLT).

Geofence (:mod:`columba.vehicle_sim.fence`), as PX4's navigator and commander apply it:
checked every 200 ms while GF_ACTION is not 0; a breach (the position's clearance to the
fence below the margin) reported at once (SYS_STATUS geofence health bit, STATUSTEXT);
its action -- 1 warning only, 2 hold where the breach was detected (PX4 repositions the
loiter to that point), 3 return, 5 land -- taken on the breach's rising edge while armed
and in the air, so a pilot (or client) may take over afterwards as in PX4; a new breach
needs the vehicle back inside first.  Messages for the ground go to :attr:`Vehicle.outbox`.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass, replace

import columba.vehicle_sim.fence as gf
from columba.gcs.mavlink.modes import FlightMode
from columba.vehicle_sim.config import SimConfig, VehicleLimits


class MavResult(enum.IntEnum):
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


MAV_FRAME_LOCAL_NED = 1
FORCE_DISARM_MAGIC = 21196

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED ("1 = ignore")
_IGNORE_X, _IGNORE_Y, _IGNORE_Z = 1, 2, 4
_IGNORE_VX, _IGNORE_VY, _IGNORE_VZ = 8, 16, 32
_IGNORE_ACCEL = 64 | 128 | 256
_FORCE = 512
_IGNORE_YAW, _IGNORE_YAW_RATE = 1024, 2048

# Values no multicopter setpoint can mean: beyond these a setpoint is garbage, not fast.
_MAX_POSITION_M = 1.0e6
_MAX_SPEED_M_S = 300.0

_ALTITUDE_AIRBORNE_M = 0.1  # above this the vehicle has left the ground
_ALTITUDE_TOUCHDOWN_M = 0.03
_BRAKED_SPEED_M_S = 0.3  # hold latches its target once the vehicle has braked to this

# MAV_SEVERITY of the STATUSTEXTs the vehicle sends
SEVERITY_CRITICAL, SEVERITY_WARNING, SEVERITY_INFO = 2, 4, 6
MAV_SYS_STATUS_GEOFENCE = 0x100000


class SetpointRejected(ValueError):
    """A SET_POSITION_TARGET_LOCAL_NED the vehicle refuses; the message says why."""


@dataclass(frozen=True)
class Setpoint:
    """A validated offboard setpoint, local NED.

    Horizontal and vertical axes are each either position-controlled (``*_position``
    set; the velocity is then a feed-forward) or velocity-controlled.
    """

    ne_position_m: tuple[float, float] | None
    ne_velocity_m_s: tuple[float, float]
    down_position_m: float | None
    down_velocity_m_s: float
    yaw_rad: float | None
    yaw_rate_rad_s: float | None
    type_mask: int


def parse_setpoint(
    coordinate_frame: int,
    type_mask: int,
    position_ned: tuple[float, float, float],
    velocity_ned: tuple[float, float, float],
    accel_ned: tuple[float, float, float],
    yaw_rad: float,
    yaw_rate_rad_s: float,
) -> Setpoint:
    """Validate SET_POSITION_TARGET_LOCAL_NED fields; raise :class:`SetpointRejected`.

    Accepted: LOCAL_NED frame; per axis group (north/east, down) a position and/or a
    velocity; yaw or yaw rate optional.  Ignored fields may hold anything (MAVSDK fills
    them with NaN); used fields must be finite and physically meaningful.
    """
    if coordinate_frame != MAV_FRAME_LOCAL_NED:
        raise SetpointRejected(f"coordinate_frame {coordinate_frame} is not MAV_FRAME_LOCAL_NED (1)")
    if type_mask & _FORCE:
        raise SetpointRejected("force setpoints are not supported")
    use_pos = [not (type_mask & bit) for bit in (_IGNORE_X, _IGNORE_Y, _IGNORE_Z)]
    use_vel = [not (type_mask & bit) for bit in (_IGNORE_VX, _IGNORE_VY, _IGNORE_VZ)]
    if (type_mask & _IGNORE_ACCEL) != _IGNORE_ACCEL:
        used = [a for a, bit in zip(accel_ned, (64, 128, 256)) if not (type_mask & bit)]
        if any(not math.isfinite(a) or a != 0.0 for a in used):
            raise SetpointRejected("acceleration setpoints are not supported")
    if use_pos[0] != use_pos[1] or use_vel[0] != use_vel[1]:
        raise SetpointRejected("north and east must be controlled alike (type_mask)")
    for axis, name in ((0, "north/east"), (2, "down")):
        if not (use_pos[axis] or use_vel[axis]):
            raise SetpointRejected(f"type_mask ignores both position and velocity on {name}")
    for i, axis in enumerate("xyz"):
        if use_pos[i]:
            value = position_ned[i]
            if not math.isfinite(value) or abs(value) > _MAX_POSITION_M:
                raise SetpointRejected(f"{axis} = {value!r} is not a usable position [m]")
        if use_vel[i]:
            value = velocity_ned[i]
            if not math.isfinite(value) or abs(value) > _MAX_SPEED_M_S:
                raise SetpointRejected(f"v{axis} = {value!r} is not a usable velocity [m/s]")
    use_yaw = not (type_mask & _IGNORE_YAW)
    use_yaw_rate = not (type_mask & _IGNORE_YAW_RATE)
    if use_yaw and not math.isfinite(yaw_rad):
        raise SetpointRejected(f"yaw = {yaw_rad!r} is not finite")
    if use_yaw_rate and not (math.isfinite(yaw_rate_rad_s) and abs(yaw_rate_rad_s) < 100.0):
        raise SetpointRejected(f"yaw_rate = {yaw_rate_rad_s!r} is not usable")
    return Setpoint(
        ne_position_m=(position_ned[0], position_ned[1]) if use_pos[0] else None,
        ne_velocity_m_s=(velocity_ned[0], velocity_ned[1]) if use_vel[0] else (0.0, 0.0),
        down_position_m=position_ned[2] if use_pos[2] else None,
        down_velocity_m_s=velocity_ned[2] if use_vel[2] else 0.0,
        yaw_rad=yaw_rad if use_yaw else None,
        yaw_rate_rad_s=yaw_rate_rad_s if (use_yaw_rate and not use_yaw) else None,
        type_mask=type_mask,
    )


@dataclass(frozen=True)
class Guidance:
    """What the physics tracks for one vehicle (local NED).

    Each axis group is position-controlled when its ``*_position`` is set (the velocity
    is then a feed-forward), else velocity-controlled.  ``pinned``: motors off or sitting
    on the ground with no climb demanded -- the vehicle does not move.
    """

    ne_position_m: tuple[float, float] | None = None
    ne_velocity_m_s: tuple[float, float] = (0.0, 0.0)
    down_position_m: float | None = None
    down_velocity_m_s: float = 0.0
    climb_limit_m_s: float = 3.0
    descent_limit_m_s: float = 1.5
    speed_limit_m_s: float | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    pinned: bool = True


Vec3 = tuple[float, float, float]


@dataclass
class _Timers:
    armed_since: float = 0.0
    landed_since: float = 0.0
    failsafe_since: float = 0.0


class Vehicle:
    """The autopilot logic of one simulated multicopter (system id ``sysid``)."""

    def __init__(self, sysid: int, config: SimConfig, home_ned: Vec3) -> None:
        self.sysid = sysid
        self.config = config
        self.limits: VehicleLimits = config.limits_of(sysid)
        self.home_ned: Vec3 = (home_ned[0], home_ned[1], 0.0)
        self.armed = False
        self.mode = FlightMode.HOLD
        self.landed = True
        self.failsafe = False
        self.took_off = False  # since the last arming
        self.speed_cap_m_s: float | None = None
        self.setpoint: Setpoint | None = None
        self.last_setpoint_t = -math.inf
        # recent setpoint arrival times, for the offboard entry check
        self._recent = collections.deque(maxlen=max(64, 4 * config.offboard_entry_min_setpoints))
        # all arrival times, for the e2e statistics (bounded)
        self.setpoint_times: collections.deque[float] = collections.deque(maxlen=config.setpoint_log_capacity)
        # PX4 parameters a client may change at run time (PARAM_SET)
        self.takeoff_altitude_m = config.takeoff_altitude_m  # MIS_TAKEOFF_ALT
        self.offboard_loss_timeout_s = config.offboard_loss_timeout_s  # COM_OF_LOSS_T
        self.takeoff_target_down_m = -config.takeoff_altitude_m
        self.rtl_target_ne: tuple[float, float] | None = None
        self._t = _Timers()
        self._hold_latched = False
        self.guidance = Guidance(pinned=True)
        self.guidance_version = 0  # bumped on every change; the fleet copies on change
        # geofence (GF_ACTION a parameter, the margin a configured value)
        self.fence = gf.Geofence((), ())  # the areas enforced
        self.fence_items: tuple[gf.FenceItem, ...] = ()  # what was uploaded (and is downloaded)
        self.fence_action = config.geofence_action  # GF_ACTION
        self.fence_margin_m = config.geofence_margin_m
        self.fence_breached = False
        self.fence_breaches = 0  # rising edges since boot
        self._fence_next_check_t = -math.inf
        # (severity, text) for STATUSTEXT, drained by the server
        self.outbox: collections.deque[tuple[int, str]] = collections.deque(maxlen=32)

    # ---- facts for telemetry -------------------------------------------------------

    def landed_state(self) -> LandedState:
        if self.landed:
            return LandedState.ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is FlightMode.LAND:
            return LandedState.LANDING
        return LandedState.IN_AIR

    def geofence_sensor_bits(self) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, health) bits of MAV_SYS_STATUS_GEOFENCE.

        PX4's rule for every component (``fillOutComponent`` of its SYS_STATUS stream):
        present if there is one, healthy unless in error, enabled if present and in use
        or unhealthy.  So with no fence only the health bit is set, which is what keeps
        MAVProxy from announcing "fence breach" at connect (it reads a clear health bit
        as a breach).
        """
        bit = MAV_SYS_STATUS_GEOFENCE
        present = bit if not self.fence.empty else 0
        health = 0 if self.fence_breached else bit
        enabled = bit if (present and self.fence_action != gf.GF_ACTION_NONE) or not health else 0
        return present, enabled, health

    def offboard_available(self, now: float) -> bool:
        """Setpoints stream faster than 2 Hz: enough of them within the entry window."""
        window = self.config.offboard_entry_window_s
        if now - self.last_setpoint_t > min(self.offboard_loss_timeout_s, 0.5):
            return False
        recent = sum(1 for t in self._recent if now - t <= window)
        return recent >= self.config.offboard_entry_min_setpoints

    # ---- inputs ------------------------------------------------------------------

    def on_setpoint(self, setpoint: Setpoint, now: float) -> None:
        """A validated setpoint for this vehicle arrived (keeps the offboard stream alive)."""
        self.setpoint = setpoint
        self.last_setpoint_t = now
        self._recent.append(now)
        self.setpoint_times.append(now)
        if self.mode is FlightMode.OFFBOARD:
            self._set_guidance(self._offboard_guidance())

    def arm(self, arm: bool, force: bool, now: float) -> MavResult:
        if arm:
            if self.armed:
                return MavResult.ACCEPTED
            if not self.landed:
                return MavResult.DENIED
            if self.mode is FlightMode.OFFBOARD and not self.offboard_available(now):
                return MavResult.DENIED
            self.armed = True
            self.took_off = False
            self._t.armed_since = now
            self._refresh_guidance()
            return MavResult.ACCEPTED
        if not self.armed:
            return MavResult.ACCEPTED
        if not self.landed and not force:
            return MavResult.DENIED
        self._disarm()
        return MavResult.ACCEPTED

    def takeoff(self, altitude_m: float | None, now: float, position: Vec3) -> MavResult:
        """NAV_TAKEOFF: climb to ``altitude_m`` above the ground (None = configured)."""
        if not self.armed:
            return MavResult.DENIED
        alt = self.takeoff_altitude_m if altitude_m is None else altitude_m
        if not (math.isfinite(alt) and 0.0 < alt < 10_000.0):
            return MavResult.DENIED
        self.takeoff_target_down_m = min(-alt, position[2])
        self.failsafe = False
        self.mode = FlightMode.TAKEOFF
        self._set_guidance(self._takeoff_guidance(position))
        return MavResult.ACCEPTED

    def set_mode(self, mode: FlightMode, now: float, position: Vec3, velocity: Vec3) -> MavResult:
        """DO_SET_MODE / NAV_* to one of the simulator's modes."""
        if mode is FlightMode.OFFBOARD:
            if not self.offboard_available(now):
                return MavResult.TEMPORARILY_REJECTED
            self.mode = FlightMode.OFFBOARD
            self.failsafe = False
            self._set_guidance(self._offboard_guidance())
            return MavResult.ACCEPTED
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(None, now, position)
        if mode in (FlightMode.HOLD, FlightMode.POSCTL):
            self.failsafe = False
            self._enter_hold(mode)
            return MavResult.ACCEPTED
        if mode is FlightMode.LAND:
            self._enter_land()
            return MavResult.ACCEPTED
        if mode is FlightMode.RTL:
            if self.landed:
                return MavResult.DENIED
            self.mode = FlightMode.RTL
            self.rtl_target_ne = (self.home_ned[0], self.home_ned[1])
            self._set_guidance(self._goto_guidance(self.rtl_target_ne, position[2]))
            return MavResult.ACCEPTED
        return MavResult.UNSUPPORTED

    def goto(self, target_ned: Vec3) -> MavResult:
        """DO_REPOSITION: hold at ``target_ned`` (AUTO.LOITER), flying there first."""
        if not self.armed or self.landed:
            return MavResult.DENIED
        self.mode = FlightMode.HOLD
        self.failsafe = False
        self._hold_latched = True
        self._set_guidance(self._goto_guidance((target_ned[0], target_ned[1]), min(target_ned[2], -0.5)))
        return MavResult.ACCEPTED

    def load_fence(self, fence: gf.Geofence, position: Vec3) -> gf.Geofence:
        """Enforce ``fence`` from now on, dropping the areas PX4 would drop (see the module
        docstring of :mod:`columba.vehicle_sim.fence`); returns what is enforced."""
        home = self.home_ned
        kept = fence.without(lambda a: a.clearance_m(home[0], home[1]) > 0.0)
        if len(kept.areas) < len(fence.areas):
            self.outbox.append((SEVERITY_CRITICAL, "Geofence invalid, doesn't contain Home position"))
        if self.fence_action != gf.GF_ACTION_NONE and not self.landed:
            flying = kept.without(lambda a: a.clearance_m(position[0], position[1]) > 0.0)
            if len(flying.areas) < len(kept.areas):
                self.outbox.append((SEVERITY_CRITICAL, "Geofence invalid, doesn't contain current vehicle position"))
            kept = flying
        self.fence = kept
        self.fence_breached = False
        self._fence_next_check_t = -math.inf
        return kept

    def set_fence_action(self, action: int) -> bool:
        """PARAM_SET GF_ACTION; False (value unchanged) for terminate or an unknown value."""
        if action not in gf.GF_ACTIONS:
            return False
        self.fence_action = action
        if action == gf.GF_ACTION_NONE:
            self.fence_breached = False
        return True

    def set_speed_cap(self, speed_m_s: float | None) -> MavResult:
        """DO_CHANGE_SPEED: cap the horizontal speed (never above the vehicle's v_max)."""
        if speed_m_s is not None and not (math.isfinite(speed_m_s) and speed_m_s > 0):
            return MavResult.DENIED
        self.speed_cap_m_s = speed_m_s
        self._set_guidance(replace(self.guidance, speed_limit_m_s=speed_m_s))
        return MavResult.ACCEPTED

    # ---- time ----------------------------------------------------------------------

    def update(self, now: float, position: Vec3, velocity: Vec3) -> None:
        """Run the timers and transitions (called at the supervisor rate)."""
        altitude = -position[2]
        speed = math.sqrt(velocity[0] ** 2 + velocity[1] ** 2 + velocity[2] ** 2)
        cfg = self.config
        # land detector
        if self.landed:
            if self.armed and altitude > _ALTITUDE_AIRBORNE_M:
                self.landed = False
                self.took_off = True
        elif altitude < _ALTITUDE_TOUCHDOWN_M and not self._climb_demanded():
            self.landed = True
            self._t.landed_since = now
            if self.mode is FlightMode.LAND or self.mode is FlightMode.RTL:
                self._enter_hold(FlightMode.LAND)  # stay in LAND, braked on the ground
        if now >= self._fence_next_check_t:
            self._check_fence(now, position)
        if not self.armed:
            if self.landed:
                self._refresh_guidance()
            return
        if self.mode is FlightMode.TAKEOFF and position[2] <= self.takeoff_target_down_m + 0.1:
            self.mode = FlightMode.HOLD
            self._hold_latched = True
            self._set_guidance(self._goto_guidance((position[0], position[1]), self.takeoff_target_down_m))
        elif self.mode is FlightMode.OFFBOARD and now - self.last_setpoint_t > self.offboard_loss_timeout_s:
            # COM_OF_LOSS_T expired: brake and hold (COM_OBL_RC_ACT = Position hold)
            self.failsafe = True
            self._t.failsafe_since = now
            self._enter_hold(FlightMode.HOLD)
        elif (self.failsafe and self.mode is FlightMode.HOLD and cfg.failsafe_land_delay_s is not None
              and now - self._t.failsafe_since >= cfg.failsafe_land_delay_s and not self.landed):
            self._enter_land()
        elif self.mode is FlightMode.RTL and self.rtl_target_ne is not None:
            dn = self.rtl_target_ne[0] - position[0]
            de = self.rtl_target_ne[1] - position[1]
            if math.hypot(dn, de) < 0.3 and speed < _BRAKED_SPEED_M_S:
                self._enter_land()
        if not self._hold_latched and speed < _BRAKED_SPEED_M_S and self.mode in (
            FlightMode.HOLD, FlightMode.POSCTL, FlightMode.LAND
        ):
            self._hold_latched = True
            down = None if self.mode is FlightMode.LAND else position[2]
            g = replace(self.guidance, ne_position_m=(position[0], position[1]), ne_velocity_m_s=(0.0, 0.0))
            if down is not None:
                g = replace(g, down_position_m=down, down_velocity_m_s=0.0)
            self._set_guidance(g)
        # automatic disarm on the ground
        if self.landed:
            if self.took_off:
                delay = cfg.disarm_after_land_s
                since = self._t.landed_since
            else:
                delay = cfg.disarm_preflight_s
                since = max(self._t.armed_since, self._t.landed_since)
            if delay is not None and now - since >= delay:
                self._disarm()
                return
        self._refresh_guidance()

    # ---- internals -----------------------------------------------------------------

    def _check_fence(self, now: float, position: Vec3) -> None:
        self._fence_next_check_t = now + gf.CHECK_INTERVAL_S
        if self.fence_action == gf.GF_ACTION_NONE or self.fence.empty:
            self.fence_breached = False
            return
        if self.fence_margin_m > 0.0:
            breached = self.fence.clearance_m(position[0], position[1]) < self.fence_margin_m
        else:  # PX4's rule, and the cheaper test (no distances)
            breached = not self.fence.contains(position[0], position[1])
        if breached and not self.fence_breached:
            self.fence_breaches += 1
            self._on_breach(position)
        self.fence_breached = breached

    def _on_breach(self, position: Vec3) -> None:
        action = self.fence_action
        acting = self.armed and not self.landed
        name = {gf.GF_ACTION_WARNING: "warning", gf.GF_ACTION_HOLD: "hold", gf.GF_ACTION_RETURN: "return",
                gf.GF_ACTION_LAND: "land"}[action]
        if not acting or action == gf.GF_ACTION_WARNING:
            self.outbox.append((SEVERITY_CRITICAL, "Geofence breached"))
            return
        self.outbox.append((SEVERITY_CRITICAL, f"Geofence breached, action: {name}"))
        if action == gf.GF_ACTION_HOLD:
            # PX4: a loiter repositioned to where the breach was detected, at that altitude
            self.mode = FlightMode.HOLD
            self._hold_latched = True
            self._set_guidance(self._goto_guidance((position[0], position[1]), position[2]))
        elif action == gf.GF_ACTION_RETURN:
            self.mode = FlightMode.RTL
            self.rtl_target_ne = (self.home_ned[0], self.home_ned[1])
            self._set_guidance(self._goto_guidance(self.rtl_target_ne, position[2]))
        elif action == gf.GF_ACTION_LAND:
            self._enter_land()

    def _disarm(self) -> None:
        self.armed = False
        if self.failsafe:
            self.failsafe = False
        if self.mode is FlightMode.OFFBOARD or self.mode is FlightMode.TAKEOFF:
            self._enter_hold(FlightMode.HOLD)
        self._refresh_guidance()

    def _climb_demanded(self) -> bool:
        return _climbs(self.guidance)

    def _refresh_guidance(self) -> None:
        pinned = not self.armed or (self.landed and not self._climb_demanded())
        if pinned != self.guidance.pinned:
            self._set_guidance(replace(self.guidance, pinned=pinned))

    def _set_guidance(self, g: Guidance) -> None:
        lim = self.limits
        climb = lim.takeoff_speed_m_s if self.mode is FlightMode.TAKEOFF else lim.climb_max_m_s
        descent = lim.land_speed_m_s if self.mode is FlightMode.LAND else lim.descent_max_m_s
        pinned = not self.armed or (self.landed and not _climbs(g))  # limits do not change _climbs
        # built directly, not with dataclasses.replace: this runs for every setpoint
        self.guidance = Guidance(
            g.ne_position_m, g.ne_velocity_m_s, g.down_position_m, g.down_velocity_m_s,
            climb, descent, self.speed_cap_m_s, g.yaw_rad, g.yaw_rate_rad_s, pinned,
        )
        self.guidance_version += 1

    def _enter_hold(self, mode: FlightMode) -> None:
        """Brake to a stop, then hold where the vehicle stopped (see :meth:`update`)."""
        self.mode = mode
        self._hold_latched = False
        if mode is FlightMode.LAND:
            self._set_guidance(Guidance(down_velocity_m_s=self.limits.land_speed_m_s if not self.landed else 0.0))
        else:
            self._set_guidance(Guidance())

    def _enter_land(self) -> None:
        self._enter_hold(FlightMode.LAND)

    def _takeoff_guidance(self, position: Vec3) -> Guidance:
        self._hold_latched = True
        return Guidance(ne_position_m=(position[0], position[1]), down_position_m=self.takeoff_target_down_m)

    def _goto_guidance(self, target_ne: tuple[float, float], down_m: float) -> Guidance:
        return Guidance(ne_position_m=target_ne, down_position_m=down_m)

    def _offboard_guidance(self) -> Guidance:
        sp = self.setpoint
        if sp is None:
            return Guidance()
        return Guidance(
            ne_position_m=sp.ne_position_m,
            ne_velocity_m_s=sp.ne_velocity_m_s,
            down_position_m=sp.down_position_m,
            down_velocity_m_s=sp.down_velocity_m_s,
            yaw_rad=sp.yaw_rad,
            yaw_rate_rad_s=sp.yaw_rate_rad_s,
        )


def _climbs(g: Guidance) -> bool:
    if g.down_position_m is not None:
        return g.down_position_m < -_ALTITUDE_AIRBORNE_M
    return g.down_velocity_m_s < -0.05
