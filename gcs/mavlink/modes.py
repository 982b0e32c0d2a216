"""PX4 flight modes as MAVLink carries them (``px4_custom_mode.h``).

HEARTBEAT ``custom_mode`` = ``main_mode << 16 | sub_mode << 24``; ``base_mode`` always has
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.  The simulator flies a handful of these modes; the
:class:`FlightMode` names are the simulator's, the numbers are PX4's.
"""

from __future__ import annotations

import enum

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128


class MainMode(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class FlightMode(enum.Enum):
    """Modes the simulator flies, each with its PX4 (main, sub) pair."""

    POSCTL = (MainMode.POSCTL, 0)
    HOLD = (MainMode.AUTO, AutoSubMode.LOITER)
    TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF)
    LAND = (MainMode.AUTO, AutoSubMode.LAND)
    RTL = (MainMode.AUTO, AutoSubMode.RTL)
    OFFBOARD = (MainMode.OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return encode_custom_mode(int(main), int(sub))

    def base_mode(self, armed: bool) -> int:
        """HEARTBEAT ``base_mode`` flags as PX4 reports them for this mode."""
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
        main = self.value[0]
        if main == MainMode.AUTO:
            flags |= MAV_MODE_FLAG_AUTO_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED
        elif main in (MainMode.OFFBOARD, MainMode.POSCTL):
            flags |= MAV_MODE_FLAG_GUIDED_ENABLED
        if main == MainMode.POSCTL:
            flags |= MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        return flags


def encode_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4 ``custom_mode``: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main_mode & 0xFF) << 16 | (sub_mode & 0xFF) << 24


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a PX4 ``custom_mode``."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_from_px4(main_mode: int, sub_mode: int) -> FlightMode | None:
    """The simulator mode for a DO_SET_MODE request, or None if it does not fly it.

    POSCTL without sticks behaves as a position hold, so it is accepted; AUTO without a
    sub mode means AUTO.LOITER, as in PX4's commander.
    """
    if main_mode == MainMode.OFFBOARD:
        return FlightMode.OFFBOARD
    if main_mode == MainMode.POSCTL:
        return FlightMode.POSCTL
    if main_mode == MainMode.AUTO:
        return {
            0: FlightMode.HOLD,
            AutoSubMode.LOITER: FlightMode.HOLD,
            AutoSubMode.TAKEOFF: FlightMode.TAKEOFF,
            AutoSubMode.LAND: FlightMode.LAND,
            AutoSubMode.RTL: FlightMode.RTL,
        }.get(sub_mode)
    return None
