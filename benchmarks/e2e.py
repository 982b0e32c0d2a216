"""Full stack on loopback for N vehicles: setpoint rate, gaps, latency, CPU, safety.

    .venv/bin/python benchmarks/e2e.py                # N = 10, 50, 100, 250
    .venv/bin/python benchmarks/e2e.py -n 100 --agent-procs 2 --window 20

For each N: a straight given tube wide enough for an N-vehicle start grid, the daemon,
``columba sim spawn`` and the agents (``--agent-procs`` processes) as separate processes
on free loopback ports; upload, wait for every agent, start, measure over a window of
flight, then abort and stop.  Measured, never asserted:

* setpoint rate per vehicle and p50/p99/max gap between setpoints, at the simulator
  (its own arrival log, ``--stats-file``), over the measurement window;
* telemetry-to-setpoint latency p50/p99 inside the agents (LOCAL_POSITION_NED sample
  handed over by MAVSDK -> the setpoint computed from it handed to MAVSDK);
* CPU per vehicle: utime + stime of every process of the stack over the window
  (agents, simulator, daemon), divided by N, in % of one core;
* safety: the daemon monitor's minimum separation, conflicts (< 2 r_p), tube exits, disc exits,
  the smallest disc-to-obstacle gap and obstacle contacts
  up to the end of the window.

With ``--profile DIR``: the CPU of every thread of every process over the window
(``/proc/<pid>/task``, exact), each thread classed by its stack in a ``py-spy dump
--native`` taken at the end of the window (MAVSDK native and callback threads, the
agents' control thread, Zenoh, the simulator loop, the daemon's listener ...), printed
as a table per process and thread class; with ``--profile-rate HZ`` also a Python sample
of the GIL holder over the window (``py-spy record --gil``; ``<name>.gil.raw``).  Native
sampling of every thread (``--native`` record) starves this machine; the dump does not.

With ``--starve``: an unrelated busy process (``taskset -c CORE python -c 'while 1: pass'``)
holds one core from before the stack starts until the window ends, so the stack runs
starved of CPU (issue 15: the agents' degraded loop must keep the vehicles apart, slower);
the row says ``starved`` = that core.

Targets (issue 5): 100 vehicles at 20 Hz with p99 gap < 100 ms on 2 cores, 250 as the
goal; latency p99 < 20 ms.  The machine is shared: run it when it is quiet.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from columba.gcs.harness import LoopbackStack

CLK_TCK = os.sysconf("SC_CLK_TCK")


def mission_text(n: int) -> str:
    per_row = max(2, math.ceil(math.sqrt(n)))
    radius = max(2.0, 0.8 * per_row / 2 + 0.6)
    return f"""
id = "bench-{n}"
name = "benchmark: {n} vehicles in a straight tube"
[environment]
bounds = [-60.0, 80.0, -30.0, 30.0]
[route]
start = [0.0, 0.0]
goal = [40.0, 0.0]
[tube.given]
centerline = [[0.0, 0.0], [40.0, 0.0]]
radius = [{radius:.2f}, {radius:.2f}]
[swarm]
count = {n}
hierarchy = "auto"
altitude_m = 5.0
[swarm.formation]
kind = "grid"
spacing_m = 0.8
"""


def cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return float("nan")


def thread_cpu(pid: int) -> dict[int, float]:
    """CPU seconds (utime + stime) of every thread of ``pid``, by thread id."""
    out: dict[int, float] = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            out[int(task.name)] = (int(fields[11]) + int(fields[12])) / CLK_TCK
        except (OSError, IndexError, ValueError):
            continue
    return out


def thread_names(pid: int) -> dict[int, str]:
    """The kernel's name (``comm``) of every thread of ``pid``, digits dropped (a native
    thread that Python does not know, e.g. MAVSDK's, is classed by it)."""
    out: dict[int, str] = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out[int(task.name)] = re.sub(r"[0-9]+", "N", (task / "comm").read_text().strip())
        except (OSError, ValueError):
            continue
    return out


# A thread is classed by the first pattern found in its stack (a native dump at the end
# of the window: an idle thread's stack still names the loop it runs).
THREAD_CLASSES: tuple[tuple[str, str], ...] = (
    ("ControlThread._run", "control thread (agent steps: law, publish, send)"),
    ("process_user_callbacks_thread", "MAVSDK user-callback threads (telemetry into Python)"),
    ("mavsdk::", "MAVSDK native threads (receive, decode, timers)"),
    ("asio::", "MAVSDK native threads (receive, decode, timers)"),
    ("SimServer._loop", "simulator loop"),
    ("MavlinkListener._run", "MAVLink listener (split, CRC, tlog)"),
    ("_tick_loop", "monitor tick (decode, evaluate, status)"),
    ("zenoh", "Zenoh (Rust runtime, Python callbacks)"),
    ("flume", "Zenoh (Rust runtime, Python callbacks)"),
    ("run_forever", "asyncio loop"),
    ("_worker", "thread pool workers"),
)


def classify_threads(dump: str) -> dict[int, str]:
    """Thread id -> class, from ``py-spy dump --native`` output."""
    out: dict[int, str] = {}
    for block in re.split(r"\n(?=Thread )", dump):
        m = re.match(r"Thread (0x[0-9a-fA-F]+|\d+)", block)
        if m:
            tid = int(m.group(1), 0)
            out[tid] = next((c for pat, c in THREAD_CLASSES if pat in block), "other")
    return out


def py_spy() -> str | None:
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    return spy if Path(spy).exists() else None


def start_profilers(pids: dict[str, int], window_s: float, out: Path, rate_hz: int) -> list[subprocess.Popen]:
    """Python samples of the GIL holder only (cheap: no native unwinding, no pausing)."""
    spy = py_spy()
    if spy is None or rate_hz <= 0:
        return []
    return [
        subprocess.Popen(
            [spy, "record", "--gil", "--nonblocking", "--rate", str(rate_hz), "--format", "raw",
             "--duration", str(int(window_s)), "-o", str(out / f"{name}.gil.raw"), "--pid", str(pid)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        for name, pid in pids.items()
    ]


def dump_threads(pids: dict[str, int], out: Path) -> dict[str, str]:
    spy = py_spy()
    dumps = {}
    for name, pid in pids.items():
        text = ""
        if spy is not None:
            text = subprocess.run([spy, "dump", "--native", "--pid", str(pid)], capture_output=True, text=True,
                                  timeout=60).stdout
        (out / f"{name}.dump.txt").write_text(text)
        dumps[name] = text
    return dumps


def profile_table(pids: dict[str, int], t0: dict[str, dict[int, float]], t1: dict[str, dict[int, float]],
                  elapsed: float, dumps: dict[str, str], names: dict[str, dict[int, str]] | None = None) -> str:
    """CPU [% of one core] per process and thread class over the window (a thread the
    Python dump does not show: ``native <its comm name>``)."""
    rows: dict[tuple[str, str], list[float]] = {}
    for name in pids:
        classes = classify_threads(dumps.get(name, ""))
        comm = (names or {}).get(name, {})
        for tid, c1 in t1[name].items():
            cpu = (c1 - t0[name].get(tid, 0.0)) / elapsed
            cls = classes.get(tid) or (f"native {comm[tid]}" if tid in comm else "unclassed")
            r = rows.setdefault((name, cls), [0.0, 0])
            r[0] += cpu
            r[1] += 1
    lines = ["| process | thread class | threads | CPU [% core] |", "|---|---|---|---|"]
    for (name, cls), (cpu, count) in sorted(rows.items(), key=lambda kv: (kv[0][0], -kv[1][0])):
        if cpu >= 0.0005:
            lines.append(f"| {name} | {cls} | {count} | {100 * cpu:.1f} |")
    return "\n".join(lines)


class BusyCore:
    """An unrelated busy process pinned to one core (``taskset``), for the starved rows."""

    def __init__(self, core: int | None) -> None:
        self.core = core
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "BusyCore":
        if self.core is not None:
            taskset = shutil.which("taskset")
            cmd = [sys.executable, "-c", "while 1: pass"]
            if taskset is None:
                raise RuntimeError("--starve needs taskset (util-linux)")
            self.proc = subprocess.Popen([taskset, "-c", str(self.core), *cmd],
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return self

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
            self.proc = None


def pct(values: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run_one(
    n: int, *, window_s: float, agent_procs: int, rate_hz: float, work: Path,
    profile: Path | None = None, profile_rate_hz: int = 0, sim_args: tuple[str, ...] = (),
    starve_core: int | None = None,
) -> dict:
    out = work / f"n{n}"
    out.mkdir(parents=True, exist_ok=True)
    mission = out / "mission.toml"
    mission.write_text(mission_text(n))
    ids = list(range(1, n + 1))
    groups = [g.tolist() for g in np.array_split(ids, max(1, min(agent_procs, n)))]
    stats_sim = out / "sim-stats.json"
    stack = LoopbackStack(
        mission, out, n, agent_groups=groups,
        sim_args=("--stats-file", str(stats_sim), *sim_args),
        agent_args=("--rate", str(rate_hz)),
    )
    # each agent process writes its own stats
    stack.agent_command_orig = stack.agent_command  # type: ignore[attr-defined]

    def agent_command(group):
        name = stack.group_name(group)
        return stack.agent_command_orig(group) + ["--stats", str(out / f"{name}-stats.json")]  # type: ignore[attr-defined]

    stack.agent_command = agent_command  # type: ignore[method-assign]
    row: dict = {"n": n, "agent_procs": len(groups)}
    if starve_core is not None:
        row["starved"] = starve_core
    t_setup = time.monotonic()
    busy = BusyCore(starve_core)
    with busy, stack:
        client = stack.client(timeout_s=60)
        reply = client.upload(mission)
        assert reply.ok, reply.error
        stack.wait_agents_up(client, n, timeout_s=120 + n)
        ack = client.command("start", reply.mission_id)
        assert ack.get("ok"), ack
        # wait until every vehicle streams offboard setpoints and moves (the go)
        deadline = time.monotonic() + 120 + 2 * n
        while time.monotonic() < deadline:
            st = client.status()
            flags = [((v.get("agent") or {}).get("flags") or 0) for v in st["vehicles"]]
            if all(f & 2 for f in flags) and (st["monitor"] or {}).get("min_separation_m") is not None:
                break
            time.sleep(0.5)
        row["setup_s"] = round(time.monotonic() - t_setup, 1)
        time.sleep(3.0)  # past the go transient
        pids = {name: p.popen.pid for name, p in stack.procs.items() if p.running}
        if profile is not None:
            prof_dir = profile / f"n{n}"
            prof_dir.mkdir(parents=True, exist_ok=True)
            spies = start_profilers(pids, window_s, prof_dir, profile_rate_hz)
            threads0 = {name: thread_cpu(pid) for name, pid in pids.items()}
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        t0 = time.monotonic()
        time.sleep(window_s)
        cpu1 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        elapsed = time.monotonic() - t0
        if profile is not None:
            threads1 = {name: thread_cpu(pid) for name, pid in pids.items()}
            names = {name: thread_names(pid) for name, pid in pids.items()}
            dumps = dump_threads(pids, prof_dir)
        row["load_1min"] = round(os.getloadavg()[0], 1)  # the machine is shared: say how busy it was
        st = client.status()
        mon = st.get("monitor") or {}
        row["min_separation_m"] = mon.get("min_separation_m")
        row["conflicts"] = mon.get("conflicts")
        row["tube_exits"] = mon.get("tube_exits")
        row["disc_exits"] = mon.get("disc_exits")
        row["obstacle_contacts"] = mon.get("obstacle_contacts")
        row["min_disc_obstacle_gap_m"] = mon.get("min_disc_obstacle_gap_m")
        row["lost"] = len(st.get("vehicles_lost", []))
        busy.__exit__()  # the window is over: the abort and the shutdown run unstarved
        try:
            client.command("abort", reply.mission_id)
        except Exception:
            pass
        client.close()
        # the simulator's setpoint log up to now
        before = stats_sim.stat().st_mtime_ns if stats_sim.exists() else 0
        os.kill(stack.procs["sim"].popen.pid, signal.SIGUSR1)
        time.sleep(1.0 + n / 100)
        deadline = time.monotonic() + 60  # a loaded machine writes it late: wait for this dump
        while time.monotonic() < deadline and not (stats_sim.exists() and stats_sim.stat().st_mtime_ns > before):
            time.sleep(0.5)
        time.sleep(0.5)  # written, not half written
    if profile is not None:
        for spy in spies:
            try:
                spy.wait(30)
            except subprocess.TimeoutExpired:
                spy.kill()
        row["profile"] = profile_table(pids, threads0, threads1, elapsed, dumps, names)
        (prof_dir / "threads.md").write_text(row["profile"] + "\n")
    cpu = {name: (cpu1[name] - cpu0[name]) / elapsed for name in pids}
    row["cpu_total_pct"] = round(100 * sum(cpu.values()), 1)
    row["cpu_per_vehicle_pct"] = round(100 * sum(cpu.values()) / n, 2)
    row["cpu_agents_pct"] = round(100 * sum(v for k, v in cpu.items() if k.startswith("agents")), 1)
    row["cpu_sim_pct"] = round(100 * cpu.get("sim", float("nan")), 1)
    row["cpu_gcs_pct"] = round(100 * cpu.get("gcs", float("nan")), 1)
    # setpoints at the simulator (its arrival log, time.monotonic like ours), in the window
    for attempt in range(20):  # the dump may still be being written
        try:
            data = json.loads(stats_sim.read_text())
            break
        except (OSError, ValueError):
            if attempt == 19:
                raise
            time.sleep(0.5)
    rates, gaps = [], []
    per = [np.array(v.get("setpoint_times_s", [])) for v in data["vehicles"].values()]
    start, end = t0, t0 + elapsed
    if per:
        for t in per:
            sel = t[(t >= start) & (t <= end)]
            rates.append(len(sel) / (end - start))
            if len(sel) > 1:
                # the gap spanning the window edges counts too: a silent vehicle shows up
                edges = np.concatenate([[start], sel, [end]])
                gaps.extend(np.diff(edges)[1:-1].tolist())
    row["rate_hz_mean"] = round(float(np.mean(rates)), 2) if rates else None
    row["rate_hz_min"] = round(float(np.min(rates)), 2) if rates else None
    row["gap_p50_ms"] = round(1000 * pct(gaps, 50), 1)
    row["gap_p99_ms"] = round(1000 * pct(gaps, 99), 1)
    row["gap_max_ms"] = round(1000 * max(gaps), 1) if gaps else None
    lat: list[float] = []
    phases: dict[str, int] = {}
    faults = stalls = batches = steps = 0
    queued = 0.0
    for f in out.glob("agents-*-stats.json"):
        stats = json.loads(f.read_text())
        for a in stats["agents"].values():
            lat.extend(a["latency_s"][-int(window_s * rate_hz * 2):])
            phases[a["phase"]] = phases.get(a["phase"], 0) + 1
            faults += a.get("fault_episodes", 0)
            queued = max(queued, a.get("max_queued_s") or 0.0)
            stalls += a.get("stall_episodes", 0)
        control = stats.get("control") or {}
        batches += control.get("batches", 0)
        steps += control.get("steps", 0)
    # the agents' own account of the flight: fail-safe episodes, phases at the end, batching
    row["fault_episodes"], row["stall_episodes"] = faults, stalls
    row["phases"] = phases
    row["steps_per_batch"] = round(steps / batches, 1) if batches else None
    row["max_queued_ms"] = round(1000 * queued, 1)  # the largest telemetry backlog delay an agent estimated
    row["latency_p50_ms"] = round(1000 * pct(lat, 50), 2)
    row["latency_p99_ms"] = round(1000 * pct(lat, 99), 2)
    return row


COLUMNS = [
    ("n", "N"), ("agent_procs", "agent procs"), ("rate_hz_mean", "rate/veh [Hz]"), ("rate_hz_min", "min rate [Hz]"),
    ("gap_p50_ms", "gap p50 [ms]"), ("gap_p99_ms", "gap p99 [ms]"), ("gap_max_ms", "gap max [ms]"),
    ("latency_p50_ms", "lat p50 [ms]"), ("latency_p99_ms", "lat p99 [ms]"),
    ("cpu_per_vehicle_pct", "CPU/veh [%core]"), ("cpu_agents_pct", "agents [%]"), ("cpu_sim_pct", "sim [%]"),
    ("cpu_gcs_pct", "gcs [%]"), ("min_separation_m", "min sep [m]"), ("conflicts", "conflicts"),
    ("tube_exits", "exits"), ("disc_exits", "disc exits"), ("min_disc_obstacle_gap_m", "disc-obstacle [m]"),
    ("obstacle_contacts", "contacts"), ("lost", "lost"), ("starved", "starved core"), ("load_1min", "load"),
]


def table(rows: list[dict]) -> str:
    head = [c[1] for c in COLUMNS]
    body = [[("-" if r.get(k) is None else str(r.get(k))) for k, _ in COLUMNS] for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(head), sep, *(line(b) for b in body)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-n", type=int, action="append", help="vehicle count (repeatable; default 10 50 100 250)")
    ap.add_argument("--window", type=float, default=15.0, help="measurement window [s]")
    ap.add_argument("--agent-procs", type=int, default=0,
                    help="agent processes, vehicles split evenly (default: 1 below 50 vehicles, else 2 = the cores)")
    ap.add_argument("--rate", type=float, default=20.0, help="agent setpoint rate [Hz]")
    ap.add_argument("--profile", type=Path, default=None,
                    help="also profile every process over the window (thread CPU; py-spy samples) into this folder")
    ap.add_argument("--profile-rate", type=int, default=0,
                    help="with --profile: also sample the GIL holder's Python stack this often [Hz] (0: off)")
    ap.add_argument("--sim-arg", action="append", default=[], metavar="ARG",
                    help="extra argument for `columba sim spawn` (repeatable), e.g. --sim-arg=--rate=ATTITUDE=0")
    ap.add_argument("--starve", type=int, nargs="?", const=1, default=None, metavar="CORE",
                    help="run every size with an unrelated busy process pinned to CORE (default 1) until the "
                         "window ends: the stack starved of CPU")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()
    counts = args.n or [10, 50, 100, 250]
    rows = []
    with tempfile.TemporaryDirectory(prefix="columba-bench-") as tmp:
        for n in counts:
            try:
                procs = args.agent_procs or (1 if n < 50 else 2)
                row = run_one(n, window_s=args.window, agent_procs=procs, rate_hz=args.rate, work=Path(tmp),
                              profile=args.profile, profile_rate_hz=args.profile_rate,
                              sim_args=tuple(args.sim_arg), starve_core=args.starve)
            except Exception as err:  # one failed size must not hide the others
                row = {"n": n, "agent_procs": args.agent_procs, "error": str(err)}
                print(f"N={n}: {err}", file=sys.stderr)
            rows.append(row)
            profile_md = row.pop("profile", None)
            print(json.dumps(row), flush=True)
            if profile_md:
                print(profile_md, flush=True)
    print()
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
