"""Simulator configuration: one frozen, validated description of a simulated fleet.

Units are in the names.  Positions (``initial_positions_ned``, the physics, ``vehicle_state``)
are NED [m] in the simulator's world: the mission plane's frame about the geodetic
``origin`` (the mission's anchor, see :mod:`columba.planner.mission.frames`).  What a
vehicle *reports* in LOCAL_POSITION_NED, and what its local setpoints mean, is about its
own EKF origin (the "EKF origins" block below), as on PX4.  Defaults mirror PX4 parameters where one exists
(COM_OF_LOSS_T, MIS_TAKEOFF_ALT, MPC_* speeds, COM_DISARM_LAND, COM_DISARM_PRFLT).
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from columba.planner.mission.frames import DEFAULT_ANCHOR, Geodetic
from columba.planner.mission.ids import NETWORK_SIZE
from columba.planner.swarm.field import CALM, FieldSpec

# PX4 SITL's default home (Zurich), so clients that show a map see something familiar;
# also a mission's default anchor (one constant: planner/mission/schema.py PX4_SITL_HOME).
DEFAULT_ORIGIN = DEFAULT_ANCHOR.as_tuple()

# message name -> default rate [Hz].  The lower the better for scale; these meet what
# MAVSDK, QGroundControl and the agents need (LOCAL_POSITION_NED >= 30 Hz).
DEFAULT_RATES_HZ: Mapping[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 2.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 5.0,
    "ATTITUDE": 5.0,
    "POSITION_TARGET_LOCAL_NED": 2.0,
    "HOME_POSITION": 0.2,
    "GPS_GLOBAL_ORIGIN": 0.1,  # PX4's configured rate (PX4 itself re-sends only on change or request)
    "GPS_RAW_INT": 1.0,
    "VFR_HUD": 1.0,
}


MAX_LINK_DELAY_MS = 60_000.0  # longest link delay (and jitter) one can ask for


class ConfigError(ValueError):
    """An invalid simulator setting; the message names the field.

    ``field`` and ``reason``, when given, are the two halves of the message, so a caller
    (the CLI) can name the field its own way (``--loss`` for ``loss``)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.reason = message


@dataclass(frozen=True)
class Impairment:
    """What one direction of one vehicle's link does to its datagrams (all off by default).

    ``loss``: the mean fraction of datagrams lost.  Independent (each datagram lost with
    probability ``loss``) unless ``loss_burst`` is given: then a two-state Gilbert-Elliott
    chain whose bad state loses everything and good state nothing, stepped once per
    datagram, with mean sojourn in the bad state ``loss_burst`` datagrams (the mean burst
    length) and stationary bad-state probability ``loss``.  ``delay_ms`` + jitter: each
    datagram is held ``max(0, delay + J)`` [ms], J uniform on [-jitter_ms, +jitter_ms]
    (``jitter_distribution="uniform"``) or normal with standard deviation jitter_ms
    (``"normal"``); jitter reorders datagrams as it does on a real link.  ``duplicate``:
    the fraction of datagrams delivered twice (the copy with its own delay).
    """

    loss: float = 0.0
    loss_burst: float | None = None  # mean burst length [datagrams], >= 1
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    jitter_distribution: Literal["uniform", "normal"] = "uniform"
    duplicate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ConfigError(f"must be a fraction in [0, 1], got {value!r}", field=name)
        for name in ("delay_ms", "jitter_ms"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 <= value <= MAX_LINK_DELAY_MS):
                raise ConfigError(f"must be between 0 and {MAX_LINK_DELAY_MS:g} ms, got {value!r}", field=name)
        if self.jitter_distribution not in ("uniform", "normal"):
            raise ConfigError(f"must be uniform or normal, got {self.jitter_distribution!r}",
                              field="jitter_distribution")
        burst = self.loss_burst
        if burst is not None:
            if not (isinstance(burst, (int, float)) and math.isfinite(burst) and burst >= 1.0):
                raise ConfigError(f"must be a mean burst length >= 1 datagram, got {burst!r}", field="loss_burst")
            if not 0.0 < self.loss < 1.0:
                raise ConfigError(f"needs a mean loss strictly between 0 and 1 (loss is {self.loss!r})",
                                  field="loss_burst")
            if self.loss / (1.0 - self.loss) > burst:
                # the good -> bad probability loss / (burst (1 - loss)) would exceed 1
                raise ConfigError(
                    f"a mean loss of {self.loss:g} needs a mean burst of at least "
                    f"{self.loss / (1.0 - self.loss):.3g} datagrams, got {burst:g}", field="loss_burst")

    @property
    def active(self) -> bool:
        return bool(self.loss or self.delay_ms or self.jitter_ms or self.duplicate)


NO_IMPAIRMENT = Impairment()


@dataclass(frozen=True)
class LinkImpairment:
    """One vehicle's link: ``up`` is vehicle -> ground (telemetry, acks, replies), ``down``
    ground -> vehicle (setpoints, commands).  Each direction has its own random stream."""

    up: Impairment = NO_IMPAIRMENT
    down: Impairment = NO_IMPAIRMENT

    @classmethod
    def of(cls, impairment: Impairment, direction: Literal["both", "up", "down"] = "both") -> LinkImpairment:
        """``impairment`` on one direction or both."""
        if direction not in ("both", "up", "down"):
            raise ConfigError(f"must be both, up or down, got {direction!r}", field="direction")
        return cls(up=impairment if direction != "down" else NO_IMPAIRMENT,
                   down=impairment if direction != "up" else NO_IMPAIRMENT)

    @property
    def active(self) -> bool:
        return self.up.active or self.down.active


NO_LINK_IMPAIRMENT = LinkImpairment()


@dataclass(frozen=True)
class Blackout:
    """Vehicle ``sysid``'s link is dead both ways from ``start_s`` for ``duration_s`` [s].

    ``since="offboard"``: ``start_s`` counts from the moment the vehicle first entered
    offboard (a window that never opens if it never does); ``"boot"``: from the
    simulator's start (:meth:`SimServer.open`).  Nothing enters or leaves the link in the
    window: datagrams still held by a delay when it opens are lost too.
    """

    sysid: int
    start_s: float
    duration_s: float
    since: Literal["offboard", "boot"] = "offboard"

    def __post_init__(self) -> None:
        if not (isinstance(self.start_s, (int, float)) and math.isfinite(self.start_s) and self.start_s >= 0):
            raise ConfigError(f"start must be >= 0 s, got {self.start_s!r}", field="blackout")
        if not (isinstance(self.duration_s, (int, float)) and math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"duration must be > 0 s, got {self.duration_s!r}", field="blackout")
        if self.since not in ("offboard", "boot"):
            raise ConfigError(f"since must be offboard or boot, got {self.since!r}", field="blackout")


@dataclass(frozen=True)
class VehicleLimits:
    """One vehicle's physical limits and loop gains.

    ``gain_l`` is the paper's velocity-tracking gain ``l`` [1/s] (time constant 1/l);
    ``a_max_m_s2`` clamps the velocity change (``None``: the paper's model exactly).
    """

    v_max_m_s: float = 5.0
    a_max_m_s2: float | None = 15.0
    gain_l: float = 4.0
    climb_max_m_s: float = 3.0  # MPC_Z_VEL_MAX_UP
    descent_max_m_s: float = 1.5  # MPC_Z_VEL_MAX_DN
    takeoff_speed_m_s: float = 1.5  # MPC_TKO_SPEED
    land_speed_m_s: float = 0.7  # MPC_LAND_SPEED
    position_gain: float = 1.0  # [1/s] position error -> velocity command (hold, goto)
    altitude_gain: float = 1.5  # [1/s] altitude error -> climb rate
    yaw_rate_max_deg_s: float = 90.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None and f.name == "a_max_m_s2":
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"limits.{f.name}: must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated fleet; see ``columba sim spawn --help``."""

    count: int = 1
    base_port: int = 14540
    gcs_port: int | None = 14550
    target_host: str = "127.0.0.1"
    bind_address: str = "127.0.0.1"
    # local UDP port of vehicle i's socket is local_base_port + i - 1; 0 = ephemeral
    local_base_port: int = 0
    origin: tuple[float, float, float] = DEFAULT_ORIGIN  # lat [deg], lon [deg], alt AMSL [m]
    # NED [m] per vehicle (altitude ignored: vehicles start landed); None = default grid
    initial_positions_ned: tuple[tuple[float, float, float], ...] | None = None
    grid_spacing_m: float = 2.0
    takeoff_altitude_m: float = 2.5  # MIS_TAKEOFF_ALT
    offboard_loss_timeout_s: float = 1.0  # COM_OF_LOSS_T
    failsafe_land_delay_s: float | None = 5.0  # hold this long after offboard loss, then land
    offboard_entry_window_s: float = 1.0
    offboard_entry_min_setpoints: int = 3  # in the window, i.e. a stream > 2 Hz
    disarm_after_land_s: float | None = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float | None = 10.0  # COM_DISARM_PRFLT
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    vehicle_limits: Mapping[int, VehicleLimits] = field(default_factory=dict)
    rates_hz: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_RATES_HZ))
    physics_rate_hz: float = 100.0
    supervisor_rate_hz: float = 20.0
    # MAVLink 2 signing: one key for every vehicle and/or per-vehicle keys (sysid -> key)
    signing_key: bytes | None = None
    vehicle_signing_keys: Mapping[int, bytes] = field(default_factory=dict)
    # a client that talked to a vehicle keeps receiving its telemetry this long
    peer_timeout_s: float = 5.0
    setpoint_log_capacity: int = 200_000
    # link impairments (see Impairment): every vehicle's, per-vehicle overrides, blackouts
    link: LinkImpairment = NO_LINK_IMPAIRMENT
    vehicle_links: Mapping[int, LinkImpairment] = field(default_factory=dict)
    blackouts: tuple[Blackout, ...] = ()
    link_seed: int = 0  # the same seed, config and traffic give the same losses
    # --- geofence (helper F; vehicle_sim/fence.py) ---------------------------------
    # GF_ACTION at boot: 0 none, 1 warning, 2 hold, 3 return, 5 land (4, terminate, is
    # not simulated).  2 is PX4's own default since v1.13 (older releases: 1, warning):
    # the fence is a last line of defence, so a breach stops the vehicle.
    geofence_action: int = 2
    # a breach is declared when the position is closer than this to leaving the fence
    # [m]; 0 = PX4's rule (outside the fence); > 0 holds a vehicle before it crosses
    geofence_margin_m: float = 0.0
    # --- end geofence --------------------------------------------------------------
    # ---- EKF origins (issue 10, "frames as PX4 has them") -------------------------
    # Each vehicle's EKF origin (GPS_GLOBAL_ORIGIN; LOCAL_POSITION_NED and local setpoints
    # are about it) is by default its own start position, as every PX4 SITL instance
    # starts at (0, 0) of its own frame.  origin_offset_m moves each vehicle's origin
    # from its start by a seeded random horizontal vector (direction uniform, length
    # uniform in [origin_offset_m / 2, origin_offset_m]); vehicle_origins gives a vehicle
    # its origin outright (lat [deg], lon [deg], alt AMSL [m]).  shared_origin: every
    # vehicle's origin is ``origin`` (a motion-capture setup; the behaviour before).
    shared_origin: bool = False
    origin_offset_m: float = 0.0
    origin_seed: int = 0
    vehicle_origins: Mapping[int, tuple[float, float, float]] = field(default_factory=dict)
    # ---- field conditions (issue 10 "sensors, wind and vehicles"; planner/swarm/field.py) --
    # Sensor noise and dropouts of what each vehicle reports (LOCAL_POSITION_NED,
    # GLOBAL_POSITION_INT, GPS_RAW_INT), wind and gusts acting on the physics, and the
    # per-vehicle spread of gain_l and v_max; all seeded (conditions.seed).  CALM: all off.
    conditions: FieldSpec = CALM
    # ---- end field conditions -----------------------------------------------------

    def __post_init__(self) -> None:
        if not (1 <= self.count <= NETWORK_SIZE):
            # vehicle i is MAVLink system i of this network (a system id is one byte; 255 is
            # a ground station's): more vehicles are more networks, one simulator each
            raise ConfigError(f"count: must be between 1 and {NETWORK_SIZE} (the MAVLink system ids of one network; "
                              f"more vehicles: several networks, planner/mission/ids.py), got {self.count}")
        for name in ("base_port", "local_base_port"):
            port = getattr(self, name)
            if not (0 <= port <= 65535) or (name == "base_port" and port == 0):
                raise ConfigError(f"{name}: not a UDP port: {port}")
        if self.base_port + self.count - 1 > 65535:
            raise ConfigError(f"base_port: {self.base_port} + {self.count} vehicles exceeds port 65535")
        if self.local_base_port and self.local_base_port + self.count - 1 > 65535:
            raise ConfigError("local_base_port: range exceeds port 65535")
        if self.gcs_port is not None and not (1 <= self.gcs_port <= 65535):
            raise ConfigError(f"gcs_port: not a UDP port: {self.gcs_port}")
        lat, lon, alt = self.origin
        if not (math.isfinite(lat) and -90 < lat < 90 and math.isfinite(lon) and -180 <= lon <= 180
                and math.isfinite(alt)):
            raise ConfigError(f"origin: not a latitude, longitude, altitude: {self.origin}")
        if self.initial_positions_ned is not None:
            if len(self.initial_positions_ned) != self.count:
                raise ConfigError(
                    f"initial_positions_ned: {len(self.initial_positions_ned)} positions for {self.count} vehicles"
                )
            for i, p in enumerate(self.initial_positions_ned):
                if len(p) != 3 or not all(math.isfinite(c) for c in p):
                    raise ConfigError(f"initial_positions_ned[{i}]: not a finite NED point: {p}")
        positive = ("grid_spacing_m", "takeoff_altitude_m", "offboard_loss_timeout_s",
                    "offboard_entry_window_s", "physics_rate_hz", "supervisor_rate_hz", "peer_timeout_s")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: must be positive, got {value!r}")
        for name in ("failsafe_land_delay_s", "disarm_after_land_s", "disarm_preflight_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name}: must be >= 0 or None (never), got {value!r}")
        if self.offboard_entry_min_setpoints < 1:
            raise ConfigError("offboard_entry_min_setpoints: must be >= 1")
        for name, rate in self.rates_hz.items():
            if name not in DEFAULT_RATES_HZ:
                raise ConfigError(f"rates_hz.{name}: not a streamed message ({', '.join(DEFAULT_RATES_HZ)})")
            if not (math.isfinite(rate) and rate >= 0):
                raise ConfigError(f"rates_hz.{name}: must be >= 0 Hz (0 = off), got {rate!r}")
        if self.geofence_action not in (0, 1, 2, 3, 5):
            raise ConfigError(f"geofence_action: must be 0, 1, 2, 3 or 5 (GF_ACTION), got {self.geofence_action!r}")
        if not (isinstance(self.geofence_margin_m, (int, float)) and math.isfinite(self.geofence_margin_m)
                and self.geofence_margin_m >= 0):
            raise ConfigError(f"geofence_margin_m: must be >= 0 m, got {self.geofence_margin_m!r}")
        if not (isinstance(self.link_seed, int) and self.link_seed >= 0):
            raise ConfigError(f"link_seed: must be an integer >= 0, got {self.link_seed!r}")
        for sysid in [*self.vehicle_limits, *self.vehicle_signing_keys, *self.vehicle_links,
                      *(b.sysid for b in self.blackouts)]:
            if not (1 <= sysid <= self.count):
                raise ConfigError(f"vehicle {sysid}: no such vehicle (count is {self.count})")
        for key in [self.signing_key, *self.vehicle_signing_keys.values()]:
            if key is not None and len(key) != 32:
                raise ConfigError(f"signing key: must be 32 bytes, got {len(key)}")
        self._check_origins()

    # ---- EKF origins (issue 10) -------------------------------------------------------
    def _check_origins(self) -> None:
        m = self.origin_offset_m
        if not (isinstance(m, (int, float)) and math.isfinite(m) and 0.0 <= m <= 10_000.0):
            raise ConfigError(f"origin_offset_m: must be between 0 and 10000 m, got {m!r}")
        if not (isinstance(self.origin_seed, int) and self.origin_seed >= 0):
            raise ConfigError(f"origin_seed: must be an integer >= 0, got {self.origin_seed!r}")
        if self.shared_origin and (m > 0.0 or self.vehicle_origins):
            raise ConfigError("shared_origin: cannot be combined with origin_offset_m or vehicle_origins")
        for sysid, value in self.vehicle_origins.items():
            if not (isinstance(sysid, int) and 1 <= sysid <= self.count):
                raise ConfigError(f"vehicle_origins: vehicle {sysid}: no such vehicle (count is {self.count})")
            try:
                Geodetic(*value)
            except (TypeError, ValueError) as err:
                raise ConfigError(f"vehicle_origins[{sysid}]: {err}") from None

    def ekf_origins_ned(self, starts_ned: Sequence[Sequence[float]]) -> list[tuple[float, float, float]]:
        """Each vehicle's EKF origin as a point of the world NED frame [m], given the
        vehicles' start positions (see the EKF origins fields)."""
        import random

        from columba.planner.mission.frames import Projection

        rng = random.Random(self.origin_seed)
        world = Projection(Geodetic(*self.origin))
        out = []
        for i, start in enumerate(starts_ned):
            sysid = i + 1
            theta, frac = rng.uniform(0.0, 2.0 * math.pi), rng.uniform(0.5, 1.0)  # drawn for every vehicle
            if sysid in self.vehicle_origins:
                out.append(world.to_ned(*self.vehicle_origins[sysid]))
            elif self.shared_origin:
                out.append((0.0, 0.0, 0.0))
            else:
                r = frac * self.origin_offset_m
                out.append((float(start[0]) + r * math.cos(theta), float(start[1]) + r * math.sin(theta), 0.0))
        return out

    def rate_hz(self, message: str) -> float:
        return float(self.rates_hz.get(message, DEFAULT_RATES_HZ[message]))

    def limits_of(self, sysid: int) -> VehicleLimits:
        return self.vehicle_limits.get(sysid, self.limits)

    def link_of(self, sysid: int) -> LinkImpairment:
        return self.vehicle_links.get(sysid, self.link)

    def blackouts_of(self, sysid: int) -> tuple[Blackout, ...]:
        return tuple(b for b in self.blackouts if b.sysid == sysid)

    def signing_key_of(self, sysid: int) -> bytes | None:
        return self.vehicle_signing_keys.get(sysid, self.signing_key)

    def offboard_port(self, sysid: int) -> int:
        """Where vehicle ``sysid`` sends its stream (an offboard client listens there)."""
        return self.base_port + sysid - 1


def default_grid_ned(count: int, spacing_m: float) -> tuple[tuple[float, float, float], ...]:
    """A square-ish grid of ``count`` ground positions, ``spacing_m`` apart, from the origin.

    Rows run east (plane x), successive rows step north (plane y).
    """
    cols = max(1, math.ceil(math.sqrt(count)))
    return tuple(
        (float((i // cols) * spacing_m), float((i % cols) * spacing_m), 0.0) for i in range(count)
    )


def parse_signing_key(data: bytes, source: str = "signing key") -> bytes:
    """A 32-byte MAVLink 2 signing key from raw bytes, hex or base64 text.

    Raises ConfigError naming ``source`` when the content is none of these.
    """
    if len(data) == 32:
        return bytes(data)
    text = data.strip()
    if len(text) == 64:
        try:
            return binascii.unhexlify(text)
        except (binascii.Error, ValueError):
            pass
    try:
        key = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        key = b""
    if len(key) == 32:
        return key
    raise ConfigError(f"{source}: not a 32-byte key (raw, 64 hex digits or base64), got {len(data)} bytes")


def load_signing_key(path: str | Path) -> bytes:
    """Read a signing key file (see :func:`parse_signing_key`)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"{p}: cannot read signing key: {err.strerror}") from err
    return parse_signing_key(data, str(p))


def parse_origin(text: str) -> tuple[float, float, float]:
    """``"LAT,LON[,ALT]"`` to ``(lat_deg, lon_deg, alt_m)``."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise ConfigError(f"origin: expected LAT,LON[,ALT], got {text!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError as err:
        raise ConfigError(f"origin: expected numbers LAT,LON[,ALT], got {text!r}") from err
    if len(values) == 2:
        values.append(0.0)
    return values[0], values[1], values[2]


def positions_from_plane(xy: Sequence[Sequence[float]]) -> tuple[tuple[float, float, float], ...]:
    """Plane (x, y) [m] start positions to ground NED (x -> east, y -> north)."""
    from columba.planner.mission.frames import plane_to_ned

    ned = plane_to_ned(xy, 0.0)
    return tuple((float(n), float(e), 0.0) for n, e, _ in ned)


def initial_positions_from_mission(mission: object, count: int) -> tuple[tuple[float, float, float], ...]:
    """Ground NED start positions: the formation of a mission whose tube it gives outright.

    Packed by ``columba.planner.swarm.formation.start_positions`` in the mission's own
    ``tube.given`` or ``tube.sine``.  A tube the daemon plans is not re-planned here (that
    would rely on two planners agreeing): such a mission raises MissionError on field
    ``tube``, and its start positions come from the plan message (``--plan``).  Raises
    ValueError if the swarm does not fit.
    """
    from columba.planner.mission.schema import MissionError
    from columba.planner.swarm.formation import start_positions
    from columba.planner.tube import Tube

    spec = mission.tube  # type: ignore[attr-defined]
    if spec.given is not None:
        tube = Tube.from_given(spec.given)
    elif spec.sine is not None:
        tube = Tube.from_sine(spec.sine)
    else:
        raise MissionError(
            "the tube is planned by the GCS daemon, so the start positions are in its plan: "
            "pass --plan FILE (`columba mission plan --out FILE`) instead of --mission",
            field="tube",
        )
    xy = start_positions(tube, count, mission.swarm.formation)  # type: ignore[attr-defined]
    return positions_from_plane(xy)


def initial_positions_from_plan(starts: Mapping[int, Sequence[float]], network: int = 0,
                                network_size: int = NETWORK_SIZE) -> tuple[tuple[float, float, float], ...]:
    """Ground NED start positions of one MAVLink network's vehicles from a plan's
    ``{vid: (x, y)}``: sysids 1..n of network ``network`` are the vehicle ids
    ``network * network_size + 1 ..`` (:mod:`columba.planner.mission.ids`).

    Raises ConfigError unless the vehicle ids are exactly 1..N and the network has vehicles.
    """
    from columba.planner.mission.ids import network_vids, networks

    ids = sorted(starts)
    if ids != list(range(1, len(ids) + 1)):
        raise ConfigError(f"plan: vehicles must be ids 1..N, got {ids[:10]}{'...' if len(ids) > 10 else ''}")
    mine = network_vids(network, len(ids), network_size)
    if not mine:
        last = networks(len(ids), network_size) - 1
        raise ConfigError(f"network: the plan's {len(ids)} vehicles are networks 0-{last} of {network_size}, "
                          f"not {network}")
    return positions_from_plane([starts[i] for i in mine])
