"""``columba demo``: the whole system on loopback, as separate processes, flown to the end.

:class:`LoopbackStack` starts and always stops the real processes -- the GCS daemon
(``columba gcs serve``), the simulated vehicles (``columba sim spawn``) and the agents
(``columba agent run``, all vehicles in one process or in groups) -- on free ports of
127.0.0.1, with every log in ``<out>/logs``.  The end-to-end tests drive the same class.

:func:`run_demo` uploads a mission, waits until every agent is up, starts it, follows it
to the daemon's verdict, prints the result table, writes figures (tube, flown
trajectories, snapshots, minimum distances, boundary distances; from the vehicles' own
telemetry in the .tlog files) and the .tlog files into ``<out>``, stops everything and
returns 0 only if the mission completed with no conflict and no tube exit.

Missions are found as given, then among the configs shipped with the package
(``gcs/configs`` in an installed wheel), then in the source tree's ``configs/``, so
``pip install . && columba demo`` works from any directory.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from planner.mission import MissionError

log = logging.getLogger(__name__)

DEFAULT_MISSION = "paper_table2.toml"


# ---------------------------------------------------------------------- missions
def shipped_configs_dir() -> Path | None:
    """Where the example missions are: the installed package data, else the repo."""
    try:
        from importlib.resources import files

        # a namespace package: files() is a MultiplexedPath, whose members are real paths
        probe = files("gcs.configs") / DEFAULT_MISSION
        if probe.is_file():
            return Path(str(probe)).parent
    except (ModuleNotFoundError, TypeError):
        pass
    repo = Path(__file__).resolve().parents[1] / "configs"
    return repo if repo.is_dir() else None


def resolve_mission(name: str | Path | None) -> Path:
    """A mission path: as given if it exists, else by name among the shipped configs."""
    if name is None:
        name = DEFAULT_MISSION
    given = Path(name).expanduser()
    if given.is_file():
        return given
    shipped = shipped_configs_dir()
    if shipped is not None:
        for candidate in (shipped / given.name, shipped / f"{given.name}.toml"):
            if candidate.is_file():
                return candidate
    raise MissionError("no such mission file (looked here and among the shipped configs)", source=str(name))


# ---------------------------------------------------------------------- ports
def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_block(count: int, *, low: int = 0, high: int = 0, attempts: int = 200) -> int:
    """A base port such that ``base .. base + count - 1`` are all free UDP ports.

    Chosen below the kernel's ephemeral range: the simulator's vehicle sockets bind
    ephemeral ports after this check, and one landing in the block would take a
    vehicle's port from its agent (seen: MAVSDK BIND_ERROR).
    """
    import random

    if not (low and high):
        try:
            eph_low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            eph_low = 32768
        low, high = 10000, max(10000 + count + 100, eph_low)

    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(attempts):
        base = rng.randrange(low, high - count)
        socks = []
        try:
            for p in range(base, base + count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {count} free UDP ports found")


# ---------------------------------------------------------------------- processes
@dataclass
class _Proc:
    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen | None = None

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.log_path, "ab")
        fh.write(f"--- {time.strftime('%H:%M:%S')} {' '.join(self.argv)}\n".encode())
        fh.flush()
        self.popen = subprocess.Popen(self.argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        fh.close()

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def stop(self, timeout_s: float = 10.0, sig: int = signal.SIGTERM) -> int | None:
        p = self.popen
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        return p.returncode

    def kill(self) -> None:
        """SIGKILL: the process dies without any cleanup (a crash)."""
        p = self.popen
        if p is not None and p.poll() is None:
            p.kill()
            p.wait(5.0)


@dataclass
class LoopbackStack:
    """Daemon + simulator + agents as separate processes on free loopback ports.

    ``agent_groups`` splits the vehicles over agent processes (default: one process
    for all).  Use as a context manager: every process is stopped on exit, whatever
    happened.
    """

    mission_path: Path
    out_dir: Path
    count: int
    agent_groups: Sequence[Sequence[int]] | None = None
    sim_args: Sequence[str] = ()
    daemon_args: Sequence[str] = ()
    agent_args: Sequence[str] = ()
    python: str = sys.executable
    # The simulator stands in for autopilots that run on their own hardware, in real
    # time; on loopback it shares the cores with the stack, and starved it integrates
    # stale setpoints (at 250 vehicles on 2 cores: conflicts and exits).  So the
    # daemon and the agents run this much nicer than it (0: as they are).
    yield_to_sim: int = 5
    base_port: int = 0
    gcs_port: int = 0
    zenoh_port: int = 0
    procs: dict[str, _Proc] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        self.base_port = self.base_port or free_udp_block(self.count)
        self.gcs_port = self.gcs_port or free_udp_port()
        self.zenoh_port = self.zenoh_port or free_tcp_port()
        if self.agent_groups is None:
            self.agent_groups = [tuple(range(1, self.count + 1))]

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    @property
    def tlog_dir(self) -> Path:
        return self.out_dir / "tlogs"

    @property
    def data_dir(self) -> Path:
        return self.out_dir / "data"

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        return env

    def _cli(self, *args: str, nice: int = 0) -> list[str]:
        prefix = ["nice", "-n", str(nice)] if nice and shutil.which("nice") else []
        return [*prefix, self.python, "-m", "gcs.cli", "-v", *args]

    def _launch(self, name: str, argv: list[str]) -> _Proc:
        proc = _Proc(name, argv, self.out_dir / "logs" / f"{name}.log")
        proc.start(self._env())
        self.procs[name] = proc
        return proc

    # -------------------------------------------------------------- pieces
    def start_daemon(self) -> _Proc:
        return self._launch("gcs", self._cli(
            "gcs", "serve", "--data-dir", str(self.data_dir), "--tlog-dir", str(self.tlog_dir),
            "--zenoh-listen", self.endpoint, "--mavlink-port", str(self.gcs_port), *self.daemon_args,
            nice=self.yield_to_sim,
        ))

    def start_sim(self) -> _Proc:
        return self._launch("sim", self._cli(
            "sim", "spawn", "-n", str(self.count), "--mission", str(self.mission_path),
            "--base-port", str(self.base_port), "--gcs-port", str(self.gcs_port), *self.sim_args,
        ))

    @staticmethod
    def group_name(group: Sequence[int]) -> str:
        ids = sorted(group)
        return f"agents-{ids[0]}" if len(ids) == 1 else f"agents-{ids[0]}-{ids[-1]}"

    def agent_command(self, group: Sequence[int]) -> list[str]:
        ids = ",".join(str(i) for i in sorted(group))
        return self._cli(
            "agent", "run", "--sysids", ids, "--base-port", str(self.base_port), "--zenoh", self.endpoint,
            *self.agent_args, nice=self.yield_to_sim,
        )

    def start_agents(self) -> list[_Proc]:
        return [self._launch(self.group_name(g), self.agent_command(g)) for g in self.agent_groups]

    def start(self) -> "LoopbackStack":
        for sub in ("data", "tlogs", "logs"):
            shutil.rmtree(self.out_dir / sub, ignore_errors=True)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.start_daemon()
        self.start_sim()
        self.start_agents()
        return self

    def stop(self) -> None:
        """Agents first (vehicles then fail safe), then simulator, then daemon."""
        order = [n for n in self.procs if n.startswith("agents")] + ["sim", "gcs"]
        for name in order:
            proc = self.procs.get(name)
            if proc is not None:
                proc.stop(timeout_s=10.0 + self.count / 10)

    def __enter__(self) -> "LoopbackStack":
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *_: Any) -> None:
        self.stop()

    def dead(self) -> list[str]:
        """Names of processes that exited although nobody stopped them."""
        return [n for n, p in self.procs.items() if p.popen is not None and p.popen.poll() is not None]

    # -------------------------------------------------------------- client side
    def client(self, timeout_s: float = 30.0):
        """A :class:`gcs.client.GcsClient` once the daemon answers status queries."""
        from gcs.client import GcsClient, GcsUnreachable

        deadline = time.monotonic() + timeout_s
        last: Exception | None = None
        while time.monotonic() < deadline:
            if "gcs" in self.procs and not self.procs["gcs"].running:
                raise RuntimeError(f"the GCS daemon exited; see {self.procs['gcs'].log_path}")
            try:
                client = GcsClient.connect(self.endpoint)
            except GcsUnreachable as err:
                last = err
                time.sleep(0.3)
                continue
            try:
                client.status(timeout_s=2.0)
                return client
            except GcsUnreachable as err:
                last = err
                client.close()
                time.sleep(0.3)
        raise RuntimeError(f"the GCS daemon did not answer within {timeout_s:.0f} s: {last}")

    def wait_agents_up(self, client, count: int | None = None, timeout_s: float = 90.0) -> dict[str, Any]:
        """Poll the status until ``count`` vehicles are up (agents alive, telemetry heard)."""
        count = self.count if count is None else count
        deadline = time.monotonic() + timeout_s
        status: dict[str, Any] = {}
        while time.monotonic() < deadline:
            bad = self.dead()
            if bad:
                raise RuntimeError(f"process(es) {bad} exited; see {self.out_dir / 'logs'}")
            status = client.status()
            if status.get("vehicles_up", 0) >= count:
                return status
            time.sleep(0.3)
        raise RuntimeError(f"only {status.get('vehicles_up', 0)} of {count} vehicles came up within {timeout_s:.0f} s")


# ---------------------------------------------------------------------- the demo
RESULT_ROWS = (
    ("completed", "completed"),
    ("pass_through_time_s", "pass-through time [s]"),
    ("min_separation_m", "min separation [m]"),
    ("conflicts", "conflicts (< 2 r_p)"),
    ("min_boundary_clearance_m", "min boundary clearance [m]"),
    ("tube_exits", "tube exits"),
)


def result_table(result: dict[str, Any], flown: dict[str, Any] | None = None, r_p: float | None = None) -> str:
    """The result as a plain-text table (daemon monitor; telemetry replay alongside)."""
    def fmt(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v)

    head = ("metric", "GCS monitor", "tlog replay") if flown is not None else ("metric", "GCS monitor")
    rows = [head]
    for key, label in RESULT_ROWS:
        row = [label, fmt(result.get(key))]
        if flown is not None:
            row.append(fmt(flown.get(key)))
        rows.append(tuple(row))
    widths = [max(len(r[c]) for r in rows) for c in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    if r_p is not None:
        lines.append(f"(vehicle radius r_p = {r_p:g} m; a conflict is two centres closer than 2 r_p = {2 * r_p:g} m)")
    return "\n".join(lines)


def passed(result: dict[str, Any] | None) -> bool:
    """The demo's success criterion: completed, no conflict, no tube exit."""
    return bool(result) and bool(result.get("completed")) and result.get("conflicts") == 0 and result.get("tube_exits") == 0


def write_figures(out_dir: Path, mission, plan, tracks, *, t0: float, t1: float | None) -> tuple[list[Path], dict[str, Any] | None]:
    """Tube figure plus the swarm figures of the flown passage; returns paths and metrics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gcs.figures.tube import draw_tube
    from planner.tube import Tube

    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    tube = Tube.from_dict(plan.tube)
    fig, ax = plt.subplots(figsize=(8.0, 6.0), dpi=110)
    draw_tube(ax, tube, mission)
    starts = [vp.start_xy for vp in plan.vehicles]
    ax.plot([s[0] for s in starts], [s[1] for s in starts], "k.", markersize=4, label="start positions")
    ax.set_title(f"{plan.mission_id}: tube (length {tube.length:.2f} m, min radius {tube.min_radius:.2f} m)", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    path = fig_dir / "tube.png"
    fig.savefig(path)
    plt.close(fig)
    paths.append(path)
    flown_metrics = None
    if tracks:
        from gcs.figures.swarm import write_swarm_figures
        from gcs.flight_log import flown_passage

        result = flown_passage(plan, tracks, t0=t0, t1=t1)
        paths += write_swarm_figures(result, fig_dir, mission)
        flown_metrics = result.metrics
    return paths, flown_metrics


@dataclass(frozen=True)
class DemoSettings:
    mission: Path
    out_dir: Path = Path("columba-demo")
    timeout_s: float = 300.0
    land_wait_s: float = 15.0
    figures: bool = True
    agent_groups: Sequence[Sequence[int]] | None = None


def run_demo(settings: DemoSettings, *, echo: Callable[[str], None] = print) -> int:
    """Fly ``settings.mission`` on loopback; 0 iff completed with no conflict and no exit."""
    from gcs.client import GcsError
    from planner.mission import load_mission

    mission = load_mission(settings.mission)
    out = Path(settings.out_dir)
    count = mission.swarm.count
    echo(f"columba demo: {mission.id} ({count} vehicles) -> {out}")
    stack = LoopbackStack(settings.mission, out, count, agent_groups=settings.agent_groups)
    result: dict[str, Any] | None = None
    status: dict[str, Any] = {}
    with stack:
        client = stack.client()
        try:
            echo(f"  daemon on {stack.endpoint}, vehicles on UDP {stack.base_port}..{stack.base_port + count - 1}, "
                 f"GCS stream on UDP {stack.gcs_port}")
            reply = client.upload(settings.mission)
            if not reply.ok:
                echo(f"columba demo: upload refused: {reply.error}")
                return 2
            plan = client.plan()
            echo(f"  planned: tube {reply.summary.get('tube_length_m')} m, {reply.summary.get('levels')} hierarchy levels")
            stack.wait_agents_up(client, count)
            echo(f"  {count} agents up; starting")
            ack = client.command("start", mission.id)
            if not ack.get("ok", False):
                echo(f"columba demo: start refused: {ack}")
                return 1
            last_print = [0.0]

            def progress(st: dict[str, Any]) -> None:
                now = time.monotonic()
                if now - last_print[0] >= 2.0:
                    last_print[0] = now
                    mon = st.get("monitor") or {}
                    done = sum(1 for v in st.get("vehicles", []) if v.get("finished"))
                    echo(f"  {st.get('phase')}: {done}/{count} past the finish, up {st.get('vehicles_up')}, "
                         f"min sep {mon.get('min_separation_m')}, conflicts {mon.get('conflicts')}, "
                         f"exits {mon.get('tube_exits')}")

            status = client.wait(mission.id, timeout_s=settings.timeout_s, on_status=progress)
            result = status.get("result")
            if settings.land_wait_s > 0:
                deadline = time.monotonic() + settings.land_wait_s
                while time.monotonic() < deadline:
                    st = client.status()
                    if all(v.get("armed") is False for v in st.get("vehicles", [])):
                        break
                    time.sleep(0.5)
        except (GcsError, TimeoutError, RuntimeError) as err:
            echo(f"columba demo: {err}")
            return 1
        finally:
            client.close()
    # Everything is stopped: the tlogs are complete.
    echo("")
    flown = None
    if settings.figures and result is not None:
        from gcs.flight_log import read_tlogs

        try:
            tracks = read_tlogs(stack.tlog_dir)
            started = status.get("started_at") or (result.get("started_at") if result else None)
            t0 = float(started) if started else 0.0
            # a second past the verdict: the monitor's clock and the tlog stamps differ by
            # a few ms, and the last crossing must be inside the replay
            t1 = t0 + float(result["elapsed_s"]) + 1.0 if result.get("elapsed_s") else None
            paths, flown = write_figures(out, mission, plan, tracks, t0=t0, t1=t1)
            echo("figures: " + ", ".join(str(p) for p in paths))
        except Exception as err:  # figures are a report, not the verdict
            log.exception("figures failed")
            echo(f"figures: not written ({err})")
    if result is None:
        echo(f"columba demo: no result (phase {status.get('phase')})")
        return 1
    r_p = plan.controller.get("r_p") if plan else None
    echo(result_table(result, flown, r_p))
    (out / "result.json").write_text(json.dumps({"result": result, "tlog_replay": flown}, indent=1, default=str))
    tlogs = sorted(stack.tlog_dir.glob("*.tlog"))
    echo(f"tlogs: {len(tlogs)} files in {stack.tlog_dir}")
    ok = passed(result)
    echo(f"columba demo: {'PASSED' if ok else 'FAILED'} ({status.get('phase')})")
    return 0 if ok else 1
