"""When a vehicle took a sample, on the receiver's clock, from the sample's ``time_boot_ms``.

A ground station that stamps telemetry with its arrival time judges the link, not the
vehicles: over a link of 80 +/- 40 ms two vehicles' latest positions are of instants up
to a hundred milliseconds apart, and two vehicles flying side by side at 0.75 m/s read
up to 0.08 m closer or further apart than they are.  PX4 stamps each estimate with the
autopilot's boot clock (``time_boot_ms``), so :class:`BootClock` maps that clock onto the
receiver's: the offset ``arrival - boot`` of the fastest sample seen (the lower envelope
of the link's delay), per vehicle.  A sample is then stamped ``boot + offset``: the
instant it was taken, plus the link's smallest delay, which is the same for every
sample of that vehicle.  Jitter and reordering no longer move it.

The offset may creep up by :data:`DRIFT` of the elapsed time (two crystals' drift,
100 ppm is generous), so a vehicle whose clock runs slow is followed; a sample that would
map more than :data:`RESET_S` before its arrival, or a boot clock that went back (the
autopilot rebooted), re-anchors the mapping at that sample.  A stamp is never later than
the sample's arrival.  Pure, no I/O: the daemon's monitor and the tlog reader use it.
"""

from __future__ import annotations

DRIFT = 1e-4  # the offset's allowed creep per second of arrival time (100 ppm)
RESET_S = 2.0  # a sample mapped this far before its arrival re-anchors the clock [s]
REBOOT_S = 1.0  # a boot clock this far behind the vehicle's last sample: it rebooted [s]


class BootClock:
    """Per-vehicle ``time_boot_ms`` -> receiver time [s] (see the module docstring)."""

    __slots__ = ("_state",)

    def __init__(self) -> None:
        self._state: dict[int, tuple[float, float, float]] = {}  # vid -> (offset, last boot, last arrival)

    def stamp(self, vid: int, time_boot_ms: int | float, received_s: float) -> float:
        """The receiver time [s] at which vehicle ``vid`` took a sample stamped
        ``time_boot_ms`` that arrived at ``received_s`` [s]."""
        boot = float(time_boot_ms) / 1000.0
        seen = received_s - boot
        state = self._state.get(vid)
        newest = boot
        if state is None:
            offset = seen
        else:
            offset, last_boot, last_arrival = state
            offset += DRIFT * max(received_s - last_arrival, 0.0)
            if boot < last_boot - REBOOT_S or seen - offset > RESET_S:
                offset = seen  # a reboot, or a clock that jumped: anchor afresh
            else:
                offset = min(offset, seen)
                newest = max(boot, last_boot)  # a reordered sample is not a reboot
        self._state[vid] = (offset, newest, received_s)
        return min(boot + offset, received_s)
