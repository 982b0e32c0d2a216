"""What a field day does to a swarm: sensor noise, dropouts, wind and gusts, vehicle spread.

One set of seeded models, shared by the offline simulator
(:mod:`columba.planner.swarm.simulation`, ``columba simulate``) and the MAVLink simulator
(:mod:`columba.vehicle_sim.fleet`, ``columba sim spawn``), so offline and flown runs meet
the same field.  Everything is off by default (:data:`CALM`); every process is seeded
from ``FieldSpec.seed``.

The models, per vehicle and per horizontal axis (2-D; altitude is untouched):

* **Position measurement** ``p_meas = p + b + n``: ``n`` white, standard deviation
  ``pos_noise_m`` per sample; ``b`` a slowly varying bias (GNSS multipath, atmosphere),
  an Ornstein-Uhlenbeck process with stationary standard deviation ``pos_bias_m`` and
  correlation time ``pos_bias_tau_s`` (autocorrelation ``exp(-|t| / tau)``).  The biases
  of different vehicles are independent (the worst case: real receivers close together
  share much of it).  **Velocity measurement** ``v_meas = v + n_v``, white, standard
  deviation ``vel_noise_m_s``.  Presets (:data:`SENSOR_PRESETS`): ``rtk`` 0.02 m,
  0.02 m/s white; ``gps`` a 0.7 m bias (60 s) plus 0.1 m and 0.1 m/s white.
* **Dropouts**: the vehicle's position estimate is not updated (the MAVLink simulator
  does not send LOCAL_POSITION_NED / GLOBAL_POSITION_INT) for a while: a two-state
  continuous-time Markov chain per vehicle, out a fraction ``dropout`` of the time, each
  dropout lasting ``dropout_mean_s`` on average (exponentially distributed).
* **Wind**: a disturbance velocity ``w = steady + g`` acting through the paper's vehicle
  model (:func:`columba.planner.swarm.dynamics.step`, ``disturbance``): the vehicle's
  velocity loop tracks ``v_c + w``, i.e. ``v' = -l (v - v_c - w)``, so in steady state
  the vehicle flies ``v_c`` relative to the air.  ``steady`` is ``(wind_north_m_s,
  wind_east_m_s)``; the gust ``g`` is an Ornstein-Uhlenbeck process per vehicle and
  axis (the first-order, Dryden-like form: autocorrelation ``exp(-|t| / gust_tau_s)``,
  stationary standard deviation ``gust_m_s``), independent between vehicles (harsher
  for separation than a shared gust field).  The autopilot rejects the wind it has
  seen for a while, as PX4's velocity-loop integrator does: what acts is ``w - w_hat``,
  ``w_hat' = (w - w_hat) / wind_rejection_tau_s`` (default 4 s: the slow closed-loop
  pole of PX4's default MPC_XY_VEL_P_ACC 1.8 and MPC_XY_VEL_I_ACC 0.4 is 0.26 1/s), and
  ``w_hat`` starts settled on the steady wind (the vehicles hovered in it before the
  flight), so the steady part acts only where it changes and the gusts act high-passed
  (their standard deviation times ``sqrt(T / (T + gust_tau_s))``).
  ``wind_rejection_tau_s = 0``: nothing is rejected, the vehicle drifts with the whole
  wind (the worst case; a zero velocity setpoint drifts at ``w``).
* **Spread**: vehicle ``i``'s velocity-tracking gain and speed limit are the nominal ones
  times factors drawn uniformly on ``[1 - gain_spread, 1 + gain_spread]`` and
  ``[1 - vmax_spread, 1 + vmax_spread]``, seeded by ``(seed, sysid)``: the same vehicle
  gets the same factors offline and flown.  The controller keeps the nominal gain (it
  does not know the vehicle's own).

Ornstein-Uhlenbeck steps are exact for any ``dt`` (``x <- a x + sigma sqrt(1 - a^2) N``,
``a = exp(-dt / tau)``) and start from the stationary distribution, so the statistics do
not depend on the step (the MAVLink simulator's steps vary when the machine is busy).

Pure: numpy only, no clocks, no I/O; one ``numpy.random.Generator`` per process and
purpose, so turning noise on does not change the gusts of the same seed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

Frame = Literal["ne", "xy"]  # (north, east) as NED, or the mission plane (x = east, y = north)

# the random streams (one Generator each, from (seed, stream))
_SPREAD, _GUST, _BIAS, _POS, _VEL, _DROPOUT = range(1, 7)

MAX_SPREAD = 0.9  # a factor of 0.1 is still a vehicle; 0 or below is not


class FieldError(ValueError):
    """An invalid field setting: ``field`` names it, ``reason`` says why (the message is
    ``field: reason``); :data:`OPTIONS` gives the command-line option of a field."""

    def __init__(self, reason: str, field: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


# The command-line option of each field, the same for ``columba simulate`` and
# ``columba sim spawn`` (the wind is one option, ``--wind N,E``).
OPTIONS: dict[str, str] = {
    "pos_noise_m": "--pos-noise",
    "pos_bias_m": "--pos-bias",
    "pos_bias_tau_s": "--pos-bias-tau",
    "vel_noise_m_s": "--vel-noise",
    "dropout": "--dropout",
    "dropout_mean_s": "--dropout-mean",
    "wind_north_m_s": "--wind",
    "wind_east_m_s": "--wind",
    "gust_m_s": "--gust",
    "gust_tau_s": "--gust-tau",
    "wind_rejection_tau_s": "--wind-rejection",
    "gain_spread": "--gain-spread",
    "vmax_spread": "--vmax-spread",
    "seed": "--field-seed",
}


@dataclass(frozen=True)
class FieldSpec:
    """The field's parameters (see the module docstring); all off by default."""

    pos_noise_m: float = 0.0  # white position noise, std per axis [m]
    pos_bias_m: float = 0.0  # slowly varying position bias, stationary std per axis [m]
    pos_bias_tau_s: float = 60.0  # its correlation time [s]
    vel_noise_m_s: float = 0.0  # white velocity noise, std per axis [m/s]
    dropout: float = 0.0  # fraction of the time a vehicle's estimate is not updated
    dropout_mean_s: float = 0.3  # mean length of one dropout [s]
    wind_north_m_s: float = 0.0  # steady wind [m/s], towards north (NED)
    wind_east_m_s: float = 0.0  # ... towards east
    gust_m_s: float = 0.0  # gust std per axis [m/s]
    gust_tau_s: float = 2.0  # gust correlation time [s]
    wind_rejection_tau_s: float = 4.0  # the autopilot's wind rejection time constant [s]; 0 = none
    gain_spread: float = 0.0  # velocity-tracking gain l: nominal x U[1 - s, 1 + s]
    vmax_spread: float = 0.0  # speed limit: nominal x U[1 - s, 1 + s]
    seed: int = 0

    def __post_init__(self) -> None:
        def number(name: str) -> float:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise FieldError(f"must be a finite number, got {value!r}", name)
            return float(value)

        for name in ("pos_noise_m", "pos_bias_m", "vel_noise_m_s", "gust_m_s"):
            if not 0.0 <= number(name) <= 100.0:
                raise FieldError(f"must be between 0 and 100, got {getattr(self, name)!r}", name)
        for name in ("pos_bias_tau_s", "dropout_mean_s", "gust_tau_s"):
            if not 0.0 < number(name) <= 1e6:
                raise FieldError(f"must be a time > 0 s, got {getattr(self, name)!r}", name)
        if not 0.0 <= number("wind_rejection_tau_s") <= 1e6:
            raise FieldError(f"must be a time >= 0 s (0: no rejection), got {self.wind_rejection_tau_s!r}",
                             "wind_rejection_tau_s")
        if not 0.0 <= number("dropout") < 1.0:
            raise FieldError(f"must be a fraction in [0, 1), got {self.dropout!r}", "dropout")
        for name in ("wind_north_m_s", "wind_east_m_s"):
            if abs(number(name)) > 50.0:
                raise FieldError(f"must be within +-50 m/s, got {getattr(self, name)!r}", name)
        for name in ("gain_spread", "vmax_spread"):
            if not 0.0 <= number(name) <= MAX_SPREAD:
                raise FieldError(f"must be a fraction in [0, {MAX_SPREAD:g}], got {getattr(self, name)!r}", name)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise FieldError(f"must be an integer >= 0, got {self.seed!r}", "seed")

    # ---- what is on -------------------------------------------------------------

    @property
    def noisy(self) -> bool:
        return bool(self.pos_noise_m or self.pos_bias_m or self.vel_noise_m_s)

    @property
    def windy(self) -> bool:
        return bool(self.wind_north_m_s or self.wind_east_m_s or self.gust_m_s)

    @property
    def spread(self) -> bool:
        return bool(self.gain_spread or self.vmax_spread)

    @property
    def active(self) -> bool:
        return self.noisy or self.windy or self.spread or bool(self.dropout)

    def replace(self, **changes: float | int) -> FieldSpec:
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)

    def describe(self) -> str:
        """A short human description of what is on (``calm`` when nothing is)."""
        parts = []
        if self.pos_noise_m or self.pos_bias_m:
            p = f"position noise {self.pos_noise_m:g} m"
            if self.pos_bias_m:
                p += f" + bias {self.pos_bias_m:g} m ({self.pos_bias_tau_s:g} s)"
            parts.append(p)
        if self.vel_noise_m_s:
            parts.append(f"velocity noise {self.vel_noise_m_s:g} m/s")
        if self.dropout:
            parts.append(f"dropouts {self.dropout:g} of the time ({self.dropout_mean_s:g} s each)")
        if self.wind_north_m_s or self.wind_east_m_s:
            parts.append(f"wind N {self.wind_north_m_s:g} E {self.wind_east_m_s:g} m/s")
        if self.gust_m_s:
            parts.append(f"gusts {self.gust_m_s:g} m/s ({self.gust_tau_s:g} s)")
        if self.windy:
            parts.append(f"rejected over {self.wind_rejection_tau_s:g} s" if self.wind_rejection_tau_s
                         else "not rejected")
        if self.gain_spread:
            parts.append(f"gain spread +-{self.gain_spread * 100:g} %")
        if self.vmax_spread:
            parts.append(f"v_max spread +-{self.vmax_spread * 100:g} %")
        return ", ".join(parts) + f" (field seed {self.seed})" if parts else "calm"

    def steady_wind(self, frame: Frame) -> FloatArray:
        """The steady wind [m/s] in ``frame``: ``(north, east)`` or plane ``(x, y) = (east, north)``."""
        n, e = self.wind_north_m_s, self.wind_east_m_s
        return np.array([n, e] if frame == "ne" else [e, n], dtype=float)

    def spread_factors(self, ids: Sequence[int]) -> tuple[FloatArray, FloatArray]:
        """``(gain_factor, vmax_factor)``, one per sysid, each on ``[1 - spread, 1 + spread]``.

        Drawn from ``(seed, sysid)`` alone: a vehicle's factors do not depend on the fleet."""
        gain = np.ones(len(ids))
        vmax = np.ones(len(ids))
        for k, sysid in enumerate(ids):
            u = np.random.default_rng([self.seed, _SPREAD, int(sysid)]).random(2)
            gain[k] = 1.0 + self.gain_spread * (2.0 * u[0] - 1.0)
            vmax[k] = 1.0 + self.vmax_spread * (2.0 * u[1] - 1.0)
        return gain, vmax


CALM = FieldSpec()

SENSOR_PRESETS: dict[str, dict[str, float]] = {
    # RTK GNSS: centimetre-level, little bias
    "rtk": {"pos_noise_m": 0.02, "vel_noise_m_s": 0.02},
    # single-frequency GNSS: a slowly wandering bias of most of a metre, plus white noise
    "gps": {"pos_bias_m": 0.7, "pos_bias_tau_s": 60.0, "pos_noise_m": 0.1, "vel_noise_m_s": 0.1},
}


def with_sensor_preset(spec: FieldSpec, preset: str) -> FieldSpec:
    """``spec`` with the sensor fields of ``preset`` (``rtk`` or ``gps``)."""
    if preset not in SENSOR_PRESETS:
        raise FieldError(f"unknown sensor preset {preset!r} (one of {', '.join(SENSOR_PRESETS)})", "sensor")
    return spec.replace(**SENSOR_PRESETS[preset])


# ---- the seeded processes -----------------------------------------------------------


def _generator(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, stream])


class OrnsteinUhlenbeck:
    """A vector Ornstein-Uhlenbeck process: stationary std ``sigma``, correlation time ``tau`` [s].

    Starts from its stationary distribution; :meth:`step` is exact for any ``dt``."""

    def __init__(self, sigma: float, tau_s: float, shape: tuple[int, ...], rng: np.random.Generator) -> None:
        self.sigma = float(sigma)
        self.tau_s = float(tau_s)
        self._rng = rng
        self.value = self.sigma * rng.standard_normal(shape) if self.sigma else np.zeros(shape)

    def step(self, dt: float) -> FloatArray:
        if self.sigma and dt > 0:
            a = math.exp(-dt / self.tau_s)
            self.value = a * self.value + self.sigma * math.sqrt(1.0 - a * a) * self._rng.standard_normal(
                self.value.shape)
        return self.value


class Dropouts:
    """Per-vehicle two-state Markov chain in continuous time: ``out`` a fraction ``fraction``
    of the time, each stay out ``mean_s`` on average (exponentially distributed).  Nobody
    is out at time 0 (the first measurement exists); exact for any ``dt``."""

    def __init__(self, fraction: float, mean_s: float, n: int, rng: np.random.Generator) -> None:
        self.fraction = float(fraction)
        self._rate = (1.0 / mean_s) / (1.0 - fraction) if fraction else 0.0  # a + b of the chain
        self._rng = rng
        self.out = np.zeros(n, dtype=bool)

    def step(self, dt: float) -> NDArray[np.bool_]:
        if self.fraction and dt > 0:
            decay = math.exp(-self._rate * dt)
            f = self.fraction
            p_out = np.where(self.out, f + (1.0 - f) * decay, f * (1.0 - decay))
            self.out = self._rng.random(self.out.shape[0]) < p_out
        return self.out


class Field:
    """The field of ``N`` vehicles (sysids ``ids``) in ``frame``: wind, measurement, dropouts.

    ``gain_factor`` / ``vmax_factor`` [(N,)] multiply each vehicle's nominal gain and
    speed limit.  :meth:`wind` advances the gusts and returns the disturbance velocity for
    the next physics step; :meth:`measure` advances the sensor processes and returns what
    the vehicles' estimators report; ``dropped`` says whose estimate is not updated now.
    """

    def __init__(self, spec: FieldSpec, ids: Sequence[int], frame: Frame = "ne") -> None:
        self.spec = spec
        self.ids = tuple(int(i) for i in ids)
        n = len(self.ids)
        self.n = n
        self.frame: Frame = frame
        self.gain_factor, self.vmax_factor = spec.spread_factors(self.ids)
        self._steady = spec.steady_wind(frame)
        self._estimate = np.tile(self._steady, (n, 1))  # the autopilot's wind estimate, settled
        self._gust = OrnsteinUhlenbeck(spec.gust_m_s, spec.gust_tau_s, (n, 2), _generator(spec.seed, _GUST))
        self._bias = OrnsteinUhlenbeck(spec.pos_bias_m, spec.pos_bias_tau_s, (n, 2), _generator(spec.seed, _BIAS))
        self._pos_rng = _generator(spec.seed, _POS)
        self._vel_rng = _generator(spec.seed, _VEL)
        self._dropouts = Dropouts(spec.dropout, spec.dropout_mean_s, n, _generator(spec.seed, _DROPOUT))

    @property
    def dropped(self) -> NDArray[np.bool_]:
        return self._dropouts.out

    def wind(self, dt: float) -> FloatArray | None:
        """The disturbance velocity [m/s; (N, 2)] over the next ``dt`` [s]; None when calm."""
        if not self.spec.windy:
            return None
        w = self._steady + self._gust.step(dt)
        tau = self.spec.wind_rejection_tau_s
        if not tau:
            return w
        acting = w - self._estimate
        self._estimate = self._estimate + acting * (1.0 - math.exp(-dt / tau))
        return acting

    def measure(self, position: ArrayLike, velocity: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
        """Measured horizontal ``(position, velocity)`` [(N, 2)] of the true ones, ``dt`` [s]
        after the previous measurement (advances the bias and the dropout chain).  Only the
        first two columns are measured: NED arrays (N, 3) keep their down column exact."""
        p = np.array(position, dtype=float)
        v = np.array(velocity, dtype=float)
        s = self.spec
        self._dropouts.step(dt)
        if s.pos_bias_m:
            p[:, :2] += self._bias.step(dt)
        if s.pos_noise_m:
            p[:, :2] += s.pos_noise_m * self._pos_rng.standard_normal((self.n, 2))
        if s.vel_noise_m_s:
            v[:, :2] += s.vel_noise_m_s * self._vel_rng.standard_normal((self.n, 2))
        return p, v
