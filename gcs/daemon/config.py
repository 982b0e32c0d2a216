"""The GCS daemon's configuration: defaults, then a TOML file, then command-line options.

Validated once, on load (:func:`load_config`); every error is a :class:`ConfigError`
(a :class:`~columba.planner.mission.schema.MissionError`, so the CLI prints one line naming the file and
the field and exits 2).

Zenoh: by default the daemon *is* the router (``mode = "router"``, listening on
``tcp/127.0.0.1:7447``, multicast scouting off).  Giving ``connect`` endpoints or a Zenoh
JSON5 ``config_file`` without an explicit ``mode`` makes it a client of existing routers
(a stock ``zenohd``), which is how a deployment across machines works.

Example (``configs/gcs.toml``)::

    data_dir = "columba-data"
    prefix = "columba"
    lost_timeout_s = 2.0

    [zenoh]
    connect = ["tcp/10.0.0.2:7447"]

    [mavlink]
    port = 14550
    bind = "127.0.0.1"
    network_size = 254  # vehicles per MAVLink network (more vehicles: more networks)
    network_stride = 1000  # network k listens on port + k * network_stride

    [upload]            # the defaults
    max_bytes = 1048576
    max_obstacles = 2000

    [security]          # the default: Zenoh auth + access control, signed GCS messages
    enabled = true      # false: a lab-bench shortcut, logged
    # dir = "columba-data/security"

    [web]               # the operator's live view (columba.gcs.web), the defaults
    enabled = true
    host = "127.0.0.1"
    port = 8080
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from columba.gcs.protocol import DEFAULT_PREFIX
from columba.gcs.zenoh_session import DEFAULT_ENDPOINT, ZenohSettings
from columba.planner.mission.ids import MAX_NETWORKS, NETWORK_SIZE, PORT_STRIDE
from columba.planner.mission.schema import MissionError, UploadLimits


class ConfigError(MissionError):
    """An invalid GCS configuration; ``str(err)`` names the source and the field."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ZenohConfig(_Section):
    """How the daemon joins the Zenoh network.

    ``mode`` unset means: ``client`` if ``connect`` or ``config_file`` is given, else
    ``router``.  ``listen`` unset means ``[tcp/127.0.0.1:7447]`` for a router and nothing
    for a client.
    """

    mode: Literal["router", "client", "peer"] | None = None
    listen: list[str] | None = None
    connect: list[str] = Field(default_factory=list)
    config_file: Path | None = None
    multicast_scouting: bool = False

    @model_validator(mode="after")
    def _file_exists(self) -> "ZenohConfig":
        if self.config_file is not None and not self.config_file.is_file():
            raise ValueError(f"config_file: no such file: {self.config_file}")
        return self

    @property
    def resolved_mode(self) -> Literal["router", "client", "peer"]:
        if self.mode is not None:
            return self.mode
        return "client" if (self.connect or self.config_file is not None) else "router"

    def settings(self) -> ZenohSettings:
        mode = self.resolved_mode
        if self.listen is not None:
            listen = list(self.listen)
        else:
            listen = [DEFAULT_ENDPOINT] if mode == "router" and self.config_file is None else []
        return ZenohSettings(
            mode=mode,
            listen=listen,
            connect=list(self.connect),
            config_file=self.config_file,
            multicast_scouting=self.multicast_scouting,
        )


class MavlinkConfig(_Section):
    """The independent safety monitor's MAVLink input: the vehicles' GCS stream."""

    port: int = Field(default=14550, ge=0, le=65535)  # 0: pick a free port (tests)
    bind: str = "127.0.0.1"
    # More than network_size vehicles are several MAVLink networks (planner/mission/ids.py):
    # network k's vehicles send to port + k * network_stride.  networks: how many ports
    # open at start (a plan needing more opens the rest when it becomes active).
    network_size: int = Field(default=NETWORK_SIZE, ge=1, le=NETWORK_SIZE)
    network_stride: int = Field(default=PORT_STRIDE, ge=1, le=65535)
    networks: int = Field(default=1, ge=1, le=MAX_NETWORKS)

    @model_validator(mode="after")
    def _ports_fit(self) -> MavlinkConfig:
        if self.port and self.port + (self.networks - 1) * self.network_stride > 65535:
            raise ValueError(f"networks: {self.networks} networks from port {self.port} every "
                             f"{self.network_stride} exceed port 65535")
        return self


class SecurityConfig(_Section):
    """Zenoh authentication, access control and signed GCS messages
    (:mod:`columba.gcs.security`); on by default.

    ``enabled = false`` is a lab-bench shortcut (logged as a warning at every start).
    ``dir`` holds the credentials, generated on first start; default ``<data_dir>/security``.
    """

    enabled: bool = True
    dir: Path | None = None
    # agent identities agent-1..agent-<agents> (vehicle ids): a mission of more vehicles
    # (several MAVLink networks) needs as many; the router's access control lists each
    agents: int = Field(default=NETWORK_SIZE, ge=1, le=MAX_NETWORKS * NETWORK_SIZE)


class WebConfig(_Section):
    """The operator's live web view, served by the daemon (:mod:`columba.gcs.web`).

    Viewing needs nothing; its controls need the operator token the daemon prints at
    start (or the operator's password from the credentials).  ``port = 0``: a free port.
    """

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = Field(default=8080, ge=0, le=65535)
    rate_hz: float = Field(default=10.0, ge=1.0, le=60.0)  # WebSocket frames per second


class FailurePolicy(_Section):
    """Which in-flight events make a flown mission ``failed`` instead of ``completed``.

    The verdict is given when every vehicle still up is past the finishing line (or the
    time limit runs out); the numbers are always reported.  ``abort_on_failure`` also
    commands ``abort`` (hold, then land) as soon as a failure is seen.

    ``obstacle_contact`` (a vehicle's disc of radius ``r_p`` touching an obstacle) fails
    the mission by default: it is a collision.  ``disc_exit`` (the disc, not the centre,
    partly outside the tube) is logged and reported but does not fail it by default:
    where the tube's wall is an obstacle's surface the disc crossing it is also an
    obstacle contact, which fails it; where the radius is capped (``tube.max_radius_m``)
    there is free space beyond the wall, and the breach is of a margin, not of safety.
    Set it true to hold the swarm to the tube with the vehicles' whole bodies.
    """

    conflict: bool = True  # two vehicles closer than 2 r_p (their discs touch)
    tube_exit: bool = True  # a vehicle's centre outside the tube
    obstacle_contact: bool = True  # a vehicle's disc touching an obstacle
    disc_exit: bool = False  # a vehicle's disc partly outside the tube (see above)
    lost_vehicle: bool = True
    abort_on_failure: bool = False


class GcsConfig(_Section):
    """Everything ``columba gcs serve`` needs; see the module docstring."""

    data_dir: Path = Path("columba-data")
    prefix: str = Field(default=DEFAULT_PREFIX, min_length=1, pattern=r"^[A-Za-z0-9_\-/]+$")
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    mavlink: MavlinkConfig = Field(default_factory=MavlinkConfig)
    tlog_dir: Path | None = None  # default: <data_dir>/tlogs
    monitor_rate_hz: float = Field(default=20.0, gt=0, le=1000)  # separation/tube checks
    persist_rate_hz: float = Field(default=1.0, gt=0, le=100)  # metrics snapshot to SQLite
    lost_timeout_s: float = Field(default=2.0, gt=0, le=60)
    mission_timeout_s: float | None = Field(default=None, gt=0)  # default: from the plan
    takeoff_allowance_s: float = Field(default=30.0, ge=0)  # added to the plan's time limit
    # no vehicle gained 0.2 m along the tube for this long: the mission ends ("stalled", with the reason)
    stall_timeout_s: float = Field(default=15.0, gt=0, le=3600)
    land_on_completion: bool = True
    failure: FailurePolicy = Field(default_factory=FailurePolicy)
    # what an upload may weigh, checked before parsing and planning (UploadLimits)
    upload: UploadLimits = Field(default_factory=UploadLimits)
    security: SecurityConfig = Field(default_factory=SecurityConfig)
    web: WebConfig = Field(default_factory=WebConfig)

    @property
    def resolved_security_dir(self) -> Path:
        return self.security.dir if self.security.dir is not None else self.data_dir / "security"

    @property
    def resolved_tlog_dir(self) -> Path:
        return self.tlog_dir if self.tlog_dir is not None else self.data_dir / "tlogs"

    @property
    def database_path(self) -> Path:
        return self.data_dir / "gcs.sqlite3"


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of nested tables; ``over`` wins, ``None`` values in ``over`` are skipped."""
    out = dict(base)
    for key, value in over.items():
        if value is None:
            continue
        if isinstance(value, dict) and isinstance(out.get(key, {}), dict):
            out[key] = _merge(out.get(key, {}), value)
        else:
            out[key] = value
    return out


def _field_path(loc: tuple[Any, ...]) -> str:
    return ".".join(str(part) if not isinstance(part, int) else f"[{part}]" for part in loc).replace(".[", "[")


def _resolve_paths(data: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """Relative paths in a config file are relative to that file, as users expect."""
    out = dict(data)
    for key in ("data_dir", "tlog_dir"):
        if isinstance(out.get(key), str) and not Path(out[key]).expanduser().is_absolute():
            out[key] = str(base_dir / out[key])
        elif isinstance(out.get(key), str):
            out[key] = str(Path(out[key]).expanduser())
    sec = out.get("security")
    if isinstance(sec, dict) and isinstance(sec.get("dir"), str):
        p = Path(sec["dir"]).expanduser()
        out["security"] = {**sec, "dir": str(p if p.is_absolute() else base_dir / p)}
    zen = out.get("zenoh")
    if isinstance(zen, dict) and isinstance(zen.get("config_file"), str):
        p = Path(zen["config_file"]).expanduser()
        out["zenoh"] = {**zen, "config_file": str(p if p.is_absolute() else base_dir / p)}
    return out


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> GcsConfig:
    """Defaults, then the TOML file at ``path`` (if any), then ``overrides`` (CLI options).

    ``overrides`` is a nested mapping like the file (``{"zenoh": {"connect": [...]}}``);
    ``None`` values mean "not given".  Raises :class:`ConfigError` naming the field.
    """
    data: dict[str, Any] = {}
    source = "<gcs config>"
    if path is not None:
        path = Path(path)
        source = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as err:
            raise ConfigError(f"cannot read: {err.strerror}", source=source) from None
        try:
            data = _resolve_paths(tomllib.loads(text), path.parent)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"not valid TOML: {err}", source=source) from None
    if overrides:
        data = _merge(data, overrides)
        if overrides and path is None:
            source = "<command line>"
    try:
        return GcsConfig.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        field = _field_path(tuple(first.get("loc", ())))
        msg = first.get("msg", "invalid")
        if first.get("type") == "extra_forbidden":
            msg = "unknown key"
        msg = msg.removeprefix("Value error, ")
        if ": " in msg and msg.split(": ", 1)[0].replace("_", "").isalnum():
            sub, msg = msg.split(": ", 1)
            field = f"{field}.{sub}" if field else sub
        raise ConfigError(msg, source=source, field=field) from None
