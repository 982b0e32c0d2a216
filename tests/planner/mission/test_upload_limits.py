"""Upload limits (:class:`UploadLimits`): checked on the bytes before parsing and on the
parsed TOML before the schema and the geometry, each refusal one line naming the limit."""

from __future__ import annotations

from pathlib import Path

import pytest

from columba.gcs.daemon.config import ConfigError, load_config
from columba.planner.mission.loading import load_mission, loads_checked_mission
from columba.planner.mission.schema import DEFAULT_LIMITS, MissionError, UploadLimits, loads_mission

TABLE2 = (Path(__file__).resolve().parents[3] / "configs" / "paper_table2.toml").read_text()


def _refused(text: str, limits: UploadLimits = DEFAULT_LIMITS) -> MissionError:
    with pytest.raises(MissionError) as err:
        loads_checked_mission(text, "m.toml", limits)
    assert "\n" not in str(err.value) and str(err.value).startswith("m.toml: ")
    return err.value


def discs(n: int) -> str:
    return ", ".join(f"{{ center = [{9.0 + 0.001 * (k % 900):.3f}, 9.8], radius = 0.01 }}" for k in range(n))


def test_the_defaults_accept_every_shipped_mission() -> None:
    for path in (Path(__file__).resolve().parents[3] / "configs").glob("paper_*.toml"):
        load_mission(path)  # no limit in the way


def test_each_count_limit_is_named_with_its_value_and_the_field() -> None:
    err = _refused(TABLE2.replace("obstacles = [", f"obstacles = [{discs(2000)},"))
    assert err.field == "environment.obstacles"
    assert "2004 obstacles" in str(err) and "max_obstacles = 2000" in str(err)

    square = ", ".join(f"[{x}, {y}]" for x, y in [(9.5, 9.5), (9.9, 9.5), (9.9, 9.9)])
    many = ", ".join(f"[{9.5 + 0.4 * k / 300:.5f}, 9.9]" for k in range(300))
    poly = TABLE2.replace("[route]", f"[[environment.polygons]]\nvertices = [{square}, {many}]\n\n[route]")
    err = _refused(poly)
    assert err.field == "environment.polygons[0].vertices" and "max_polygon_vertices = 256" in str(err)
    err = _refused(poly, UploadLimits(max_polygon_vertices=1000, max_total_vertices=100))
    assert "303 polygon vertices in all" in str(err) and "max_total_vertices = 100" in str(err)

    err = _refused(TABLE2.replace('name = "', 'name = "' + "x" * 5000))
    assert err.field == "name" and "5051 characters" in str(err) and "max_string_chars = 4096" in str(err)

    err = _refused(TABLE2.replace("iterations = 200", "iterations = 100000"))
    assert err.field == "planner.iterations" and "3000000 evaluations" in str(err)

    err = _refused(TABLE2, UploadLimits(max_bytes=1000))
    assert err.field == "" and f"{len(TABLE2.encode())} bytes" in str(err) and "max_bytes = 1000" in str(err)


def test_counts_are_checked_before_the_schema_builds_anything() -> None:
    """100,000 obstacles of an invalid kind: refused by the count, not after validating them all."""
    text = TABLE2.replace("obstacles = [", "obstacles = [" + "{ radius = -1 }, " * 100_000)
    err = _refused(text, UploadLimits(max_bytes=10 << 20))
    assert "max_obstacles" in str(err)


def test_undecodable_deeply_nested_and_non_toml_files_are_one_line(tmp_path: Path) -> None:
    cases = {
        "garbage.bin": (bytes(range(256)) * 8, "not UTF-8 text"),
        "prose.txt": (b"Dear operator,\nplease fly.\n", "not valid TOML"),
        "nested.toml": (b"x = " + b"[" * 50_000, "nested too deeply"),
        "nul.toml": (b'id = "a\x00b"\n', "not valid TOML"),
    }
    for name, (data, reason) in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(MissionError) as err:
            load_mission(path)
        assert str(err.value).startswith(f"{path}: ") and reason in str(err.value), str(err.value)
        assert "\n" not in str(err.value)


def test_an_oversized_file_is_refused_by_its_size_without_being_read(tmp_path: Path) -> None:
    path = tmp_path / "huge.toml"
    with path.open("wb") as f:
        f.truncate(3 << 30)  # sparse 3 GiB: reading it would take the memory the limit protects
    with pytest.raises(MissionError) as err:
        load_mission(path)
    assert f"{3 << 30} bytes, over the limit max_bytes = {1 << 20}" in str(err.value)


def test_without_limits_a_stored_text_is_read_as_it_is() -> None:
    text = TABLE2.replace("obstacles = [", f"obstacles = [{discs(2100)},")
    assert len(loads_mission(text, "stored", None).environment.obstacles) == 2104


def test_the_daemon_config_has_an_upload_section(tmp_path: Path) -> None:
    assert load_config().upload == DEFAULT_LIMITS
    path = tmp_path / "gcs.toml"
    path.write_text("[upload]\nmax_obstacles = 10000\nmax_bytes = 4194304\n")
    cfg = load_config(path)
    assert (cfg.upload.max_obstacles, cfg.upload.max_bytes, cfg.upload.max_polygon_vertices) == (10000, 4 << 20, 256)
    path.write_text("[upload]\nmax_obstacle = 3\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert err.value.field == "upload.max_obstacle" and "unknown key" in str(err.value)
