"""Turning known errors into the CLI's one-line message and exit status 2."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from planner.mission import MissionError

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
