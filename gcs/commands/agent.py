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
@click.option("--sysids", default=None, help="Several vehicles in this process, e.g. 1-20 or 1-4,7.")
@click.option("--base-port", type=int, default=DEFAULT_BASE_PORT, show_default=True,
              help="Vehicle i's offboard link is udpin://127.0.0.1:(base-port + i - 1).")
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
@click.option("--stats", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write per-agent setpoint statistics (JSON) here on exit.")
def run(sysid, sysids, base_port, connect, listen, zenoh_config, prefix, rate, stale_after, stats) -> None:
    """Run agents until interrupted (SIGINT/SIGTERM)."""
    from columba.gcs.agent.agent import AgentConfig
    from columba.gcs.agent.runner import RunnerSettings, exit_hard, main, parse_sysids

    if (sysid is None) == (sysids is None):
        raise click.UsageError("give exactly one of --sysid N or --sysids A-B")
    try:
        ids = parse_sysids(str(sysid) if sysid is not None else sysids)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None
    if not rate > 0:
        raise click.BadParameter("--rate must be positive")
    settings = RunnerSettings(
        sysids=ids, base_port=base_port, connect=tuple(connect), listen=tuple(listen), prefix=prefix,
        agent=AgentConfig(rate_hz=rate, stale_after_s=stale_after), stats_path=stats, zenoh_config=zenoh_config,
    )
    exit_hard(main(settings))
