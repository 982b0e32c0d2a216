"""The loopback harness: the whole stack as real processes on free ports of 127.0.0.1.

:class:`LoopbackStack` starts and always stops the GCS daemon (``columba gcs serve``),
the simulated vehicles (``columba sim spawn``) and the agents (``columba agent run``, all
vehicles in one process or in groups), with every log in ``<out>/logs``.  The demo, the
end-to-end tests and the benchmarks all drive this one class.

For fault injection (``benchmarks/faults.py``, ``tests/e2e/test_faults.py``) it also
signals one vehicle's agent process (:meth:`LoopbackStack.signal_agent`: SIGSTOP,
SIGKILL), kills the daemon and restarts it on the same data directory
(:meth:`LoopbackStack.restart_daemon`), and with ``router=True`` runs the Zenoh router as
a process of its own (a Python session in router mode; the daemon and the agents are its
clients) that :meth:`LoopbackStack.restart_router` kills and starts again on the same
port.  :class:`StatusWatch` polls the daemon's status in the background and keeps the
slowest reply; :func:`store_problems` checks that the store and the tlogs kept a flown
mission.

Security is on as it is by default (:mod:`columba.gcs.security`): the stack generates the
credentials in ``<out>/data/security`` before anything starts, the router requires them,
and the agents and every client of the stack use them; ``secure=False`` is the lab-bench
shortcut (``--insecure`` everywhere).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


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
    vehicle's port from its agent.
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
        if _udp_free(range(base, base + count)):
            return base
    raise RuntimeError(f"no block of {count} free UDP ports found")


def _udp_free(ports) -> bool:
    """Whether every one of ``ports`` can be bound on 127.0.0.1 (UDP) right now."""
    socks = []
    try:
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", p))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


class UploadRefused(RuntimeError):
    """The daemon refused the stack's mission (its reply's error is the message)."""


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
            p.send_signal(signal.SIGCONT)  # a SIGSTOPped process acts on it only once resumed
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

    def signal(self, sig: int) -> None:
        """Send ``sig`` (e.g. SIGSTOP: the process hangs, its sockets stay open)."""
        if self.popen is not None and self.popen.poll() is None:
            self.popen.send_signal(sig)


# A Zenoh router as a process of its own: a Python session in router mode (the stock
# zenohd is not on PyPI), listening on argv[1] until SIGTERM/SIGINT; with argv[2] (a
# security directory) and argv[3] (the key prefix) it requires Columba's credentials and
# applies its access control, as a deployment's zenohd does with router.json5.
_ROUTER_SCRIPT = """
import signal, sys, threading
from columba.gcs.zenoh_session import ZenohSettings, open_session
settings = ZenohSettings(mode="router", listen=[sys.argv[1]])
if len(sys.argv) > 2:
    from columba.gcs.security import ensure_security_files, secured_router
    settings = secured_router(settings, ensure_security_files(sys.argv[2], sys.argv[3]), sys.argv[3])
session = open_session(settings)
print("zenoh router listening on", sys.argv[1], flush=True)
stop = threading.Event()
for sig in (signal.SIGTERM, signal.SIGINT):
    signal.signal(sig, lambda *_: stop.set())
stop.wait()
session.close()
"""


def free_udp_blocks(sizes: Sequence[int], stride: int, *, attempts: int = 200) -> int:
    """A base port such that ``base + k * stride .. + sizes[k] - 1`` are free for every k
    (one MAVLink network's port block each, :mod:`columba.planner.mission.ids`)."""
    if len(sizes) == 1:
        return free_udp_block(sizes[0])
    top = (len(sizes) - 1) * stride + max(sizes)
    try:  # below the ephemeral range, as free_udp_block
        eph_low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        eph_low = 32768
    if eph_low - top <= 10000 + sizes[0]:
        raise RuntimeError(f"{len(sizes)} port blocks {stride} apart do not fit below the ephemeral ports ({eph_low})")
    for _ in range(attempts):
        base = free_udp_block(sizes[0], low=10000, high=eph_low - top)
        if _udp_free([p for k, size in enumerate(sizes) for p in range(base + k * stride, base + k * stride + size)]):
            return base
    raise RuntimeError(f"no {len(sizes)} blocks of free UDP ports {stride} apart found")


@dataclass
class LoopbackStack:
    """Daemon + simulator + agents as separate processes on free loopback ports.

    ``agent_groups`` splits the vehicles over agent processes (default: one process
    for all).  ``router=True`` runs the Zenoh router as a separate process that the
    daemon and the agents connect to as clients (default: the daemon is the router).
    Use as a context manager: every process is stopped on exit, whatever happened.
    """

    mission_path: Path
    out_dir: Path
    count: int
    agent_groups: Sequence[Sequence[int]] | None = None
    sim_args: Sequence[str] = ()
    daemon_args: Sequence[str] = ()
    agent_args: Sequence[str] = ()
    # more options for the agent process flying a given sysid (e.g. a fault to inject there)
    agent_args_for: dict[int, Sequence[str]] = field(default_factory=dict)
    python: str = sys.executable
    # The simulator stands in for autopilots that run on their own hardware, in real
    # time; on loopback it shares the cores with the stack, and starved it integrates
    # stale setpoints (at 250 vehicles on 2 cores: conflicts and exits).  So the
    # daemon and the agents run this much nicer than it (0: as they are).
    yield_to_sim: int = 5
    base_port: int = 0
    gcs_port: int = 0
    zenoh_port: int = 0
    router: bool = False
    secure: bool = True  # False: the lab-bench shortcut (--insecure everywhere)
    prefix: str = "columba"
    web: bool = False  # the daemon's live web view on web_port (a free one); off: --no-web
    web_port: int = 0
    # vehicles per MAVLink network and the port stride between networks (planner/mission/ids.py):
    # more than network_size vehicles are one simulator process per network ("sim", "sim-1", ...)
    network_size: int = 254
    network_stride: int = 1000
    procs: dict[str, _Proc] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        from columba.planner.mission.ids import network_vids, networks

        self.networks = networks(self.count, self.network_size)
        sizes = [len(network_vids(k, self.count, self.network_size)) for k in range(self.networks)]
        self.base_port = self.base_port or free_udp_blocks(sizes, self.network_stride)
        self.gcs_port = self.gcs_port or (free_udp_port() if self.networks == 1
                                          else free_udp_blocks([1] * self.networks, self.network_stride))
        self.zenoh_port = self.zenoh_port or free_tcp_port()
        if self.web:
            self.web_port = self.web_port or free_tcp_port()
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

    @property
    def security_dir(self) -> Path:
        return self.data_dir / "security"

    @property
    def credentials_path(self) -> Path:
        from columba.gcs.security import CREDENTIALS_FILE

        return self.security_dir / CREDENTIALS_FILE

    def ensure_credentials(self) -> None:
        """Generate the stack's credentials (as the daemon's first start would; also for
        an insecure stack, whose GCS still signs)."""
        from columba.gcs.security import ensure_security_files

        ensure_security_files(self.security_dir, self.prefix, max(254, self.count))

    def client_options(self) -> dict[str, Any]:
        """How a client of this stack authenticates: ``GcsClient.connect(endpoint, **options)``
        (insecure: no Zenoh credentials, the GCS's signatures still checked)."""
        return {"credentials": self.credentials_path, "insecure": not self.secure}

    def _security_args(self) -> list[str]:
        return ["--credentials", str(self.credentials_path), *([] if self.secure else ["--insecure"])]

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        return env

    def _cli(self, *args: str, nice: int = 0) -> list[str]:
        prefix = ["nice", "-n", str(nice)] if nice and shutil.which("nice") else []
        return [*prefix, self.python, "-m", "columba.gcs.cli", "-v", *args]

    def _launch(self, name: str, argv: list[str]) -> _Proc:
        proc = _Proc(name, argv, self.out_dir / "logs" / f"{name}.log")
        proc.start(self._env())
        self.procs[name] = proc
        return proc

    # -------------------------------------------------------------- pieces
    def start_router(self) -> _Proc:
        """The separate Zenoh router (``router=True``) on ``endpoint``; returns once it listens."""
        security = [str(self.security_dir), self.prefix] if self.secure else []
        proc = self._launch("router", [self.python, "-c", _ROUTER_SCRIPT, self.endpoint, *security])
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            if not proc.running:
                raise RuntimeError(f"the Zenoh router exited; see {proc.log_path}")
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                if s.connect_ex(("127.0.0.1", self.zenoh_port)) == 0:
                    return proc
            time.sleep(0.1)
        raise RuntimeError(f"the Zenoh router did not listen on {self.endpoint} within 20 s")

    def restart_router(self, down_s: float = 1.0) -> None:
        """Kill the router (SIGKILL), leave the network without it ``down_s``, start it again."""
        self.procs["router"].kill()
        time.sleep(down_s)
        self.start_router()

    def start_daemon(self) -> _Proc:
        zenoh = (["--zenoh-mode", "client", "--zenoh-connect", self.endpoint] if self.router
                 else ["--zenoh-listen", self.endpoint])
        return self._launch("gcs", self._cli(
            "gcs", "serve", "--data-dir", str(self.data_dir), "--tlog-dir", str(self.tlog_dir),
            *zenoh, "--mavlink-port", str(self.gcs_port), *([] if self.secure else ["--insecure"]),
            *self._network_args(), "--networks", str(self.networks), "--agents", str(max(254, self.count)),
            *(["--web-port", str(self.web_port)] if self.web else ["--no-web"]),
            *self.daemon_args,
            nice=self.yield_to_sim,
        ))

    def restart_daemon(self, down_s: float = 0.0) -> _Proc:
        """``kill -9`` the daemon, wait ``down_s``, start it again on the same data directory."""
        self.procs["gcs"].kill()
        (self.data_dir / "web.json").unlink(missing_ok=True)  # its web view's token dies with it
        time.sleep(down_s)
        return self.start_daemon()

    @property
    def web_url(self) -> str:
        return f"http://127.0.0.1:{self.web_port}/"

    def web_token(self, timeout_s: float = 30.0) -> str:
        """The operator token of the daemon's web view (from ``<data_dir>/web.json``, written
        once it listens; a restarted daemon has a new one)."""
        import json

        path = self.data_dir / "web.json"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                info = json.loads(path.read_text(encoding="utf-8"))
                if info.get("url") == self.web_url:
                    return str(info["token"])
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.1)
        raise RuntimeError(f"the daemon's web view did not come up on {self.web_url} within {timeout_s:g} s")

    @property
    def plan_path(self) -> Path:
        return self.out_dir / "plan.json"

    def upload_and_save_plan(self) -> None:
        """Upload the mission to the daemon and keep its plan message in ``plan_path``.

        The simulator places the vehicles at that plan's start positions; re-uploading
        the same file later (as a flight does) is idempotent.
        """
        client = self.client()
        try:
            reply = client.upload(self.mission_path)
            if not reply.ok:
                raise UploadRefused(reply.error or "refused")
            self.plan_path.write_text(client.plan().model_dump_json(), encoding="utf-8")
        finally:
            client.close()

    def _network_args(self) -> list[str]:
        return ["--network-size", str(self.network_size), "--network-stride", str(self.network_stride)]

    @staticmethod
    def sim_name(network: int) -> str:
        return "sim" if network == 0 else f"sim-{network}"

    def start_sim(self) -> _Proc:
        """The simulator: one process per MAVLink network (``sim``, ``sim-1``, ...); returns network 0's."""
        procs = [self._launch(self.sim_name(k), self._cli(
            "sim", "spawn", "-n", str(self.count), "--plan", str(self.plan_path),
            "--base-port", str(self.base_port), "--gcs-port", str(self.gcs_port), *self.sim_args,
            *(self._network_args() + ["--network", str(k)] if self.networks > 1 else []),
        )) for k in range(self.networks)]
        return procs[0]

    @staticmethod
    def group_name(group: Sequence[int]) -> str:
        ids = sorted(group)
        return f"agents-{ids[0]}" if len(ids) == 1 else f"agents-{ids[0]}-{ids[-1]}"

    def agent_command(self, group: Sequence[int]) -> list[str]:
        ids = ",".join(str(i) for i in sorted(group))
        extra = [a for sysid in sorted(group) for a in self.agent_args_for.get(sysid, ())]
        return self._cli(
            "agent", "run", "--sysids", ids, "--base-port", str(self.base_port), "--zenoh", self.endpoint,
            *(self._network_args() if self.networks > 1 else []),
            *self._security_args(), *self.agent_args, *extra, nice=self.yield_to_sim,
        )

    def start_agents(self) -> list[_Proc]:
        return [self._launch(self.group_name(g), self.agent_command(g)) for g in self.agent_groups]

    def agent_proc(self, sysid: int) -> _Proc:
        """The agent process flying ``sysid``."""
        for group in self.agent_groups or ():
            if sysid in group:
                return self.procs[self.group_name(group)]
        raise KeyError(f"no agent group flies vehicle {sysid}")

    def signal_agent(self, sysid: int, sig: int) -> None:
        """Send ``sig`` to the agent process of ``sysid`` (give it a group of its own to
        hit that vehicle alone); SIGKILL also reaps it."""
        proc = self.agent_proc(sysid)
        if sig == signal.SIGKILL:
            proc.kill()
        else:
            proc.signal(sig)

    def start_service(self) -> "LoopbackStack":
        """The ground side: (the router,) the daemon, the mission uploaded, its plan saved."""
        for sub in ("data", "tlogs", "logs"):
            shutil.rmtree(self.out_dir / sub, ignore_errors=True)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.ensure_credentials()
        if self.router:
            self.start_router()
        self.start_daemon()
        self.upload_and_save_plan()
        return self

    def start_vehicles(self) -> "LoopbackStack":
        """The simulator on the saved plan, and the agents."""
        self.start_sim()
        self.start_agents()
        return self

    def start(self) -> "LoopbackStack":
        return self.start_service().start_vehicles()

    def plan(self):  # -> columba.gcs.protocol.SwarmPlan
        """The plan message saved by :meth:`upload_and_save_plan`."""
        from columba.gcs.protocol import SwarmPlan

        return SwarmPlan.model_validate_json(self.plan_path.read_text(encoding="utf-8"))

    def stop(self) -> None:
        """Agents first (vehicles then fail safe), then simulator, then daemon."""
        order = ([n for n in self.procs if n.startswith("agents")] + [n for n in self.procs if n.startswith("sim")]
                 + ["gcs", "router"])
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

    close = stop  # contextlib.closing

    def dead(self) -> list[str]:
        """Names of processes that exited although nobody stopped them."""
        return [n for n, p in self.procs.items() if p.popen is not None and p.popen.poll() is not None]

    # -------------------------------------------------------------- client side
    def client(self, timeout_s: float = 30.0):
        """A :class:`columba.gcs.client.GcsClient` once the daemon answers status queries."""
        from columba.gcs.client import GcsClient, GcsUnreachable

        deadline = time.monotonic() + timeout_s
        last: Exception | None = None
        while time.monotonic() < deadline:
            if "gcs" in self.procs and not self.procs["gcs"].running:
                raise RuntimeError(f"the GCS daemon exited; see {self.procs['gcs'].log_path}")
            try:
                client = GcsClient.connect(self.endpoint, **self.client_options())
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


# ---------------------------------------------------------------------- observers
class StatusWatch:
    """Polls the daemon's ``mission/status`` in the background and times every reply.

    Its own Zenoh client on ``endpoint``; a query every ``poll_s``, waiting up to
    ``timeout_s`` (an unanswered query counts as ``timeout_s``).  Inside
    :meth:`outage` (a daemon or router deliberately down, and ``grace_s`` after it ends,
    while sessions reconnect) queries are still made but timed separately: ``worst_s``
    is the slowest reply outside those windows, ``outage_worst_s`` inside them.
    ``latest`` is the last status answered.  Use as a context manager.
    """

    def __init__(self, endpoint: str, *, poll_s: float = 0.25, timeout_s: float = 5.0, grace_s: float = 5.0,
                 client_options: dict[str, Any] | None = None) -> None:
        self.endpoint = endpoint
        self.client_options = dict(client_options or {})  # GcsClient.connect's credentials
        self.poll_s = poll_s
        self.timeout_s = timeout_s
        self.grace_s = grace_s
        self.samples: list[tuple[float, float, bool]] = []  # (monotonic start, seconds, answered)
        self.excused: list[tuple[float, float]] = []  # outage windows [monotonic s]
        self.latest: dict[str, Any] | None = None
        self._open_outage: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def __enter__(self) -> "StatusWatch":
        self.start()
        return self

    def __exit__(self, *_: Any) -> None:
        self.stop()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="status-watch", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.timeout_s + 5.0)

    @contextlib.contextmanager
    def outage(self) -> Iterator[None]:
        """Mark the block as a deliberate outage (plus ``grace_s`` after it)."""
        start = time.monotonic()
        with self._lock:
            self._open_outage = start
        try:
            yield
        finally:
            with self._lock:
                self._open_outage = None
                self.excused.append((start, time.monotonic() + self.grace_s))

    def _excused(self, t0: float, t1: float) -> bool:
        with self._lock:
            if self._open_outage is not None and t1 >= self._open_outage:
                return True
            return any(a <= t1 and t0 <= b for a, b in self.excused)

    def _run(self) -> None:
        from columba.gcs.client import GcsClient, GcsError

        client = None
        while not self._stop.is_set():
            t0 = time.monotonic()
            answered = False
            try:
                if client is None:
                    client = GcsClient.connect(self.endpoint, **self.client_options)
                self.latest = client.status(timeout_s=self.timeout_s)
                answered = True
            except GcsError:
                pass
            except Exception:  # the session itself failed (router gone at open): retry
                if client is not None:
                    with contextlib.suppress(Exception):
                        client.close()
                client = None
            t1 = time.monotonic()
            with self._lock:
                self.samples.append((t0, t1 - t0 if answered else max(t1 - t0, self.timeout_s), answered))
            self._stop.wait(max(0.0, self.poll_s - (t1 - t0)))
        if client is not None:
            with contextlib.suppress(Exception):
                client.close()

    def _split(self) -> tuple[list[tuple[float, float, bool]], list[tuple[float, float, bool]]]:
        with self._lock:
            samples = list(self.samples)
        inside = [s for s in samples if self._excused(s[0], s[0] + s[1])]
        outside = [s for s in samples if not self._excused(s[0], s[0] + s[1])]
        return outside, inside

    @property
    def worst_s(self) -> float:
        """The slowest status reply outside outages [s] (nan: none made)."""
        outside, _ = self._split()
        return max((s[1] for s in outside), default=math.nan)

    @property
    def outage_worst_s(self) -> float:
        _, inside = self._split()
        return max((s[1] for s in inside), default=math.nan)

    @property
    def unanswered(self) -> int:
        """Queries outside outages that got no reply within ``timeout_s``."""
        outside, _ = self._split()
        return sum(1 for s in outside if not s[2])

    @property
    def queries(self) -> int:
        return len(self.samples)


def store_problems(data_dir: Path, mission_id: str, sysids: Sequence[int], tlog_dir: Path | None = None) -> list[str]:
    """What the store and the tlogs lost of a flown mission (empty: nothing).

    The SQLite store in ``data_dir`` must still hold the mission with its plan, its
    start command, a final phase with its result (and the monitor's metrics), and
    ``tlog_dir`` (default ``data_dir/tlogs``) a non-empty ``.tlog`` per vehicle.
    Open it only once the daemon has stopped or between its writes (SQLite WAL: reading
    alongside a running daemon is safe too).
    """
    from columba.gcs.daemon.phases import FINAL
    from columba.gcs.daemon.store import Store
    from columba.gcs.daemon.tlog import tlog_name

    problems: list[str] = []
    db = Path(data_dir) / "gcs.sqlite3"
    if not db.is_file():
        return [f"no store at {db}"]
    store = Store(db)
    try:
        rec = store.mission(mission_id)
        if rec is None:
            return [f"mission {mission_id!r} not in the store"]
        if store.plan(mission_id) is None:
            problems.append("no plan stored")
        commands = [c.command for c in store.commands(mission_id)]
        if "start" not in commands:
            problems.append(f"no start command logged (commands: {commands})")
        if rec.phase not in FINAL:
            problems.append(f"phase {rec.phase!r} is not final")
        if rec.result is None:
            problems.append("no result stored")
        if rec.metrics is None:
            problems.append("no metrics stored")
        if rec.started_at is None:
            problems.append("no start time stored")
    finally:
        store.close()
    tlogs = Path(tlog_dir) if tlog_dir is not None else Path(data_dir) / "tlogs"
    for sysid in sysids:
        path = tlogs / tlog_name(sysid)
        if not path.is_file() or path.stat().st_size == 0:
            problems.append(f"no tlog for vehicle {sysid} ({path.name})")
    return problems


# ---------------------------------------------------------------------- flights under a fault
HOLD_MODE = 0x03040000  # PX4 AUTO.LOITER (main 4, sub 3), the offboard-loss failsafe
LANDED_ALTITUDE_M = 0.3


def middle_follower(plan) -> int:
    """A vehicle that leads nobody, in the middle of the swarm (the median such sysid)."""
    leaders = {le for v in plan.vehicles for le in v.leaders}
    leaves = sorted(v.sysid for v in plan.vehicles if v.sysid not in leaders) or sorted(v.sysid for v in plan.vehicles)
    return leaves[len(leaves) // 2]


def first_level_leader(plan) -> int:
    """The first-level leader (level 1) with the most followers (then the lowest sysid)."""
    first = [v.sysid for v in plan.vehicles if v.level == 1]
    if not first:
        raise ValueError("the plan's hierarchy has no first-level leader")
    followers = {i: sum(i in v.leaders for v in plan.vehicles) for i in first}
    return min(first, key=lambda i: (-followers[i], i))


@dataclass
class FaultFlight:
    """What one flight under a fault showed (see :func:`fly_under_fault`)."""

    mission_id: str
    sysids: list[int]
    fault_note: str = ""  # what was done, and when (s after the start command)
    final: dict[str, Any] = field(default_factory=dict)  # the status at the verdict
    settled: dict[str, Any] = field(default_factory=dict)  # the status once the vehicles settled
    end_state: dict[str, list[int]] = field(default_factory=dict)  # landed / holding / flying -> sysids
    status_worst_s: float = math.nan
    status_outage_worst_s: float = math.nan
    status_unanswered: int = 0
    status_queries: int = 0
    store_problems: list[str] = field(default_factory=list)
    error: str | None = None  # the flight itself broke (a timeout, a process died)
    # seconds from the call to: every agent up, the start command, the verdict, the
    # vehicles settled, the stack stopped (where the time of a flight goes)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def result(self) -> dict[str, Any]:
        return dict(self.final.get("result") or {})

    @property
    def phase(self) -> str | None:
        return self.final.get("phase")


def vehicle_end_state(status: dict[str, Any]) -> dict[str, list[int]]:
    """Each vehicle landed (disarmed, or on the ground), holding (PX4 hold) or still flying."""
    out: dict[str, list[int]] = {"landed": [], "holding": [], "flying": []}
    for v in status.get("vehicles", []):
        alt = v.get("altitude_m")
        if v.get("armed") is False or (alt is not None and alt < LANDED_ALTITUDE_M):
            out["landed"].append(v["sysid"])
        elif v.get("custom_mode") == HOLD_MODE:
            out["holding"].append(v["sysid"])
        else:
            out["flying"].append(v["sysid"])
    return out


def fly_under_fault(
    stack: LoopbackStack,
    fault: Any = None,
    *,
    trigger_progress: float = 0.15,
    timeout_s: float = 240.0,
    settle_s: float = 30.0,
    status_poll_s: float = 0.25,
) -> FaultFlight:
    """Fly the started stack's mission once with ``fault`` injected mid-flight.

    ``stack`` has its service and vehicles started.  Waits for every agent, starts the
    mission with a :class:`StatusWatch` running, and once the swarm's mean progress along
    the tube has grown by ``trigger_progress`` (of the tube's length) calls
    ``fault(stack, watch)`` (which returns a note of what it did; a deliberate outage is
    done inside ``watch.outage()``); then waits for the verdict (``timeout_s``), for every
    vehicle to land (or to hold, up to ``settle_s``), stops the stack and checks the
    store.  Never raises for what the flight did: a broken flight is ``error``.
    """
    from columba.gcs.client import TERMINAL_PHASES, GcsError

    plan = stack.plan()
    flight = FaultFlight(mission_id=plan.mission_id, sysids=sorted(v.sysid for v in plan.vehicles))
    watch = StatusWatch(stack.endpoint, poll_s=status_poll_s, client_options=stack.client_options())
    client = None
    t0 = time.monotonic()

    def mark(what: str) -> None:
        flight.timings[what] = round(time.monotonic() - t0, 2)

    try:
        client = stack.client(timeout_s=60.0)
        stack.wait_agents_up(client, timeout_s=120.0 + stack.count)
        mark("up")
        watch.start()
        ack = client.command("start", plan.mission_id)
        if not ack.get("ok"):
            raise RuntimeError(f"start refused: {ack}")
        t_start = time.monotonic()
        mark("start")

        def mean_progress(st: dict[str, Any]) -> float:
            vals = [v.get("progress") or 0.0 for v in st.get("vehicles", [])]
            return sum(vals) / len(vals) if vals else 0.0

        if fault is not None:
            base: float | None = None
            deadline = t_start + timeout_s
            while time.monotonic() < deadline:
                st = client.status()
                if st.get("phase") in TERMINAL_PHASES:
                    break
                p = mean_progress(st)
                if base is None and st.get("phase") == "flying":
                    base = p
                if base is not None and p - base >= trigger_progress:
                    break
                time.sleep(0.1)
            at = time.monotonic() - t_start
            note = fault(stack, watch) or ""
            flight.fault_note = f"{note} at {at:.1f} s".strip()
        remaining = max(10.0, timeout_s - (time.monotonic() - t_start))
        flight.final = client.wait(plan.mission_id, timeout_s=remaining, poll_s=0.3)
        mark("verdict")
        deadline = time.monotonic() + settle_s
        while True:
            try:
                st = client.status()
            except GcsError:
                st = None
            if st is not None:
                flight.settled = st
                flight.end_state = vehicle_end_state(st)
                if not flight.end_state["flying"] and not flight.end_state["holding"]:
                    break
            if time.monotonic() > deadline:
                break
            time.sleep(0.5)
        mark("settled")
        if flight.settled.get("result") and flight.settled.get("phase") in TERMINAL_PHASES:
            flight.final = {**flight.final, "result": flight.settled["result"], "phase": flight.settled["phase"]}
    except Exception as err:  # noqa: BLE001 -- reported in the row, the next row still runs
        flight.error = f"{type(err).__name__}: {err}"
    finally:
        watch.stop()
        if client is not None:
            with contextlib.suppress(Exception):
                client.close()
        stack.stop()
        mark("stopped")
        log.info("flight %s: %s", plan.mission_id, flight.timings)
    flight.status_worst_s = watch.worst_s
    flight.status_outage_worst_s = watch.outage_worst_s
    flight.status_unanswered = watch.unanswered
    flight.status_queries = watch.queries
    flight.store_problems = store_problems(stack.data_dir, plan.mission_id, flight.sysids, stack.tlog_dir)
    return flight
