"""Link impairments the simulator applies itself: loss, bursts, delay, jitter, duplication, blackouts.

No root, no kernel module (netem): every datagram a vehicle sends (``UP``: telemetry,
acks, replies) or receives (``DOWN``: setpoints, commands) passes through that vehicle's
:class:`ImpairedLink`, which says whether it is lost and, if not, after which delay each
copy of it is delivered.  The server holds delayed datagrams in the network's delay line
(:class:`columba.vehicle_sim.network.Network`), served by the selector loop's timeout, so
no thread sleeps and the physics never waits.

This module is pure: no sockets, no clock of its own (``now`` is passed in).  The random
streams are seeded from ``(link_seed, sysid, direction)``, so one seed gives the same
fate to the same traffic, and the two directions (and the vehicles) are independent.

Decisions are per datagram *offered*: a telemetry message broadcast to the offboard
client and the ground station is one radio transmission, lost, delayed or duplicated for
both alike; the counters count the datagrams (one per destination) it costs.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass, fields

from columba.vehicle_sim.config import Blackout, Impairment, LinkImpairment

UP = 0  # vehicle -> ground
DOWN = 1  # ground -> vehicle
DIRECTIONS = ("up", "down")


@dataclass
class DirectionCounters:
    """What one direction of a link did to the datagrams offered to it (monotonic counts)."""

    dropped: int = 0  # datagrams lost: random loss and blackouts
    dropped_blackout: int = 0  # of those, lost in a blackout window
    duplicated: int = 0  # extra copies delivered
    delayed: int = 0  # datagrams (copies included) held before delivery

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def add(self, other: DirectionCounters) -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


class DirectionModel:
    """One direction's loss process, delay distribution and duplication (see :class:`Impairment`)."""

    __slots__ = ("_rng", "_loss", "_ge", "_bad", "_p_good_bad", "_p_bad_good", "_delay_s", "_jitter_s",
                 "_normal", "_duplicate")

    def __init__(self, spec: Impairment, rng: random.Random) -> None:
        self._rng = rng
        self._loss = spec.loss
        self._ge = spec.loss_burst is not None
        if spec.loss_burst is not None:
            # bad -> good with 1/L ends a burst after L datagrams on average; stationary
            # P(bad) = p_gb / (p_gb + p_bg) = loss gives p_gb (validated <= 1 by Impairment)
            self._p_bad_good = 1.0 / spec.loss_burst
            self._p_good_bad = spec.loss / (spec.loss_burst * (1.0 - spec.loss))
            self._bad = rng.random() < spec.loss  # start in the stationary distribution
        else:
            self._p_bad_good = self._p_good_bad = 0.0
            self._bad = False
        self._delay_s = spec.delay_ms / 1000.0
        self._jitter_s = spec.jitter_ms / 1000.0
        self._normal = spec.jitter_distribution == "normal"
        self._duplicate = spec.duplicate

    def lost(self) -> bool:
        """Whether the next datagram is lost (steps the Gilbert-Elliott chain once)."""
        rng = self._rng
        if not self._ge:
            return self._loss > 0.0 and rng.random() < self._loss
        lost = self._bad
        if lost:
            if rng.random() < self._p_bad_good:
                self._bad = False
        elif rng.random() < self._p_good_bad:
            self._bad = True
        return lost

    def delay_s(self) -> float:
        """One copy's delay [s]: ``max(0, delay + jitter)``."""
        j = self._jitter_s
        if not j:
            return self._delay_s
        if self._normal:
            return max(0.0, self._rng.gauss(self._delay_s, j))
        return max(0.0, self._delay_s + self._rng.uniform(-j, j))

    def plan(self) -> tuple[float, ...]:
        """Delays [s] of the copies of the next datagram: () lost, one, or two (duplicated)."""
        if self.lost():
            return ()
        if self._duplicate and self._rng.random() < self._duplicate:
            return self.delay_s(), self.delay_s()
        return (self.delay_s(),)


class ImpairedLink:
    """Both directions of one vehicle's link, its blackout windows and its counters."""

    def __init__(self, sysid: int, link: LinkImpairment, blackouts: Sequence[Blackout], seed: int,
                 boot_s: float) -> None:
        self.sysid = sysid
        self.models = (DirectionModel(link.up, random.Random(f"{seed}/{sysid}/up")),
                       DirectionModel(link.down, random.Random(f"{seed}/{sysid}/down")))
        self.counters = (DirectionCounters(), DirectionCounters())
        # absolute windows [start, end) on the server's clock; offboard-relative ones are
        # placed when the vehicle first enters offboard
        self.windows: list[tuple[float, float]] = [
            (boot_s + b.start_s, boot_s + b.start_s + b.duration_s) for b in blackouts if b.since == "boot"]
        self._after_offboard = [b for b in blackouts if b.since == "offboard"]
        self.offboard_since: float | None = None

    def note_offboard(self, now: float) -> None:
        """The vehicle is in offboard (called on every mode change into it; the first counts)."""
        if self.offboard_since is None:
            self.offboard_since = now
            self.windows += [(now + b.start_s, now + b.start_s + b.duration_s) for b in self._after_offboard]

    def blacked_out(self, now: float) -> bool:
        for start, end in self.windows:
            if start <= now < end:
                return True
        return False

    def admit(self, direction: int, now: float, fanout: int = 1) -> tuple[float, ...]:
        """A datagram enters the link at ``now``: the delays [s] of its copies (empty: lost).

        ``fanout`` is how many datagrams it stands for (destinations of a broadcast)."""
        c = self.counters[direction]
        if self.windows and self.blacked_out(now):
            c.dropped += fanout
            c.dropped_blackout += fanout
            return ()
        delays = self.models[direction].plan()
        if not delays:
            c.dropped += fanout
            return delays
        if len(delays) > 1:
            c.duplicated += fanout
        for d in delays:
            if d > 0.0:
                c.delayed += fanout
        return delays

    def deliverable(self, direction: int, now: float, fanout: int = 1) -> bool:
        """A held datagram is due at ``now``: False (and counted lost) inside a blackout."""
        if self.windows and self.blacked_out(now):
            c = self.counters[direction]
            c.dropped += fanout
            c.dropped_blackout += fanout
            return False
        return True

    def stats(self) -> dict[str, dict[str, int]]:
        return {name: self.counters[d].as_dict() for d, name in enumerate(DIRECTIONS)}
