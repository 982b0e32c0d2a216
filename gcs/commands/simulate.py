"""``columba simulate MISSION``: fly a mission's swarm through its tube offline.

The tube is the mission's (planned, or given / sinusoidal outright), the swarm and
formation the mission's, the controller ``pigeon`` (the paper's law with the mission's
parameters; unset ones take Columba's defaults) or the ``flocking`` baseline.  Prints a
short summary, or with ``--json`` one JSON object with at least ``controller``, ``n``,
``completed``, ``pass_through_time_s``, ``lower_bound_time_s``, ``min_separation_m``,
``conflicts`` (pair-events closer than 2 r_p), ``conflicts_rp`` (closer than r_p),
``min_boundary_clearance_m``, ``tube_exits``, the capacity bound (``capacity_bound_s``,
``ratio_to_capacity_bound`` and ``capacity``: the narrowest section's lanes and vehicles
per second at 2 r_p and v_max, :mod:`columba.planner.swarm.capacity`) and the disc figures (the vehicle as a disc
of radius r_p): ``min_disc_obstacle_gap_m``, ``obstacle_contacts``,
``min_disc_boundary_clearance_m`` and ``disc_exits`` (:mod:`columba.planner.swarm.metrics`).
``--plot-dir DIR`` writes PNGs like the paper's Figures 6-9.

Field conditions, the same options and models as ``columba sim spawn``
(:mod:`columba.gcs.commands.field_options`, :mod:`columba.planner.swarm.field`):
``--sensor``, ``--pos-noise``, ``--pos-bias``, ``--vel-noise``, ``--dropout``, ``--wind N,E``,
``--gust``, ``--wind-rejection``, ``--gain-spread``, ``--vmax-spread``, ``--field-seed`` and
the time constants.  The controller sees the measured state; the metrics judge the true one.

Exit status: 0 simulated (whatever the metrics say); 1 the tube could not be planned;
2 invalid input (one line on stderr naming the file or option and the field).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from columba.gcs.commands.field_options import FieldOptionError, field_options, field_spec
from columba.gcs.errors import invalid_input_exits_2, no_traceback, planning_failure_exits_1
from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import MissionError
from columba.planner.swarm.field import FieldSpec

CONTROLLERS = ("pigeon", "flocking")


def _parse_int(text: str | None, option: str) -> int | None:
    if text is None:
        return None
    try:
        return int(text, 10)
    except ValueError:
        raise MissionError(f"must be an integer, got {text!r}", source="columba simulate", field=option) from None


def _parse_latency(text: str | None, option: str = "--latency-ms") -> float:
    if text is None:
        return 0.0
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (value >= 0.0 and value < 10_000):
        raise MissionError(f"must be a number of milliseconds >= 0, got {text!r}",
                           source="columba simulate", field=option)
    return value / 1000.0


def main(
    mission_path: str | Path,
    *,
    controller: str | None = None,
    seed: int | None = None,
    plot_dir: str | Path | None = None,
    latency_s: float = 0.0,
    own_latency_s: float = 0.0,
    field: FieldSpec | None = None,
    flocking_params: str | Path | None = None,
) -> dict[str, Any]:
    """Load, validate and simulate a mission; returns the ``--json`` object.

    ``field``: sensor noise, dropouts, wind and vehicle spread (None: calm).
    ``flocking_params``: the flocking baseline's parameters: ``"tuned"``
    (``configs/flocking_tuned.toml``) or a TOML file with a ``[flocking]`` table; None:
    its defaults.  Either way at the mission's ``v_max`` and run-out.

    Raises :class:`MissionError` for invalid input (including a swarm that does not fit
    in the tube's start terminal).
    """
    from columba.planner.swarm.simulation import simulate

    if controller is not None and controller not in CONTROLLERS:
        raise MissionError(f"unknown controller {controller!r}; choose pigeon or flocking",
                           source="columba simulate", field="--controller")
    mission = load_mission(mission_path)
    flocking = None
    if flocking_params is not None:
        import dataclasses

        from columba.planner.swarm.control import ControlParams
        from columba.planner.swarm.flocking import load_params, tuned_file

        path = tuned_file() if str(flocking_params) == "tuned" else Path(flocking_params)
        try:
            base = load_params(path)
        except (OSError, ValueError) as err:
            raise MissionError(str(err), source="columba simulate", field="--flocking-params") from None
        law = ControlParams.for_mission(mission)
        flocking = dataclasses.replace(base, v_max=law.v_max, exit_distance_m=law.exit_distance_m)
    try:
        result = simulate(mission, controller=controller, seed=seed, latency_s=latency_s,  # type: ignore[arg-type]
                          own_latency_s=own_latency_s, record=plot_dir is not None, field=field, flocking=flocking)
    except ValueError as err:
        if isinstance(err, MissionError):
            raise
        raise MissionError(str(err).removeprefix("swarm.formation: "), source=str(mission_path),
                           field="swarm.formation" if "fit" in str(err) else "controller") from None
    out = {"mission": mission.id, **result.to_dict(), "own_latency_s": own_latency_s}
    if result.field.active:
        out["field_description"] = result.field.describe()
    if plot_dir is not None:
        from columba.gcs.figures.swarm import write_swarm_figures

        out["plots"] = [str(p) for p in write_swarm_figures(result, plot_dir, mission)]
    return out


def _fmt(value: float | None, unit: str, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f} {unit}"


def summary(r: dict[str, Any]) -> str:
    """The human summary of a ``main`` result."""
    done = "completed" if r["completed"] else f"did NOT complete ({r['passed']}/{r['n']} passed)"
    ratio = f" ({r['ratio_to_lower_bound']:.2f} x the lower bound)" if r["ratio_to_lower_bound"] else ""
    lines = [
        f"{r['mission']}: {r['controller']}, {r['n']} vehicles, {done}",
        f"  pass-through {_fmt(r['pass_through_time_s'], 's', 2)}{ratio}; lower bound "
        f"{_fmt(r['lower_bound_time_s'], 's', 2)}",
        *([f"  capacity bound {_fmt(r['capacity_bound_s'], 's', 2)}"
           + (f" ({r['ratio_to_capacity_bound']:.2f} x)" if r.get("ratio_to_capacity_bound") else "")
           + f": narrowest section {cap['width_m']:.2f} m wide, {cap['lanes']} lane(s) at 2 r_p, "
           f"{cap['vehicles_per_s']:.1f} vehicles/s at v_max"] if (cap := r.get("capacity")) else []),
        f"  min separation {_fmt(r['min_separation_m'], 'm')} at {_fmt(r['min_separation_time_s'], 's', 2)} "
        f"(r_p {r['r_p_m']:g} m, 2 r_p {2 * r['r_p_m']:g} m); conflicts < 2 r_p: {r['conflicts']}, "
        f"< r_p: {r['conflicts_rp']}",
        *([f"  field: {r['field_description']}"] if r.get("field_description") else []),
        f"  min boundary clearance {_fmt(r['min_boundary_clearance_m'], 'm')}; tube exits: {r['tube_exits']}",
        f"  discs (r_p): min clearance to the tube wall {_fmt(r['min_disc_boundary_clearance_m'], 'm')}, "
        f"disc exits: {r['disc_exits']}; min gap to an obstacle {_fmt(r['min_disc_obstacle_gap_m'], 'm')}"
        + (f" (obstacle {r['min_disc_obstacle']}, vehicle {r['min_disc_obstacle_vehicle']})"
           if r.get("min_disc_obstacle") else "")
        + f", obstacle contacts: {r['obstacle_contacts']}",
    ]
    for p in r.get("plots", []):
        lines.append(f"  figure: {p}")
    return "\n".join(lines)


@click.command("simulate")
@click.argument("mission", metavar="MISSION")
@click.option("--controller", "controller", default=None, metavar="pigeon|flocking",
              help="Controller (default: the mission's, normally pigeon).")
@click.option("--seed", "seed", default=None, metavar="N", help="Start-jitter seed (default: the mission's).")
@click.option("--latency-ms", "latency_ms", default=None, metavar="MS",
              help="Age of the neighbour states the pigeon agents use (default 0).")
@click.option("--own-latency-ms", "own_latency_ms", default=None, metavar="MS",
              help="Age of each agent's own state, used as it is (telemetry delay; default 0).")
@click.option("--flocking-params", "flocking_params", default=None, metavar="tuned|FILE",
              help="The flocking baseline's parameters: the tuned set or a TOML [flocking] table.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a summary.")
@click.option("--plot-dir", "plot_dir", default=None, metavar="DIR",
              help="Write PNGs like the paper's Figures 6-9 into DIR.")
@field_options
@invalid_input_exits_2
def command(mission: str, controller: str | None, seed: str | None, latency_ms: str | None,
            own_latency_ms: str | None, flocking_params: str | None, as_json: bool, plot_dir: str | None,
            **field: str | None) -> None:
    """Simulate MISSION's swarm passing through its virtual tube."""
    try:
        spec = field_spec(field)
    except FieldOptionError as err:
        raise MissionError(err.reason, source="columba simulate", field=err.option) from None
    with no_traceback(mission), planning_failure_exits_1(mission):
        result = main(mission, controller=controller, seed=_parse_int(seed, "--seed"),
                      plot_dir=plot_dir, latency_s=_parse_latency(latency_ms),
                      own_latency_s=_parse_latency(own_latency_ms, "--own-latency-ms"), field=spec,
                      flocking_params=flocking_params)
    if as_json:
        click.echo(json.dumps(result))
    else:
        click.echo(summary(result))
