"""The law under declared field conditions: margins derived from ``[conditions]``, the
mission check that refuses what cannot be flown safely (naming the condition), and a
few seeded offline runs in gusts that the margin-free law flies into a conflict."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from columba.planner.swarm.conditions import check_conditions as check_mission
from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import ConditionsSpec, MissionError
from columba.planner.swarm.control import ControlParams
from columba.planner.swarm.field import FieldSpec
from columba.planner.swarm.simulation import mission_tube, simulate

ROOT = Path(__file__).resolve().parents[3]
SINE = ROOT / "configs" / "sine_tube.toml"
TABLE2 = ROOT / "configs" / "paper_table2.toml"


def test_calm_conditions_leave_the_law_as_it_was() -> None:
    mission = load_mission(SINE)
    assert mission.conditions.calm
    assert ControlParams.for_mission(mission) == ControlParams.from_spec(mission.controller)
    assert ControlParams.for_mission(mission).position_margin_m == 0.0


def test_declared_conditions_give_the_margins() -> None:
    mission = load_mission(SINE).model_copy(
        update={"conditions": ConditionsSpec(pos_noise_m=0.02, vel_noise_m_s=0.02, gust_m_s=0.5, wind_m_s=2.0)})
    params = ControlParams.for_mission(mission)
    assert params.position_margin_m == pytest.approx(2.0 * (0.02 ** 2 + (0.02 / params.gain_l) ** 2) ** 0.5)
    assert params.disturbance_m_s == pytest.approx(1.25)  # 2.5 gust sigma; the steady wind is rejected
    unrejected = mission.model_copy(update={"conditions": ConditionsSpec(gust_m_s=0.5, wind_m_s=2.0,
                                                                         wind_rejected=False)})
    assert ControlParams.for_mission(unrejected).disturbance_m_s == pytest.approx(3.25)


@pytest.mark.parametrize("conditions, field", [
    (ConditionsSpec(gust_m_s=0.5, wind_m_s=2.0), "conditions.gust_m_s"),
    (ConditionsSpec(pos_noise_m=0.3, vel_noise_m_s=0.1), "conditions.pos_noise_m"),
])
def test_the_check_refuses_table2_naming_the_condition_and_the_numbers(conditions: ConditionsSpec,
                                                                      field: str) -> None:
    mission = load_mission(TABLE2).model_copy(update={"conditions": conditions})
    with pytest.raises(MissionError) as err:
        check_mission(mission, "t2.toml")
    assert err.value.field == field
    assert "swarm.formation.spacing_m is 0.55 m" in str(err.value)
    assert str(err.value).startswith(f"t2.toml: {field}: these conditions need a start spacing of at least")


def test_the_check_refuses_the_sine_tube_that_must_ride_out_telemetry_outages_in_gusts() -> None:
    gusty = ConditionsSpec(pos_noise_m=0.02, vel_noise_m_s=0.02, gust_m_s=0.5, wind_m_s=2.0)
    check_mission(load_mission(SINE).model_copy(update={"conditions": gusty}))
    outages = gusty.model_copy(update={"dropout_s": 0.9})
    with pytest.raises(MissionError) as err:
        check_mission(load_mission(SINE).model_copy(update={"conditions": outages}), "sine.toml")
    assert err.value.field == "conditions.dropout_s"
    assert "1.25 m/s x dropout_s 0.9 s" in str(err.value) and "spacing_m is 0.8 m" in str(err.value)


def test_the_check_refuses_the_sine_tube_in_gusts_over_a_delayed_link() -> None:
    """The gusts act for the link's round trip before the law answers: the margin the
    agents add in flight (``w x round trip``) must fit in the start pack."""
    gusty = ConditionsSpec(pos_noise_m=0.02, vel_noise_m_s=0.02, gust_m_s=0.5, wind_m_s=2.0)
    check_mission(load_mission(SINE).model_copy(update={"conditions": gusty.model_copy(update={"link_delay_s": 0.005})}))
    delayed = gusty.model_copy(update={"link_delay_s": 0.08})
    with pytest.raises(MissionError) as err:
        check_mission(load_mission(SINE).model_copy(update={"conditions": delayed}), "sine.toml")
    assert err.value.field == "conditions.link_delay_s"
    assert "1.25 m/s x 2 link_delay_s 0.08 s" in str(err.value) and "spacing_m is 0.8 m" in str(err.value)
    assert "at least 0.966 m" in str(err.value)  # 0.5 + 0.041 + 1.25 x 0.16 + 2 x 1.25 x 0.05 + 0.1
    # a delayed link without gusts asks for nothing more: the Smith predictor carries the commands
    check_mission(load_mission(TABLE2).model_copy(
        update={"conditions": ConditionsSpec(pos_noise_m=0.02, vel_noise_m_s=0.02, link_delay_s=0.08)}))


def test_table2_at_rtk_noise_and_the_sine_tube_in_gusts_pass_the_check() -> None:
    check_mission(load_mission(TABLE2).model_copy(
        update={"conditions": ConditionsSpec(pos_noise_m=0.02, vel_noise_m_s=0.02)}))
    check_mission(load_mission(SINE).model_copy(
        update={"conditions": ConditionsSpec(pos_noise_m=0.02, vel_noise_m_s=0.02, gust_m_s=0.5, wind_m_s=2.0)}))


def test_columba_plan_refuses_with_exit_2_and_a_line_naming_the_field(tmp_path: Path) -> None:
    text = TABLE2.read_text() + "\n[conditions]\ngust_m_s = 0.5\nwind_m_s = 2.0\n"
    path = tmp_path / "gusty.toml"
    path.write_text(text)
    out = subprocess.run([sys.executable, "-m", "columba.gcs.cli", "plan", str(path)], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2
    assert "conditions.gust_m_s" in out.stderr and "spacing" in out.stderr
    assert "Traceback" not in out.stderr


# Seeds of the sine tube in 2 m/s wind + 0.5 m/s gusts (rejected over 4 s) that the
# margin-free law of the defaults before issue 14 flew into a conflict in the start pack
# within 2 s (min 0.397 m and 0.472 m): benchmarks/field_mc.py's row ``wind``, runs 15 and
# 89 (field seed, wind N, E).  The issue-14 defaults keep 2 r_p there without margins too
# (and in field_mc's first 60 ``wind`` runs, whole passages): the margins stay for the
# guarantee, which the declared plan must keep.
GUSTY = ((15, 1.352185802965114, -1.4736327745607418), (89, 1.8389647192410703, -0.7862625270141084))


def test_the_sine_tube_in_gusts() -> None:
    base = load_mission(SINE)
    tube = mission_tube(base)
    declared = base.model_copy(update={"conditions": ConditionsSpec(gust_m_s=0.5, wind_m_s=2.0)})
    check_mission(declared)
    for seed, north, east in GUSTY:
        spec = FieldSpec(gust_m_s=0.5, gust_tau_s=2.0, wind_rejection_tau_s=4.0, wind_north_m_s=north,
                         wind_east_m_s=east, seed=seed)
        # what the plan flies: the declared conditions' margins, the whole passage
        m = simulate(declared, tube=tube, record=False, field=spec).metrics
        assert m["completed"]
        assert m["conflicts"] == 0 and m["min_separation_m"] >= 0.5, (seed, m["min_separation_m"])
        assert m["obstacle_contacts"] == 0 and m["disc_exits"] == 0
