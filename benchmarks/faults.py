"""The fault matrix: the whole loopback stack flown once per fault, one table.

    python benchmarks/faults.py                                  # every row, configs/paper_table2.toml
    python benchmarks/faults.py --rows none,loss20,daemon-kill   # some rows
    python benchmarks/faults.py --mission configs/sine_tube.toml -n 6 --json faults.json
    python benchmarks/faults.py --list                           # the rows and what each does

Each row starts the GCS daemon, the simulator and the agents as separate processes on
free loopback ports (:class:`columba.gcs.harness.LoopbackStack`), flies the mission once
with one fault injected and prints, per row: whether the mission completed, its
pass-through time, the minimum separation, conflicts (pairs closer than 2 r_p), the
smallest gap between a vehicle's disc and an obstacle's disc, disc exits (vehicles whose
disc left the tube), lost vehicles, messages the impaired link dropped, the slowest
status reply (a background thread queries ``mission/status`` every 0.25 s throughout;
deliberate outages of the daemon or the router are timed separately), how it ended
(``completed``, or the phase and the reasons the daemon gave, with where the vehicles
came to rest: landed ``L``, holding ``H``, still flying ``F``) and whether the store
kept the mission (its plan, start command, final phase, result, metrics, and a tlog per
vehicle).  What is expected of every row: 0 conflicts, 0 disc-obstacle contacts, the
mission completed or ended in a safe state (every vehicle landed or holding) with a
reason, status answered within 2 s, nothing stored lost.

Faults are injected with the pieces' own means: link impairments by the simulator
(``columba sim spawn --loss/--loss-burst/--delay-ms/--jitter-ms/--blackout``), an
exception in the law by the agent (``columba agent run --fault``), processes by
signals (SIGSTOP, SIGKILL of one vehicle's agent process, ``kill -9`` of the daemon,
restarted on the same data directory; the Zenoh router run as its own process and
killed and restarted).  A row whose means are not available in this install is shown as
``n/a (needs ...)``.

Pending, not yet rows: the outsider faults of the security issue (forged vehicle states
and swarm commands on Zenoh, garbage to the monitor's MAVLink port, bad uploads).

Rows run one at a time (the machine's cores are shared); with Table 2 (20 vehicles) a
full run takes 12-15 minutes.  Measured, never asserted here: ``tests/e2e/test_faults.py``
asserts the faster rows.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from columba.gcs.harness import (
    FaultFlight,
    LoopbackStack,
    StatusWatch,
    first_level_leader,
    fly_under_fault,
    middle_follower,
)

REPO = Path(__file__).resolve().parents[1]
STATUS_BOUND_S = 2.0
FAULT_AFTER_S = 2.0  # self-timed faults (blackout, law exception): seconds into the flight

Fault = Callable[[LoopbackStack, StatusWatch], str]


# ---------------------------------------------------------------------- the faults
def _signal_victim(sig: int, what: str) -> Callable[[int], Fault]:
    def make(victim: int) -> Fault:
        def fault(stack: LoopbackStack, _watch: StatusWatch) -> str:
            stack.signal_agent(victim, sig)
            return f"{what} agent of vehicle {victim}"
        return fault
    return make


def _daemon_kill(_victim: int) -> Fault:
    def fault(stack: LoopbackStack, watch: StatusWatch) -> str:
        with watch.outage():
            t0 = time.monotonic()
            stack.restart_daemon()
            stack.client(timeout_s=60.0).close()
            back = time.monotonic() - t0
        return f"daemon kill -9, restarted (answering after {back:.1f} s)"
    return fault


def _router_restart(_victim: int) -> Fault:
    def fault(stack: LoopbackStack, watch: StatusWatch) -> str:
        with watch.outage():
            t0 = time.monotonic()
            stack.restart_router(down_s=1.0)
            stack.client(timeout_s=60.0).close()
            back = time.monotonic() - t0
        return f"router killed, 1 s down, restarted (status after {back:.1f} s)"
    return fault


@dataclass(frozen=True)
class Row:
    key: str
    label: str
    sim_args: tuple[str, ...] = ()  # "{victim}" and "{after}" are filled in
    agent_args: tuple[str, ...] = ()
    victim_agent_args: tuple[str, ...] = ()  # for the victim's agent process only
    fault: Callable[[int], Fault] | None = None  # victim -> the mid-flight action
    victim: str | None = None  # "follower" | "leader"
    own_process: bool = False  # the victim's agent in a process of its own (to signal it alone)
    router: bool = False
    needs: tuple[str, ...] = ()  # options the row needs: "sim --loss", "agent --fault"


ROWS: tuple[Row, ...] = (
    Row("none", "none"),
    Row("loss20", "20 % loss", sim_args=("--loss", "0.2"), needs=("sim --loss",)),
    Row("bursty", "bursty loss (20 %, bursts of 10)", sim_args=("--loss", "0.2", "--loss-burst", "10"),
        needs=("sim --loss-burst",)),
    Row("delay", "80 +/- 40 ms delay", sim_args=("--delay-ms", "80", "--jitter-ms", "40"),
        needs=("sim --delay-ms",)),
    Row("blackout", "2 s link blackout, one vehicle", sim_args=("--blackout", "{victim}@{after}+2"),
        victim="follower", needs=("sim --blackout",)),
    Row("sigstop", "agent SIGSTOP (left stopped)", fault=_signal_victim(signal.SIGSTOP, "SIGSTOP"),
        victim="follower", own_process=True),
    Row("agent-kill", "agent killed", fault=_signal_victim(signal.SIGKILL, "SIGKILL"), victim="follower",
        own_process=True),
    Row("law-raise", "law exception injected", agent_args=("--fault", "law-raise:{after}:{victim}"),
        victim="follower", needs=("agent --fault",)),
    Row("control-stall", "agent control loop stalled (own process)",
        victim_agent_args=("--fault", "control-stall:{after}"), victim="follower", own_process=True,
        needs=("agent --fault",)),
    Row("daemon-kill", "daemon kill -9 + restart", fault=_daemon_kill),
    Row("router-restart", "router restart", fault=_router_restart, router=True),
    Row("leader-lost", "leader lost (first level, SIGKILL)", fault=_signal_victim(signal.SIGKILL, "SIGKILL"),
        victim="leader", own_process=True),
)
ROW_BY_KEY = {r.key: r for r in ROWS}


# ---------------------------------------------------------------------- capabilities
_HELP: dict[str, str] = {}


def _has_option(need: str, python: str) -> bool:
    """Whether ``columba <command> --help`` lists the option (``"sim --loss"``)."""
    command, option = need.split()
    if command not in _HELP:
        argv = {"sim": ["sim", "spawn"], "agent": ["agent", "run"]}[command]
        proc = subprocess.run([python, "-m", "columba.gcs.cli", *argv, "--help"], capture_output=True, text=True,
                              check=False)
        _HELP[command] = proc.stdout
    return re.search(rf"(^|\s){re.escape(option)}(\s|,|=|$)", _HELP[command], re.M) is not None


# ---------------------------------------------------------------------- one row
def _first(d: dict[str, Any], *names: str) -> Any:
    for name in names:
        if d.get(name) is not None:
            return d[name]
    return None


def dropped_messages(stats_file: Path) -> int | None:
    """Messages the simulator's link impairments dropped, both directions, loss and
    blackouts (its ``--stats-file``: ``link.<direction>.dropped*``; None: no such figures)."""
    try:
        link = json.loads(stats_file.read_text(encoding="utf-8")).get("link")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(link, dict):
        return None
    return sum(int(v) for d in link.values() if isinstance(d, dict)
               for k, v in d.items() if k.startswith("dropped") and isinstance(v, (int, float)))


@dataclass
class RowResult:
    key: str
    label: str
    skipped: str | None = None  # why the row did not run
    victim: int | None = None
    flight: FaultFlight | None = None
    dropped: int | None = None
    wall_s: float = 0.0
    table: dict[str, Any] = field(default_factory=dict)

    def ok(self) -> bool | None:
        """Whether the row met every expectation (None: not run)."""
        if self.flight is None:
            return None
        t = self.table
        return (self.flight.error is None and t["conflicts"] == 0 and t["_contacts"] in (0, None)
                and t["_safe_end"] and t["_status_ok"] and not self.flight.store_problems)


def run_row(row: Row, mission: Path, out_dir: Path, *, count: int, timeout_s: float, python: str) -> RowResult:
    res = RowResult(row.key, row.label)
    missing = [n for n in row.needs if not _has_option(n, python)]
    if missing:
        res.skipped = f"needs {', '.join(missing)}"
        return res
    t0 = time.monotonic()
    stack = LoopbackStack(mission, out_dir / row.key, count, router=row.router, python=python)
    stats_file = stack.out_dir / "sim-stats.json"
    try:
        stack.start_service()
        plan = stack.plan()
        if row.victim == "leader":
            res.victim = first_level_leader(plan)
        elif row.victim == "follower":
            res.victim = middle_follower(plan)
        fill = {"victim": res.victim, "after": f"{FAULT_AFTER_S:g}"}
        stack.sim_args = (*(a.format(**fill) for a in row.sim_args), "--stats-file", str(stats_file))
        stack.agent_args = tuple(a.format(**fill) for a in row.agent_args)
        if row.victim_agent_args and res.victim is not None:
            stack.agent_args_for = {res.victim: tuple(a.format(**fill) for a in row.victim_agent_args)}
        if row.own_process and res.victim is not None:
            stack.agent_groups = [[res.victim], [i for i in range(1, count + 1) if i != res.victim]]
        stack.start_vehicles()
    except Exception as err:  # noqa: BLE001 -- the row reports it, the matrix goes on
        stack.stop()
        res.flight = FaultFlight(mission_id="?", sysids=list(range(1, count + 1)), error=f"{type(err).__name__}: {err}")
        res.wall_s = time.monotonic() - t0
        res.table = summarise(res)
        return res
    fault = row.fault(res.victim or 0) if row.fault is not None else None
    res.flight = fly_under_fault(stack, fault, timeout_s=timeout_s)
    res.dropped = dropped_messages(stats_file)
    res.wall_s = time.monotonic() - t0
    res.table = summarise(res)
    return res


def id_ranges(ids: list[int]) -> str:
    """``[1, 2, 3, 5]`` -> ``"1-3,5"``."""
    out: list[str] = []
    for i in sorted(set(ids)):
        if out and out[-1].split("-")[-1] == str(i - 1):
            out[-1] = f"{out[-1].split('-')[0]}-{i}"
        else:
            out.append(str(i))
    return ",".join(out)


def _short(text: str, limit: int = 70) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _ended(flight: FaultFlight) -> tuple[str, bool]:
    """The ``ended`` cell and whether it is an acceptable end (completed, or a safe state)."""
    if flight.error is not None and not flight.final:
        return f"broken: {flight.error}", False
    result, phase = flight.result, flight.phase or "?"
    where = flight.end_state
    rest = " ".join(f"{k[0].upper()}{len(v)}" for k, v in where.items() if v)
    safe = bool(where) and not where.get("flying")
    reasons = _first(result, "safe_state_reason", "reason", "end_reason")
    if not reasons:
        kinds: dict[str, list[Any]] = {}
        for f in result.get("failures") or flight.final.get("failures") or []:
            kind = f.get("kind", "?")
            if kind not in ("lost_vehicle", "conflict", "obstacle_contact") and f.get("reason"):
                kind = f"{kind} ({_short(str(f['reason']).split(':')[0])})"  # e.g. why it stalled, in short
            kinds.setdefault(kind, []).append(f.get("sysid"))
        reasons = ", ".join(f"{k} {id_ranges([s for s in v if s is not None])}".strip() for k, v in kinds.items())
    safe_state = _first(result, "safe_state")
    if result.get("completed"):
        text = f"completed ({rest})" if rest else "completed"
        ok = True
    else:
        state = f" -> {safe_state}" if safe_state else ""
        text = f"{phase}{state}: {reasons or 'no reason given'} ({rest or 'rest unknown'})"
        ok = safe and bool(reasons)
    if flight.error is not None:
        text += f" [{flight.error}]"
        ok = False
    return text, ok


def summarise(res: RowResult) -> dict[str, Any]:
    """The row's cells (and, prefixed ``_``, what the checks use)."""
    flight = res.flight
    assert flight is not None
    r = flight.result
    lost = r.get("lost_vehicles")
    if lost is None:
        lost = flight.final.get("vehicles_lost", [])
    contacts = _first(r, "obstacle_contacts", "disc_obstacle_contacts")
    ended, safe_end = _ended(flight)
    worst = flight.status_worst_s
    return {
        "fault": res.label,
        "completed": r.get("completed"),
        "pass_through_s": r.get("pass_through_time_s"),
        "min_separation_m": r.get("min_separation_m"),
        "conflicts": r.get("conflicts"),
        "disc_obstacle_gap_m": _first(r, "min_obstacle_gap_m", "min_disc_obstacle_gap_m", "disc_obstacle_gap_m"),
        "disc_exits": _first(r, "disc_exits", "tube_disc_exits"),
        "tube_exits": r.get("tube_exits"),
        "lost": list(lost or []),
        "dropped": res.dropped,
        "status_max_s": None if math.isnan(worst) else round(worst, 3),
        "status_outage_max_s": None if math.isnan(flight.status_outage_worst_s) else round(
            flight.status_outage_worst_s, 3),
        "status_unanswered": flight.status_unanswered,
        "ended": ended,
        "store": "intact" if not flight.store_problems else "LOST: " + "; ".join(flight.store_problems),
        "victim": res.victim,
        "fault_note": flight.fault_note,
        "wall_s": round(res.wall_s, 1),
        "_contacts": contacts,
        "_safe_end": safe_end,
        "_status_ok": (not math.isnan(worst)) and worst <= STATUS_BOUND_S and flight.status_unanswered == 0,
    }


# ---------------------------------------------------------------------- the table
COLUMNS = (
    ("fault", "fault"),
    ("completed", "completed"),
    ("pass_through_s", "pass-through [s]"),
    ("min_separation_m", "min sep [m]"),
    ("conflicts", "conflicts"),
    ("disc_obstacle_gap_m", "disc-obstacle gap [m]"),
    ("disc_exits", "disc exits"),
    ("lost", "lost"),
    ("dropped", "dropped msgs"),
    ("status_max_s", "status p_max [s]"),
    ("ended", "ended"),
    ("store", "store"),
)


def _cell(key: str, value: Any) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, list):
        return id_ranges(value) if value else "-"
    if isinstance(value, float):
        return f"{value:.2f}" if key == "pass_through_s" else f"{value:.3f}"
    return str(value)


def table(results: list[RowResult]) -> str:
    rows = []
    for res in results:
        if res.skipped is not None:
            rows.append([res.label] + ["n/a"] * (len(COLUMNS) - 3) + [f"not run ({res.skipped})", ""])
            continue
        t = dict(res.table)
        if t.get("status_outage_max_s") is not None:
            t["status_max_s"] = f"{_cell('status_max_s', t['status_max_s'])} (outage {t['status_outage_max_s']:.1f})"
        rows.append([_cell(k, t.get(k)) for k, _ in COLUMNS])
    head = [h for _, h in COLUMNS]
    widths = [max(len(head[i]), *(len(r[i]) for r in rows)) for i in range(len(head))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip(),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------------- main
def _mission_with_count(mission: Path, count: int, out_dir: Path) -> Path:
    """A copy of ``mission`` flying ``count`` vehicles (checked like any mission)."""
    from columba.planner.mission.loading import load_mission

    text = mission.read_text(encoding="utf-8")
    section = re.search(r"(?ms)^\[swarm\]\s*$(.*?)(?=^\[|\Z)", text)
    if section is None or not re.search(r"(?m)^count\s*=", section.group(1)):
        raise SystemExit(f"{mission}: field swarm.count: not set, cannot change it with -n")
    body = re.sub(r"(?m)^count\s*=\s*\d+", f"count = {count}", section.group(1), count=1)
    out = out_dir / f"{mission.stem}-n{count}.toml"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text[:section.start(1)] + body + text[section.end(1):], encoding="utf-8")
    load_mission(out)  # a swarm that does not fit the tube's start exits 2 here, naming the field
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mission", type=Path, default=REPO / "configs" / "paper_table2.toml")
    ap.add_argument("-n", "--count", type=int, default=None, help="vehicles (default: the mission's)")
    ap.add_argument("--rows", default="all", help=f"comma-separated, from: {', '.join(ROW_BY_KEY)}")
    ap.add_argument("--timeout", type=float, default=180.0, help="per row: start command to verdict [s]")
    ap.add_argument("--out", type=Path, default=None, help="logs, tlogs and stores per row (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None, help="write every row's figures here")
    ap.add_argument("--list", action="store_true", help="list the rows and exit")
    args = ap.parse_args(argv)

    if args.list:
        for r in ROWS:
            print(f"{r.key:15s} {r.label}")
        return 0
    keys = list(ROW_BY_KEY) if args.rows == "all" else [k.strip() for k in args.rows.split(",") if k.strip()]
    unknown = [k for k in keys if k not in ROW_BY_KEY]
    if unknown:
        print(f"--rows: unknown row(s) {', '.join(unknown)}; rows: {', '.join(ROW_BY_KEY)}", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="columba-faults-"))
    mission = args.mission.resolve()
    from columba.planner.mission.loading import load_mission
    from columba.planner.mission.schema import MissionError

    try:
        count = load_mission(mission, check_geometry=False).swarm.count
        if args.count is not None and args.count != count:
            mission, count = _mission_with_count(mission, args.count, out), args.count
    except MissionError as err:
        print(err, file=sys.stderr)
        return 2

    print(f"fault matrix: {mission.name}, {count} vehicles, rows {', '.join(keys)}; out {out}", flush=True)
    results: list[RowResult] = []
    for key in keys:
        row = ROW_BY_KEY[key]
        res = run_row(row, mission, out, count=count, timeout_s=args.timeout, python=sys.executable)
        results.append(res)
        if res.skipped:
            print(f"  {key}: not run ({res.skipped})", flush=True)
        else:
            t = res.table
            print(f"  {key}: {t['ended']}; conflicts {t['conflicts']}, status max {t['status_max_s']} s, "
                  f"store {t['store']}, {t['fault_note'] or 'no action'}; {res.wall_s:.0f} s", flush=True)
        if args.json is not None:
            _write_json(args.json, mission, count, results)
    print()
    print(table(results))
    bad = [r.key for r in results if r.ok() is False]
    print()
    print("every row as expected" if not bad else f"not as expected: {', '.join(bad)}")
    return 0


def _write_json(path: Path, mission: Path, count: int, results: list[RowResult]) -> None:
    rows = []
    for r in results:
        entry: dict[str, Any] = {"key": r.key, "label": r.label, "skipped": r.skipped, "ok": r.ok()}
        entry.update({k: v for k, v in r.table.items() if not k.startswith("_")})
        if r.flight is not None:
            entry["result"] = r.flight.result
            entry["phase"] = r.flight.phase
            entry["end_state"] = r.flight.end_state
            entry["error"] = r.flight.error
            entry["store_problems"] = r.flight.store_problems
        rows.append(entry)
    path.write_text(json.dumps({"mission": str(mission), "count": count, "rows": rows}, indent=2), encoding="utf-8")


if __name__ == "__main__":
    sys.exit(main())
