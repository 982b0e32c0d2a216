"""``columba plan MISSION``: plan a mission's virtual tube and report its quality.

Prints a short human summary, or with ``--json`` one JSON object with ``planner``,
``seed``, ``path_length_m``, ``exact_length_m``, ``ratio_to_exact``, ``clearance_m``,
``plan_time_s``, ``evaluations``, ``feasible``, ``waypoints`` and ``tube``
(``centerline``, ``radius``, ``length_m``, ``min_radius_m``).  ``--plot FILE`` writes a
PNG like the paper's Figure 14.

Exit status: 0 planned; 1 the planner failed on a valid mission (or ran out of
memory: one line, never a traceback); 2 invalid input (one line on stderr naming the
file or option and the field, or the upload limit it breaks:
:class:`~columba.planner.mission.schema.UploadLimits`).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import click

from columba.gcs.errors import invalid_input_exits_2, no_traceback, planning_failure_exits_1
from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import MissionError

PLANNERS = ("pio", "pso", "ga", "pppio", "exact")


def _parse_seed(text: str | None) -> int | None:
    if text is None:
        return None
    try:
        seed = int(text, 10)
    except ValueError:
        seed = -1
    if seed < 0:
        raise MissionError(f"must be a non-negative integer, got {text!r}", source="columba plan", field="--seed")
    return seed


def main(
    mission_path: str | Path,
    *,
    planner: str | None = None,
    seed: int | None = None,
    plot: str | Path | None = None,
) -> dict[str, Any]:
    """Load, validate and plan a mission; returns the ``--json`` object.

    Raises :class:`MissionError` for invalid input and :class:`columba.planner.path.planning.PlanningError`
    when the planner fails.
    """
    from columba.planner.path.planning import plan_mission
    from columba.planner.swarm.conditions import check_conditions

    if planner is not None and planner not in PLANNERS:
        raise MissionError(
            f"unknown planner {planner!r}; choose one of {', '.join(PLANNERS)}",
            source="columba plan",
            field="--planner",
        )
    mission = load_mission(mission_path)
    t0 = time.perf_counter()
    plan = plan_mission(mission, algorithm=planner, seed=seed)
    check_conditions(mission, str(mission_path), plan.tube)  # the declared [conditions] vs the law's margins
    plan_time_s = time.perf_counter() - t0
    out = {"mission": mission.id, **plan.to_dict(), "plan_time_s": plan_time_s}
    if plot is not None:
        from columba.gcs.figures.tube import write_plan_figure

        try:
            write_plan_figure(plot, mission, plan)
        except OSError as err:
            raise MissionError(
                f"cannot write {str(plot)!r}: {err.strerror or err}", source="columba plan", field="--plot"
            ) from None
        out["plot"] = str(plot)
    return out


def summary(result: dict[str, Any]) -> str:
    """The human summary of a ``main`` result."""
    tube = result["tube"]
    radius = tube["radius"]
    lines = [f"{result['mission']}: planner {result['planner']}"
             + (f" (seed {result['seed']})" if result["seed"] is not None else "")]
    if result["exact_length_m"] is not None:
        lines.append(
            f"  path {result['path_length_m']:.4f} m, exact {result['exact_length_m']:.4f} m at "
            f"{result['clearance_m']:g} m clearance: ratio {result['ratio_to_exact']:.5f}"
        )
    else:
        lines.append(f"  given tube, centre line {result['path_length_m']:.3f} m")
    lines.append(
        f"  {len(result['waypoints'])} waypoints, {result['evaluations']} evaluations, "
        f"{'feasible' if result['feasible'] else 'NOT feasible'}, planned in {result['plan_time_s']:.3f} s"
    )
    lines.append(
        f"  tube: {len(tube['centerline'])} samples, length {tube['length_m']:.3f} m, "
        f"radius {min(radius):.3f}..{max(radius):.3f} m"
    )
    if "plot" in result:
        lines.append(f"  figure: {result['plot']}")
    return "\n".join(lines)


class _OneLineUsageErrors(click.Command):
    """Usage errors (missing MISSION, unknown option) as one stderr line and exit 2."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        try:
            return super().parse_args(ctx, args)
        except click.UsageError as err:
            message = " ".join(err.format_message().split())
            print(f"columba: error: columba plan: {message} (see columba plan --help)", file=sys.stderr)
            sys.exit(2)


@click.command("plan", cls=_OneLineUsageErrors)
@click.argument("mission", metavar="MISSION")
@click.option("--planner", "planner", default=None, metavar="|".join(PLANNERS),
              help="Planner to use (default: the mission's, normally pio).")
@click.option("--seed", "seed", default=None, metavar="N", help="Random seed (default: the mission's).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a summary.")
@click.option("--plot", "plot", default=None, metavar="FILE", help="Write a PNG of the tube (like Figure 14).")
@invalid_input_exits_2
def command(mission: str, planner: str | None, seed: str | None, as_json: bool, plot: str | None) -> None:
    """Plan MISSION's virtual tube and compare it with the exact shortest path."""
    with no_traceback(mission), planning_failure_exits_1(mission):
        result = main(mission, planner=planner, seed=_parse_seed(seed), plot=plot)
    if as_json:
        click.echo(json.dumps(result))
    else:
        click.echo(summary(result))
