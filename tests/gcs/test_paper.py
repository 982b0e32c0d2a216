"""``columba paper``: the quick, seeded report, checked against the runs it made.

The report's numbers must be those of its runs (re-derived from ``paper.json`` and, for
two runs, from a fresh simulation), its verdicts must follow from those numbers and the
paper's, and its explanations must hold (a time below the capacity bound only with
overlapping discs; the paper's two short paths shorter than any path that touches no
obstacle).  Nothing is compared with stored numbers.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from columba.gcs import paper
from columba.gcs.paper import PaperSettings, build_paper, claim_row, claims

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("paper")
    data = build_paper(PaperSettings(out_dir=out, quick=True, configs=CONFIGS))
    return out, data


def test_the_report_states_the_numbers_of_its_runs(built: tuple[Path, dict]) -> None:
    out, data = built
    stored = json.loads((out / "paper.json").read_text())
    report = (out / "report.md").read_text()
    # the claims follow from the runs' metrics alone, and the report prints exactly them
    assert claims(stored["runs"]) == stored["claims"] == json.loads(json.dumps(data["claims"]))
    for c in stored["claims"]:
        assert claim_row(c) in report
    # two runs re-simulated from scratch give the numbers the report took
    from columba.planner.mission.loading import load_mission
    from columba.planner.swarm.simulation import simulate

    for name, mission in (("table2_pigeon_defaults", "paper_table2.toml"), ("sine_pigeon_paper", "paper_fig6.toml")):
        fresh = simulate(load_mission(CONFIGS / mission), record=False).metrics
        run = stored["runs"][name]
        for key in ("pass_through_time_s", "min_separation_m", "conflicts", "capacity_bound_s",
                    "min_boundary_clearance_m"):
            assert run[key] == pytest.approx(fresh[key]), (name, key)


def test_its_verdicts_and_explanations_hold(built: tuple[Path, dict]) -> None:
    _, data = built
    runs = {c["id"]: c for c in data["claims"]}
    m = data["runs"]
    # verdicts: times within 15 % of the paper's, thresholds exceeded
    t = m["sine_pigeon_paper"]["pass_through_time_s"]
    assert runs["pass_pigeon_5_1"]["agrees"] == (abs(t - paper.PAPER_PASS_PIGEON_S) <= 0.15 * paper.PAPER_PASS_PIGEON_S)
    t = m["table2_pigeon_paper"]["pass_through_time_s"]
    assert runs["pass_table2"]["agrees"] == (abs(t - 4.0) <= 0.6)
    assert runs["min_separation_5_1"]["agrees"] == (m["sine_pigeon_paper"]["min_separation_m"] > 0.25)
    assert runs["min_boundary_5_1"]["agrees"] == (m["sine_pigeon_paper"]["min_boundary_clearance_m"] > 0.4)
    # the capacity bound is a floor for every safe run, and the paper's ~4 s is above it
    for name, r in m.items():
        if r["completed"] and r["pass_through_time_s"] < r["capacity_bound_s"]:
            assert r["conflicts"] > 0, name  # beaten only with discs overlapping
        assert r["capacity_bound_s"] >= r["lower_bound_distance_s"]
    assert paper.PAPER_PASS_TABLE2_S >= m["table2_pigeon_defaults"]["capacity_bound_s"]
    assert m["table2_pigeon_defaults"]["conflicts"] == 0
    assert m["table2_pigeon_defaults"]["pass_through_time_s"] >= m["table2_pigeon_defaults"]["capacity_bound_s"]


def test_tables_1_and_3(built: tuple[Path, dict]) -> None:
    out, data = built
    from columba.planner.swarm.hierarchy import Hierarchy

    h = Hierarchy.table1()
    assert all(r["same"] for r in data["table1"]) and len(data["table1"]) == 10
    assert {r["vehicle"]: tuple(r["leaders"]) for r in data["table1"]} == h.leaders
    t3 = data["table3"]
    assert {r["planner"] for r in t3["rows"]} == {"pio", "pso", "ga", "pppio"}
    for r in t3["rows"]:
        assert r["collision_free"] and r["length_m"] >= t3["exact_length_m"] - 1e-6
        # flagged exactly when the paper's length is below every path that touches no obstacle
        assert r["paper_crosses_obstacle"] == (r["paper_length_m"] < t3["shortest_touching_nothing_m"])
    assert {r["planner"] for r in t3["rows"] if r["paper_crosses_obstacle"]} == {"pio", "pppio"}
    assert t3["straight_line_crosses"] == [2]
    assert t3["exact_length_m"] > t3["shortest_touching_nothing_m"] > t3["straight_line_m"]
    report = (out / "report.md").read_text()
    assert f"{t3['exact_length_m']:.4f} m" in report and "7.117 (crosses obstacle 2)" in report


def test_the_figures_are_written(built: tuple[Path, dict]) -> None:
    out, data = built
    figs = data["figures"]
    for p in figs:
        assert (out / p).read_bytes()[:8] == PNG, p
        assert p in (out / "report.md").read_text()
    for folder in ("fig06-09_pigeon_paper_parameters", "fig06-09_pigeon_columba_defaults",
                   "fig10-13_flocking_defaults", "fig15_table2_pigeon_columba_defaults"):
        names = {Path(p).name for p in figs if Path(p).parent.name == folder}
        assert {n.split("_", 1)[1] for n in names} == {"snapshots.png", "min_distance.png",
                                                        "boundary_distance.png", "trajectories.png"}, folder
    assert "figures/fig14_table2_pio_tube.png" in figs


def test_bad_options_exit_2_naming_them(tmp_path: Path) -> None:
    from columba.gcs.commands.paper import command

    r = CliRunner().invoke(command, ["--out", str(tmp_path / "x"), "--seeds", "zero"])
    assert r.exit_code == 2 and "--seeds" in r.output
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = CliRunner().invoke(command, ["--out", str(blocker / "sub")])
    assert r.exit_code == 2 and "--out" in r.output
