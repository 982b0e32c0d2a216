"""The mission phase machine, as a table of allowed moves (pure: no clock, no I/O).

Phases: ``idle`` (no mission), ``planned``, ``flying``, ``holding``, ``landing``
(commanded before the verdict), ``completed``, ``failed``, ``aborted``.

A user command moves the phase only where :data:`MOVES` lists it.  ``start`` is the one
command that can be refused; ``hold``, ``land`` and ``abort`` are safety commands, never
refused while a mission exists: where the table has no move they leave the phase as it
is and are still sent to the swarm.  The verdict (:mod:`columba.gcs.daemon.verdict`)
moves a flying mission to ``completed`` or ``failed`` (:data:`VERDICTS`).  Uploads are
refused while a mission is in flight unless they repeat it exactly
(:func:`upload_refusal`).
"""

from __future__ import annotations

from dataclasses import dataclass

PHASES = ("idle", "planned", "flying", "holding", "landing", "completed", "failed", "aborted")
IN_FLIGHT = frozenset({"flying", "holding", "landing"})
FINAL = frozenset({"completed", "failed", "aborted"})
COMMANDS = ("start", "hold", "land", "abort")
REFUSABLE = frozenset({"start"})

# command -> {phase it moves -> phase after}
MOVES: dict[str, dict[str, str]] = {
    "start": {"planned": "flying", "holding": "flying"},
    "hold": {"flying": "holding", "holding": "holding"},
    "land": {"planned": "landing", "flying": "landing", "holding": "landing"},
    "abort": {phase: "aborted" for phase in PHASES if phase not in FINAL},
}

# verdict -> {phase it applies in -> phase after}.  A failure that aborted the flight
# (``failure.abort_on_failure``) and then ends it is still judged ``failed``.
VERDICTS: dict[str, dict[str, str]] = {
    "completed": {"flying": "completed"},
    "failed": {"flying": "failed", "aborted": "failed"},
}

_ENDS_EARLY = frozenset({"landing", "aborted"})


@dataclass(frozen=True)
class Move:
    """One accepted command: the phase before and after, and what it switches."""

    command: str
    before: str
    after: str

    @property
    def ends_flight_early(self) -> bool:
        """The mission stops before its verdict: its numbers are recorded now."""
        return self.after in _ENDS_EARLY and self.before not in _ENDS_EARLY

    @property
    def monitor_on(self) -> bool:
        """The safety monitor starts (or resumes) judging at a start command."""
        return self.command == "start"

    @property
    def monitor_off(self) -> bool:
        """Aborted, or landed without ever flying: nothing more to judge."""
        return self.after == "aborted" or (self.after == "landing" and self.before == "planned")

    @property
    def starts_hold(self) -> bool:
        """Time in ``holding`` is not counted against the time limit."""
        return self.after == "holding"


class CommandRefused(Exception):
    """A command the current phase does not allow; ``str(err)`` says why."""


def command(phase: str, name: str, *, mission_id: str) -> Move:
    """The move ``name`` makes from ``phase``; raises :class:`CommandRefused` or, for a
    name that is no command, ``ValueError``."""
    if name not in MOVES:
        raise ValueError(f"unknown command {name!r}")
    after = MOVES[name].get(phase)
    if after is None:
        if name in REFUSABLE:
            hint = "; upload it again to fly it again" if phase in FINAL else ""
            raise CommandRefused(f"cannot {name}: mission {mission_id!r} is {phase}{hint}")
        after = phase
    return Move(name, phase, after)


def verdict(phase: str, outcome: str) -> str:
    """The phase the verdict ``outcome`` (``completed``/``failed``) leads to from ``phase``."""
    after = VERDICTS[outcome].get(phase)
    if after is None:
        raise ValueError(f"no verdict {outcome!r} for a mission that is {phase}")
    return after


def upload_refusal(*, current_id: str, phase: str, current_sha: str, current_version: int,
                   mission_id: str, sha: str) -> str | None:
    """Why an upload must wait for the current mission (None: it may go ahead).

    In flight, only the same mission with the same text is accepted (it changes nothing).
    """
    if phase not in IN_FLIGHT:
        return None
    if current_id != mission_id:
        return f"mission {current_id!r} is {phase}; land or abort it before uploading {mission_id!r}"
    if current_sha != sha:
        return (f"mission {mission_id!r} is {phase} with other content (v{current_version}); "
                "land or abort it before changing it")
    return None
