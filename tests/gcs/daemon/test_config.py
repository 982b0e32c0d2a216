"""GCS configuration: defaults, then the TOML file, then CLI options; errors name the field."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from columba.gcs.daemon.config import ConfigError, load_config
from columba.gcs.zenoh_session import DEFAULT_ENDPOINT

REPO = Path(__file__).resolve().parents[3]


def test_defaults_host_a_loopback_router_and_listen_on_14550() -> None:
    cfg = load_config()
    settings = cfg.zenoh.settings()
    assert (settings.mode, settings.listen, settings.connect, settings.multicast_scouting) == (
        "router", [DEFAULT_ENDPOINT], [], False)
    assert (cfg.mavlink.port, cfg.mavlink.bind) == (14550, "127.0.0.1")
    assert cfg.resolved_tlog_dir == cfg.data_dir / "tlogs"
    assert cfg.lost_timeout_s < 3.0  # "lost within 3 s" needs a timeout below it


def test_file_then_command_line(tmp_path: Path) -> None:
    path = tmp_path / "gcs.toml"
    path.write_text(
        'data_dir = "data"\nprefix = "site-a"\nlost_timeout_s = 1.5\n'
        '[zenoh]\nconnect = ["tcp/10.0.0.2:7447"]\n[mavlink]\nport = 14600\n'
    )
    cfg = load_config(path)
    assert cfg.data_dir == tmp_path / "data"  # relative to the file
    assert cfg.prefix == "site-a" and cfg.mavlink.port == 14600
    settings = cfg.zenoh.settings()
    assert (settings.mode, settings.listen, settings.connect) == ("client", [], ["tcp/10.0.0.2:7447"])
    over = load_config(path, {"mavlink": {"port": 15000, "bind": None}, "prefix": None, "data_dir": "/srv/c"})
    assert over.mavlink.port == 15000 and over.prefix == "site-a" and over.data_dir == Path("/srv/c")


def test_explicit_mode_and_listen_win(tmp_path: Path) -> None:
    cfg = load_config(overrides={"zenoh": {"mode": "router", "listen": ["tcp/0.0.0.0:7447"],
                                           "connect": ["tcp/10.0.0.3:7447"]}})
    s = cfg.zenoh.settings()
    assert (s.mode, s.listen, s.connect) == ("router", ["tcp/0.0.0.0:7447"], ["tcp/10.0.0.3:7447"])


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[mavlink]\nport = 70000\n", "mavlink.port"),
        ("[zenoh]\nmode = 'mesh'\n", "zenoh.mode"),
        ("lost_timeout_s = -1\n", "lost_timeout_s"),
        ("[zenoh]\nconfig_file = 'missing.json5'\n", "zenoh.config_file"),
        ("colour = 'blue'\n", "colour"),
    ],
)
def test_errors_name_the_file_and_the_field(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.field == field
    assert str(info.value).startswith(f"{path}: {field}: ")


def test_unreadable_or_broken_files_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("data_dir = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)


def test_shipped_examples_are_valid() -> None:
    cfg = load_config(REPO / "configs" / "gcs.toml")
    assert (cfg.prefix, cfg.mavlink.port, cfg.lost_timeout_s) == ("columba", 14550, 2.0)  # what the file says
    import zenoh

    zenoh.Config.from_file(str(REPO / "configs" / "zenoh-client.json5"))  # parses as a Zenoh config


@pytest.mark.timeout(60)
def test_serve_with_a_bad_config_exits_2_with_one_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[mavlink]\nport = 'x'\n")
    proc = subprocess.run([sys.executable, "-m", "columba.gcs.cli", "gcs", "serve", "--config", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "mavlink.port" in lines[0] and str(path) in lines[0]
