"""The simulator flies the field models (SimConfig.conditions), seen over real UDP with pymavlink.

* wind: a vehicle in offboard with a zero velocity setpoint drifts with the wind the
  way the shared vehicle model predicts (``columba.planner.swarm.dynamics.step`` with the
  disturbance), and its true state (``vehicle_state``) agrees with what it reports;
* noise: LOCAL_POSITION_NED carries the configured position noise while the true
  position stands still;
* dropouts: the position messages stop for a while, the heartbeat does not.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from columba.gcs.mavlink.modes import FlightMode, encode_custom_mode
from columba.planner.swarm.dynamics import step
from columba.planner.swarm.field import FieldSpec

NAN = math.nan
OFFBOARD = encode_custom_mode(6)


def _hover(sim, client, wait_until, altitude: float = 2.0):
    to = sim.local_address(1)
    assert client.command(to, 1, 400, 1) == 0
    assert client.command(to, 1, 22, NAN, NAN, NAN, NAN, NAN, NAN, sim.config.origin[2] + altitude) == 0
    assert wait_until(lambda: sim.vehicle_state(1).mode is FlightMode.HOLD and not sim.vehicle_state(1).landed
                      and abs(sim.vehicle_state(1).position_ned[2] + altitude) < 0.12, 10.0), sim.vehicle_state(1)
    return to


def test_zero_setpoint_drifts_with_the_wind_as_the_model_predicts(make_sim, make_client, wait_until) -> None:
    wind = (0.8, -0.4)  # towards north, east [m/s]; not rejected, no gusts: a deterministic drift
    sim = make_sim(
        1, offboard_loss_timeout_s=1.0,
        conditions=FieldSpec(wind_north_m_s=wind[0], wind_east_m_s=wind[1], wind_rejection_tau_s=0.0))
    client = make_client(port=sim.config.base_port)
    to = _hover(sim, client, wait_until)
    client.stream_setpoints(to, 1, 0.4, vel=(0.0, 0.0, 0.0))
    client.send(client.command_msg(1, 176, 129, 6, 0), to)
    samples = []  # (t [s], north, east, vn, ve) from LOCAL_POSITION_NED
    in_offboard = False
    end = time.monotonic() + 2.5
    next_sp = 0.0
    while time.monotonic() < end:
        if time.monotonic() >= next_sp:
            client.send(client.setpoint_msg(1, vel=(0.0, 0.0, 0.0)), to)
            next_sp = time.monotonic() + 0.05
        for m in client.messages(0.01):
            if m.get_type() == "HEARTBEAT" and m.custom_mode == OFFBOARD:
                in_offboard = True
            elif m.get_type() == "LOCAL_POSITION_NED" and in_offboard:
                samples.append((m.time_boot_ms / 1000.0, m.x, m.y, m.vx, m.vy))
    assert in_offboard, "heartbeat never reported OFFBOARD"
    assert len(samples) > 40, len(samples)
    # after a few time constants 1/l the vehicle moves with the air: velocity = wind
    t_last, *_, vn, ve = samples[-1]
    assert vn == pytest.approx(wind[0], abs=0.03) and ve == pytest.approx(wind[1], abs=0.03)
    # and the drift from a sample on follows the shared model exactly: p(t) from step()
    t0, n0, e0, vn0, ve0 = samples[5]
    p, v = np.array([[n0, e0]]), np.array([[vn0, ve0]])
    t = t0
    for ts, n, e, *_ in samples[6:]:
        while t < ts - 1e-9:
            h = min(0.01, ts - t)
            p, v = step(p, v, np.zeros((1, 2)), sim.config.limits.gain_l, sim.config.limits.v_max_m_s, h,
                        sim.config.limits.a_max_m_s2, disturbance=np.array([wind]))
            t += h
        assert abs(p[0, 0] - n) < 0.03 and abs(p[0, 1] - e) < 0.03, (ts - t0, p, n, e)
    drift = math.hypot(samples[-1][1] - n0, samples[-1][2] - e0)
    assert drift > 0.8 * math.hypot(*wind) * (t_last - t0) - 0.1  # it really drifted, at about |w|
    # the true state is what it reports (no noise configured)
    truth = sim.vehicle_state(1)
    assert truth.mode is FlightMode.OFFBOARD and math.hypot(*(np.array(truth.velocity_ned[:2]) - wind)) < 0.03


def test_reported_position_carries_the_noise_and_dropouts_stop_it(make_sim, make_client) -> None:
    sim = make_sim(2, conditions=FieldSpec(pos_noise_m=0.1, seed=7),
                   rates_hz={"LOCAL_POSITION_NED": 50.0})
    client = make_client(port=sim.config.base_port)
    xs = [m.x for m in client.messages(2.0) if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(xs) > 60
    assert np.std(xs) == pytest.approx(0.1, rel=0.3)  # the vehicle stands still on the ground
    assert sim.vehicle_state(1).position_ned[0] == pytest.approx(0.0, abs=1e-9)
    sim.stop()
    # half the time in dropouts of 0.3 s: about half the position messages, every heartbeat
    dropping = make_sim(1, conditions=FieldSpec(dropout=0.5, dropout_mean_s=0.3, seed=3),
                        rates_hz={"LOCAL_POSITION_NED": 50.0, "HEARTBEAT": 5.0})
    listener = make_client(port=dropping.config.base_port)
    times, beats = [], 0
    t_start = time.monotonic()
    for m in listener.messages(4.0):
        if m.get_type() == "LOCAL_POSITION_NED":
            times.append(time.monotonic() - t_start)
        elif m.get_type() == "HEARTBEAT":
            beats += 1
    assert beats >= 15
    assert 0.2 * 50 * 4 < len(times) < 0.8 * 50 * 4, len(times)
    assert max(np.diff(times)) > 0.15  # a gap much longer than the 20 ms interval
