"""The Zenoh protocol between the GCS daemon and the agents: one source of truth.

Key expressions (``prefix`` defaults to ``columba``):

=============================================  =======================================
``{prefix}/mission/upload``                    queryable (GCS): payload = mission TOML
                                               text; optional attachment = JSON
                                               ``{"start": bool, "source": name}``;
                                               reply = JSON :class:`UploadReply`
``{prefix}/mission/status``                    queryable (GCS): reply = JSON status
``{prefix}/mission/command``                   queryable (GCS): payload = JSON
                                               :class:`CommandRequest`; reply = ack JSON
``{prefix}/plan/current``                      queryable (GCS): reply = latest JSON
                                               :class:`SwarmPlan` (late joiners)
``{prefix}/plan/{mission_id}/v{version}``      publication (GCS): each new plan version
``{prefix}/swarm/command``                     publication + queryable (GCS): the latest
                                               JSON :class:`SwarmCommand` (sequence-numbered)
``{prefix}/state/{sysid}``                     publication (agent): binary
                                               :class:`AgentState` at the control rate
``{prefix}/alive/agent/{sysid}``               liveliness token (agent)
``{prefix}/alive/gcs``                         liveliness token (GCS daemon)
=============================================  =======================================

``plan/current`` and ``swarm/command`` answer with a Zenoh error reply (``reply.err``)
until a mission is planned.  ``swarm/command`` ``seq`` is global and increasing across
missions (the GCS logs it in SQLite); a new plan version is followed by an ``idle``
command for that mission, and a completed mission by ``land``.

Plane coordinates are the paper's (x, y) [m]; the agents map them to NED at the MAVLink
edge (x -> east, y -> north).
"""

from __future__ import annotations

import struct
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

DEFAULT_PREFIX = "columba"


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

    def state(self, sysid: int) -> str:
        return f"{self.prefix}/state/{sysid}"

    @property
    def state_any(self) -> str:
        return f"{self.prefix}/state/*"

    def agent_alive(self, sysid: int) -> str:
        return f"{self.prefix}/alive/agent/{sysid}"

    @property
    def agent_alive_any(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    @property
    def gcs_alive(self) -> str:
        return f"{self.prefix}/alive/gcs"

    @staticmethod
    def sysid_of(key: str) -> int:
        """The trailing vehicle id of a state or liveliness key."""
        return int(str(key).rsplit("/", 1)[1])


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class VehiclePlan(_Msg):
    sysid: int = Field(ge=1, le=255)
    level: int = Field(ge=0)
    leaders: list[int] = Field(default_factory=list)
    start_xy: tuple[float, float]


class SwarmPlan(_Msg):
    """Everything an agent needs to fly: the tube, its role, the controller parameters."""

    mission_id: str
    version: int = Field(ge=1)
    issued_at: float  # Unix time [s]
    altitude_m: float
    tube: dict[str, Any]  # columba.planner.tube.Tube.to_dict()
    controller: dict[str, Any]  # columba.planner.swarm.control.ControlParams as a dict
    vehicles: list[VehiclePlan]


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
_STATE = struct.Struct("<HHd9f")
STATE_SIZE = _STATE.size

FLAG_FINISHED = 1
FLAG_OFFBOARD = 2
FLAG_HOLDING = 4
FLAG_LANDED = 8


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

    def __repr__(self) -> str:
        return f"AgentState(sysid={self.sysid}, stamp={self.stamp:.3f}, xi={self.xi}, v={self.v})"
