"""Vehicle ids and MAVLink networks: one vehicle id everywhere, (network, sysid) on the wire.

A MAVLink system id is one byte (0 is broadcast, 255 a ground station), so one MAVLink
network holds at most :data:`NETWORK_SIZE` = 254 vehicles.  A mission keeps ONE id per
vehicle, its *vid* (1..N, the plan's numbering), which the plan, the Zenoh keys, the
agents' states, the hierarchy and the security identities (``agent-<vid>``) use.  A
mission of more vehicles is split into networks of ``size`` vehicles (default 254), in vid
order, as Skybrush runs several networks to reach thousands of drones:

    network = (vid - 1) // size          sysid = (vid - 1) % size + 1

Network 0 is vids 1..size with sysid == vid, so a mission of at most ``size`` vehicles
is exactly what it was before networks existed (same ids, ports and names).

Each network is its own MAVLink link (in the simulator, its own process) with its own
block of UDP ports: network ``k`` uses network 0's ports shifted by ``k * stride``
(:data:`PORT_STRIDE` = 1000): vehicle ports ``base + k * stride + sysid - 1`` and the
GCS telemetry port ``gcs + k * stride``.  :data:`MAX_NETWORKS` = 32 networks (8,128
vehicles) keep every port of the default layout (14540.., 14550) below 65536.

:func:`label` is how people see a vehicle: ``"17"`` in a one-network mission, ``"2:17"``
(network 2, sysid 17) when there is more than one.
"""

from __future__ import annotations

from typing import NamedTuple

NETWORK_SIZE = 254  # MAVLink system ids 1..254 (255 is a ground station's)
PORT_STRIDE = 1000  # network k's ports are network 0's + k * PORT_STRIDE
MAX_NETWORKS = 32
MAX_VID = NETWORK_SIZE * MAX_NETWORKS  # 8128; AgentState carries a uint16


class MavlinkId(NamedTuple):
    """Where a vehicle is on the wire: its MAVLink network (0..) and system id (1..size)."""

    network: int
    sysid: int


def _check_size(size: int) -> int:
    if not (isinstance(size, int) and 1 <= size <= NETWORK_SIZE):
        raise ValueError(f"network_size: must be 1..{NETWORK_SIZE} (MAVLink system ids), got {size!r}")
    return size


def split(vid: int, size: int = NETWORK_SIZE) -> MavlinkId:
    """Vehicle ``vid`` (1..) -> (network, sysid)."""
    _check_size(size)
    if not (isinstance(vid, int) and vid >= 1):
        raise ValueError(f"vehicle id: must be an integer >= 1, got {vid!r}")
    return MavlinkId((vid - 1) // size, (vid - 1) % size + 1)


def join(network: int, sysid: int, size: int = NETWORK_SIZE) -> int:
    """(network, sysid) -> the vehicle id; ValueError for a sysid outside 1..size."""
    _check_size(size)
    if not (isinstance(network, int) and network >= 0):
        raise ValueError(f"network: must be an integer >= 0, got {network!r}")
    if not (isinstance(sysid, int) and 1 <= sysid <= size):
        raise ValueError(f"sysid: must be 1..{size} in a network of {size}, got {sysid!r}")
    return network * size + sysid


def networks(count: int, size: int = NETWORK_SIZE) -> int:
    """How many networks ``count`` vehicles (vids 1..count) take."""
    _check_size(size)
    return max(1, -(-int(count) // size))


def network_vids(network: int, count: int, size: int = NETWORK_SIZE) -> range:
    """The vids of ``network`` in a mission of ``count`` vehicles (empty past the last)."""
    _check_size(size)
    first = network * size + 1
    return range(first, min(count, first + size - 1) + 1)


def label(vid: int, count: int, size: int = NETWORK_SIZE) -> str:
    """How a vehicle is shown: ``"17"`` when ``count`` vehicles fit one network, else
    ``"<network>:<sysid>"`` (``"2:17"``)."""
    if networks(count, size) == 1:
        return str(vid)
    n, s = split(vid, size)
    return f"{n}:{s}"


def port(base: int, vid: int, size: int = NETWORK_SIZE, stride: int = PORT_STRIDE) -> int:
    """Vehicle ``vid``'s UDP port in a port block starting at ``base`` for network 0
    (its offboard-API port with the vehicle base, e.g. 14540)."""
    n, s = split(vid, size)
    return base + n * stride + s - 1


def network_port(base: int, network: int, stride: int = PORT_STRIDE) -> int:
    """Network ``network``'s port of a per-network port (the GCS telemetry port)."""
    return base + network * stride
