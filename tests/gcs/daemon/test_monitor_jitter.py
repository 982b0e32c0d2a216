"""Over a jittery link the monitor judges the vehicles, not the link (issue 10, 80 +/- 40 ms).

Telemetry is stamped with the instant the vehicle took it (its ``time_boot_ms`` through
:class:`~columba.gcs.mavlink.boot_clock.BootClock`, as the daemon does), not with its
arrival: two vehicles whose latest samples took different times over the link are
otherwise judged at different instants of their flight.
"""

from __future__ import annotations

import numpy as np
import pytest

from columba.gcs.daemon.monitor import SafetyMonitor
from columba.gcs.mavlink.boot_clock import RESET_S, BootClock
from columba.planner.tube import Tube

RATE_HZ = 30.0
TICK_S = 0.05  # the daemon's monitor period (20 Hz)
WARM_S = 3.0


def _file_of_two(stamped_by: str, seed: int) -> tuple[SafetyMonitor, float]:
    """A leader and its follower in single file 0.56 m apart (2 r_p = 0.5 m), both at
    1.5 m/s for 12 s with a 0.4 m/s sway across the tube of the leader only; each sample
    is delayed 80 +/- 40 ms (normal, as ``--jitter-dist normal``) on its way to the
    monitor, which takes each vehicle's newest arrival every ``TICK_S`` (as the daemon's
    listener and tick do).  The monitor hears them for ``WARM_S`` before it judges (the
    daemon hears its vehicles from their first heartbeat; the clock learns each link's
    fastest sample).  Returns the monitor and the true smallest separation."""
    tube = Tube.from_samples([[0.0, 0.0], [40.0, 0.0]], [2.0, 2.0])
    mon = SafetyMonitor(tube, r_p=0.25, sysids=[1, 2])
    rng = np.random.default_rng(seed)
    boots = {1: 3.7, 2: 11.2}  # each autopilot booted at its own time: its own time_boot_ms
    t0 = 1000.0
    events = []  # (arrival, sysid, boot_ms, north, east, v_north, v_east)
    true_min = np.inf
    for k in range(int(12.0 * RATE_HZ)):
        t = t0 + k / RATE_HZ
        x_lead = 3.0 + 1.5 * (t - t0)
        y_lead, vy_lead = 0.2 * np.sin(2.0 * (t - t0)), 0.4 * np.cos(2.0 * (t - t0))
        states = {1: (y_lead, x_lead, vy_lead, 1.5), 2: (0.0, x_lead - 0.56, 0.0, 1.5)}
        true_min = min(true_min, float(np.hypot(y_lead, 0.56)))
        for sysid, (n, e, vn, ve) in states.items():
            delay = max(0.0, rng.normal(0.080, 0.040))
            events.append((t + delay, sysid, int(round((t - t0 + boots[sysid]) * 1000)), n, e, vn, ve))
    events.sort()
    clock = BootClock()
    latest: dict[int, tuple] = {}
    tick = t0
    for arrival, sysid, boot_ms, n, e, vn, ve in events:
        while arrival > tick + TICK_S:
            tick += TICK_S
            for vid, (a, b, nn, ee, vvn, vve) in latest.items():
                stamp = clock.stamp(vid, b, a) if stamped_by == "vehicle" else a
                mon.observe(vid, stamp, nn, ee, -3.0, vvn, vve)
            latest.clear()
            if tick >= t0 + WARM_S and not mon.active:
                mon.activate()
            mon.evaluate(tick)
        latest[sysid] = (arrival, boot_ms, n, e, vn, ve)  # the newest arrival wins, as the listener keeps
    return mon, true_min


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_arrival_stamps_over_a_jittery_link_show_a_pair_closer_than_it_flies(seed: int) -> None:
    mon, true_min = _file_of_two("arrival", seed)
    assert true_min >= 0.56 - 1e-9
    assert mon.min_separation_m < true_min - 0.03  # judged at two different instants of the flight


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_vehicles_own_stamps_judge_the_pair_where_it_flies(seed: int) -> None:
    mon, true_min = _file_of_two("vehicle", seed)
    assert mon.conflicts == 0
    assert abs(mon.min_separation_m - true_min) < 0.025, (mon.min_separation_m, true_min)


def test_boot_clock_maps_each_vehicle_by_its_fastest_sample_and_never_past_arrival() -> None:
    clock = BootClock()
    rng = np.random.default_rng(7)
    errors = []
    for k in range(600):
        t = 500.0 + k / 30.0
        delay = 0.02 + abs(rng.normal(0.0, 0.05))
        arrival = t + delay
        stamp = clock.stamp(4, (t - 490.0) * 1000.0, arrival)
        assert stamp <= arrival
        if k > 100:
            errors.append(stamp - t)
    errors = np.array(errors)
    # every sample is placed at its own instant plus the link's smallest delay (0.02 m):
    # the same for all of them, whatever each one's own delay was
    assert np.all(errors > 0.0) and np.ptp(errors) < 0.006, (errors.min(), errors.max())
    assert errors.max() < 0.03


def test_boot_clock_follows_a_reboot_a_reordered_sample_and_a_slow_crystal() -> None:
    clock = BootClock()
    assert clock.stamp(1, 60_000, 100.05) == pytest.approx(100.05)
    assert clock.stamp(1, 60_100, 100.15) == pytest.approx(100.15)
    # reordered: the older sample arrives after the newer, and is placed at its own instant
    assert clock.stamp(1, 60_050, 100.2) == pytest.approx(100.1)
    # the autopilot rebooted: its boot clock restarts near 0; the mapping re-anchors
    assert clock.stamp(1, 500, 200.0) == pytest.approx(200.0)
    assert clock.stamp(1, 600, 200.1) == pytest.approx(200.1)
    # another vehicle has a mapping of its own
    assert clock.stamp(2, 5, 200.1) == pytest.approx(200.1)
    # a crystal 50 ppm slow: arrival - boot grows, and the mapping follows (100 ppm creep)
    clock = BootClock()
    for k in range(20 * 600):  # ten minutes at 20 Hz
        arrival = 300.0 + k * 0.05
        boot_ms = k * 0.05 * (1.0 - 50e-6) * 1000.0
        stamp = clock.stamp(3, boot_ms, arrival + 0.01)
    assert arrival + 0.01 - stamp < 0.02
    # a mapping that would place a sample RESET_S before its arrival is re-anchored
    assert clock.stamp(3, boot_ms + 50.0, arrival + 0.06 + RESET_S + 0.5) == pytest.approx(arrival + 0.06 + RESET_S + 0.5)
