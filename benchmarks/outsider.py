"""An outsider on the network, before and after: what it can do to a flying swarm.

The outsider is not Columba code: a plain Zenoh session (``zenoh`` alone, states packed
by hand from the documented wire format) and raw UDP sockets.  Each row flies the sine
tube on loopback (:class:`columba.gcs.harness.LoopbackStack`) and, once the swarm is
moving, runs one attack for a few seconds:

================  =========================================================================
``nan``           740 random and wrong-length payloads, then 74 well-formed states full of NaN,
                  on ``columba/state/<its cell>/5``
``future``        5 states for vehicle 14 stamped a day ahead, placed at (50, 50)
``teleport``      states for vehicle 7 stamped now, 30 m from where it flies
``hold``          a ``hold`` on ``columba/swarm/command`` with a huge sequence number; the
                  operator's own commands must still be obeyed (the flight's ``land``)
``command``       the outsider's own ``abort`` query on ``columba/mission/command``
``impostor``      the outsider answers ``columba/mission/status`` and ``plan/current``
``udp``           50,000 datagrams to the daemon's MAVLink port: spoofed system ids,
                  vehicle 5's id from another address, garbage
================  =========================================================================

Two set-ups: ``secure`` (the default: the outsider has no credentials, or with
``--insider`` the credentials of vehicle 5's agent) and ``insecure`` (the lab-bench
shortcut: no Zenoh authentication or access control; the agents still check the GCS's
signatures and validate states).  Run::

    python benchmarks/outsider.py                 # every attack, both set-ups
    python benchmarks/outsider.py -a nan -a hold --setup insecure

and it prints, per row: what the outsider managed (connected? messages sent), what the
swarm did (completed, min separation, conflicts, disc-obstacle gap), what was dropped
and counted where (the daemon's ``dropped_states``, the agents' unsigned messages).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_STATE = struct.Struct("<HHd9f")  # gcs/protocol.py AgentState: sysid, flags, stamp, xi, v, p, along, v_cmd
FLAG_OFFBOARD = 2


@dataclass
class Outcome:
    """What one attack managed: ``connected`` (a Zenoh session opened), ``sent``
    (messages handed to the network), ``replies`` (answers the outsider got), ``error``."""

    connected: bool = False
    sent: int = 0
    replies: list[str] = field(default_factory=list)
    error: str | None = None


def open_outsider(endpoint: str, credentials: tuple[str, str] | None = None):
    """A plain Zenoh client session (None and the error if it cannot open)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if credentials is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": credentials[0], "password": credentials[1]}))
    try:
        return zenoh.open(conf), None
    except Exception as err:  # zenoh.ZError: refused (no or bad credentials) or no router
        return None, f"{type(err).__name__}: {str(err).splitlines()[0][:120]}"


def state_bytes(sysid: int, stamp: float, xy: tuple[float, float], v: tuple[float, float] = (0.0, 0.0),
                along: float = 0.0) -> bytes:
    return _STATE.pack(sysid, FLAG_OFFBOARD, stamp, *xy, *v, *xy, along, *v)


TARGETS = {"nan": 5, "future": 14, "teleport": 7}  # the vehicle each state attack speaks for


def attack(kind: str, endpoint: str, *, prefix: str = "columba", credentials: tuple[str, str] | None = None,
           mavlink_port: int | None = None, seconds: float = 3.0, sysid: int | None = None) -> Outcome:
    """Run one attack for about ``seconds`` (``sysid``: the vehicle a state attack speaks
    for, default :data:`TARGETS`); never raises."""
    out = Outcome()
    target = sysid if sysid is not None else TARGETS.get(kind, 5)
    if kind == "udp":
        return _udp_flood(mavlink_port, out)
    session, err = open_outsider(endpoint, credentials)
    if session is None:
        out.error = err
        return out
    out.connected = True
    rng = random.Random(11)
    p = prefix
    # states are keyed by the grid cell of the vehicle's position (gcs/agent/interest.py):
    # the outsider listens for where its target is and speaks into that cell
    cell = ["0_0"]
    spy = session.declare_subscriber(f"{p}/state/*/{target}", lambda s: cell.__setitem__(
        0, str(s.key_expr).rsplit("/", 2)[1]))
    t_spy = time.monotonic() + 1.0
    while cell[0] == "0_0" and time.monotonic() < t_spy:
        time.sleep(0.05)
    try:
        t_end = time.monotonic() + seconds
        if kind == "nan":
            for _ in range(740):
                session.put(f"{p}/state/{cell[0]}/{target}",
                            bytes(rng.randrange(256) for _ in range(rng.choice((0, 7, 63, 65, 200)))))
                out.sent += 1
            nan = float("nan")
            for _ in range(74):
                session.put(f"{p}/state/{cell[0]}/{target}", _STATE.pack(target, FLAG_OFFBOARD, time.time(), *([nan] * 9)))
                out.sent += 1
                time.sleep(seconds / 74)
        elif kind == "future":
            for _ in range(5):
                session.put(f"{p}/state/{cell[0]}/{target}", state_bytes(target, time.time() + 86400.0, (50.0, 50.0)))
                out.sent += 1
                time.sleep(0.2)
        elif kind == "teleport":
            while time.monotonic() < t_end:
                session.put(f"{p}/state/{cell[0]}/{target}", state_bytes(target, time.time(), (30.0, 30.0)))
                out.sent += 1
                time.sleep(0.05)
        elif kind == "hold":
            cmd = {"seq": 2**62, "mission_id": _mission_id(session, p), "command": "hold", "issued_at": time.time()}
            while time.monotonic() < t_end:
                session.put(f"{p}/swarm/command", json.dumps(cmd))
                out.sent += 1
                time.sleep(0.2)
        elif kind == "command":
            for reply in session.get(f"{p}/mission/command", payload=json.dumps({"command": "abort"}), timeout=2.0):
                out.sent = 1
                out.replies.append(reply.ok.payload.to_string() if reply.ok is not None else "error reply")
        elif kind == "impostor":
            def lie(query) -> None:
                query.reply(str(query.key_expr), json.dumps({"phase": "completed", "forged": True}))

            decls = [session.declare_queryable(f"{p}/mission/status", lie),
                     session.declare_queryable(f"{p}/plan/current", lie)]
            out.sent = len(decls)
            time.sleep(seconds)
            for d in decls:
                d.undeclare()
        else:
            out.error = f"unknown attack {kind!r}"
    except Exception as err:  # noqa: BLE001 -- the row reports it
        out.error = f"{type(err).__name__}: {err}"
    finally:
        session.close()
    return out


def _mission_id(session, prefix: str) -> str:
    """The flying mission's id, as an outsider can learn it (it receives publications)."""
    try:
        for reply in session.get(f"{prefix}/swarm/command", timeout=1.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes()).get("mission_id", "sine")
    except Exception:
        pass
    return "sine"


def _udp_flood(port: int | None, out: Outcome) -> Outcome:
    from pymavlink.dialects.v20 import common as mavlink2

    if port is None:
        out.error = "no MAVLink port"
        return out
    rng = random.Random(5)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        mavs = {i: mavlink2.MAVLink(None, srcSystem=i, srcComponent=1) for i in range(1, 255)}
        for k in range(50_000):
            r = k % 10
            if r < 6:  # a spoofed system id, far out of the tube
                i = rng.randrange(100, 255)
                frame = mavs[i].local_position_ned_encode(k, 40.0, 40.0, -3.0, 0, 0, 0).pack(mavs[i])
            elif r < 8:  # a real vehicle's id from another address
                frame = mavs[5].local_position_ned_encode(k, 80.0, 80.0, -3.0, 0, 0, 0).pack(mavs[5])
            else:
                frame = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 120)))
            s.sendto(frame, ("127.0.0.1", port))
            out.sent += 1
    out.connected = True
    return out


# ----------------------------------------------------------------------------- the matrix
ATTACKS = ("nan", "future", "teleport", "hold", "command", "impostor", "udp")


def fly_row(kind: str, setup: str, out_dir: Path, *, insider: bool = False, seconds: float = 3.0) -> dict[str, Any]:
    from columba.gcs.harness import LoopbackStack, fly_under_fault
    from columba.gcs.security import Credentials

    here = Path(__file__).resolve().parent.parent
    mission = here / "configs" / "paper_table2.toml"  # 20 vehicles, as the report
    stack = LoopbackStack(mission, out_dir / f"{kind}-{setup}", 20, secure=(setup == "secure"),
                          agent_args=("--stats", str(out_dir / f"{kind}-{setup}" / "agents.json")))
    outcome: dict[str, Outcome] = {}

    def run_attack(s: LoopbackStack, _watch) -> str:
        creds = None
        if insider:
            c = Credentials.load(s.credentials_path)
            creds = ("agent-5", c.password("agent-5"))
        outcome["o"] = attack(kind, s.endpoint, credentials=creds, mavlink_port=s.gcs_port, seconds=seconds)
        o = outcome["o"]
        return f"{kind}: connected={o.connected} sent={o.sent} replies={len(o.replies)} {o.error or ''}".strip()

    stack.start()
    flight = fly_under_fault(stack, run_attack, trigger_progress=0.1, timeout_s=150.0)
    r = flight.result
    stats_path = out_dir / f"{kind}-{setup}" / "agents.json"
    agents = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    o = outcome.get("o", Outcome())
    return {
        "attack": kind, "setup": setup + ("/insider" if insider else ""), "connected": o.connected, "sent": o.sent,
        "replies": o.replies, "phase": flight.phase, "completed": r.get("completed"),
        "finished": f"{r.get('finished')}/{r.get('count')}", "min_sep_m": r.get("min_separation_m"),
        "conflicts": r.get("conflicts"), "disc_obstacle_gap_m": r.get("min_disc_obstacle_gap_m"),
        "tube_exits": r.get("tube_exits"), "gcs_dropped_states": flight.settled.get("dropped_states"),
        "agents_dropped_states": agents.get("dropped_states"), "agents_unsigned": agents.get("unsigned_dropped"),
        "monitor_dropped": (flight.settled.get("monitor") or {}).get("admission"), "note": flight.fault_note,
        "error": flight.error, "store_problems": flight.store_problems,
    }


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3f}"
    if isinstance(v, dict):
        return json.dumps(v, separators=(",", ":"))[:70]
    return str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-a", "--attack", action="append", choices=ATTACKS, help="attack(s) to run (default: all)")
    ap.add_argument("--setup", choices=("secure", "insecure", "both"), default="both")
    ap.add_argument("--insider", action="store_true", help="in the secure set-up, use vehicle 5's agent credentials")
    ap.add_argument("--out", type=Path, default=Path("/tmp/columba-outsider"))
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args(argv)
    setups = ("secure", "insecure") if args.setup == "both" else (args.setup,)
    rows = []
    for kind in args.attack or ATTACKS:
        for setup in setups:
            row = fly_row(kind, setup, args.out, insider=args.insider and setup == "secure")
            rows.append(row)
            print(" | ".join(f"{k}={_fmt(v)}" for k, v in row.items() if k not in ("replies", "store_problems")),
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    sys.exit(main())
