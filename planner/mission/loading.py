"""Loading a mission file: its schema, then (by default) its geometric feasibility."""

from __future__ import annotations

from pathlib import Path

from columba.planner.mission.feasibility import check_mission
from columba.planner.mission.schema import Mission, MissionError, loads_mission


def loads_checked_mission(text: str, source: str = "<mission>") -> Mission:
    """Parse mission TOML text, then check its geometry (what :func:`load_mission` does
    for a file)."""
    mission = loads_mission(text, source)
    check_mission(mission, source=source)
    return mission


def load_mission(path: str | Path, *, check_geometry: bool = True) -> Mission:
    """Load and validate a mission file.

    With ``check_geometry`` the start/goal clearance and route feasibility are also
    checked (:func:`columba.planner.mission.feasibility.check_mission`).
    """
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise MissionError(f"cannot read: {err.strerror}", source=source) from None
    return loads_checked_mission(text, source) if check_geometry else loads_mission(text, source)
