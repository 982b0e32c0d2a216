"""``columba demo``: the whole system on loopback, as separate processes, flown to the end.

The processes are started and stopped by :class:`columba.gcs.harness.LoopbackStack`.
:func:`run_demo` uploads a mission, waits until every agent is up, starts it, follows it
to the daemon's verdict, prints the result table, writes figures (tube, flown
trajectories, snapshots, minimum distances, boundary distances; from the vehicles' own
telemetry in the .tlog files) and the .tlog files into ``<out>``, stops everything and
returns 0 only if the mission completed with no conflict and no tube exit.  Beside the
daemon's result it reports the offline pass-through of the same plan and its capacity
bound, so the flown transit (take-off excluded) can be read against both.

Missions are found as given, then among the configs shipped with the package
(``columba/configs`` in an installed wheel), then in the source tree's ``configs/``, so
``pip install . && columba demo`` works from any directory.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from columba.gcs.harness import LoopbackStack, UploadRefused
from columba.planner.mission.schema import MissionError

log = logging.getLogger(__name__)

DEFAULT_MISSION = "paper_table2.toml"


# ---------------------------------------------------------------------- missions
def shipped_configs_dir() -> Path | None:
    """Where the example missions are: the installed package data, else the repo."""
    try:
        from importlib.resources import files

        # a namespace package: files() is a MultiplexedPath, whose members are real paths
        probe = files("columba.configs") / DEFAULT_MISSION
        if probe.is_file():
            return Path(str(probe)).parent
    except (ModuleNotFoundError, TypeError, NotADirectoryError):
        pass  # an editable install's namespace path is not a directory: the repo's folder below
    repo = Path(__file__).resolve().parents[1] / "configs"
    return repo if repo.is_dir() else None


def resolve_mission(name: str | Path | None) -> Path:
    """A mission path: as given if it exists, else by name among the shipped configs."""
    if name is None:
        name = DEFAULT_MISSION
    given = Path(name).expanduser()
    if given.is_file():
        return given
    shipped = shipped_configs_dir()
    if shipped is not None:
        for candidate in (shipped / given.name, shipped / f"{given.name}.toml"):
            if candidate.is_file():
                return candidate
    raise MissionError("no such mission file (looked here and among the shipped configs)", source=str(name))


# ---------------------------------------------------------------------- the demo
RESULT_ROWS = (
    ("completed", "completed"),
    ("pass_through_time_s", "pass-through time [s]"),
    ("takeoff_time_s", "  take-off [s]"),
    ("transit_time_s", "  transit [s]"),
    ("offline_pass_through_time_s", "offline pass-through [s]"),
    ("capacity_bound_s", "capacity bound [s]"),
    ("min_separation_m", "min separation [m]"),
    ("conflicts", "conflicts (< 2 r_p)"),
    ("min_boundary_clearance_m", "min boundary clearance [m]"),
    ("tube_exits", "tube exits"),
    ("min_disc_boundary_clearance_m", "min disc-wall clearance [m]"),
    ("disc_exits", "disc exits"),
    ("min_disc_obstacle_gap_m", "min disc-obstacle gap [m]"),
    ("obstacle_contacts", "obstacle contacts"),
)


def result_table(result: dict[str, Any], flown: dict[str, Any] | None = None, r_p: float | None = None) -> str:
    """The result as a plain-text table (daemon monitor; telemetry replay alongside)."""
    def fmt(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v)

    head = ("metric", "GCS monitor", "tlog replay") if flown is not None else ("metric", "GCS monitor")
    rows = [head]
    for key, label in RESULT_ROWS:
        row = [label, fmt(result.get(key))]
        if flown is not None:
            row.append(fmt(flown.get(key)))
        rows.append(tuple(row))
    widths = [max(len(r[c]) for r in rows) for c in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    if r_p is not None:
        lines.append(f"(vehicle radius r_p = {r_p:g} m; a conflict is two centres closer than 2 r_p = {2 * r_p:g} m;"
                     " the disc rows measure each vehicle as a disc of radius r_p)")
    return "\n".join(lines)


def offline_figures(mission: Any, plan: Any) -> dict[str, Any]:
    """What the transit is measured against: the offline pass-through of the same plan
    (``columba simulate``) and its capacity bound (:mod:`columba.planner.swarm.capacity`)."""
    from columba.planner.swarm.capacity import capacity_bound
    from columba.planner.swarm.simulation import simulate

    tube = plan.tube.to_tube()
    starts = [vp.start_xy for vp in plan.vehicles]  # where the daemon's plan starts them
    cap = capacity_bound(tube, starts, plan.controller.v_max, plan.controller.r_p)
    offline = simulate(mission, tube=tube, params=plan.controller.to_params(), start=starts,
                       ids=[vp.sysid for vp in plan.vehicles], record=False).metrics
    return {"offline_pass_through_time_s": offline["pass_through_time_s"],
            "capacity_bound_s": cap.bound_s if cap.bound_s < float("inf") else None, "capacity": cap.to_dict()}


def passed(result: dict[str, Any] | None) -> bool:
    """The demo's success criterion: completed, no conflict, no tube exit, no obstacle contact."""
    return (bool(result) and bool(result.get("completed")) and result.get("conflicts") == 0
            and result.get("tube_exits") == 0 and not result.get("obstacle_contacts"))


def write_figures(out_dir: Path, mission, plan, tracks, *, t0: float, t1: float | None) -> tuple[list[Path], dict[str, Any] | None]:
    """Tube figure plus the swarm figures of the flown passage; returns paths and metrics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from columba.gcs.figures.tube import draw_tube

    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    tube = plan.tube.to_tube()
    fig, ax = plt.subplots(figsize=(8.0, 6.0), dpi=110)
    draw_tube(ax, tube, mission)
    starts = [vp.start_xy for vp in plan.vehicles]
    ax.plot([s[0] for s in starts], [s[1] for s in starts], "k.", markersize=4, label="start positions")
    ax.set_title(f"{plan.mission_id}: tube (length {tube.length:.2f} m, min radius {tube.min_radius:.2f} m)", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    path = fig_dir / "tube.png"
    fig.savefig(path)
    plt.close(fig)
    paths.append(path)
    flown_metrics = None
    if tracks:
        from columba.gcs.daemon.flight_log import flown_passage
        from columba.gcs.figures.swarm import write_swarm_figures

        from columba.planner.mission.geometry import Obstacles

        result = flown_passage(plan, tracks, t0=t0, t1=t1, obstacles=Obstacles.from_environment(mission.environment))
        paths += write_swarm_figures(result, fig_dir, mission)
        flown_metrics = result.metrics
    return paths, flown_metrics


def _tcp_port_free(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _mean_progress(status: dict[str, Any]) -> float:
    vals = [v.get("progress") or 0.0 for v in status.get("vehicles", [])]
    return sum(vals) / len(vals) if vals else 0.0


def _screenshot_later(url: str, path: Path) -> Any:
    """A thread taking a headless Chromium screenshot of the live view (the demo's flight
    goes on meanwhile); its ``outcome`` is the file or a one-line reason there is none."""
    import threading

    from columba.gcs.web.browser import NoBrowser, screenshot

    def run() -> None:
        try:
            thread.outcome = str(screenshot(url, path, nice=10))
        except NoBrowser as why:
            thread.outcome = f"not taken ({why})"
        except Exception as err:  # a figure, not the verdict
            thread.outcome = f"not taken ({type(err).__name__}: {err})"

    thread = threading.Thread(target=run, name="web-screenshot", daemon=True)
    thread.outcome = "not taken (still running)"
    thread.start()
    return thread


@dataclass(frozen=True)
class DemoSettings:
    mission: Path
    out_dir: Path = Path("columba-demo")
    timeout_s: float = 300.0
    land_wait_s: float = 15.0
    figures: bool = True
    agent_groups: Sequence[Sequence[int]] | None = None
    web: bool = False  # the daemon's live web view up during the demo, a screenshot mid-flight
    web_port: int = 8080  # taken if free, else a free one


def run_demo(settings: DemoSettings, *, echo: Callable[[str], None] = print) -> int:
    """Fly ``settings.mission`` on loopback; 0 iff completed with no conflict and no exit."""
    from columba.gcs.client import GcsError
    from columba.planner.mission.loading import load_mission

    mission = load_mission(settings.mission)
    out = Path(settings.out_dir)
    count = mission.swarm.count
    echo(f"columba demo: {mission.id} ({count} vehicles) -> {out}")
    web_port = (settings.web_port if _tcp_port_free(settings.web_port) else 0) if settings.web else 0
    stack = LoopbackStack(settings.mission, out, count, agent_groups=settings.agent_groups, web=settings.web,
                          web_port=web_port)
    shot: list[Any] = []
    result: dict[str, Any] | None = None
    status: dict[str, Any] = {}
    try:
        stack.start()
    except UploadRefused as err:
        stack.stop()
        echo(f"columba demo: upload refused: {err}")
        return 2
    except BaseException:
        stack.stop()
        raise
    with contextlib.closing(stack):
        client = stack.client()
        try:
            echo(f"  daemon on {stack.endpoint}, vehicles on UDP {stack.base_port}..{stack.base_port + count - 1}, "
                 f"GCS stream on UDP {stack.gcs_port}")
            echo(f"  security on: Zenoh auth + access control, signed GCS messages; credentials {stack.credentials_path}")
            if settings.web:
                echo(f"  live view: {stack.web_url} (operator token {stack.web_token()})")
            reply = client.upload(settings.mission)
            if not reply.ok:
                echo(f"columba demo: upload refused: {reply.error}")
                return 2
            plan = client.plan()
            echo(f"  planned: tube {reply.summary.get('tube_length_m')} m, {reply.summary.get('levels')} hierarchy levels")
            stack.wait_agents_up(client, count)
            echo(f"  {count} agents up; starting")
            ack = client.command("start", mission.id)
            if not ack.get("ok", False):
                echo(f"columba demo: start refused: {ack}")
                return 1
            last_print = [0.0]
            start_progress: dict[str, float] = {}

            def progress(st: dict[str, Any]) -> None:
                if settings.web and not shot and st.get("phase") == "flying":
                    # mid-flight: a fifth of the way from where the swarm stood at the start command
                    # (the screenshot itself takes a few seconds more)
                    p = _mean_progress(st)
                    p0 = start_progress.setdefault("p", p)
                    if p >= p0 + 0.2 * (1.0 - p0):
                        shot.append(_screenshot_later(stack.web_url, out / "figures" / "web_view.png"))
                now = time.monotonic()
                if now - last_print[0] >= 2.0:
                    last_print[0] = now
                    mon = st.get("monitor") or {}
                    done = sum(1 for v in st.get("vehicles", []) if v.get("finished"))
                    echo(f"  {st.get('phase')}: {done}/{count} past the finish, up {st.get('vehicles_up')}, "
                         f"min sep {mon.get('min_separation_m')}, conflicts {mon.get('conflicts')}, "
                         f"exits {mon.get('tube_exits')}")

            status = client.wait(mission.id, timeout_s=settings.timeout_s, on_status=progress)
            result = status.get("result")
            if settings.land_wait_s > 0:
                deadline = time.monotonic() + settings.land_wait_s
                while time.monotonic() < deadline:
                    st = client.status()
                    if all(v.get("armed") is False for v in st.get("vehicles", [])):
                        break
                    time.sleep(0.5)
        except (GcsError, TimeoutError, RuntimeError) as err:
            echo(f"columba demo: {err}")
            return 1
        finally:
            client.close()
            if shot:
                shot[0].join()
    # Everything is stopped: the tlogs are complete.
    echo("")
    flown = None
    if settings.figures and result is not None:
        from columba.gcs.daemon.flight_log import read_tlogs

        try:
            tracks = read_tlogs(stack.tlog_dir, anchor=plan.anchor if plan is not None else None)  # None: the default
            started = status.get("started_at") or (result.get("started_at") if result else None)
            t0 = float(started) if started else 0.0
            # a second past the verdict: the monitor's clock and the tlog stamps differ by
            # a few ms, and the last crossing must be inside the replay
            t1 = t0 + float(result["elapsed_s"]) + 1.0 if result.get("elapsed_s") else None
            paths, flown = write_figures(out, mission, plan, tracks, t0=t0, t1=t1)
            echo("figures: " + ", ".join(str(p) for p in paths))
        except Exception as err:  # figures are a report, not the verdict
            log.exception("figures failed")
            echo(f"figures: not written ({err})")
    if settings.web:
        echo(f"live view screenshot: {shot[0].outcome}" if shot else "live view screenshot: none (the flight ended first)")
    if result is None:
        echo(f"columba demo: no result (phase {status.get('phase')})")
        return 1
    r_p = plan.controller.r_p if plan else None
    if plan is not None:
        try:
            result = {**result, **offline_figures(mission, plan)}
        except Exception as err:  # a report beside the verdict, not part of it
            log.exception("offline figures failed")
            echo(f"offline pass-through: not computed ({err})")
    echo(result_table(result, flown, r_p))
    (out / "result.json").write_text(json.dumps({"result": result, "tlog_replay": flown}, indent=1, default=str))
    tlogs = sorted(stack.tlog_dir.glob("*.tlog"))
    echo(f"tlogs: {len(tlogs)} files in {stack.tlog_dir}")
    ok = passed(result)
    echo(f"columba demo: {'PASSED' if ok else 'FAILED'} ({status.get('phase')})")
    return 0 if ok else 1
