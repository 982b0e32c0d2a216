"""Vectorised physics of every simulated vehicle: one numpy step for the whole fleet.

Horizontal motion (north, east) is the paper's kinematic model,
:func:`columba.planner.swarm.dynamics.step` -- the single vehicle model of the project -- driven by the
velocity command each vehicle's :class:`~columba.vehicle_sim.vehicle.Guidance` asks for (a
position target becomes a proportional velocity command plus feed-forward).  Altitude is
a separate loop: an altitude (or climb-rate) command, clipped to the climb and descent
limits, tracked through the same first-order model in one dimension.  The ground is at
down = 0; a pinned vehicle (disarmed, or on the ground with no climb demanded) sits on
the ground and stays put.

Field conditions (:mod:`columba.planner.swarm.field`, the models ``columba simulate``
uses too): the wind is a disturbance velocity in the horizontal model, each vehicle's
``gain_l`` and ``v_max`` carry its seeded spread, and what the vehicles *report*
(:attr:`Fleet.measured_position_ned`, :attr:`Fleet.measured_velocity_ned`, read by the
telemetry snapshot) is the true state measured with noise, every physics step;
:attr:`Fleet.position_dropped` says whose estimate is in a dropout (the server then does
not send it).  The vehicle state machines (landing detection, hold) use the true state.

Attitude is derived for telemetry only: roll and pitch from the horizontal acceleration
(a multicopter tilts to accelerate), yaw from the yaw setpoint or yaw rate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from columba.planner.swarm.dynamics import step
from columba.planner.swarm.field import Field, FieldSpec
from columba.vehicle_sim.config import VehicleLimits
from columba.vehicle_sim.vehicle import Guidance

GRAVITY_M_S2 = 9.80665

FloatArray = NDArray[np.float64]


class Fleet:
    """State of ``N`` vehicles: ``position_ned`` [m] and ``velocity_ned`` [m/s], (N, 3)."""

    def __init__(self, initial_ned: FloatArray | Sequence[Sequence[float]], limits: Sequence[VehicleLimits],
                 conditions: FieldSpec | None = None, ids: Sequence[int] | None = None) -> None:
        """``conditions``: the field (None or calm: perfect sensors, no wind, identical
        vehicles); ``ids``: the vehicles' sysids (default 1..N), which seed their spread."""
        p = np.array(initial_ned, dtype=float).reshape(-1, 3)
        n = p.shape[0]
        if len(limits) != n:
            raise ValueError(f"{len(limits)} limits for {n} vehicles")
        ids = tuple(range(1, n + 1)) if ids is None else tuple(ids)
        self.field = Field(conditions, ids, frame="ne") if conditions is not None and conditions.active else None
        p[:, 2] = 0.0  # vehicles start landed
        self.n = n
        self.position_ned = p
        self.velocity_ned = np.zeros((n, 3))
        self.accel_ned = np.zeros((n, 3))
        self.yaw_rad = np.zeros(n)
        self.yaw_rate_rad_s = np.zeros(n)
        self.roll_rad = np.zeros(n)
        self.pitch_rad = np.zeros(n)
        self.gain_l = np.array([lim.gain_l for lim in limits])
        self.v_max = np.array([lim.v_max_m_s for lim in limits])
        if self.field is not None:  # each vehicle's own gain and speed limit
            self.gain_l = self.gain_l * self.field.gain_factor
            self.v_max = self.v_max * self.field.vmax_factor
        self._measured: tuple[FloatArray, FloatArray] | None = None
        self.position_dropped = np.zeros(n, dtype=bool)
        a_max = [lim.a_max_m_s2 for lim in limits]
        self.a_max = None if all(a is None for a in a_max) else np.array([math.inf if a is None else a for a in a_max])
        self.kp_ne = np.array([lim.position_gain for lim in limits])
        self.kp_down = np.array([lim.altitude_gain for lim in limits])
        self.yaw_rate_max = np.radians([lim.yaw_rate_max_deg_s for lim in limits])
        # guidance, one row per vehicle
        self.ne_pos_mode = np.zeros(n, dtype=bool)
        self.ne_target = np.zeros((n, 2))
        self.ne_velocity_cmd = np.zeros((n, 2))
        self.down_pos_mode = np.zeros(n, dtype=bool)
        self.down_target = np.zeros(n)
        self.down_velocity_cmd = np.zeros(n)
        self.climb_limit = np.full(n, 3.0)
        self.descent_limit = np.full(n, 1.5)
        self.speed_limit = self.v_max.copy()
        self.yaw_mode = np.zeros(n, dtype=np.int8)  # 0 keep, 1 target, 2 rate
        self.yaw_target = np.zeros(n)
        self.yaw_rate_cmd = np.zeros(n)
        self.pinned = np.ones(n, dtype=bool)

    @property
    def measured_position_ned(self) -> FloatArray:
        """What the vehicles' estimators report [m; (N, 3)]: the truth without a field."""
        return self.position_ned if self._measured is None else self._measured[0]

    @property
    def measured_velocity_ned(self) -> FloatArray:
        """[m/s; (N, 3)], as :attr:`measured_position_ned`."""
        return self.velocity_ned if self._measured is None else self._measured[1]

    def set_guidance(self, i: int, g: Guidance) -> None:
        """Copy vehicle ``i``'s (0-based) guidance into the fleet's arrays."""
        if g.ne_position_m is None:
            self.ne_pos_mode[i] = False
        else:
            self.ne_pos_mode[i] = True
            self.ne_target[i] = g.ne_position_m
        self.ne_velocity_cmd[i] = g.ne_velocity_m_s
        if g.down_position_m is None:
            self.down_pos_mode[i] = False
        else:
            self.down_pos_mode[i] = True
            self.down_target[i] = g.down_position_m
        self.down_velocity_cmd[i] = g.down_velocity_m_s
        self.climb_limit[i] = g.climb_limit_m_s
        self.descent_limit[i] = g.descent_limit_m_s
        cap = self.v_max[i] if g.speed_limit_m_s is None else min(self.v_max[i], g.speed_limit_m_s)
        self.speed_limit[i] = cap
        if g.yaw_rad is not None:
            self.yaw_mode[i] = 1
            self.yaw_target[i] = g.yaw_rad
        elif g.yaw_rate_rad_s is not None:
            self.yaw_mode[i] = 2
            self.yaw_rate_cmd[i] = g.yaw_rate_rad_s
        else:
            self.yaw_mode[i] = 0
        if g.pinned and not self.pinned[i]:
            # sitting down is immediate, so "landed" is never reported a few cm in the air
            self.position_ned[i, 2] = 0.0
            self.velocity_ned[i] = 0.0
        self.pinned[i] = g.pinned

    def step(self, dt: float) -> None:
        """Advance every vehicle by ``dt`` [s]."""
        p, v = self.position_ned, self.velocity_ned
        # horizontal: velocity command (position targets through a P loop + feed-forward)
        ne_cmd = self.ne_velocity_cmd + np.where(
            self.ne_pos_mode[:, None], self.kp_ne[:, None] * (self.ne_target - p[:, :2]), 0.0
        )
        wind = None if self.field is None else self.field.wind(dt)
        ne_p, ne_v = step(p[:, :2], v[:, :2], ne_cmd, self.gain_l, self.speed_limit, dt, self.a_max, wind)
        # altitude loop: a climb-rate command within the climb/descent limits
        d_cmd = self.down_velocity_cmd + np.where(self.down_pos_mode, self.kp_down * (self.down_target - p[:, 2]), 0.0)
        d_cmd = np.clip(d_cmd, -self.climb_limit, self.descent_limit)
        d_p, d_v = step(p[:, 2:], v[:, 2:], d_cmd[:, None], self.gain_l, np.inf, dt, self.a_max)
        new_p = np.concatenate([ne_p, d_p], axis=1)
        new_v = np.concatenate([ne_v, d_v], axis=1)
        # the ground: no flying below it, no velocity into it
        below = new_p[:, 2] > 0.0
        new_p[below, 2] = 0.0
        new_v[below, 2] = np.minimum(new_v[below, 2], 0.0)
        # pinned vehicles sit on the ground (the land detector fires a few cm above it;
        # a forced disarm in the air drops the vehicle)
        pinned = self.pinned
        new_p[pinned] = p[pinned]
        new_p[pinned, 2] = 0.0
        new_v[pinned] = 0.0
        self.accel_ned = (new_v - v) / dt
        self.position_ned = new_p
        self.velocity_ned = new_v
        if self.field is not None:
            self._measured = self.field.measure(new_p, new_v, dt)
            self.position_dropped = self.field.dropped
        self._step_attitude(dt)

    def _step_attitude(self, dt: float) -> None:
        target_rate = np.where(
            self.yaw_mode == 1,
            _wrap(self.yaw_target - self.yaw_rad) / max(dt, 1e-9),
            np.where(self.yaw_mode == 2, self.yaw_rate_cmd, 0.0),
        )
        rate = np.clip(target_rate, -self.yaw_rate_max, self.yaw_rate_max)
        rate[self.pinned] = 0.0
        self.yaw_rate_rad_s = rate
        self.yaw_rad = _wrap(self.yaw_rad + rate * dt)
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        a_n, a_e = self.accel_ned[:, 0], self.accel_ned[:, 1]
        forward = a_n * c + a_e * s
        right = -a_n * s + a_e * c
        self.pitch_rad = -np.arctan2(forward, GRAVITY_M_S2)
        self.roll_rad = np.arctan2(right, GRAVITY_M_S2)


def _wrap(angle: FloatArray) -> FloatArray:
    return (angle + np.pi) % (2 * np.pi) - np.pi
