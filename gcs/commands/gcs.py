"""``columba gcs serve``: run the ground-station daemon.

Layered configuration: defaults, then ``--config FILE`` (TOML, see ``configs/gcs.toml``),
then the options given here.  By default the daemon hosts the Zenoh router itself on
``tcp/127.0.0.1:7447``; ``--zenoh-connect`` or ``--zenoh-config`` joins existing routers.
Security is on by default (:mod:`columba.gcs.security`); ``--insecure`` is the logged
lab-bench shortcut.  ``columba gcs credentials`` writes one identity's credentials file.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from columba.gcs.errors import invalid_input_exits_2


@click.group(name="gcs")
def command() -> None:
    """The ground-station daemon."""


@command.command(name="serve")
@click.option("--config", "config_file", type=click.Path(path_type=Path), help="GCS config (TOML).")
@click.option("--data-dir", type=click.Path(path_type=Path), help="Where the SQLite store and tlogs live.")
@click.option("--prefix", help="Zenoh key prefix (default columba).")
@click.option("--zenoh-mode", type=click.Choice(["router", "client", "peer"]), help="Zenoh session mode.")
@click.option("--zenoh-listen", multiple=True, help="Zenoh listen endpoint (repeatable).")
@click.option("--zenoh-connect", multiple=True, help="Zenoh router to connect to (repeatable).")
@click.option("--zenoh-config", type=click.Path(path_type=Path), help="Zenoh JSON5 config file.")
@click.option("--mavlink-port", type=int, help="UDP port of the vehicles' GCS stream (default 14550).")
@click.option("--mavlink-bind", help="Address to bind the MAVLink port (default 127.0.0.1).")
@click.option("--network-size", type=int,
              help="Vehicles per MAVLink network (default 254; more vehicles: more networks).")
@click.option("--network-stride", type=int,
              help="Network K's vehicles send to MAVLINK_PORT + K * STRIDE (default 1000).")
@click.option("--networks", type=int, help="MAVLink networks listened to from the start (default 1; a plan "
                                           "needing more opens their ports).")
@click.option("--agents", type=int, help="Agent identities agent-1..agent-N in the credentials (default 254).")
@click.option("--tlog-dir", type=click.Path(path_type=Path), help="Where .tlog files go (default DATA_DIR/tlogs).")
@click.option("--lost-timeout", "lost_timeout_s", type=float, help="Seconds of silence before a vehicle is lost.")
@click.option("--stall-timeout", "stall_timeout_s", type=float,
              help="Seconds without progress along the tube before the mission ends as stalled (default 15).")
@click.option("--insecure", is_flag=True, default=None,
              help="Lab bench only: no Zenoh authentication or access control, unsigned messages (logged).")
@click.option("--web-port", type=int, help="Port of the live web view (default 8080; 0: a free port).")
@click.option("--web-host", help="Address the web view listens on (default 127.0.0.1).")
@click.option("--no-web", is_flag=True, default=None, help="Do not serve the live web view.")
@invalid_input_exits_2
def serve(
    config_file: Path | None,
    data_dir: Path | None,
    prefix: str | None,
    zenoh_mode: str | None,
    zenoh_listen: tuple[str, ...],
    zenoh_connect: tuple[str, ...],
    zenoh_config: Path | None,
    mavlink_port: int | None,
    mavlink_bind: str | None,
    network_size: int | None,
    network_stride: int | None,
    networks: int | None,
    agents: int | None,
    tlog_dir: Path | None,
    lost_timeout_s: float | None,
    stall_timeout_s: float | None,
    insecure: bool | None,
    web_port: int | None,
    web_host: str | None,
    no_web: bool | None,
) -> None:
    """Serve missions over Zenoh and monitor the swarm's MAVLink telemetry.

    Also serves the operator's live view (http://127.0.0.1:8080 by default): viewing needs
    nothing, its controls the operator token printed at start (or the operator password).
    """
    from columba.gcs.daemon.config import load_config
    from columba.gcs.daemon.service import main

    overrides: dict[str, Any] = {
        "data_dir": str(data_dir) if data_dir else None,
        "prefix": prefix,
        "tlog_dir": str(tlog_dir) if tlog_dir else None,
        "lost_timeout_s": lost_timeout_s,
        "stall_timeout_s": stall_timeout_s,
        "zenoh": {
            "mode": zenoh_mode,
            "listen": list(zenoh_listen) or None,
            "connect": list(zenoh_connect) or None,
            "config_file": str(zenoh_config) if zenoh_config else None,
        },
        "mavlink": {"port": mavlink_port, "bind": mavlink_bind, "network_size": network_size,
                    "network_stride": network_stride, "networks": networks},
        "security": {"enabled": False if insecure else None, "agents": agents},
        "web": {"enabled": False if no_web else None, "port": web_port, "host": web_host},
    }
    config = load_config(config_file, overrides)
    from columba.gcs.security import ensure_security_files

    files = ensure_security_files(config.resolved_security_dir, config.prefix, config.security.agents)  # as the daemon's start would
    if config.security.enabled:
        print(f"columba gcs: security on (Zenoh auth + access control, signed messages); credentials for the agents "
              f"and the CLI: {files.credentials_path} (one vehicle's: columba gcs credentials --agent N --out FILE); "
              f"a separate router: {files.router_config_path}", flush=True)
    from columba.planner.swarm.control import warm_up

    warm_up()  # the monitor projects every telemetry sample onto the tube
    try:
        status = main(config, on_web=_print_web)
    except OSError as err:  # e.g. the MAVLink port is taken by another ground station
        print(f"columba: error: cannot bind udp://{config.mavlink.bind}:{config.mavlink.port}: {err.strerror}",
              file=sys.stderr)
        sys.exit(1)
    except Exception as err:
        if type(err).__name__ != "ZError":
            raise
        print(f"columba: error: cannot open the Zenoh session: {err}", file=sys.stderr)
        sys.exit(1)
    sys.exit(status)


def _print_web(server: Any) -> None:
    print(f"columba gcs: live view on {server.url} (viewing needs nothing); operator token for its controls: "
          f"{server.auth.token} (also in DATA_DIR/web.json; or the operator password of credentials.json)", flush=True)


@command.command(name="credentials")
@click.option("--config", "config_file", type=click.Path(path_type=Path), help="GCS config (TOML).")
@click.option("--data-dir", type=click.Path(path_type=Path), help="The daemon's data directory.")
@click.option("--agent", "agents", multiple=True, metavar="SYSIDS",
              help="The identity of these vehicles' agents, e.g. 5 or 1-20 (repeatable).")
@click.option("--operator", is_flag=True, help="The operator's identity (the CLI).")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Where to write the credentials file (created readable by its owner only).")
@invalid_input_exits_2
def credentials(config_file: Path | None, data_dir: Path | None, agents: tuple[str, ...], operator: bool,
                out_path: Path) -> None:
    """Write the credentials of some identities, e.g. for one vehicle's companion computer.

    Generates the daemon's credentials first if it has none yet (as its first start does).
    """
    from columba.gcs.agent.runner import parse_sysids
    from columba.gcs.daemon.config import load_config
    from columba.gcs.security import OPERATOR_USER, SecurityError, agent_user, ensure_security_files
    from columba.gcs.security import write_private

    config = load_config(config_file, {"data_dir": str(data_dir) if data_dir else None})
    users = [agent_user(i) for text in agents for i in parse_sysids(text)]
    if operator:
        users.append(OPERATOR_USER)
    if not users:
        raise click.UsageError("name at least one identity: --agent SYSIDS or --operator")
    files = ensure_security_files(config.resolved_security_dir, config.prefix, config.security.agents)
    try:
        subset = files.credentials.subset(users)
    except SecurityError as err:
        raise click.UsageError(str(err)) from None
    write_private(out_path, subset.to_json())
    print(f"wrote {len(users)} identit{'y' if len(users) == 1 else 'ies'} to {out_path}")
