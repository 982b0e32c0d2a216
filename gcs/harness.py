"""The loopback harness: the whole stack as real processes on free ports of 127.0.0.1.

:class:`LoopbackStack` starts and always stops the GCS daemon (``columba gcs serve``),
the simulated vehicles (``columba sim spawn``) and the agents (``columba agent run``, all
vehicles in one process or in groups), with every log in ``<out>/logs``.  The demo, the
end-to-end tests and the benchmarks all drive this one class.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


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
        return [*prefix, self.python, "-m", "columba.gcs.cli", "-v", *args]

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

    def start_sim(self) -> _Proc:
        return self._launch("sim", self._cli(
            "sim", "spawn", "-n", str(self.count), "--plan", str(self.plan_path),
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
        self.upload_and_save_plan()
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
