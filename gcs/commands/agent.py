"""``columba agent run``: fly vehicles with per-vehicle agents (one or several per process)."""

from __future__ import annotations

from pathlib import Path

import click

from columba.gcs.agent.link import DEFAULT_BASE_PORT
from columba.gcs.zenoh_session import DEFAULT_ENDPOINT


@click.group(name="agent")
def command() -> None:
    """Per-vehicle agents: MAVSDK link + the pigeon-inspired law + Zenoh."""


@command.command(name="run")
@click.option("--sysid", type=int, default=None, help="One vehicle (MAVLink system id).")
@click.option("--sysids", default=None, help="Several vehicles in this process, e.g. 1-20 or 1-4,7 (vehicle ids: "
                                              "past 254, several MAVLink networks, see --network-size).")
@click.option("--base-port", type=int, default=DEFAULT_BASE_PORT, show_default=True,
              help="Vehicle i's offboard link is udpin://127.0.0.1:(base-port + i - 1).")
@click.option("--network-size", type=click.IntRange(1, 254), default=254, show_default=True,
              help="Vehicles per MAVLink network: vehicle id V is sysid (V-1) % SIZE + 1 of network (V-1) // SIZE.")
@click.option("--network-stride", type=click.IntRange(1, 65535), default=1000, show_default=True,
              help="Network k's ports are network 0's + k * STRIDE (vehicle V: base-port + k*STRIDE + sysid - 1).")
@click.option("--zenoh", "connect", multiple=True, default=(DEFAULT_ENDPOINT,), show_default=True,
              help="Zenoh router endpoint(s) to connect to (the GCS daemon's).")
@click.option("--listen", multiple=True, default=(),
              help="Be a Zenoh peer listening here (e.g. tcp/127.0.0.1:0) for direct links between agent "
                   "processes; default: a client of the router.")
@click.option("--zenoh-config", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="A Zenoh JSON5 config file, applied before the options above.")
@click.option("--prefix", default="columba", show_default=True, help="Key-expression prefix.")
@click.option("--rate", type=float, default=20.0, show_default=True, help="Setpoint rate [Hz].")
@click.option("--stale-after", type=float, default=0.5, show_default=True,
              help="A neighbour state older than this [s] is a stationary obstacle.")
@click.option("--fault-hold-after", type=float, default=0.5, show_default=True,
              help="Fail-safe: a fault (law raised, control thread stalled, stale or non-finite inputs) gets "
                   "zero velocity at once and, lasting longer than this [s], a hold.")
@click.option("--takeoff", type=click.Choice(["offboard", "autopilot"]), default="offboard", show_default=True,
              help="offboard: switch to offboard on the ground and arm, the law (holding station, keeping the "
                   "neighbours apart) climbing from the first centimetre; autopilot: the autopilot's own take-off "
                   "(MAV_CMD_NAV_TAKEOFF, position hold without the neighbours), offboard once in the air.")
@click.option("--stats", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write per-agent setpoint statistics (JSON) here on exit.")
@click.option("--fault", "faults", multiple=True, metavar="KIND:AFTER_S[:SYSID]",
              help="Testing aid: inject a fault AFTER_S seconds after the agent enters phase flying, in vehicle "
                   "SYSID only (default: every agent of this process; a SYSID this process does not fly: none "
                   "here, so one option can be given to every agent process); repeatable.  KIND law-raise: that agent's "
                   "law raises from then on; control-stall: the control thread blocks for good (every agent of "
                   "the process stalls) while MAVSDK and the asyncio loop stay alive.  E.g. --fault law-raise:3:2.")
@click.option("--credentials", "credentials_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Zenoh credentials of these vehicles' agents (the daemon writes DATA_DIR/security/credentials.json; "
                   "one vehicle's: columba gcs credentials --agent N).  Default: $COLUMBA_CREDENTIALS, else "
                   "columba-data/security/credentials.json.")
@click.option("--state-keys", type=click.Choice(["cells", "all"]), default="cells", show_default=True,
              help="Which vehicle states this process hears: cells, those in the grid cells near its vehicles and "
                   "the leaders they follow (the state key space is partitioned by position); all, every vehicle's "
                   "(all-to-all, N^2 deliveries: the fallback).")
@click.option("--insecure", is_flag=True, help="Lab bench only: connect without credentials, accept unsigned "
                                               "plans and commands (logged).")
def run(sysid, sysids, base_port, network_size, network_stride, connect, listen, zenoh_config, prefix, rate, stale_after, fault_hold_after, takeoff,
        stats,
        faults, credentials_path, state_keys, insecure) -> None:
    """Run agents until interrupted (SIGINT/SIGTERM)."""
    from columba.gcs.agent.agent import AgentConfig
    from columba.gcs.agent.runner import RunnerSettings, exit_hard, main, parse_fault, parse_sysids

    if (sysid is None) == (sysids is None):
        raise click.UsageError("give exactly one of --sysid N or --sysids A-B")
    try:
        ids = parse_sysids(str(sysid) if sysid is not None else sysids)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None
    try:
        specs = tuple(parse_fault(f) for f in faults)
    except ValueError as err:
        raise click.BadParameter(str(err), param_hint="--fault") from None
    try:
        config = AgentConfig(rate_hz=rate, stale_after_s=stale_after, fault_hold_after_s=fault_hold_after,
                             takeoff=takeoff)
    except ValueError as err:
        name = str(err).split(":", 1)[0]
        hint = {"rate_hz": "--rate", "stale_after_s": "--stale-after", "fault_hold_after_s": "--fault-hold-after"}
        raise click.BadParameter(str(err), param_hint=hint.get(name)) from None
    from columba.gcs.security import SecurityError, resolve_credentials

    try:
        creds = resolve_credentials(credentials_path, insecure=insecure, who="agents")
    except SecurityError as err:
        raise click.UsageError(str(err)) from None
    settings = RunnerSettings(
        sysids=ids, base_port=base_port, network_size=network_size, network_stride=network_stride,
        connect=tuple(connect), listen=tuple(listen), prefix=prefix,
        agent=config, stats_path=stats, zenoh_config=zenoh_config, faults=specs, credentials=creds,
        insecure=insecure, state_keys=state_keys,
    )
    exit_hard(main(settings))
