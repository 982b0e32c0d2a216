"""What Columba's Zenoh security costs: the router with and without auth + access control.

N agent sessions (each authenticated as its own ``agent-<sysid>``, or anonymous with
security off) publish their state at 20 Hz through one router (a Python session in router
mode, as the daemon hosts it); one subscriber session hears all of them, as an agent
process does.  Side by side in one run, per N: session opening time, the router
process's CPU, deliveries per second and the age of a state on arrival (p50, p99).
Every session lives in this one process but talks to the router over loopback TCP.

    python benchmarks/zenoh_security.py -n 20 -n 250 --seconds 10
"""

from __future__ import annotations

import argparse
import os
import socket
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

_STATE = struct.Struct("<HHd9f")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def run(n: int, secure: bool, seconds: float) -> dict[str, float]:
    from columba.gcs.security import agent_user, ensure_security_files, secured_router
    from columba.gcs.zenoh_session import ZenohSettings, open_session

    with tempfile.TemporaryDirectory() as tmp:
        ep = f"tcp/127.0.0.1:{_free_port()}"
        files = ensure_security_files(Path(tmp) / "security")
        router_settings = ZenohSettings(mode="router", listen=[ep])
        if secure:
            router_settings = secured_router(router_settings, files)
        t0 = time.perf_counter()
        router = open_session(router_settings)
        router_open_s = time.perf_counter() - t0

        def client(user: str):
            s = ZenohSettings.client_of(ep)
            return open_session(s.with_auth(user, files.credentials.password(user)) if secure else s)

        t0 = time.perf_counter()
        sessions = [client(agent_user(i)) for i in range(1, n + 1)]
        open_s = time.perf_counter() - t0
        listener = client(agent_user(1))
        ages: list[float] = []
        lock = threading.Lock()

        def on_state(sample) -> None:
            stamp = _STATE.unpack_from(sample.payload.to_bytes())[2]
            with lock:
                ages.append(time.time() - stamp)

        sub = listener.declare_subscriber("columba/state/*/*", on_state)
        pubs = [s.declare_publisher(f"columba/state/0_0/{i}") for i, s in enumerate(sessions, start=1)]
        time.sleep(0.5)
        ages.clear()
        cpu0, wall0 = _cpu_s(), time.perf_counter()
        period = 1.0 / 20.0
        next_t = time.perf_counter()
        sent = 0
        while time.perf_counter() - wall0 < seconds:
            now = time.time()
            for i, pub in enumerate(pubs, start=1):
                pub.put(_STATE.pack(i, 2, now, *([0.0] * 9)))
            sent += n
            next_t += period
            time.sleep(max(0.0, next_t - time.perf_counter()))
        time.sleep(0.3)
        cpu = _cpu_s() - cpu0
        wall = time.perf_counter() - wall0
        with lock:
            got = sorted(ages)
        sub.undeclare()
        for s in [*sessions, listener]:
            s.close()
        router.close()
    pct = (lambda q: got[min(len(got) - 1, int(q * len(got)))] * 1e3) if got else (lambda q: float("nan"))
    return {"n": n, "secure": secure, "router_open_s": router_open_s, "open_s": open_s,
            "cpu_per_s": cpu / wall, "delivered_per_s": len(got) / wall, "sent_per_s": sent / wall,
            "age_p50_ms": pct(0.5), "age_p99_ms": pct(0.99)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", action="append", type=int, help="agents (repeatable; default 20 and 250)")
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args(argv)
    print(f"load before: {os.getloadavg()[0]:.2f}")
    print(f"{'N':>5} {'security':>8} {'router open s':>13} {'sessions open s':>15} {'process CPU':>11} "
          f"{'sent/s':>8} {'heard/s':>8} {'age p50 ms':>10} {'age p99 ms':>10}")
    for n in args.n or [20, 250]:
        for secure in (False, True):
            r = run(n, secure, args.seconds)
            print(f"{n:>5} {'on' if secure else 'off':>8} {r['router_open_s']:>13.3f} {r['open_s']:>15.3f} "
                  f"{r['cpu_per_s']:>11.2f} {r['sent_per_s']:>8.0f} {r['delivered_per_s']:>8.0f} "
                  f"{r['age_p50_ms']:>10.2f} {r['age_p99_ms']:>10.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    sys.exit(main())
