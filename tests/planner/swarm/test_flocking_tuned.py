"""The flocking baseline takes tuned parameters as data, and changes nothing unless asked."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from columba.planner.mission.schema import MissionError
from columba.planner.swarm.flocking import FLOCKING_DEFAULTS, FlockingParams, load_params, tuned_file, tuned_params

SINE = Path(__file__).resolve().parents[3] / "configs" / "sine_tube.toml"


def test_the_tuned_set_is_data_and_the_defaults_are_untouched() -> None:
    tuned = load_params(tuned_file())
    assert tuned != FLOCKING_DEFAULTS and FlockingParams() == FLOCKING_DEFAULTS
    assert tuned_params(v_max=2.0).v_max == 2.0 and tuned_params(v_max=2.0).p_rep == tuned.p_rep


def test_a_bad_parameter_file_names_the_field(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="flocking.bogus: unknown parameter"):
        FlockingParams.from_dict({"bogus": 1.0})
    with pytest.raises(ValueError, match="flocking.p_rep must be a non-negative number"):
        dataclasses.replace(FLOCKING_DEFAULTS, p_rep=-1.0)
    bad = tmp_path / "f.toml"
    bad.write_text("[flocking]\nv_flock = 2.0\nbogus = 1\n")
    from columba.gcs.commands.simulate import main

    with pytest.raises(MissionError, match="--flocking-params.*flocking.bogus"):
        main(SINE, controller="flocking", flocking_params=bad)


def test_simulate_flies_the_file_it_is_given(tmp_path: Path) -> None:
    from columba.gcs.commands.simulate import main

    slow = tmp_path / "slow.toml"
    slow.write_text("[flocking]\nv_flock = 1.0\n")
    out = main(SINE, controller="flocking", flocking_params=slow)
    assert out["flocking_params"]["v_flock"] == 1.0 and out["flocking_params"]["exit_distance_m"] == 3.0
    assert out["pass_through_time_s"] > 1.5 * out["capacity_bound_s"]  # a third of the speed shows
