"""Mission files: the validated description of one swarm passage.

A mission (TOML) names the environment (bounds, circular and polygonal obstacles),
the route (start, goal), the tube requirements (or a given tube), the planner and its
budget, the swarm (count, hierarchy, start formation) and the controller parameters.

Coordinates are the paper's plane: ``x`` [m] and ``y`` [m].  The MAVLink edge maps
them to NED once (x -> east, y -> north); nothing in ``planner`` knows about NED.

Validation happens once, on load (:func:`load_mission`).  Every error is a
:class:`MissionError` whose message names the file and the field, e.g.
``configs/x.toml: route.start: inside obstacle 2 (centre (5, 3), radius 0.8)``.
Geometric feasibility (start/goal clearance, a route at the required clearance) is
checked by :func:`columba.planner.mission.feasibility.check_mission` after the schema is valid.
"""

from __future__ import annotations

import math
import tomllib
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)


class MissionError(ValueError):
    """An invalid mission; ``str(err)`` is one line naming the source and the field."""

    def __init__(self, message: str, *, source: str = "<mission>", field: str = "") -> None:
        self.source = source
        self.field = field
        self.reason = message
        where = f"{source}: {field}: " if field else f"{source}: "
        super().__init__(where + message)


def _finite(value: float, name: str = "value") -> float:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return value


Finite = Annotated[float, Field(allow_inf_nan=False)]
Point2 = tuple[Finite, Finite]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CircleObstacle(_Model):
    """A disc obstacle: centre [m] and radius [m]."""

    center: Point2
    radius: Positive


class PolygonObstacle(_Model):
    """A simple polygon obstacle, vertices [m] in order (either winding)."""

    vertices: list[Point2] = Field(min_length=3)


class Anchor(_Model):
    """Where the mission plane's origin (0, 0) is on Earth: latitude, longitude [deg,
    WGS84], altitude [m, AMSL]; the plane's x points east and y north there.  Default:
    :data:`columba.planner.mission.frames.DEFAULT_ANCHOR` (PX4 SITL's home, which the
    simulator also uses).  Each vehicle's telemetry reaches the plane through its own
    EKF origin and this anchor (:class:`columba.planner.mission.frames.LocalFrame`)."""

    lat_deg: Annotated[float, Field(gt=-90, lt=90, allow_inf_nan=False)]
    lon_deg: Annotated[float, Field(ge=-180, le=180, allow_inf_nan=False)]
    alt_m: Annotated[float, Field(gt=-100_000, lt=100_000, allow_inf_nan=False)] = 0.0

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.lat_deg, self.lon_deg, self.alt_m)


# PX4 SITL's default home (Zurich): a mission's default anchor, and the simulator's
# (columba.planner.mission.frames.DEFAULT_ANCHOR is this point)
PX4_SITL_HOME = (47.397742, 8.545594, 488.0)


def _default_anchor() -> Anchor:
    lat, lon, alt = PX4_SITL_HOME
    return Anchor(lat_deg=lat, lon_deg=lon, alt_m=alt)


class Environment(_Model):
    """Rectangular workspace bounds [xmin, xmax, ymin, ymax], obstacles, and the plane's
    geodetic ``anchor`` (optional, see :class:`Anchor`)."""

    bounds: tuple[Finite, Finite, Finite, Finite]
    anchor: Anchor = Field(default_factory=_default_anchor)
    obstacles: list[CircleObstacle] = Field(default_factory=list)
    polygons: list[PolygonObstacle] = Field(default_factory=list)

    @field_validator("bounds")
    @classmethod
    def _bounds_ordered(cls, b: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        if not (b[0] < b[1] and b[2] < b[3]):
            raise ValueError("must be [xmin, xmax, ymin, ymax] with xmin < xmax and ymin < ymax")
        return b

    def contains(self, p: tuple[float, float], margin: float = 0.0) -> bool:
        x, y = p
        b = self.bounds
        return b[0] + margin <= x <= b[1] - margin and b[2] + margin <= y <= b[3] - margin


class Route(_Model):
    start: Point2
    goal: Point2

    @model_validator(mode="after")
    def _distinct(self) -> "Route":
        if math.dist(self.start, self.goal) < 1e-6:
            raise ValueError("start and goal coincide")
        return self


class GivenTube(_Model):
    """A tube given explicitly: centre-line points [m] and a radius [m] per point."""

    centerline: list[Point2] = Field(min_length=2)
    radius: list[Positive] = Field(min_length=2)

    @model_validator(mode="after")
    def _same_length(self) -> "GivenTube":
        if len(self.centerline) != len(self.radius):
            raise ValueError(
                f"centerline has {len(self.centerline)} points but radius has {len(self.radius)}"
            )
        return self


class SineTube(_Model):
    """A sinusoidal generating curve with a continuously varying radius.

    Centre line: ``x in [x0, x0 + length]``, ``y = y0 + amplitude * sin(2 pi (x - x0) / wavelength)``.
    Radius: ``radius_mean + radius_amplitude * cos(2 pi s / radius_wavelength)`` along x.
    """

    origin: Point2 = (0.0, 0.0)
    length_m: Positive = 30.0
    amplitude_m: NonNegative = 2.0
    wavelength_m: Positive = 20.0
    radius_mean_m: Positive = 2.0
    radius_amplitude_m: NonNegative = 0.4
    radius_wavelength_m: Positive = 15.0
    samples: int = Field(default=400, ge=10, le=100_000)

    @model_validator(mode="after")
    def _radius_positive(self) -> "SineTube":
        if self.radius_amplitude_m >= self.radius_mean_m:
            raise ValueError("radius_amplitude_m must be smaller than radius_mean_m")
        return self


class TubeSpec(_Model):
    """Tube requirements for planning, or a tube given outright."""

    min_radius_m: Positive = 0.5
    max_radius_m: Positive = 1.0
    given: GivenTube | None = None
    sine: SineTube | None = None
    smoothing: NonNegative = 0.0

    @model_validator(mode="after")
    def _consistent(self) -> "TubeSpec":
        if self.min_radius_m > self.max_radius_m:
            raise ValueError(
                f"min_radius_m ({self.min_radius_m}) exceeds max_radius_m ({self.max_radius_m})"
            )
        if self.given is not None and self.sine is not None:
            raise ValueError("give at most one of tube.given and tube.sine")
        return self


class PlannerSpec(_Model):
    """Which planner, its seed and its budget."""

    algorithm: Literal["pio", "pso", "ga", "pppio", "exact"] = "pio"
    seed: int = 0
    waypoints: int = Field(default=8, ge=1, le=64)
    population: int = Field(default=30, ge=4, le=10_000)
    iterations: int = Field(default=200, ge=2, le=100_000)
    evaluations: int | None = Field(default=None, ge=10)
    # PIO (columba.planner.path.pio): map-and-compass factor R and the two phases' iterations.
    # None: R = 0.2, Nc1 = 3/4 of ``iterations``, Nc2 = the rest.
    map_compass_factor: NonNegative | None = None
    nc1: int | None = Field(default=None, ge=1, le=100_000)
    nc2: int | None = Field(default=None, ge=0, le=100_000)
    # Spend what the operators leave of the budget on a compass-search polish.
    polish: bool = True


class HierarchyEdge(_Model):
    vehicle: int = Field(ge=1)
    leaders: list[int] = Field(default_factory=list)


class FormationSpec(_Model):
    """How vehicles are packed in the tube's start terminal (:mod:`columba.planner.swarm.formation`).

    ``grid``: rows across the tube, filled from the start terminal forward along the
    tube, the top leader in front; ``jitter_m`` adds a seeded random offset of at most
    that much to each vehicle.  Slots are ``spacing_m + 2 jitter_m`` apart, so vehicles
    start at least ``spacing_m`` apart and at least ``wall_margin_m`` (default half the
    spacing) inside the tube.
    """

    kind: Literal["grid", "hex"] = "grid"
    spacing_m: Positive = 0.8
    jitter_m: NonNegative = 0.0
    seed: int = 0
    wall_margin_m: NonNegative | None = None


class SwarmSpec(_Model):
    count: int = Field(default=10, ge=1, le=10_000)
    hierarchy: Literal["auto", "table1", "none"] | list[HierarchyEdge] = "auto"
    altitude_m: Positive = 5.0
    formation: FormationSpec = Field(default_factory=FormationSpec)

    @model_validator(mode="after")
    def _table1_size(self) -> "SwarmSpec":
        if self.hierarchy == "table1" and self.count != 10:
            raise ValueError(f"hierarchy 'table1' is the paper's 10-vehicle network; count is {self.count}")
        if isinstance(self.hierarchy, list):
            for edge in self.hierarchy:
                bad = [v for v in [edge.vehicle, *edge.leaders] if v > self.count]
                if bad:
                    raise ValueError(f"hierarchy names vehicle {bad[0]} but count is {self.count}")
        return self


class ControllerSpec(_Model):
    """Controller parameters (METHOD.md section 4).  ``None`` means Columba's default.

    Defaults are in :mod:`columba.planner.swarm.control` (``DEFAULTS``) and are what a user gets
    for real flights.
    """

    kind: Literal["pigeon", "flocking"] = "pigeon"
    # which parameter set fills the fields left out: Columba's defaults or the paper's
    # section 5.1 values (columba.planner.swarm.control.PAPER)
    preset: Literal["columba", "paper"] = "columba"
    k1: NonNegative | None = None
    k2: NonNegative | None = None
    k3: NonNegative | None = None
    k4: NonNegative | None = None
    k5: NonNegative | None = None
    r_p: Positive | None = None
    r_s: Positive | None = None
    r_c: Positive | None = None
    r_d: Positive | None = None
    v_max: Positive | None = None
    gain_l: Positive | None = None
    dt: Positive | None = None
    time_limit_s: Positive | None = None
    barrier: Literal["paper", "gap"] | None = None
    saturation: Literal["clip", "priority"] | None = None
    wall_offset_m: NonNegative | None = None
    pair_cap: Positive | None = None
    exit_distance_m: NonNegative | None = None
    follow_cap: NonNegative | None = None
    wall_step: Annotated[float, Field(gt=0, le=2)] | None = None
    filter_gamma: Annotated[float, Field(gt=0, le=1)] | None = None
    latency_margin_s: NonNegative | None = None
    # > 0: towards any neighbour, close the gap beyond 2 r_p at most over this
    # time [s]: set to the vehicles' COM_OF_LOSS_T, a vehicle whose agent froze (flying its
    # last setpoint for that long, then braking) stops short of where a neighbour would
    # stop, braking; slower in single file (README, agents section)
    failsafe_horizon_s: NonNegative | None = None


class ConditionsSpec(_Model):
    """The field conditions a mission is declared to be flown in (``[conditions]``;
    every default is calm: the law's margins are 0 and it flies as in the paper).

    From them the plan derives the law's margins
    (:meth:`columba.planner.swarm.control.ControlParams.for_mission`): a position margin of
    ``2 sqrt(pos_noise_m^2 + pos_bias_m^2 + (vel_noise_m_s / l)^2)`` per vehicle and a
    disturbance speed of ``2.5 gust_m_s`` (plus ``wind_m_s`` where the autopilot does not
    reject the steady wind); :func:`columba.planner.swarm.conditions.check_conditions`
    refuses a start spacing or a tube too narrow to keep the discs and those margins, and,
    for ``dropout_s`` (a vehicle's telemetry lost that long: it is commanded zero and
    drifts unseen with the disturbance), the drift ``disturbance x dropout_s`` on top, and
    for ``link_delay_s`` the disturbance over the link's round trip (``disturbance x 2
    link_delay_s``, the margin the agents add in flight once they measured it).
    The same fields as the simulators' field model (:mod:`columba.planner.swarm.field`).
    """

    pos_noise_m: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 0.0  # white, std per axis [m]
    pos_bias_m: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 0.0  # slow bias, std per axis [m]
    vel_noise_m_s: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 0.0  # white, std per axis [m/s]
    gust_m_s: Annotated[float, Field(ge=0, le=50, allow_inf_nan=False)] = 0.0  # gust std per axis [m/s]
    wind_m_s: Annotated[float, Field(ge=0, le=50, allow_inf_nan=False)] = 0.0  # steady wind speed [m/s]
    wind_rejected: bool = True  # the autopilot rejects the steady wind (PX4's velocity integrator)
    dropout_s: Annotated[float, Field(ge=0, le=3600, allow_inf_nan=False)] = 0.0  # longest telemetry outage [s]
    # typical one-way delay of each vehicle's link to its agent [s]: the disturbance acts
    # for its round trip before the law answers (the agents measure it in flight)
    link_delay_s: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] = 0.0

    @property
    def calm(self) -> bool:
        return not (self.pos_noise_m or self.pos_bias_m or self.vel_noise_m_s or self.gust_m_s
                    or (self.wind_m_s and not self.wind_rejected) or self.dropout_s)


class Mission(_Model):
    id: str = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.\-]+$")
    name: str = ""
    environment: Environment
    route: Route
    tube: TubeSpec = Field(default_factory=TubeSpec)
    planner: PlannerSpec = Field(default_factory=PlannerSpec)
    swarm: SwarmSpec = Field(default_factory=SwarmSpec)
    controller: ControllerSpec = Field(default_factory=ControllerSpec)
    conditions: ConditionsSpec = Field(default_factory=ConditionsSpec)

    @model_validator(mode="after")
    def _route_in_bounds(self) -> "Mission":
        for label, point in (("route.start", self.route.start), ("route.goal", self.route.goal)):
            if self.tube.given is None and self.tube.sine is None and not self.environment.contains(point):
                raise ValueError(f"{label}: {point} is outside environment.bounds {self.environment.bounds}")
        return self


def _field_path(loc: tuple[Any, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts)


def _from_validation_error(err: ValidationError, source: str) -> MissionError:
    first = err.errors()[0]
    field = _field_path(tuple(first.get("loc", ())))
    msg = first.get("msg", "invalid")
    if first.get("type") == "extra_forbidden":
        msg = "unknown key"
    msg = msg.removeprefix("Value error, ")
    # Model-level validators report their own field path as "label: reason".
    if not field and ": " in msg and msg.split(": ", 1)[0].replace(".", "").replace("_", "").isalnum():
        field, msg = msg.split(": ", 1)
    return MissionError(msg, source=source, field=field)


def parse_mission(data: dict[str, Any], source: str = "<mission>") -> Mission:
    """Validate a mission mapping; raise :class:`MissionError` naming the field."""
    try:
        mission = Mission.model_validate(data)
    except ValidationError as err:
        raise _from_validation_error(err, source) from None
    return mission


class UploadLimits(_Model):
    """How much a mission may weigh, checked before it is parsed and before it is planned.

    A mission comes from a file or from anyone on the network who can reach the GCS
    daemon, so its size is bounded before any work scales with it: ``max_bytes`` and
    UTF-8 decodability on the raw bytes, ``max_string_chars`` on the text and every string
    value, the counts right after TOML parsing (before the schema builds objects and
    before any geometry or planning).  Every refusal is a :class:`MissionError` naming the
    limit and the value, e.g. ``big.toml: environment.obstacles: 100004 obstacles (discs and
    polygons), over the limit max_obstacles = 2000``.  The CLI uses the defaults; the daemon takes them
    from its config's ``[upload]`` section.  (Vehicles: at most ``ids.MAX_VID`` = 8,128, 32
    MAVLink networks of 254 (:mod:`columba.planner.mission.ids`), checked by the daemon's compile.)
    """

    max_bytes: int = Field(default=1 << 20, ge=1)  # the mission text, UTF-8 encoded
    max_string_chars: int = Field(default=4096, ge=1)  # any one string value (name, id, ...)
    max_obstacles: int = Field(default=2000, ge=0)  # discs plus polygons
    max_polygon_vertices: int = Field(default=256, ge=3)  # per polygon
    max_total_vertices: int = Field(default=20_000, ge=3)  # over all polygons
    max_tube_points: int = Field(default=20_000, ge=2)  # tube.given centre-line points
    max_evaluations: int = Field(default=2_000_000, ge=10)  # planner budget (population x iterations)


#: The limits every command uses (and the daemon's default ``[upload]`` section).
DEFAULT_LIMITS = UploadLimits()


def _over(what: str, limits: UploadLimits, name: str, source: str, field: str = "") -> MissionError:
    return MissionError(f"{what}, over the limit {name} = {getattr(limits, name)}", source=source, field=field)


def decode_mission_bytes(data: bytes, source: str = "<mission>",
                         limits: UploadLimits | None = DEFAULT_LIMITS) -> str:
    """Mission bytes as text: at most ``limits.max_bytes``, and UTF-8 (else :class:`MissionError`)."""
    if limits is not None and len(data) > limits.max_bytes:
        raise _over(f"{len(data)} bytes", limits, "max_bytes", source)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise MissionError(
            f"not UTF-8 text (byte 0x{data[err.start]:02x} at offset {err.start}): a mission is a TOML text file",
            source=source,
        ) from None


def _long_string(value: Any, limit: int, path: str = "") -> tuple[str, int] | None:
    """The first string (or key) longer than ``limit`` in parsed TOML: (field, length)."""
    if isinstance(value, str):
        return (path, len(value)) if len(value) > limit else None
    if isinstance(value, dict):
        for key, item in value.items():
            sub = f"{path}.{key}" if path else str(key)
            if len(key) > limit:
                return (sub[:80] + "...", len(key))
            found = _long_string(item, limit, sub)
            if found:
                return found
    if isinstance(value, list):
        for i, item in enumerate(value):
            found = _long_string(item, limit, f"{path}[{i}]")
            if found:
                return found
    return None


def check_limits(data: dict[str, Any], limits: UploadLimits, source: str = "<mission>") -> None:
    """The count limits on parsed TOML, before the schema builds anything from it."""
    found = _long_string(data, limits.max_string_chars)
    if found:
        raise _over(f"a string of {found[1]} characters", limits, "max_string_chars", source, found[0])
    env = data.get("environment")
    env = env if isinstance(env, dict) else {}
    discs, polys = env.get("obstacles", []), env.get("polygons", [])
    discs = discs if isinstance(discs, list) else []
    polys = polys if isinstance(polys, list) else []
    if len(discs) + len(polys) > limits.max_obstacles:
        n = len(discs) + len(polys)
        raise _over(f"{n} obstacles (discs and polygons)", limits, "max_obstacles", source,
                    "environment.obstacles" if len(discs) >= len(polys) else "environment.polygons")
    total = 0
    for i, poly in enumerate(polys):
        vertices = poly.get("vertices", []) if isinstance(poly, dict) else []
        n = len(vertices) if isinstance(vertices, list) else 0
        if n > limits.max_polygon_vertices:
            raise _over(f"{n} vertices", limits, "max_polygon_vertices", source,
                        f"environment.polygons[{i}].vertices")
        total += n
    if total > limits.max_total_vertices:
        raise _over(f"{total} polygon vertices in all", limits, "max_total_vertices", source,
                    "environment.polygons")
    tube = data.get("tube")
    given = tube.get("given") if isinstance(tube, dict) else None
    for key in ("centerline", "radius"):
        items = given.get(key) if isinstance(given, dict) else None
        if isinstance(items, list) and len(items) > limits.max_tube_points:
            raise _over(f"{len(items)} points", limits, "max_tube_points", source, f"tube.given.{key}")
    planner = data.get("planner")
    planner = planner if isinstance(planner, dict) else {}
    budget = planner.get("evaluations")
    if not isinstance(budget, int):
        pop, its = planner.get("population", 30), planner.get("iterations", 200)
        budget = pop * its if isinstance(pop, int) and isinstance(its, int) else 0
    if budget > limits.max_evaluations:
        raise _over(f"a budget of {budget} evaluations", limits, "max_evaluations", source,
                    "planner.evaluations" if "evaluations" in planner else "planner.iterations")


def loads_mission(text: str, source: str = "<mission>", limits: UploadLimits | None = None) -> Mission:
    """Parse mission TOML text (schema only; see :func:`load_mission` for geometry).

    With ``limits`` the text's size is checked before parsing and the counts right after
    (:class:`UploadLimits`); without, nothing is limited (text already checked once).
    """
    if limits is not None:
        size = len(text) if 4 * len(text) <= limits.max_bytes else len(text.encode("utf-8", "surrogatepass"))
        if size > limits.max_bytes:
            raise _over(f"{size} bytes", limits, "max_bytes", source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise MissionError(f"not valid TOML: {' '.join(str(err).split())}", source=source) from None
    except RecursionError:
        raise MissionError("not a mission: arrays or tables nested too deeply", source=source) from None
    try:
        if limits is not None:
            check_limits(data, limits, source)
        return parse_mission(data, source)
    except RecursionError:
        raise MissionError("not a mission: arrays or tables nested too deeply", source=source) from None
