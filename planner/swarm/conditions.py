"""The field conditions a mission declares (``[conditions]``), against the law's margins.

:func:`check_conditions` refuses a mission whose start spacing or tube cannot keep the
discs plus the margins the plan derives from its conditions
(:meth:`columba.planner.swarm.control.ControlParams.for_mission`), with a
:class:`~columba.planner.mission.schema.MissionError` naming the condition and the
numbers.  It lives with the law (the mission layer does not know the law's defaults) and
is called by ``columba plan``, :func:`columba.planner.swarm.simulation.simulate` (so
``columba simulate``) and the daemon's compile of an upload: one check for all three.
"""

from __future__ import annotations

from columba.planner.mission.schema import Mission, MissionError
from columba.planner.swarm.control import ControlParams
from columba.planner.tube import Tube


def check_conditions(mission: Mission, source: str = "<mission>", tube: Tube | None = None) -> None:
    """Refuse a mission its declared ``[conditions]`` cannot be flown safely in.

    The law (:class:`columba.planner.swarm.control.ControlParams`, margins from
    :meth:`~columba.planner.swarm.control.ControlParams.for_mission`) holds two vehicles
    where its hard limit is reached: discs ``2 r_p`` plus both position margins plus
    ``2 dt`` of the disturbance speed (what a gust closes in the period before the
    command answers); it holds ``xi`` ``r_p + m + dt w`` from a wall.  A start formation
    denser than ``2 r_p + m + 2 dt w`` (a pack standing still may start inside its
    position margins by one margin: noise moves no vehicle, and the law reopens the
    measured gaps first; measured with benchmarks/field_mc.py), plus, under any gust,
    one safety-disc allowance ``r_s - r_p``: the hard limit is on the filtered positions
    ``xi``, and vehicles merging at different speeds have their discs ``|v_i - v_j| / l``
    away from them (measured: Table 2's 0.55 m pack conflicts while merging into the
    narrowing even under 0.05 m/s gusts, the sine tube's 0.8 m grid under 0.5 m/s flies
    clean), or a tube narrower than
    ``r_p + m + dt w`` at its narrowest, would be flown into a conflict or a wall contact:
    refused, naming the condition that needs the room and the numbers.  A declared
    ``dropout_s`` adds the drift ``w dropout_s`` of a vehicle whose telemetry is lost (it
    is commanded zero and nobody sees where the gusts take it; measured: all 4 conflict
    runs of 250 of the sine tube at rtk + gusts + spread + 1 % dropouts were in outages of
    1.3-1.5 s).  A declared ``link_delay_s`` grows the position margin by ``w 2
    link_delay_s``, as the agents' law does in flight with the round trip they measure
    (:func:`columba.planner.swarm.neighbours.degraded`, ``unseen_s``): the gusts act that
    long before the law answers, and a start pack denser than that margin cannot be
    opened in time (measured: the sine tube's 0.8 m grid in 0.5 m/s gusts over 80 +/- 40 ms
    links with 20 % loss, a pair closed from 0.8 m to 0.31 m in the 1.2 s after lift-off).
    Calm conditions (the default) check nothing.
    """
    cond = mission.conditions
    if cond.calm:
        return
    params = ControlParams.for_mission(mission)
    m, w, dt, r_p = params.position_margin_m, params.disturbance_m_s, params.dt, params.r_p
    noise = "conditions.pos_bias_m" if cond.pos_bias_m > cond.pos_noise_m else "conditions.pos_noise_m"
    wind = "conditions.gust_m_s" if cond.gust_m_s or cond.wind_rejected else "conditions.wind_m_s"
    noise_key = noise.split(".")[1]
    why = (f"position margin {m:.3f} m per vehicle (from {noise_key} {getattr(cond, noise_key):g}), "
           f"disturbance {w:.2f} m/s (from gust_m_s {cond.gust_m_s:g}"
           + ("" if cond.wind_rejected else f" + wind_m_s {cond.wind_m_s:g} not rejected") + ")")
    allowance = params.r_s - r_p if w > 0 else 0.0
    drift = w * cond.dropout_s  # a vehicle without telemetry drifts unseen: no margin of the law covers it
    unseen = w * 2.0 * cond.link_delay_s  # the law's margin in flight over the link's round trip
    field = noise if m >= 2.0 * dt * w + allowance else wind
    if drift > max(m, 2.0 * dt * w + allowance):
        field = "conditions.dropout_s"
    spacing = float(mission.swarm.formation.spacing_m)
    need = 2.0 * r_p + m + unseen + 2.0 * dt * w + allowance + drift
    if unseen and spacing >= need - unseen - 1e-9:  # the delayed link is what tips it
        field = "conditions.link_delay_s"
    if spacing < need - 1e-9:
        gusty = f" + r_s - r_p {allowance:g} m" if allowance else ""
        if drift:
            gusty += f" + {w:.2f} m/s x dropout_s {cond.dropout_s:g} s"
        if unseen:
            gusty += f" + {w:.2f} m/s x 2 link_delay_s {cond.link_delay_s:g} s"
        raise MissionError(
            f"these conditions need a start spacing of at least {need:.3f} m (2 r_p {2 * r_p:g} m + "
            f"{m:.3f} m + 2 x {w:.2f} m/s x dt {dt:g} s{gusty}; {why}), but swarm.formation.spacing_m is "
            f"{spacing:g} m: the start pack would be flown into a conflict",
            source=source, field=field)
    if tube is None:
        if mission.tube.given is not None:
            tube = Tube.from_given(mission.tube.given)
        elif mission.tube.sine is not None:
            tube = Tube.from_sine(mission.tube.sine)
    radius = float(tube.min_radius) if tube is not None else float(mission.tube.min_radius_m)
    need_r = r_p + m + unseen + dt * w + drift
    if radius < need_r - 1e-9:
        what = "the tube's narrowest radius" if tube is not None else "tube.min_radius_m"
        raise MissionError(
            f"these conditions need a tube radius of at least {need_r:.3f} m (r_p {r_p:g} m + {m:.3f} m + "
            f"{w:.2f} m/s x dt {dt:g} s" + (f" + {drift:.3f} m of drift in a dropout" if drift else "")
            + (f" + {unseen:.3f} m over the link's round trip" if unseen else "")
            + f"; {why}), but {what} is {radius:.3f} m: a disc would be flown "
            "into the wall",
            source=source, field=("conditions.link_delay_s" if unseen and radius >= need_r - unseen - 1e-9
                                  else noise if m >= dt * w else wind))
