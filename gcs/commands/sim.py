"""``columba sim spawn``: run N simulated PX4 multicopters in one process.

Vehicle i is MAVLink system i, component 1; it streams to ``--target-host``:(base port
+ i - 1) (MAVSDK: ``udpin://127.0.0.1:14540`` for vehicle 1) and to the GCS port, and
answers whoever talks to it.  One line on stdout when ready; SIGINT/SIGTERM stop it
cleanly; SIGUSR1 (and exit) writes ``--stats-file``.

Link impairments (``--loss``, ``--loss-burst``, ``--delay-ms``, ``--jitter-ms``,
``--duplicate``, ``--blackout``) are applied by the simulator itself, per vehicle and per
direction: see :mod:`columba.vehicle_sim.impairment`.

More than ``--network-size`` (254) vehicles are several MAVLink networks
(:mod:`columba.planner.mission.ids`): vehicle id V is sysid ``(V-1) % size + 1`` of network
``(V-1) // size``, and network k's ports are network 0's plus ``k * --network-stride``
(1000).  ``--network K`` runs network K alone; without it a fleet of several networks is
one child process per network (each ``--network K``), stopped together.  Per-vehicle options
(``--vehicle-limit``, ``--impair-sysids``, ``--blackout``, ``--vehicle-origin``,
``--vehicle-signing-key``) name vehicle ids; each network's process takes its own.

Field conditions (``--sensor``, ``--pos-noise``, ``--vel-noise``, ``--dropout``, ``--wind N,E``,
``--gust``, ``--gain-spread``, ``--vmax-spread``, ``--field-seed``, ...; the same options and
models as ``columba simulate``): see :mod:`columba.gcs.commands.field_options`.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path
from types import FrameType

import click

from columba.gcs.commands.field_options import field_options
from columba.gcs.errors import EXIT_FAILED, EXIT_INVALID, invalid_input_exits_2


def _parse_rates(values: tuple[str, ...]) -> dict[str, float]:
    from columba.vehicle_sim.config import DEFAULT_RATES_HZ, ConfigError

    rates = dict(DEFAULT_RATES_HZ)
    for item in values:
        name, sep, hz = item.partition("=")
        name = name.strip().upper()
        if not sep or name not in DEFAULT_RATES_HZ:
            raise ConfigError(f"--rate: expected MESSAGE=HZ with MESSAGE one of {', '.join(DEFAULT_RATES_HZ)}, got {item!r}")
        try:
            rates[name] = float(hz)
        except ValueError as err:
            raise ConfigError(f"--rate {name}: not a number: {hz!r}") from err
    return rates


def _parse_vehicle_limits(values: tuple[str, ...], base: object) -> dict[int, object]:
    """``SYSID:v_max=3,a_max=5`` items to per-vehicle VehicleLimits (over ``base``)."""
    import dataclasses

    from columba.vehicle_sim.config import ConfigError, VehicleLimits

    names = {"v_max": "v_max_m_s", "a_max": "a_max_m_s2", "gain_l": "gain_l", "climb_max": "climb_max_m_s",
             "descent_max": "descent_max_m_s"}
    out: dict[int, object] = {}
    for item in values:
        sysid_text, sep, spec = item.partition(":")
        try:
            sysid = int(sysid_text)
            changes = {}
            for pair in spec.split(","):
                key, eq, value = pair.partition("=")
                if not eq or key.strip() not in names:
                    raise ValueError(pair)
                changes[names[key.strip()]] = float(value)
        except ValueError as err:
            raise ConfigError(
                f"--vehicle-limit: expected SYSID:KEY=VALUE[,KEY=VALUE] with KEY in {', '.join(names)}, got {item!r}"
            ) from err
        if not sep:
            raise ConfigError(f"--vehicle-limit: expected SYSID:KEY=VALUE, got {item!r}")
        assert isinstance(base, VehicleLimits)
        out[sysid] = dataclasses.replace(out.get(sysid, base), **changes)  # type: ignore[arg-type]
    return out


def _parse_vehicle_keys(values: tuple[str, ...]) -> dict[int, bytes]:
    from columba.vehicle_sim.config import ConfigError, load_signing_key

    out: dict[int, bytes] = {}
    for item in values:
        sysid_text, sep, path = item.partition("=")
        if not sep or not sysid_text.strip().isdigit():
            raise ConfigError(f"--vehicle-signing-key: expected SYSID=FILE, got {item!r}")
        out[int(sysid_text)] = load_signing_key(path)
    return out


def _parse_sysids(text: str, count: int) -> tuple[int, ...]:
    """``--impair-sysids``: ``1-20``, ``3,5`` or both (``1-4,9``), each within 1..count."""
    from columba.vehicle_sim.config import ConfigError

    out: set[int] = set()
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            lo = int(first)
            hi = int(last) if dash else lo
        except ValueError:
            raise ConfigError(f"--impair-sysids: expected system ids like 1-20 or 3,5, got {text!r}") from None
        if lo > hi:
            raise ConfigError(f"--impair-sysids: empty range {part.strip()!r}")
        if lo < 1 or hi > count:
            raise ConfigError(f"--impair-sysids: {part.strip()} is not within the vehicles 1-{count}")
        out.update(range(lo, hi + 1))
    return tuple(sorted(out))


def _parse_blackout(text: str, count: int) -> object:
    """``--blackout SYSID@START+DURATION`` [s] from offboard entry, or ``SYSID@boot:START+DURATION``
    from the simulator's start."""
    from columba.vehicle_sim.config import Blackout, ConfigError

    expected = f"--blackout: expected SYSID@START_S+DURATION_S (or SYSID@boot:START_S+DURATION_S), got {text!r}"
    sysid_text, at, window = text.partition("@")
    since = "offboard"
    if window.startswith("boot:"):
        since, window = "boot", window[len("boot:"):]
    start_text, plus, duration_text = window.partition("+")
    try:
        sysid, start, duration = int(sysid_text), float(start_text), float(duration_text)
    except ValueError:
        raise ConfigError(expected) from None
    if not (at and plus):
        raise ConfigError(expected)
    if not 1 <= sysid <= count:
        raise ConfigError(f"--blackout {text}: no vehicle {sysid} (vehicles 1-{count})")
    try:
        return Blackout(sysid, start, duration, since)  # type: ignore[arg-type]
    except ConfigError as err:
        raise ConfigError(f"--blackout {text}: {err.reason}") from None


def _link_options(count: int, loss: float, loss_burst: float | None, delay_ms: float, jitter_ms: float,
                  jitter_dist: str, duplicate: float, direction: str, sysids_text: str | None,
                  blackouts: tuple[str, ...], seed: int) -> dict[str, object]:
    """The link-impairment fields of SimConfig from the options; errors name the option."""
    from columba.vehicle_sim.config import NO_LINK_IMPAIRMENT, ConfigError, Impairment, LinkImpairment

    if loss_burst is not None and not loss:
        raise ConfigError("--loss-burst: is the mean burst length of --loss, which is not given")
    try:
        impairment = Impairment(loss=loss, loss_burst=loss_burst, delay_ms=delay_ms, jitter_ms=jitter_ms,
                                jitter_distribution=jitter_dist, duplicate=duplicate)  # type: ignore[arg-type]
    except ConfigError as err:
        option = "--jitter-dist" if err.field == "jitter_distribution" else "--" + (err.field or "").replace("_", "-")
        raise ConfigError(err.reason, field=option) from None
    if seed < 0:
        raise ConfigError(f"--link-seed: must be >= 0, got {seed}")
    link = LinkImpairment.of(impairment, direction)  # type: ignore[arg-type]
    if sysids_text is None:
        every, per_vehicle = link, {}
    else:
        if not link.active:
            raise ConfigError(
                "--impair-sysids: nothing to impair (give --loss, --delay-ms, --jitter-ms or --duplicate)")
        every, per_vehicle = NO_LINK_IMPAIRMENT, {s: link for s in _parse_sysids(sysids_text, count)}
    return {"link": every, "vehicle_links": per_vehicle,
            "blackouts": tuple(_parse_blackout(b, count) for b in blackouts), "link_seed": seed}


def _link_summary(config: object) -> str:
    """``; link ...`` for the ready line (empty for perfect links)."""
    from columba.vehicle_sim.config import SimConfig

    assert isinstance(config, SimConfig)
    impaired = [s for s in range(1, config.count + 1) if config.link_of(s).active]
    parts = []
    if impaired:
        link = config.link_of(impaired[0])
        imp = link.up if link.up.active else link.down
        what = []
        if imp.loss:
            what.append(f"loss {imp.loss:g}" + (f" in bursts of {imp.loss_burst:g}" if imp.loss_burst else ""))
        if imp.delay_ms or imp.jitter_ms:
            what.append(f"delay {imp.delay_ms:g}+-{imp.jitter_ms:g} ms")
        if imp.duplicate:
            what.append(f"duplicate {imp.duplicate:g}")
        direction = "both ways" if link.up.active and link.down.active else ("up" if link.up.active else "down")
        parts.append(f"{', '.join(what)} {direction} on {len(impaired)} vehicle{'s' if len(impaired) != 1 else ''}")
    if config.blackouts:
        parts.append(f"{len(config.blackouts)} blackout{'s' if len(config.blackouts) != 1 else ''}")
    return f"; impaired links: {'; '.join(parts)} (seed {config.link_seed})" if parts else ""


# ---- field conditions (issue 10; planner/swarm/field.py, gcs/commands/field_options.py) ----
def _field_conditions(options: dict[str, object]) -> object:
    """SimConfig.conditions from the field options; ConfigError names the option."""
    from columba.gcs.commands.field_options import FieldOptionError, field_spec
    from columba.vehicle_sim.config import ConfigError

    try:
        return field_spec(options)
    except FieldOptionError as err:
        raise ConfigError(err.reason, field=err.option) from None


def _field_summary(config: object) -> str:
    """``; field ...`` for the ready line (empty when calm)."""
    conditions = getattr(config, "conditions", None)
    return f"; field: {conditions.describe()}" if conditions is not None and conditions.active else ""
# ---- end field conditions ---------------------------------------------------------------


# ---- EKF origins (issue 10, frames as PX4 has them; SimConfig's "EKF origins" fields) ----
def origin_options(f):
    """--shared-origin, --origin-offset, --origin-seed, --vehicle-origin."""
    for option in reversed([
        click.option("--shared-origin", is_flag=True, default=False,
                     help="Every vehicle's EKF origin is --origin (a motion-capture setup) [default: each "
                          "vehicle's own start position, as PX4 SITL instances each start at (0, 0)]."),
        click.option("--origin-offset", type=float, default=0.0, show_default=True, metavar="M",
                     help="Move each vehicle's EKF origin from its start by a seeded random horizontal "
                          "vector of length M/2..M [m], so the vehicles' local frames differ by tens of metres."),
        click.option("--origin-seed", type=int, default=0, show_default=True, metavar="N",
                     help="Seed of --origin-offset's directions and lengths."),
        click.option("--vehicle-origin", "vehicle_origins", multiple=True, metavar="SYSID=LAT,LON[,ALT]",
                     help="Vehicle SYSID's EKF origin outright (ALT [m AMSL] defaults to --origin's); repeatable."),
    ]):
        f = option(f)
    return f


def _origin_fields(options: dict[str, object], world_alt_m: float) -> dict[str, object]:
    """SimConfig's EKF origin fields from the options (ConfigError names the option)."""
    from columba.vehicle_sim.config import ConfigError, parse_origin

    vehicle_origins: dict[int, tuple[float, float, float]] = {}
    for item in options.pop("vehicle_origins") or ():  # type: ignore[union-attr]
        sysid_text, sep, where = str(item).partition("=")
        try:
            sysid = int(sysid_text)
        except ValueError:
            sysid = -1
        if not sep or sysid < 1:
            raise ConfigError(f"--vehicle-origin: expected SYSID=LAT,LON[,ALT], got {item!r}")
        lat, lon, alt = parse_origin(where)
        vehicle_origins[sysid] = (lat, lon, alt if len(where.split(",")) == 3 else world_alt_m)
    offset = float(options.pop("origin_offset"))  # type: ignore[arg-type]
    if not offset >= 0.0:
        raise ConfigError(f"--origin-offset: must be >= 0 m, got {offset}")
    return {"shared_origin": bool(options.pop("shared_origin")), "origin_offset_m": offset,
            "origin_seed": int(options.pop("origin_seed")), "vehicle_origins": vehicle_origins}  # type: ignore[arg-type]


# ---- geofence (helper F; SimConfig's "geofence" fields, vehicle_sim/fence.py) -------------
def geofence_options(f):
    """--geofence-action, --geofence-margin."""
    for option in reversed([
        click.option("--geofence-action", type=int, default=2, show_default=True, metavar="GF_ACTION",
                     help="PX4's GF_ACTION at boot: 0 none, 1 warning, 2 hold, 3 return, 5 land (a client may "
                          "change it with PARAM_SET)."),
        click.option("--geofence-margin", type=float, default=0.0, show_default=True, metavar="M",
                     help="A breach is declared this close to leaving the uploaded fence [m] (0: once outside, "
                          "as PX4)."),
    ]):
        f = option(f)
    return f


def _geofence_fields(options: dict[str, object]) -> dict[str, object]:
    """SimConfig's geofence fields from the options (ConfigError names the option)."""
    from columba.vehicle_sim.config import ConfigError

    margin = float(options.pop("geofence_margin"))  # type: ignore[arg-type]
    if not margin >= 0.0:
        raise ConfigError(f"--geofence-margin: must be >= 0 m, got {margin}")
    action = int(options.pop("geofence_action"))  # type: ignore[arg-type]
    if action not in (0, 1, 2, 3, 5):
        raise ConfigError(f"--geofence-action: must be 0, 1, 2, 3 or 5 (GF_ACTION; 4, terminate, is not simulated), "
                          f"got {action}")
    return {"geofence_action": action, "geofence_margin_m": margin}
# ---- end geofence -----------------------------------------------------------------------------


def _anchor_of(plan_path: Path | None, mission_path: Path | None) -> tuple[float, float, float] | None:
    """The plan's or the mission's anchor (the world origin, unless --origin says otherwise)."""
    if plan_path is not None:
        from columba.gcs.protocol import SwarmPlan

        try:
            return SwarmPlan.model_validate_json(plan_path.read_bytes()).anchor
        except Exception:  # already read and checked by _plan_starts
            return None
    if mission_path is not None:
        from columba.planner.mission.loading import load_mission

        return load_mission(mission_path).environment.anchor.as_tuple()
    return None


def _origin_summary(config: object) -> str:
    """``; EKF origins ...`` for the ready line."""
    if getattr(config, "shared_origin", False):
        return "; EKF origins: shared (--origin)"
    offset = getattr(config, "origin_offset_m", 0.0)
    own = getattr(config, "vehicle_origins", {})
    return ("; EKF origins: each vehicle's start" + (f" + up to {offset:g} m (seed {config.origin_seed})"  # type: ignore[attr-defined]
            if offset else "") + (f", {len(own)} given" if own else ""))
# ---- end EKF origins -----------------------------------------------------------------------


NETWORK_SEED_STEP = 7919  # network K's link, origin and field seeds are network 0's + K * this


def _to_network(by_vid: dict, network: int, size: int) -> dict:
    """Per-vehicle options keyed by vehicle id -> those of ``network``, keyed by its sysids."""
    from columba.planner.mission.ids import split

    return {split(v, size).sysid: x for v, x in by_vid.items() if split(v, size).network == network}


def _spawn_networks(nets: int) -> None:
    """One ``columba sim spawn ... --network K`` child per network (this command line again,
    from ``sys.argv``); SIGINT/SIGTERM stop them all, and a parent that dies (even by
    SIGKILL) takes them along (Linux: PR_SET_PDEATHSIG); exits with the worst child's status."""
    import subprocess

    from columba.vehicle_sim.config import ConfigError

    if "spawn" not in sys.argv:
        raise ConfigError(f"--network: {nets} networks need --network K when not run from the command line")
    argv = [sys.executable, "-m", "columba.gcs.cli", *sys.argv[1:]]

    def _die_with_parent() -> None:
        try:
            import ctypes

            ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    children = [subprocess.Popen([*argv, "--network", str(k)], preexec_fn=_die_with_parent) for k in range(nets)]

    def _stop(signum: int, frame: FrameType | None) -> None:
        for child in children:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    codes = [child.wait() for child in children]
    sys.exit(max(codes, key=abs))


def _optional_seconds(value: float) -> float | None:
    return None if value < 0 else value


def _plan_starts(path: Path) -> dict[int, tuple[float, float]]:
    """``{sysid: (x, y)}`` from a plan message file (``columba mission plan --out``)."""
    from pydantic import ValidationError

    from columba.gcs.protocol import SwarmPlan
    from columba.vehicle_sim.config import ConfigError

    try:
        plan = SwarmPlan.model_validate_json(path.read_bytes())
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror}") from err
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(x) for x in first.get("loc", ())) or "plan"
        raise ConfigError(f"{path}: {where}: {first.get('msg', 'invalid')}") from None
    return {v.sysid: v.start_xy for v in plan.vehicles}


@click.group()
def command() -> None:
    """Simulated PX4 vehicles speaking MAVLink over UDP."""


@command.command("spawn")
@click.option("-n", "--count", type=int, default=None, help="Number of vehicles [default: the plan's or the mission's, else 1].")
@click.option("--base-port", type=int, default=14540, show_default=True, help="Vehicle i streams to BASE_PORT + i - 1.")
@click.option("--gcs-port", type=int, default=14550, show_default=True, help="Ground station port (0: none).")
@click.option("--network", type=click.IntRange(0, 31), default=None,
              help="Run this MAVLink network's vehicles only (vehicle ids K*SIZE+1..); default: every network, "
                   "one process each.")
@click.option("--network-size", type=click.IntRange(1, 254), default=254, show_default=True,
              help="Vehicles per MAVLink network.")
@click.option("--network-stride", type=click.IntRange(1, 65535), default=1000, show_default=True,
              help="Network K's ports (vehicle, GCS, local) are network 0's + K * STRIDE.")
@click.option("--mission", "mission_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Mission TOML with a given or sinusoidal tube: vehicles start in its start-terminal formation.")
@click.option("--plan", "plan_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Plan message JSON (columba mission plan --out FILE): vehicles start where the plan puts them.")
@click.option("--origin", default=None,
              help="Geodetic point of the world's (0, 0): LAT,LON[,ALT]  [default: the plan's or mission's anchor, "
                   "else PX4 SITL home].")
@click.option("--target-host", default="127.0.0.1", show_default=True, help="Host the streams are sent to.")
@click.option("--bind", "bind_address", default="127.0.0.1", show_default=True, help="Address the vehicle sockets bind.")
@click.option("--local-base-port", type=int, default=0, show_default=True,
              help="Vehicle i's socket binds LOCAL_BASE_PORT + i - 1 (0: ephemeral).")
@click.option("--takeoff-alt", type=float, default=2.5, show_default=True, help="NAV_TAKEOFF default altitude [m] (MIS_TAKEOFF_ALT).")
@click.option("--offboard-loss-timeout", type=float, default=1.0, show_default=True,
              help="COM_OF_LOSS_T [s]: setpoint silence before the failsafe hold.")
@click.option("--failsafe-land-delay", type=float, default=5.0, show_default=True,
              help="Hold this long [s] after offboard loss, then land (negative: hold forever).")
@click.option("--disarm-after-land", type=float, default=2.0, show_default=True, help="COM_DISARM_LAND [s] (negative: never).")
@click.option("--disarm-preflight", type=float, default=10.0, show_default=True, help="COM_DISARM_PRFLT [s] (negative: never).")
@click.option("--v-max", type=float, default=5.0, show_default=True, help="Horizontal speed limit [m/s].")
@click.option("--a-max", type=float, default=15.0, show_default=True, help="Acceleration limit [m/s^2] (0: none).")
@click.option("--gain-l", type=float, default=4.0, show_default=True, help="Velocity-tracking gain l [1/s] of the vehicle model.")
@click.option("--spacing", type=float, default=2.0, show_default=True, help="Default grid spacing [m] (without --plan or --mission).")
@click.option("--signing-key", "signing_key", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="MAVLink 2 signing key file (32 raw bytes, hex or base64): unsigned commands are rejected.")
@click.option("--vehicle-signing-key", "vehicle_keys", multiple=True, metavar="SYSID=FILE",
              help="A signing key for one vehicle only (repeatable).")
@click.option("--vehicle-limit", "vehicle_limits", multiple=True, metavar="SYSID:KEY=V[,KEY=V]",
              help="Per-vehicle limits, KEY in v_max, a_max, gain_l, climb_max, descent_max (repeatable).")
@click.option("--rate", "rates", multiple=True, metavar="MESSAGE=HZ", help="Stream rate, e.g. LOCAL_POSITION_NED=50 (repeatable).")
@click.option("--physics-rate", type=float, default=100.0, show_default=True, help="Physics steps per second.")
@click.option("--stats-file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write per-vehicle statistics (setpoint arrival times, counters) here on SIGUSR1 and at exit.")
@click.option("--loss", type=float, default=0.0, show_default=True, metavar="FRACTION",
              help="Link impairment: mean fraction of datagrams lost (independently, unless --loss-burst).")
@click.option("--loss-burst", type=float, default=None, metavar="MEAN_BURST_LEN",
              help="With --loss: bursty loss (Gilbert-Elliott) with this mean burst length [datagrams].")
@click.option("--delay-ms", type=float, default=0.0, show_default=True, metavar="MS", help="Link delay [ms].")
@click.option("--jitter-ms", type=float, default=0.0, show_default=True, metavar="MS",
              help="Delay jitter [ms]: uniform on +-MS (or normal, sigma MS, with --jitter-dist normal); reorders.")
@click.option("--jitter-dist", type=click.Choice(["uniform", "normal"]), default="uniform", show_default=True,
              help="Distribution of the jitter.")
@click.option("--duplicate", type=float, default=0.0, show_default=True, metavar="FRACTION",
              help="Fraction of datagrams delivered twice.")
@click.option("--blackout", "blackouts", multiple=True, metavar="SYSID@START_S+DURATION_S",
              help="Vehicle SYSID's link dead both ways for DURATION_S from START_S after it entered offboard "
                   "(SYSID@boot:START_S+DURATION_S: after the simulator started); repeatable.")
@click.option("--impair-direction", type=click.Choice(["both", "up", "down"]), default="both", show_default=True,
              help="Impair up (vehicle -> ground: telemetry, acks), down (setpoints, commands) or both.")
@click.option("--impair-sysids", default=None, metavar="LIST",
              help="Impair only these vehicles, e.g. 1-20 or 3,5 [default: all].")
@click.option("--link-seed", type=int, default=0, show_default=True, metavar="N",
              help="Seed of the impairments' random streams (same seed, same losses).")
@field_options  # the field conditions: --sensor, --pos-noise, --wind N,E, --gust, ... (see the module docstring)
@origin_options  # EKF origins: --shared-origin, --origin-offset, --origin-seed, --vehicle-origin
@geofence_options  # --geofence-action, --geofence-margin
@invalid_input_exits_2
def spawn(
    count: int | None, base_port: int, gcs_port: int, network: int | None, network_size: int, network_stride: int,
    mission_path: Path | None, plan_path: Path | None,
    origin: str | None,
    target_host: str, bind_address: str, local_base_port: int, takeoff_alt: float, offboard_loss_timeout: float,
    failsafe_land_delay: float, disarm_after_land: float, disarm_preflight: float, v_max: float, a_max: float,
    gain_l: float, spacing: float, signing_key: Path | None, vehicle_keys: tuple[str, ...],
    vehicle_limits: tuple[str, ...], rates: tuple[str, ...], physics_rate: float,
    stats_file: Path | None, loss: float, loss_burst: float | None, delay_ms: float, jitter_ms: float,
    jitter_dist: str, duplicate: float, blackouts: tuple[str, ...], impair_direction: str,
    impair_sysids: str | None, link_seed: int, **field_opts: str | None,
) -> None:
    """Spawn N simulated multicopters (MAVLink 2, PX4 conventions) and run until signalled."""
    from columba.vehicle_sim.config import (
        DEFAULT_ORIGIN,
        ConfigError,
        SimConfig,
        VehicleLimits,
        initial_positions_from_mission,
        initial_positions_from_plan,
        load_signing_key,
        parse_origin,
    )
    from columba.vehicle_sim.server import SimServer

    try:
        initial = None
        if plan_path is not None and mission_path is not None:
            raise ConfigError("--plan and --mission: give one of them")
        if plan_path is not None:
            starts = _plan_starts(plan_path)
            if count is not None and count != len(starts):
                raise ConfigError(f"{plan_path}: the plan has {len(starts)} vehicles, -n asked for {count}")
            count = len(starts)
        if mission_path is not None:
            from columba.planner.mission.loading import load_mission
            from columba.planner.mission.schema import MissionError

            mission = load_mission(mission_path)
            count = mission.swarm.count if count is None else count
            try:
                initial = initial_positions_from_mission(mission, count)
            except MissionError as err:
                raise MissionError(err.reason, source=str(mission_path), field=err.field) from None
            except ValueError as err:
                raise MissionError(str(err), source=str(mission_path)) from err
        world = parse_origin(origin) if origin is not None else (_anchor_of(plan_path, mission_path) or DEFAULT_ORIGIN)
        origin_fields = _origin_fields(field_opts, world[2])  # type: ignore[arg-type]
        geofence_fields = _geofence_fields(field_opts)  # type: ignore[arg-type]
        limits = VehicleLimits(v_max_m_s=v_max, a_max_m_s2=a_max or None, gain_l=gain_l)
        count = 1 if count is None else count
        from columba.planner.mission.ids import MAX_VID, network_vids, networks

        if not 1 <= count <= MAX_VID:
            raise ConfigError(f"count: must be between 1 and {MAX_VID} (vehicle ids), got {count}")
        nets = networks(count, network_size)
        if nets > 1 and network is None:
            _spawn_networks(nets)  # one process per network, each of them this command with --network K
        net = 0 if network is None else network
        if net >= nets:
            raise ConfigError(f"--network: {count} vehicles in networks of {network_size} are networks 0-{nets - 1}, "
                              f"not {net}")
        vids = network_vids(net, count, network_size)
        if plan_path is not None:
            initial = initial_positions_from_plan(starts, net, network_size)
        elif initial is not None:
            initial = initial[vids[0] - 1: vids[-1]]
        elif nets > 1:  # the default grid of the whole fleet, so the networks do not overlap
            from columba.vehicle_sim.config import default_grid_ned

            initial = default_grid_ned(count, spacing)[vids[0] - 1: vids[-1]]
        link_fields = _link_options(count, loss, loss_burst, delay_ms, jitter_ms, jitter_dist, duplicate,
                                    impair_direction, impair_sysids, blackouts, link_seed)
        shift = net * network_stride
        if nets > 1:
            import dataclasses

            link_fields["vehicle_links"] = _to_network(link_fields["vehicle_links"], net, network_size)  # type: ignore[arg-type]
            link_fields["blackouts"] = tuple(
                dataclasses.replace(b, sysid=sysid) for b in link_fields["blackouts"]  # type: ignore[union-attr]
                for sysid in _to_network({b.sysid: 0}, net, network_size))
            origin_fields["vehicle_origins"] = _to_network(origin_fields["vehicle_origins"], net, network_size)  # type: ignore[arg-type]
            if stats_file is not None:
                stats_file = stats_file.with_name(f"{stats_file.stem}-network-{net}{stats_file.suffix}")
            if net:  # each network its own random streams: its sysids repeat network 0's
                step = NETWORK_SEED_STEP * net
                link_fields["link_seed"] = int(link_fields["link_seed"]) + step  # type: ignore[call-overload]
                origin_fields["origin_seed"] = int(origin_fields["origin_seed"]) + step  # type: ignore[call-overload]
                field_opts["field_seed"] = str(int(field_opts.get("field_seed") or 0) + step)
        n_here = len(vids)
        config = SimConfig(
            count=n_here,
            base_port=base_port + shift,
            gcs_port=gcs_port + shift if gcs_port else None,
            target_host=target_host,
            bind_address=bind_address,
            local_base_port=local_base_port + shift if local_base_port else 0,
            origin=world,
            initial_positions_ned=initial,
            grid_spacing_m=spacing,
            takeoff_altitude_m=takeoff_alt,
            offboard_loss_timeout_s=offboard_loss_timeout,
            failsafe_land_delay_s=_optional_seconds(failsafe_land_delay),
            disarm_after_land_s=_optional_seconds(disarm_after_land),
            disarm_preflight_s=_optional_seconds(disarm_preflight),
            limits=limits,
            vehicle_limits=_to_network(_parse_vehicle_limits(vehicle_limits, limits), net, network_size),  # type: ignore[arg-type]
            vehicle_signing_keys=_to_network(_parse_vehicle_keys(vehicle_keys), net, network_size),
            rates_hz=_parse_rates(rates),
            physics_rate_hz=physics_rate,
            signing_key=None if signing_key is None else load_signing_key(signing_key),
            **link_fields,  # type: ignore[arg-type]
            conditions=_field_conditions(field_opts),  # type: ignore[arg-type]
            **origin_fields,  # type: ignore[arg-type]
            **geofence_fields,  # type: ignore[arg-type]
        )
    except ConfigError as err:
        print(f"columba: error: {err}", file=sys.stderr)
        sys.exit(EXIT_INVALID)

    server = SimServer(config)
    try:
        server.open()
    except OSError as err:
        print(f"columba: error: cannot open the vehicle sockets (bind {bind_address}, target {target_host}): {err.strerror or err}", file=sys.stderr)
        sys.exit(EXIT_FAILED)

    def _stop(signum: int, frame: FrameType | None) -> None:
        server.request_stop()

    def _dump(signum: int, frame: FrameType | None) -> None:
        if stats_file is not None:
            server.write_stats(stats_file)

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    if hasattr(signal, "SIGUSR1"):
        signal.signal(signal.SIGUSR1, _dump)

    n = config.count
    first, last = server.local_address(1), server.local_address(n)
    gcs = f", GCS {target_host}:{config.gcs_port}" if config.gcs_port else ""
    signed = ", signed" if config.signing_key or config.vehicle_signing_keys else ""
    local = (f"{first[0]}:{first[1]}-{last[1]}" if local_base_port
             else f"{first[0]}, ephemeral ports (vehicle 1: {first[1]})")
    where = f"network {net}: vehicles {vids[0]}-{vids[-1]}, " if nets > 1 else ""
    print(
        f"columba sim: {where}{n} vehicle{'s' if n != 1 else ''} ready: sysid 1-{n} -> {target_host}:"
        f"{config.base_port}-{config.base_port + n - 1}{gcs}; sockets on {local}{signed}{_link_summary(config)}{_field_summary(config)}"
        f"{_origin_summary(config)}",
        flush=True,
    )
    try:
        server.run_forever()
    finally:
        if stats_file is not None:
            server.write_stats(stats_file)
    counters = server.counters()
    print(
        f"columba sim: stopped; rx {counters['rx_frames']} frames ({counters['setpoints_accepted']} setpoints), "
        f"tx {counters['tx_messages']} messages; {counters['rx_bad_crc']} bad frames, "
        f"{counters['rx_garbage_bytes']} garbage bytes",
        flush=True,
    )
