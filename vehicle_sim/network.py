"""UDP endpoints of the simulated vehicles, all served by one selector.

Each vehicle owns one non-blocking UDP socket.  It sends its stream to fixed
destinations (the offboard client's port, the ground station's port) and to every
peer that has recently sent it a valid MAVLink frame; replies (COMMAND_ACK, requested
messages) go to the source address of the request, as PX4 does.

A vehicle whose link is impaired (:mod:`columba.vehicle_sim.impairment`) has an
``ImpairedLink`` on its endpoint; datagrams its link delays wait in the network's delay
line (:meth:`Network.hold`), one heap for every endpoint, whose earliest due time bounds
the selector's timeout, so they leave (or are processed) on time without a thread.
"""

from __future__ import annotations

import errno
import heapq
import itertools
import selectors
import socket
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from columba.vehicle_sim.impairment import ImpairedLink

Address = tuple[str, int]

_RECV_BUFFER_BYTES = 1 << 20
_MAX_DATAGRAM = 65535


class UdpEndpoint:
    """One vehicle's socket with its default destinations and its live peers."""

    def __init__(self, index: int, bind: Address, destinations: Iterable[Address]) -> None:
        self.index = index  # 0-based vehicle index
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RECV_BUFFER_BYTES)
            sock.bind(bind)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self.sock = sock
        self.local_address: Address = sock.getsockname()[:2]
        self.destinations: tuple[Address, ...] = tuple(dict.fromkeys(destinations))
        self.peers: dict[Address, float] = {}  # address -> last time a valid frame came from it
        self._targets: tuple[Address, ...] = self.destinations
        self.link: ImpairedLink | None = None  # None: a perfect link

    def note_peer(self, address: Address, now: float) -> None:
        if address not in self.peers and address not in self.destinations:
            self.peers[address] = now
            self._targets = self.destinations + tuple(self.peers)
        else:
            self.peers[address] = now

    def expire_peers(self, now: float, timeout_s: float) -> None:
        stale = [a for a, t in self.peers.items() if now - t > timeout_s]
        if stale:
            for a in stale:
                del self.peers[a]
            self._targets = self.destinations + tuple(self.peers)

    @property
    def targets(self) -> tuple[Address, ...]:
        """Where telemetry goes: the fixed destinations and the live peers."""
        return self._targets

    def send(self, data: bytes, address: Address) -> bool:
        try:
            self.sock.sendto(data, address)
            return True
        except OSError:
            # ECONNREFUSED (an ICMP from a closed port), ENOBUFS, EAGAIN: UDP is lossy anyway
            return False

    def receive(self, limit: int = 64) -> Iterator[tuple[bytes, Address]]:
        """Datagrams waiting on the socket (at most ``limit``, so one vehicle cannot starve the rest).

        Reading stops at ``limit`` or when the socket is empty -- which takes one more
        ``recvfrom`` that fails.  The server's loop reads one datagram per readiness
        (``limit=1``): the selector is level-triggered, so what is left is read on the
        next poll, and the failing call per datagram is saved."""
        for _ in range(limit):
            try:
                data, address = self.sock.recvfrom(_MAX_DATAGRAM)
            except BlockingIOError:
                return
            except OSError as err:
                if err.errno in (errno.ECONNREFUSED, errno.ECONNRESET, errno.EINTR):
                    continue
                return
            yield data, address[:2]

    def close(self) -> None:
        self.sock.close()


# (due time [s], sequence, endpoint, incoming?, datagram, addresses: destinations or the source)
Held = tuple[float, int, UdpEndpoint, bool, bytes, tuple[Address, ...]]


class Network:
    """All endpoints behind one selector, a wake-up pipe for a clean stop, and the delay line."""

    def __init__(self) -> None:
        self._held: list[Held] = []  # a heap on (due, sequence): equal delays keep their order
        self._sequence = itertools.count()
        self.selector = selectors.DefaultSelector()
        self.endpoints: list[UdpEndpoint] = []
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.selector.register(self._wake_r, selectors.EVENT_READ, None)

    def add(self, endpoint: UdpEndpoint) -> None:
        self.endpoints.append(endpoint)
        self.selector.register(endpoint.sock, selectors.EVENT_READ, endpoint)

    def poll(self, timeout_s: float) -> list[UdpEndpoint]:
        """Endpoints with datagrams waiting (empty after ``timeout_s`` or a wake-up)."""
        ready = []
        for key, _ in self.selector.select(max(0.0, timeout_s)):
            if key.data is None:
                try:
                    self._wake_r.recv(4096)
                except OSError:
                    pass
            else:
                ready.append(key.data)
        return ready

    def hold(self, due_s: float, endpoint: UdpEndpoint, incoming: bool, data: bytes,
             addresses: tuple[Address, ...]) -> None:
        """Keep a datagram until ``due_s``: one to send to ``addresses``, or one received
        from ``addresses[0]`` (``incoming``) to process then."""
        heapq.heappush(self._held, (due_s, next(self._sequence), endpoint, incoming, data, addresses))

    @property
    def next_due_s(self) -> float | None:
        """When the earliest held datagram is due (None: nothing held)."""
        return self._held[0][0] if self._held else None

    def pop_due(self, now: float) -> list[Held]:
        """The held datagrams due at ``now``, earliest first."""
        held = self._held
        out = []
        while held and held[0][0] <= now:
            out.append(heapq.heappop(held))
        return out

    @property
    def held_count(self) -> int:
        return len(self._held)

    def wake(self) -> None:
        try:
            self._wake_w.send(b"\x00")
        except OSError:
            pass

    def close(self) -> None:
        for ep in self.endpoints:
            try:
                self.selector.unregister(ep.sock)
            except (KeyError, ValueError):
                pass
            ep.close()
        self.endpoints.clear()
        self.selector.close()
        self._wake_r.close()
        self._wake_w.close()
