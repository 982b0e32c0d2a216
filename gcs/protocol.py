"""The Zenoh protocol between the GCS daemon and the agents: one source of truth.

Key expressions (``prefix`` defaults to ``columba``):

=============================================  =======================================
``{prefix}/mission/upload``                    queryable (GCS): payload = mission TOML
                                               text; optional attachment = JSON
                                               ``{"start": bool, "source": name}``;
                                               reply = JSON :class:`UploadReply`.
                                               A change of the mission in flight
                                               (replan): attachment ``{"replan":
                                               "obstacle", "obstacle": [x, y, r]}``,
                                               ``{"replan": "goal", "goal": [x, y]}``
                                               (empty payload) or ``{"replan":
                                               "mission"}`` (payload = the new TOML),
                                               each with an optional ``"mission_id"``
``{prefix}/mission/status``                    queryable (GCS): reply = JSON status
``{prefix}/mission/command``                   queryable (GCS): payload = JSON
                                               :class:`CommandRequest`; reply = ack JSON
``{prefix}/plan/current``                      queryable (GCS): reply = latest JSON
                                               :class:`SwarmPlan` (late joiners)
``{prefix}/plan/{mission_id}/v{version}``      publication (GCS): each new plan version
``{prefix}/swarm/command``                     publication + queryable (GCS): the latest
                                               JSON :class:`SwarmCommand` (sequence-numbered)
``{prefix}/state/{cell}/{sysid}``              publication (agent): binary
                                               :class:`AgentState` at the control rate,
                                               under the grid cell of its position
                                               (:func:`state_cell`); the 3 states after
                                               a cell change also as a copy on
                                               ``{prefix}/state/{old cell}/moved/{sysid}``
``{prefix}/alive/agent/{sysid}``               liveliness token (agent)
``{prefix}/alive/gcs``                         liveliness token (GCS daemon)
=============================================  =======================================

``plan/current`` and ``swarm/command`` answer with a Zenoh error reply (``reply.err``)
until a mission is planned.  ``swarm/command`` ``seq`` is global and increasing across
missions (the GCS logs it in SQLite); a new plan version is followed by an ``idle``
command for that mission, and a completed mission by ``land`` -- except a replan in
flight: its version v+1 is published alone, and the agents switch to it as they fly.

Plane coordinates are the paper's (x, y) [m]; the agents map them to NED at the MAVLink
edge (x -> east, y -> north).
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from columba.planner.mission.ids import MAX_VID

if TYPE_CHECKING:  # pragma: no cover - the planner (numpy, scipy) loads only when a plan is used
    from columba.planner.swarm.control import ControlParams
    from columba.planner.tube import Tube

DEFAULT_PREFIX = "columba"
# a vehicle id (vid): 1..MAX_VID; the MAVLink sysid only in a mission of one network
# (planner/mission/ids.py: more than 254 vehicles are several MAVLink networks)
MAX_SYSID = MAX_VID


class Keys:
    """Key expressions under one prefix."""

    def __init__(self, prefix: str = DEFAULT_PREFIX) -> None:
        self.prefix = prefix.rstrip("/")

    @property
    def upload(self) -> str:
        return f"{self.prefix}/mission/upload"

    @property
    def status(self) -> str:
        return f"{self.prefix}/mission/status"

    @property
    def command(self) -> str:
        return f"{self.prefix}/mission/command"

    @property
    def plan_current(self) -> str:
        return f"{self.prefix}/plan/current"

    def plan_version(self, mission_id: str, version: int) -> str:
        return f"{self.prefix}/plan/{mission_id}/v{version}"

    @property
    def plan_any(self) -> str:
        return f"{self.prefix}/plan/*/*"

    @property
    def swarm_command(self) -> str:
        return f"{self.prefix}/swarm/command"

    def state(self, sysid: int, cell: str) -> str:
        """Where vehicle ``sysid`` publishes its state while in ``cell`` (:func:`state_cell`)."""
        return f"{self.prefix}/state/{cell}/{sysid}"

    def state_at(self, sysid: int, p: tuple[float, float]) -> str:
        """The state key of vehicle ``sysid`` at position ``p`` [m; plane]."""
        return self.state(sysid, state_cell(p))

    def state_moved(self, sysid: int, cell: str) -> str:
        """A copy of a state, in the cell ``sysid`` just left (so that who listens there
        only learns it moved on, instead of taking it for silent: gcs/agent/interest.py)."""
        return f"{self.prefix}/state/{cell}/moved/{sysid}"

    def state_in(self, cell: str) -> str:
        """Every state in ``cell``, and the copies of those that just left it."""
        return f"{self.prefix}/state/{cell}/**"

    def state_of(self, sysid: int) -> str:
        """Vehicle ``sysid``'s states wherever it is (a leader followed)."""
        return f"{self.prefix}/state/*/{sysid}"

    @property
    def state_any(self) -> str:
        """Every vehicle's state, in every cell (without the copies of :meth:`state_moved`)."""
        return f"{self.prefix}/state/*/*"

    def agent_alive(self, sysid: int) -> str:
        return f"{self.prefix}/alive/agent/{sysid}"

    @property
    def agent_alive_any(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    @property
    def fleet(self) -> str:
        """The ground station's telemetry of vehicles whose agents it lost (:class:`FleetReport`)."""
        return f"{self.prefix}/fleet/lost"

    @property
    def gcs_alive(self) -> str:
        return f"{self.prefix}/alive/gcs"

    @staticmethod
    def sysid_of(key: str) -> int:
        """The trailing vehicle id of a state or liveliness key."""
        return int(str(key).rsplit("/", 1)[1])


# The state key space is partitioned by a square grid over the mission plane, so that an
# agent can subscribe only to the cells near its vehicles (gcs/agent/interest.py).  The
# grid is part of the protocol, not of a plan: every publisher and subscriber must agree
# on it across plan versions.  8 m is about the distance within which one vehicle's state
# can matter to another's law with the default parameters (9.25 m:
# interest.subscription_radius_m).
STATE_CELL_M = 8.0


def state_cell_index(p: tuple[float, float]) -> tuple[int, int]:
    """The grid cell (ix, iy) of position ``p`` [m; plane]."""
    return math.floor(p[0] / STATE_CELL_M), math.floor(p[1] / STATE_CELL_M)


def state_cell(p: tuple[float, float]) -> str:
    """The key chunk of the grid cell of position ``p`` [m; plane], e.g. ``"3_-1"``."""
    ix, iy = state_cell_index(p)
    return f"{ix}_{iy}"


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class VehiclePlan(_Msg):
    sysid: int = Field(ge=1, le=MAX_SYSID)
    level: int = Field(ge=0)
    leaders: list[int] = Field(default_factory=list)
    start_xy: tuple[float, float]
    # a replan in flight whose tube does not hold this vehicle's disc: the point [m; plane]
    # of its centre line the vehicle reaches in a straight line clear of every obstacle, to
    # step back in after holding; None: inside (or no such way: it holds where it is)
    rejoin_xy: tuple[float, float] | None = None


_Positive = Annotated[float, Field(gt=0)]


class TubeMessage(_Msg):
    """The virtual tube as a plan carries it: :meth:`columba.planner.tube.Tube.to_dict`.

    The centre line [m; plane] and the radius [m] at every sample, finite, one radius
    per point; ``length_m`` and ``min_radius_m`` are facts about it for readers.
    """

    centerline: list[tuple[float, float]] = Field(min_length=2)
    radius: list[_Positive]
    length_m: _Positive
    min_radius_m: _Positive

    @field_validator("radius")
    @classmethod
    def _one_radius_per_point(cls, radius: list[float], info: ValidationInfo) -> list[float]:
        points = info.data.get("centerline")
        if points is not None and len(radius) != len(points):
            raise ValueError(f"{len(radius)} radii for {len(points)} centre-line points")
        return radius

    @classmethod
    def from_tube(cls, tube: "Tube") -> "TubeMessage":
        return cls.model_validate(tube.to_dict())

    def to_tube(self) -> "Tube":
        from columba.planner.tube import Tube

        return Tube.from_dict(self.model_dump())


class ControllerMessage(_Msg):
    """Every :class:`~columba.planner.swarm.control.ControlParams` field, typed.

    All are required: a plan carries the parameters it was planned with, and defaults
    live in :mod:`columba.planner.swarm.control` alone.  The law's own range checks run
    on validation, so a plan an agent could not fly is refused naming the field.
    """

    k1: float
    k2: float
    k3: float
    k4: float
    k5: float
    r_p: float
    r_s: float
    r_c: float
    r_d: float
    v_max: float
    gain_l: float
    dt: float
    time_limit_s: float
    barrier: Literal["paper", "gap"]
    saturation: Literal["clip", "priority"]
    wall_offset_m: float
    gap_floor_m: float
    pair_cap: float | None
    exit_distance_m: float
    follow_cap: float | None
    wall_step: float | None
    filter_gamma: float | None
    filter_iterations: int
    latency_margin_s: float
    position_margin_m: float
    disturbance_m_s: float
    ahead_share: float
    side_share: float
    bend_margin: float
    failsafe_horizon_s: float

    @model_validator(mode="after")
    def _flyable(self) -> "ControllerMessage":
        self.to_params()  # ValueError("controller.<field> must be ...")
        return self

    @classmethod
    def from_params(cls, params: "ControlParams") -> "ControllerMessage":
        return cls.model_validate(params.to_dict())

    def to_params(self) -> "ControlParams":
        from columba.planner.swarm.control import ControlParams

        return ControlParams(**self.model_dump())


class SwarmPlan(_Msg):
    """Everything an agent needs to fly: the tube, its role, the controller parameters."""

    mission_id: str
    version: int = Field(ge=1)
    issued_at: float  # Unix time [s]
    altitude_m: float
    tube: TubeMessage
    controller: ControllerMessage
    vehicles: list[VehiclePlan]
    # the mission plane's geodetic origin (lat [deg], lon [deg], alt [m AMSL]); None: the
    # documented default, columba.planner.mission.frames.DEFAULT_ANCHOR
    anchor: tuple[Annotated[float, Field(gt=-90, lt=90)], Annotated[float, Field(ge=-180, le=180)],
                  Annotated[float, Field(gt=-100_000, lt=100_000)]] | None = None


class SwarmCommand(_Msg):
    """A swarm-wide command; agents act on a ``seq`` newer than the last they obeyed."""

    seq: int = Field(ge=0)
    mission_id: str
    command: Literal["idle", "start", "hold", "land", "abort"]
    issued_at: float


class CommandRequest(_Msg):
    command: Literal["start", "hold", "land", "abort"]
    mission_id: str | None = None


class UploadReply(_Msg):
    ok: bool
    mission_id: str | None = None
    version: int | None = None
    error: str | None = None
    field: str | None = None
    summary: dict[str, Any] = Field(default_factory=dict)


# --------------------------------------------------------------------- agent state
# Binary, fixed size, little endian: sysid, flags, unix time [s], xi (x, y) [m],
# v (x, y) [m/s], p (x, y) [m], along-tube arc length [m], and the velocity command
# v_c (x, y) [m/s] the agent just sent.  v_c is what the vehicle keeps flying if the
# agent dies (until the offboard-loss failsafe), so neighbours need it exactly:
# differencing consecutive states is too noisy (telemetry at 30 Hz, states at 20 Hz).
# The flags' high byte is the plan version the agent flies (:func:`version_code`).
_STATE = struct.Struct("<HHd9f")
STATE_SIZE = _STATE.size

class SeenVehicle(_Msg):
    """One vehicle as the ground station's MAVLink monitor sees it."""

    sysid: int = Field(ge=1, le=MAX_SYSID)
    xy: tuple[float, float]  # position [m; mission plane]
    v_xy: tuple[float, float] = (0.0, 0.0)  # velocity [m/s; mission plane]
    altitude_m: float
    landed: bool  # on the ground: disarmed, or below LANDED_ALTITUDE_M


class FleetReport(_Msg):
    """Published by the daemon a few times a second while a mission flies: the vehicles
    whose agents it lost, as their own telemetry has them.  The agents use it only for
    vehicles whose agents they do not hear either (a landed one is then no obstacle;
    one in the air is where its telemetry says)."""

    mission_id: str
    stamp: float  # the daemon's wall time [Unix s]
    vehicles: list[SeenVehicle] = Field(default_factory=list, max_length=MAX_SYSID)


LANDED_ALTITUDE_M = 0.3  # below this height above its local origin a vehicle is on the ground [m]

FLAG_FINISHED = 1
FLAG_OFFBOARD = 2
FLAG_HOLDING = 4
FLAG_LANDED = 8
_VERSION_SHIFT = 8  # flags bits 8-15: the plan version flown (version_code); bits 0-7: the flags above


def version_code(version: int | None) -> int:
    """A plan version as an agent state carries it: 1..255 (versions wrap modulo 255); 0: no plan."""
    return 0 if not version else (int(version) - 1) % 255 + 1


class AgentState:
    """One agent's published state (filtered position and velocity, time-stamped)."""

    __slots__ = ("sysid", "flags", "stamp", "xi", "v", "p", "along", "v_cmd")

    def __init__(
        self,
        sysid: int,
        stamp: float,
        xi: tuple[float, float],
        v: tuple[float, float],
        p: tuple[float, float],
        along: float = 0.0,
        flags: int = 0,
        v_cmd: tuple[float, float] | None = None,
    ) -> None:
        self.sysid = sysid
        self.flags = flags
        self.stamp = stamp
        self.xi = xi
        self.v = v
        self.p = p
        self.along = along
        self.v_cmd = v if v_cmd is None else v_cmd  # no command known: its velocity

    def encode(self) -> bytes:
        return _STATE.pack(
            self.sysid, self.flags, self.stamp, *self.xi, *self.v, *self.p, self.along, *self.v_cmd
        )

    @classmethod
    def decode(cls, data: bytes) -> "AgentState":
        if len(data) != STATE_SIZE:
            raise ValueError(f"agent state must be {STATE_SIZE} bytes, got {len(data)}")
        sysid, flags, stamp, x1, x2, v1, v2, p1, p2, along, c1, c2 = _STATE.unpack(data)
        return cls(sysid, stamp, (x1, x2), (v1, v2), (p1, p2), along, flags, (c1, c2))

    @property
    def finished(self) -> bool:
        return bool(self.flags & FLAG_FINISHED)

    @property
    def plan_code(self) -> int:
        """The :func:`version_code` of the plan version this agent flies (0: none)."""
        return (self.flags >> _VERSION_SHIFT) & 0xFF

    @staticmethod
    def flags_with_plan(flags: int, version: int | None) -> int:
        """``flags`` (bits 0-7) with the plan version flown in bits 8-15."""
        return (flags & 0xFF) | (version_code(version) << _VERSION_SHIFT)

    def __repr__(self) -> str:
        return f"AgentState(sysid={self.sysid}, stamp={self.stamp:.3f}, xi={self.xi}, v={self.v})"
