"""Fixtures for the simulator tests: free UDP ports, a running simulator, a MAVLink client.

Everything is real: UDP sockets on 127.0.0.1, MAVLink 2 frames packed and parsed by
pymavlink.  Every simulator and socket a test opens is closed in a ``finally``.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from columba.gcs.harness import free_udp_block
from columba.vehicle_sim.config import SimConfig
from columba.vehicle_sim.server import SimServer


def free_port_range(count: int) -> int:
    """A base port such that ``count`` consecutive UDP ports are free right now (below
    the ephemeral range, where the simulator's own sockets cannot take one)."""
    return free_udp_block(count)


class MavClient:
    """A ground station / offboard client on one UDP port, speaking through pymavlink."""

    def __init__(self, port: int = 0, sysid: int = 255, compid: int = 190, signing_key: bytes | None = None,
                 link_id: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(("127.0.0.1", port))
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.sysid, self.compid = sysid, compid
        self.sent: list[bytes] = []

    def close(self) -> None:
        self.sock.close()

    # -- sending ------------------------------------------------------------------

    def send(self, msg: Any, to: tuple[str, int]) -> bytes:
        data = msg.pack(self.mav)
        self.sent.append(data)
        self.sock.sendto(data, to)
        return data

    def send_raw(self, data: bytes, to: tuple[str, int]) -> None:
        self.sock.sendto(data, to)

    def command_msg(self, target: int, command: int, *params: float) -> Any:
        p = list(params) + [0.0] * (7 - len(params))
        return mavlink.MAVLink_command_long_message(target, 1, command, 0, *p)

    def setpoint_msg(self, target: int, vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
                     pos: tuple[float, float, float] | None = None, type_mask: int | None = None,
                     frame: int = 1, yaw: float = 0.0) -> Any:
        if type_mask is None:
            type_mask = 0x0DF8 if pos is not None else 0x09C7
        x, y, z = pos if pos is not None else (math.nan, math.nan, math.nan)
        return mavlink.MAVLink_set_position_target_local_ned_message(
            0, target, 1, frame, type_mask, x, y, z, *vel, 0.0, 0.0, 0.0, yaw, 0.0)

    # -- receiving ------------------------------------------------------------------

    def drain(self) -> None:
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recv(65535)
        except BlockingIOError:
            pass
        finally:
            self.sock.setblocking(True)

    def messages(self, timeout_s: float) -> Iterator[Any]:
        """Decoded messages (rejecting bad CRCs/signatures) until ``timeout_s`` passes."""
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.sock.settimeout(left)
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, socket.timeout):
                return
            try:
                msgs = self.mav.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            for m in msgs:
                if m.get_type() != "BAD_DATA":
                    m._source_addr = addr
                    yield m

    def wait(self, kind: str, timeout_s: float = 3.0, sysid: int | None = None,
             cond: Callable[[Any], bool] | None = None) -> Any | None:
        for m in self.messages(timeout_s):
            if m.get_type() == kind and (sysid is None or m.get_srcSystem() == sysid) and (cond is None or cond(m)):
                return m
        return None

    def heartbeats(self, sysids: set[int], timeout_s: float) -> set[int]:
        """The systems heard heartbeating, as soon as all of ``sysids`` were (or at ``timeout_s``)."""
        seen: set[int] = set()
        for m in self.messages(timeout_s):
            if m.get_type() == "HEARTBEAT":
                seen.add(m.get_srcSystem())
                if sysids <= seen:
                    break
        return seen

    def command(self, to: tuple[str, int], target: int, command: int, *params: float, timeout_s: float = 2.0) -> int | None:
        """Send COMMAND_LONG, return the ACK's result (None: no ack)."""
        self.send(self.command_msg(target, command, *params), to)
        ack = self.wait("COMMAND_ACK", timeout_s, sysid=target, cond=lambda m: m.command == command)
        return None if ack is None else ack.result

    def stream_setpoints(self, to: tuple[str, int], target: int, duration_s: float, rate_hz: float = 20.0,
                         **kw: Any) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.send(self.setpoint_msg(target, **kw), to)
            time.sleep(1.0 / rate_hz)


@pytest.fixture
def make_sim() -> Iterator[Callable[..., SimServer]]:
    """Factory: a started simulator on free ports; stopped at teardown."""
    servers: list[SimServer] = []

    def factory(count: int = 1, **overrides: Any) -> SimServer:
        base = overrides.pop("base_port", None) or free_port_range(count)
        overrides.setdefault("gcs_port", None)
        sim = SimServer(SimConfig(count=count, base_port=base, **overrides))
        servers.append(sim)
        return sim.start()

    try:
        yield factory
    finally:
        for s in servers:
            s.stop()


@pytest.fixture
def make_client() -> Iterator[Callable[..., MavClient]]:
    clients: list[MavClient] = []

    def factory(**kw: Any) -> MavClient:
        c = MavClient(**kw)
        clients.append(c)
        return c

    try:
        yield factory
    finally:
        for c in clients:
            c.close()


def wait_until(pred: Callable[[], Any], timeout_s: float, period_s: float = 0.02) -> Any:
    """Poll ``pred`` until it returns something truthy (returned) or ``timeout_s`` passes
    (then its last value: callers assert it, naming what was not reached)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(period_s)
    return pred()


@pytest.fixture(name="wait_until")
def _wait_until_fixture() -> Callable[..., Any]:
    return wait_until


@pytest.fixture(name="free_ports")
def _free_ports_fixture() -> Callable[[int], int]:
    return free_port_range
