"""Turning known errors into the CLI's one-line message and exit status 2."""

from __future__ import annotations

import contextlib
import functools
import sys
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

from columba.planner.mission.schema import MissionError

F = TypeVar("F", bound=Callable[..., Any])

EXIT_FAILED = 1
EXIT_INVALID = 2


def invalid_input_exits_2(func: F) -> F:
    """Decorator: a :class:`MissionError` (or ValueError from input) prints one line, exits 2."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except MissionError as err:
            print(f"columba: error: {err}", file=sys.stderr)
            sys.exit(EXIT_INVALID)

    return wrapper  # type: ignore[return-value]


@contextlib.contextmanager
def planning_failure_exits_1(mission: str) -> Iterator[None]:
    """A valid mission the planner could not serve: one stderr line, exit 1."""
    from columba.planner.path.planning import PlanningError
    from columba.planner.path.tube_fit import TubeFitError

    try:
        yield
    except (PlanningError, TubeFitError) as err:
        print(f"columba: error: {mission}: planning failed: {err}", file=sys.stderr)
        sys.exit(EXIT_FAILED)
