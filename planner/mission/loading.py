"""Loading a mission file: its size, its schema, then (by default) its geometric feasibility.

Every entry point takes :class:`~columba.planner.mission.schema.UploadLimits` (default
:data:`~columba.planner.mission.schema.DEFAULT_LIMITS`): the size and the encoding are
checked on the raw bytes before parsing, the counts right after TOML parsing, before
the schema builds objects and before any geometry.  ``limits=None`` checks nothing
(for text that was checked once already).
"""

from __future__ import annotations

from pathlib import Path

from columba.planner.mission.feasibility import check_mission
from columba.planner.mission.schema import (
    DEFAULT_LIMITS,
    Mission,
    MissionError,
    UploadLimits,
    decode_mission_bytes,
    loads_mission,
)


def loads_checked_mission(text: str, source: str = "<mission>",
                          limits: UploadLimits | None = DEFAULT_LIMITS) -> Mission:
    """Parse mission TOML text, then check its geometry (what :func:`load_mission` does
    for a file)."""
    mission = loads_mission(text, source, limits)
    check_mission(mission, source=source)
    return mission


def read_mission_text(path: str | Path, limits: UploadLimits | None = DEFAULT_LIMITS) -> str:
    """A mission file's text: readable, at most ``limits.max_bytes`` (checked before
    reading it), UTF-8; else a :class:`MissionError` naming the file."""
    path = Path(path)
    source = str(path)
    try:
        size = path.stat().st_size
        if limits is not None and size > limits.max_bytes:  # not read at all
            raise MissionError(f"{size} bytes, over the limit max_bytes = {limits.max_bytes}", source=source)
        with path.open("rb") as f:  # bounded even for a pipe or a device
            data = f.read() if limits is None else f.read(limits.max_bytes + 1)
    except OSError as err:
        raise MissionError(f"cannot read: {err.strerror or err}", source=source) from None
    return decode_mission_bytes(data, source, limits)


def load_mission(path: str | Path, *, check_geometry: bool = True,
                 limits: UploadLimits | None = DEFAULT_LIMITS) -> Mission:
    """Load and validate a mission file.

    With ``check_geometry`` the start/goal clearance and route feasibility are also
    checked (:func:`columba.planner.mission.feasibility.check_mission`).
    """
    source = str(path)
    text = read_mission_text(path, limits)
    return loads_checked_mission(text, source, limits) if check_geometry else loads_mission(text, source, limits)
