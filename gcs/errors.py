"""Turning known errors into the CLI's one-line message and exit status 2 (bad input) or 1.

Nothing a command does ends in a traceback: :func:`no_traceback` turns running out of
memory and any unexpected exception into one line and exit 1.
"""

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


@contextlib.contextmanager
def no_traceback(what: str) -> Iterator[None]:
    """Out of memory, or any exception no handler knew: one stderr line, exit 1.

    Invalid input (:class:`MissionError`) passes through to :func:`invalid_input_exits_2`;
    click's own exits pass through too.
    """
    import click

    try:
        yield
    except (MissionError, click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
        raise
    except MemoryError:
        print(f"columba: error: {what}: out of memory (the mission is too large for this machine)",
              file=sys.stderr)
        sys.exit(EXIT_FAILED)
    except Exception as err:  # a bug: say what, not where
        text = " ".join(str(err).split())[:300]
        print(f"columba: error: {what}: internal error: {type(err).__name__}" + (f": {text}" if text else ""),
              file=sys.stderr)
        sys.exit(EXIT_FAILED)
