"""The field models (planner/swarm/field.py): the statistics the docstring promises.

Gust correlation time and std, the rejected gusts' residual, noise std, bias correlation,
dropout fraction and length, spread bounds, determinism by seed, the wind in the vehicle
model, validation naming the field; and that the offline simulator judges true positions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from columba.planner.swarm.dynamics import step
from columba.planner.swarm.field import (
    CALM,
    OPTIONS,
    Dropouts,
    Field,
    FieldError,
    FieldSpec,
    OrnsteinUhlenbeck,
    with_sensor_preset,
)


def autocorrelation(x: np.ndarray, lag: int) -> float:
    """Of (T, ...) series, pooled over the other axes."""
    a, b = x[:-lag].ravel(), x[lag:].ravel()
    return float(np.mean(a * b) / np.mean(x * x))


@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_gusts_have_the_documented_std_and_correlation_time(dt: float) -> None:
    spec = FieldSpec(gust_m_s=0.5, gust_tau_s=2.0, wind_rejection_tau_s=0.0, seed=3)
    f = Field(spec, range(1, 201))
    steps = int(40.0 / dt)
    w = np.array([f.wind(dt) for _ in range(steps)])  # (T, 200, 2); no steady wind
    assert np.std(w) == pytest.approx(0.5, rel=0.05)
    lag = int(round(2.0 / dt))
    assert autocorrelation(w, lag) == pytest.approx(math.exp(-1.0), abs=0.04)  # exp(-|t| / tau) at tau
    assert autocorrelation(w, lag // 2) == pytest.approx(math.exp(-0.5), abs=0.04)
    # vehicles are independent
    assert abs(np.corrcoef(w[:, 0, 0], w[:, 1, 0])[0, 1]) < 0.15


def test_wind_rejection_removes_the_steady_part_and_high_passes_the_gusts() -> None:
    steady = Field(FieldSpec(wind_north_m_s=2.0, wind_east_m_s=-1.0), [1, 2])
    for _ in range(50):
        assert np.allclose(steady.wind(0.01), 0.0)  # settled on the steady wind
    raw = Field(FieldSpec(wind_north_m_s=2.0, wind_east_m_s=-1.0, wind_rejection_tau_s=0.0), [1, 2])
    assert np.allclose(raw.wind(0.01), [[2.0, -1.0], [2.0, -1.0]])  # (north, east)
    xy = Field(FieldSpec(wind_north_m_s=2.0, wind_east_m_s=-1.0, wind_rejection_tau_s=0.0), [1], frame="xy")
    assert np.allclose(xy.wind(0.01), [[-1.0, 2.0]])  # plane x = east, y = north
    spec = FieldSpec(gust_m_s=0.5, gust_tau_s=2.0, wind_rejection_tau_s=4.0, seed=1)
    f = Field(spec, range(1, 201))
    for _ in range(500):  # past the estimator's start-up
        f.wind(0.05)
    w = np.array([f.wind(0.05) for _ in range(1200)])
    assert np.std(w) == pytest.approx(0.5 * math.sqrt(4.0 / 6.0), rel=0.08)


def test_noise_std_and_bias_correlation() -> None:
    spec = FieldSpec(pos_noise_m=0.3, vel_noise_m_s=0.1, seed=2)
    f = Field(spec, range(1, 101))
    p = np.zeros((100, 3))
    p[:, 2] = -5.0
    samples = [f.measure(p, np.zeros((100, 3)), 0.05) for _ in range(200)]
    pos = np.array([s[0] for s in samples])
    vel = np.array([s[1] for s in samples])
    assert np.std(pos[..., :2]) == pytest.approx(0.3, rel=0.03)
    assert abs(np.mean(pos[..., :2])) < 0.01
    assert np.std(vel[..., :2]) == pytest.approx(0.1, rel=0.03)
    assert np.all(pos[..., 2] == -5.0) and np.all(vel[..., 2] == 0.0)  # altitude untouched
    assert abs(autocorrelation(pos[..., :2], 1)) < 0.05  # white
    bias = Field(FieldSpec(pos_bias_m=0.7, pos_bias_tau_s=10.0, seed=2), range(1, 101))
    b = np.array([bias.measure(np.zeros((100, 2)), np.zeros((100, 2)), 0.5)[0] for _ in range(400)])
    assert np.std(b) == pytest.approx(0.7, rel=0.08)
    assert autocorrelation(b, 20) == pytest.approx(math.exp(-1.0), abs=0.06)


def test_dropouts_fraction_and_mean_length() -> None:
    d = Dropouts(0.1, 0.3, 200, np.random.default_rng(5))
    assert not d.out.any()  # nobody out at the start
    dt = 0.01
    out = np.array([d.step(dt).copy() for _ in range(6000)])  # 60 s
    assert out[1000:].mean() == pytest.approx(0.1, abs=0.01)
    starts = np.sum(out[1:] & ~out[:-1])
    assert out.sum() * dt / starts == pytest.approx(0.3, rel=0.1)  # mean length of a dropout


def test_spread_within_bounds_and_per_sysid() -> None:
    spec = FieldSpec(gain_spread=0.2, vmax_spread=0.1, seed=4)
    gain, vmax = spec.spread_factors(range(1, 501))
    assert gain.min() >= 0.8 and gain.max() <= 1.2 and vmax.min() >= 0.9 and vmax.max() <= 1.1
    assert gain.min() < 0.82 and gain.max() > 1.18  # uniform: both ends are used
    assert abs(gain.mean() - 1.0) < 0.02
    g3, v3 = spec.spread_factors([3])
    assert g3[0] == gain[2] and v3[0] == vmax[2]  # vehicle 3 is vehicle 3, whatever the fleet
    assert np.all(CALM.spread_factors(range(1, 10))[0] == 1.0)


def test_determinism_by_seed() -> None:
    spec = FieldSpec(pos_noise_m=0.1, pos_bias_m=0.2, vel_noise_m_s=0.1, dropout=0.2, gust_m_s=0.5,
                     wind_north_m_s=1.0, gain_spread=0.2, seed=11)

    def run(s: FieldSpec) -> list[np.ndarray]:
        f = Field(s, range(1, 6))
        out = [f.gain_factor]
        for _ in range(50):
            out.append(f.wind(0.01))
            pm, vm = f.measure(np.zeros((5, 2)), np.zeros((5, 2)), 0.01)
            out += [pm, vm, f.dropped.copy()]
        return out

    a, b, c = run(spec), run(spec), run(spec.replace(seed=12))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
    # one stream per purpose: noise on or off does not change the gusts of a seed
    quiet = Field(FieldSpec(gust_m_s=0.5, seed=11), range(1, 6))
    loud = Field(FieldSpec(gust_m_s=0.5, pos_noise_m=1.0, seed=11), range(1, 6))
    for _ in range(10):
        loud.measure(np.zeros((5, 2)), np.zeros((5, 2)), 0.01)
        assert np.array_equal(quiet.wind(0.01), loud.wind(0.01))


def test_ou_is_exact_for_any_step() -> None:
    """One step of 1 s has the statistics of 100 steps of 10 ms."""
    x_big = OrnsteinUhlenbeck(1.0, 2.0, (20000,), np.random.default_rng(1))
    x0 = x_big.value.copy()
    x1 = x_big.step(1.0)
    assert np.corrcoef(x0, x1)[0, 1] == pytest.approx(math.exp(-0.5), abs=0.02)
    x_small = OrnsteinUhlenbeck(1.0, 2.0, (20000,), np.random.default_rng(2))
    y0 = x_small.value.copy()
    for _ in range(100):
        y1 = x_small.step(0.01)
    assert np.corrcoef(y0, y1)[0, 1] == pytest.approx(math.exp(-0.5), abs=0.02)
    assert np.std(y1) == pytest.approx(1.0, rel=0.03)


def test_wind_in_the_vehicle_model_drifts_a_zero_command() -> None:
    """v' = -l (v - v_c - w): from rest with v_c = 0, p(t) = w (t - (1 - e^{-l t}) / l)."""
    w = np.array([[1.0, -0.5]])
    p, v = np.zeros((1, 2)), np.zeros((1, 2))
    l, t = 4.0, 0.0
    for _ in range(300):
        p, v = step(p, v, np.zeros((1, 2)), l, 3.0, 0.01, disturbance=w)
        t += 0.01
    assert np.allclose(v, w * (1 - math.exp(-l * t)))
    assert np.allclose(p, w * (t - (1 - math.exp(-l * t)) / l))
    # the speed limit applies to the command, not to the wind
    p, v = np.zeros((1, 2)), np.zeros((1, 2))
    for _ in range(500):
        p, v = step(p, v, np.array([[10.0, 0.0]]), l, 3.0, 0.01, disturbance=np.array([[2.0, 0.0]]))
    assert v[0, 0] == pytest.approx(5.0, abs=1e-6)


@pytest.mark.parametrize("change, field", [
    ({"pos_noise_m": -0.1}, "pos_noise_m"), ({"gust_tau_s": 0.0}, "gust_tau_s"), ({"dropout": 1.0}, "dropout"),
    ({"gain_spread": 1.0}, "gain_spread"), ({"wind_east_m_s": math.nan}, "wind_east_m_s"),
    ({"wind_rejection_tau_s": -1.0}, "wind_rejection_tau_s"), ({"seed": -1}, "seed"),
])
def test_invalid_settings_name_the_field(change: dict, field: str) -> None:
    with pytest.raises(FieldError) as err:
        FieldSpec(**change)
    assert err.value.field == field and str(err.value).startswith(field + ":")
    assert field in OPTIONS


def test_presets() -> None:
    assert with_sensor_preset(CALM, "rtk").pos_noise_m == 0.02
    assert with_sensor_preset(CALM, "gps").pos_bias_m == 0.7
    with pytest.raises(FieldError, match="sensor"):
        with_sensor_preset(CALM, "lidar")
    assert not CALM.active and CALM.describe() == "calm"


def test_offline_calm_field_changes_nothing_and_metrics_judge_the_true_positions() -> None:
    from columba.planner.mission.schema import SineTube
    from columba.planner.swarm.simulation import simulate
    from columba.planner.tube import Tube

    tube = Tube.from_sine(SineTube(length_m=12.0, amplitude_m=0.5, wavelength_m=12.0, radius_mean_m=1.5,
                                   radius_amplitude_m=0.0, radius_wavelength_m=10.0))
    a = simulate(tube=tube, count=4, record=False)
    b = simulate(tube=tube, count=4, record=False, field=CALM)
    assert a.metrics == b.metrics
    r = simulate(tube=tube, count=4, field=FieldSpec(pos_noise_m=0.3, seed=1))
    steps = np.linalg.norm(np.diff(r.positions, axis=0), axis=-1)
    dts = np.diff(r.times_s)[:, None]
    # recorded positions are the physics' (smooth, within the speed limit), not the noisy measurement
    assert np.all(steps <= r.params.v_max * dts + 1e-9)
    assert r.to_dict()["field"]["pos_noise_m"] == 0.3
