"""``columba mission ...``: upload missions to the GCS daemon, follow and command them.

Exit status: 0 success; 2 invalid mission (one stderr line naming the field); 1 the
mission failed in flight (or was aborted/landed early), a refused command, or no daemon.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import click

from columba.gcs.errors import EXIT_FAILED, EXIT_INVALID, invalid_input_exits_2
from columba.gcs.zenoh_session import DEFAULT_ENDPOINT

RESULT_KEYS = (
    "completed",
    "pass_through_time_s",
    "min_separation_m",
    "conflicts",
    "min_boundary_clearance_m",
    "tube_exits",
)


def _fail(message: str, status: int = EXIT_FAILED) -> None:
    print(f"columba: error: {message}", file=sys.stderr)
    sys.exit(status)


def _client(ctx: click.Context) -> Any:
    from columba.gcs.client import GcsClient, GcsUnreachable

    from columba.gcs.security import SecurityError

    opts = ctx.obj
    try:
        return GcsClient.connect(list(opts["connect"]), prefix=opts["prefix"], config_file=opts["zenoh_config"],
                                 credentials=opts["credentials"], insecure=opts["insecure"])
    except GcsUnreachable as err:
        _fail(str(err))
    except SecurityError as err:
        _fail(str(err), EXIT_INVALID)


@click.group(name="mission")
@click.option("--connect", multiple=True, default=[DEFAULT_ENDPOINT], show_default=True, envvar="COLUMBA_ZENOH",
              help="Zenoh router(s) where the GCS daemon is reachable (repeatable).")
@click.option("--zenoh-config", type=click.Path(exists=True, path_type=Path), help="Zenoh JSON5 client config.")
@click.option("--prefix", default="columba", show_default=True, help="Zenoh key prefix.")
@click.option("--credentials", "credentials_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The operator's Zenoh credentials (the daemon writes DATA_DIR/security/credentials.json).  "
                   "Default: $COLUMBA_CREDENTIALS, else columba-data/security/credentials.json.")
@click.option("--insecure", is_flag=True, help="Lab bench only: connect without credentials, take unsigned replies.")
@click.pass_context
def command(ctx: click.Context, connect: tuple[str, ...], zenoh_config: Path | None, prefix: str,
            credentials_path: Path | None, insecure: bool) -> None:
    """Upload, follow and command missions on the GCS daemon."""
    ctx.obj = {"connect": connect if not zenoh_config or connect != (DEFAULT_ENDPOINT,) else (),
               "zenoh_config": zenoh_config, "prefix": prefix, "credentials": credentials_path,
               "insecure": insecure}


# ---------------------------------------------------------------------------- upload
@command.command(name="upload")
@click.argument("file", type=click.Path(path_type=Path))
@click.option("--start", is_flag=True, help="Start the mission once planned.")
@click.option("--wait", is_flag=True, help="Follow the mission until it ends; print the result.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--timeout", "timeout_s", type=float, default=None, help="Give up waiting after this many seconds.")
@click.pass_context
@invalid_input_exits_2
def upload(ctx: click.Context, file: Path, start: bool, wait: bool, as_json: bool, timeout_s: float | None) -> None:
    """Upload (validate, plan, store, distribute) a mission FILE."""
    from columba.gcs.client import GcsUnreachable
    from columba.planner.mission.schema import MissionError

    if not file.is_file():
        raise MissionError("cannot read: no such file", source=str(file))
    client = _client(ctx)
    try:
        reply = client.upload(file, start=start)
        if not reply.ok:
            internal = (reply.error or "").startswith("internal error")  # the daemon's fault, not the file's
            _fail(reply.error or "upload refused", EXIT_FAILED if internal else EXIT_INVALID)
        assert reply.mission_id is not None
        if not as_json:
            _print_summary(reply.mission_id, reply.version, reply.summary)
        if start and reply.summary.get("start", {"ok": True}).get("ok") is False:
            _fail(f"start refused: {reply.summary['start'].get('error')}")
        out: dict[str, Any] = {"ok": True, "mission_id": reply.mission_id, "version": reply.version,
                               "summary": reply.summary}
        status_code = 0
        if wait:
            progress = _Progress(sys.stderr if as_json else sys.stdout)
            try:
                final = client.wait(reply.mission_id, timeout_s=timeout_s, on_status=progress.update)
            except (TimeoutError, RuntimeError) as err:  # gave up, or another mission replaced it
                progress.close()
                _fail(str(err))
            progress.close()
            result = final.get("result") or {}
            out.update(phase=final.get("phase"), result=result)
            if not as_json:
                _print_result(final)
            status_code = 0 if final.get("phase") == "completed" else EXIT_FAILED
        if as_json:
            print(json.dumps(out, indent=2))
        sys.exit(status_code)
    except GcsUnreachable as err:
        _fail(str(err))
    finally:
        client.close()


def _print_summary(mission_id: str, version: int | None, summary: dict[str, Any]) -> None:
    how = "unchanged" if summary.get("unchanged") else "planned"
    line = f"mission {mission_id} v{version} {how}: {summary.get('vehicles')} vehicles"
    if summary.get("tube_length_m") is not None:
        line += f", tube {summary['tube_length_m']:.2f} m (min radius {summary.get('min_radius_m', 0):.2f} m)"
    if summary.get("ratio_to_exact") is not None:
        line += f", {summary['ratio_to_exact']:.3f} x exact shortest path"
    if summary.get("plan_time_s") is not None:
        line += f", planned in {summary['plan_time_s']:.2f} s"
    print(line)
    if "start" in summary and summary["start"].get("ok"):
        print(f"started (command seq {summary['start'].get('seq')})")


def _fmt(value: Any, unit: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}{unit}"
    return f"{value}{unit}"


def _print_result(status: dict[str, Any]) -> None:
    result = status.get("result") or {}
    print(f"mission {status.get('mission_id')}: {status.get('phase')}")
    width = max(len(k) for k in RESULT_KEYS)
    for key in RESULT_KEYS:
        unit = " s" if key.endswith("_s") else (" m" if key.endswith("_m") else "")
        print(f"  {key:<{width}}  {_fmt(result.get(key), unit)}")
    if result.get("lost_vehicles"):
        print(f"  {'lost_vehicles':<{width}}  {result['lost_vehicles']}")
    for failure in result.get("failures", []):
        print(f"  failure: {failure.get('kind')} {json.dumps({k: v for k, v in failure.items() if k != 'kind'})}")


class _Progress:
    """A one-line progress display on a terminal; plain lines (on change, or every 5 s) otherwise."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._last_line = ""
        self._last_print = 0.0

    def update(self, status: dict[str, Any]) -> None:
        line = self._line(status)
        if self.tty:
            self.stream.write("\r\x1b[2K" + line)
            self.stream.flush()
        elif line.split(" | ")[0] != self._last_line.split(" | ")[0] or time.monotonic() - self._last_print > 5.0:
            self.stream.write(line + "\n")
            self.stream.flush()
            self._last_print = time.monotonic()
        self._last_line = line

    def close(self) -> None:
        if self.tty and self._last_line:
            self.stream.write("\n")
            self.stream.flush()

    @staticmethod
    def _line(status: dict[str, Any]) -> str:
        m = status.get("monitor") or {}
        vehicles = status.get("vehicles") or []
        progresses = [v["progress"] for v in vehicles if v.get("progress") is not None]
        mean = sum(progresses) / len(progresses) if progresses else 0.0
        bar_n = 20
        filled = int(round(mean * bar_n))
        bar = "#" * filled + "." * (bar_n - filled)
        parts = [
            f"{status.get('phase')}",
            f"[{bar}] {100 * mean:5.1f}%",
            f"{m.get('finished', 0)}/{m.get('count', len(vehicles))} past finish",
            f"up {status.get('vehicles_up', 0)}",
            f"t {status['elapsed_s']:.1f} s" if status.get("elapsed_s") is not None else "t -",
            f"min sep {_fmt(m.get('min_separation_m'), ' m')}",
            f"conflicts {m.get('conflicts', 0)}",
            f"exits {m.get('tube_exits', 0)}",
        ]
        if status.get("vehicles_lost"):
            parts.append(f"lost {status['vehicles_lost']}")
        return " | ".join(parts)


# ---------------------------------------------------------------------------- status
@command.command(name="status")
@click.option("--json", "as_json", is_flag=True, help="The daemon's status reply as JSON.")
@click.pass_context
def status(ctx: click.Context, as_json: bool) -> None:
    """Show the current mission, its vehicles and the monitor's numbers."""
    from columba.gcs.client import GcsUnreachable

    client = _client(ctx)
    try:
        st = client.status()
    except GcsUnreachable as err:
        _fail(str(err))
    finally:
        client.close()
    if as_json:
        print(json.dumps(st, indent=2))
        return
    if st.get("mission_id") is None:
        print("no mission")
        return
    print(f"mission {st['mission_id']} v{st.get('version')}: {st.get('phase')}")
    print(_Progress._line(st))
    if st.get("result"):
        _print_result(st)
    dropped = st.get("dropped_states") or {}
    if dropped:  # agent states the daemon refused (gcs/admission.py), per sender
        print("  dropped states: " + "; ".join(
            f"{sender}: " + ", ".join(f"{reason} {n}" for reason, n in sorted(reasons.items()))
            for sender, reasons in sorted(dropped.items(), key=lambda kv: int(kv[0]))))
    admission = (st.get("monitor") or {}).get("admission") or {}
    if admission.get("dropped"):  # MAVLink frames the monitor refused
        print("  dropped MAVLink: " + ", ".join(f"{k} {v}" for k, v in sorted(admission["dropped"].items()) if v))
    if (st.get("security") or {}).get("enabled") is False:
        print("  security: OFF (lab bench: no Zenoh authentication or access control)")
    # several MAVLink networks: each vehicle also by (network, sysid), e.g. 2:17 (planner/mission/ids.py)
    networks = any(v.get("label", str(v["sysid"])) != str(v["sysid"]) for v in st.get("vehicles", []))
    print(f"  {'sysid':>5}{' net:sysid' if networks else ''} {'up':>3} {'lost':>4} {'progress':>8} {'boundary_m':>10}"
          f" {'state_age_s':>11} {'tele_age_s':>10}")
    for v in st.get("vehicles", []):
        print(
            f"  {v['sysid']:>5}{' ' + format(v.get('label', ''), '>9') if networks else ''}"
            f" {'yes' if v['up'] else 'no':>3} {'yes' if v['lost'] else 'no':>4}"
            f" {_fmt(v.get('progress')):>8} {_fmt(v.get('boundary_distance_m')):>10}"
            f" {_fmt(v.get('state_age_s')):>11} {_fmt(v.get('telemetry_age_s')):>10}"
        )


# ---------------------------------------------------------------------------- plan
@command.command(name="plan")
@click.option("--out", "out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the plan message to FILE instead of standard output.")
@click.pass_context
def plan(ctx: click.Context, out: Path | None) -> None:
    """The current plan message (JSON): tube, controller, every vehicle's role and start.

    What the agents fly; ``columba sim spawn --plan FILE`` places simulated vehicles at
    its start positions.
    """
    from columba.gcs.client import GcsError, GcsUnreachable

    client = _client(ctx)
    try:
        message = client.plan()
    except (GcsUnreachable, GcsError) as err:
        _fail(str(err))
    finally:
        client.close()
    text = message.model_dump_json(indent=2)
    if out is None:
        print(text)
    else:
        out.write_text(text + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------- replanning in flight
def _replan(ctx: click.Context, as_json: bool, **change: Any) -> None:
    """Send one change of the current mission; print the new plan version (or the error)."""
    from columba.gcs.client import GcsUnreachable

    client = _client(ctx)
    try:
        reply = client.replan(**change)
    except GcsUnreachable as err:
        _fail(str(err))
    finally:
        client.close()
    if not reply.ok:
        if as_json:
            print(json.dumps(reply.model_dump(), indent=2))
        internal = (reply.error or "").startswith("internal error")
        # no route: a valid update the swarm cannot fly (it holds, the mission failed): 1;
        # anything the update itself gets wrong: 2, and the mission flies on
        _fail(reply.error or "update refused", EXIT_FAILED if internal or reply.field == "route" else EXIT_INVALID)
    if as_json:
        print(json.dumps(reply.model_dump(), indent=2))
        return
    s = reply.summary
    if not s.get("replanned"):
        _print_summary(reply.mission_id or "?", reply.version, s)
        return
    hold = s.get("hold") or []
    print(f"mission {reply.mission_id} v{reply.version} replanned in flight ({s.get('kind')}): tube "
          f"{s.get('tube_length_m', 0):.2f} m from the swarm, planned in {1000 * s.get('plan_time_s', 0):.0f} ms; "
          + (f"vehicles {', '.join(map(str, hold))} hold first (outside the new tube)" if hold
             else "every vehicle switches without stopping"))


@command.group(name="obstacle")
def obstacle() -> None:
    """Change the obstacles of the current mission (in flight: replanned from where the swarm is)."""


@obstacle.command(name="add")
@click.argument("x", type=float)
@click.argument("y", type=float)
@click.argument("r", type=float)
@click.option("--mission", "mission_id", help="Only if this is the current mission id.")
@click.option("--json", "as_json", is_flag=True, help="The daemon's reply as JSON.")
@click.pass_context
def obstacle_add(ctx: click.Context, x: float, y: float, r: float, mission_id: str | None, as_json: bool) -> None:
    """A disc obstacle at (X, Y) of radius R [m, mission plane] (use -- before negative numbers)."""
    _replan(ctx, as_json, obstacle=(x, y, r), mission_id=mission_id, source="obstacle add")


@command.command(name="goal")
@click.argument("x", type=float)
@click.argument("y", type=float)
@click.option("--mission", "mission_id", help="Only if this is the current mission id.")
@click.option("--json", "as_json", is_flag=True, help="The daemon's reply as JSON.")
@click.pass_context
def goal(ctx: click.Context, x: float, y: float, mission_id: str | None, as_json: bool) -> None:
    """Move the goal of the current mission to (X, Y) [m, mission plane]."""
    _replan(ctx, as_json, goal=(x, y), mission_id=mission_id, source="goal")


@command.command(name="update")
@click.argument("file", type=click.Path(path_type=Path))
@click.option("--mission", "mission_id", help="Only if this is the current mission id.")
@click.option("--json", "as_json", is_flag=True, help="The daemon's reply as JSON.")
@click.pass_context
@invalid_input_exits_2
def update(ctx: click.Context, file: Path, mission_id: str | None, as_json: bool) -> None:
    """A new mission FILE for the current mission (same id and swarm): replanned in flight."""
    from columba.planner.mission.schema import MissionError

    if not file.is_file():
        raise MissionError("cannot read: no such file", source=str(file))
    _replan(ctx, as_json, mission=file, mission_id=mission_id, source=str(file))


# ---------------------------------------------------------------------------- commands
def _command(ctx: click.Context, name: str, mission_id: str | None) -> None:
    from columba.gcs.client import GcsUnreachable

    client = _client(ctx)
    try:
        ack = client.command(name, mission_id)
    except GcsUnreachable as err:
        _fail(str(err))
    finally:
        client.close()
    if not ack.get("ok"):
        _fail(f"{name} refused: {ack.get('error')}")
    print(f"{name}: mission {ack.get('mission_id')} {ack.get('phase')} (command seq {ack.get('seq')})")


def _make_command(name: str, help_text: str) -> click.Command:
    @click.command(name=name, help=help_text)
    @click.option("--mission", "mission_id", help="Only if this is the current mission id.")
    @click.pass_context
    def _cmd(ctx: click.Context, mission_id: str | None) -> None:
        _command(ctx, name, mission_id)

    return _cmd


for _name, _help in (
    ("start", "Start the planned mission: arm, take off, offboard, go (or resume after hold)."),
    ("hold", "All vehicles hold position."),
    ("land", "All vehicles land."),
    ("abort", "All vehicles hold, then land; the mission ends as aborted."),
):
    command.add_command(_make_command(_name, _help))
