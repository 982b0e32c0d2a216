"""The field-condition options shared by ``columba simulate`` and ``columba sim spawn``.

One set of option names for the one set of models (:mod:`columba.planner.swarm.field`),
so an offline run and a flown run are asked for the same way::

    --sensor rtk|gps  --pos-noise M  --pos-bias M  --pos-bias-tau S  --vel-noise M_S
    --dropout FRACTION  --dropout-mean S  --wind N,E  --gust M_S  --gust-tau S
    --wind-rejection S  --gain-spread FRACTION  --vmax-spread FRACTION  --field-seed N

``--sensor`` sets a preset; the other sensor options override its fields.  Every value
is validated here; :func:`field_spec` raises :class:`FieldOptionError` naming the option.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import click

from columba.planner.swarm.field import CALM, OPTIONS, SENSOR_PRESETS, FieldError, FieldSpec, with_sensor_preset

F = TypeVar("F", bound=Callable[..., Any])

# option -> (parameter name, FieldSpec field, metavar, help)
_NUMBERS: tuple[tuple[str, str, str, str, str], ...] = (
    ("--pos-noise", "pos_noise", "pos_noise_m", "M", "White position noise, std per axis [m] (RTK-like 0.02)."),
    ("--pos-bias", "pos_bias", "pos_bias_m", "M",
     "Slowly varying position bias, std per axis [m] (an Ornstein-Uhlenbeck process)."),
    ("--pos-bias-tau", "pos_bias_tau", "pos_bias_tau_s", "S", "Correlation time of the bias [s] (default 60)."),
    ("--vel-noise", "vel_noise", "vel_noise_m_s", "M_S", "White velocity noise, std per axis [m/s]."),
    ("--dropout", "dropout", "dropout", "FRACTION",
     "Fraction of the time a vehicle's position estimate is not updated (not sent)."),
    ("--dropout-mean", "dropout_mean", "dropout_mean_s", "S", "Mean length of one dropout [s] (default 0.3)."),
    ("--gust", "gust", "gust_m_s", "M_S", "Gusts: std per axis [m/s] of an Ornstein-Uhlenbeck process per vehicle."),
    ("--gust-tau", "gust_tau", "gust_tau_s", "S", "Correlation time of the gusts [s] (default 2)."),
    ("--wind-rejection", "wind_rejection", "wind_rejection_tau_s", "S",
     "The autopilot rejects the wind over this time constant [s] (default 4, PX4-like; 0: not at all)."),
    ("--gain-spread", "gain_spread", "gain_spread", "FRACTION",
     "Per-vehicle spread of the velocity-tracking gain: nominal x U[1 - F, 1 + F]."),
    ("--vmax-spread", "vmax_spread", "vmax_spread", "FRACTION", "Per-vehicle spread of the speed limit, likewise."),
)


class FieldOptionError(ValueError):
    """An invalid field option: ``option`` names it, ``reason`` says why."""

    def __init__(self, reason: str, option: str) -> None:
        super().__init__(f"{option}: {reason}")
        self.option = option
        self.reason = reason


def field_options(func: F) -> F:
    """Add the field-condition options to a click command (as strings, parsed by :func:`field_spec`)."""
    decorators = [
        click.option("--sensor", "sensor", default=None, type=click.Choice(sorted(SENSOR_PRESETS)),
                     help="Sensor preset: rtk (0.02 m, 0.02 m/s white) or gps (0.7 m bias + 0.1 m white, 0.1 m/s)."),
        *[click.option(opt, name, default=None, metavar=metavar, help=text)
          for opt, name, _, metavar, text in _NUMBERS],
        click.option("--wind", "wind", default=None, metavar="N,E",
                     help="Steady wind [m/s] towards north, east (NED), e.g. 2,0."),
        click.option("--field-seed", "field_seed", default=None, metavar="N",
                     help="Seed of the field's random processes (default 0)."),
    ]
    for d in reversed(decorators):
        func = d(func)
    return func


def _number(text: str, option: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise FieldOptionError(f"must be a number, got {text!r}", option) from None


def field_spec(options: dict[str, Any]) -> FieldSpec:
    """The FieldSpec of the options :func:`field_options` added (the command's keyword
    arguments; other keys are ignored).  Raises FieldOptionError naming the option."""
    spec = CALM
    try:
        if options.get("sensor"):
            spec = with_sensor_preset(spec, options["sensor"])
        changes: dict[str, float | int] = {}
        for opt, name, key, _, _ in _NUMBERS:
            if options.get(name) is not None:
                changes[key] = _number(options[name], opt)
        wind = options.get("wind")
        if wind is not None:
            parts = wind.split(",")
            if len(parts) != 2:
                raise FieldOptionError(f"expected NORTH,EAST [m/s], got {wind!r}", "--wind")
            changes["wind_north_m_s"], changes["wind_east_m_s"] = (_number(p, "--wind") for p in parts)
        seed = options.get("field_seed")
        if seed is not None:
            try:
                changes["seed"] = int(seed, 10)
            except ValueError:
                raise FieldOptionError(f"must be an integer >= 0, got {seed!r}", "--field-seed") from None
        return spec.replace(**changes)
    except FieldError as err:
        raise FieldOptionError(err.reason, OPTIONS.get(err.field, "--" + err.field)) from None
