"""The GCS daemon: plans, stores and distributes missions over Zenoh; monitors the swarm.

``GcsDaemon(config).start()`` / ``.stop()`` (tests run it in-process); ``main(config)``
runs it until SIGINT/SIGTERM (``columba gcs serve``).

What it does (the key expressions are in :mod:`columba.gcs.protocol`):

* **Upload** (queryable ``mission/upload``; payload = mission TOML text; optional
  attachment = JSON ``{"start": bool, "source": "file name for errors"}``).  On a worker
  thread, off the Zenoh callback: validate (schema, then geometry), plan the tube,
  assign the hierarchy, the start formation and the controller parameters, store the
  plan durably, publish it under ``plan/{id}/v{version}`` and reply an
  :class:`~columba.gcs.protocol.UploadReply`.  An invalid upload only gets its error reply.
  The same id with the same text is idempotent (same version, no re-planning); different
  text for a mission in flight, or any other mission while one is in flight, is refused.
* **Distribution**: ``plan/current`` and ``swarm/command`` answer queries with the
  latest plan and swarm command, so late or restarted agents catch up at once.
* **Commands** (queryable ``mission/command``): start, hold, land, abort; each is
  logged (global sequence number), moves the mission phase, is published as a
  :class:`~columba.gcs.protocol.SwarmCommand` and acknowledged.  ``hold``/``land``/``abort``
  are never refused while a mission exists.
* **Presence**: agents' liveliness tokens (with history) and their AgentState
  publications.  A vehicle is *lost* once its token is gone, or when neither its state
  nor its telemetry has been heard for ``lost_timeout_s``.
* **Monitor**: :mod:`columba.gcs.daemon.monitor` on the MAVLink GCS port, recording ``.tlog`` files.
* **Verdict**: when every vehicle still up is past the finishing line the mission ends:
  ``completed``, or ``failed`` if a conflict (< 2 r_p), a tube exit or a lost vehicle
  happened (the :class:`~columba.gcs.daemon.config.FailurePolicy`), or if the time limit (the plan's
  ``time_limit_s`` plus ``takeoff_allowance_s``, time spent holding excluded) ran out, or
  every vehicle is lost.  Then ``land`` is commanded.
* **Restart**: the current mission, plan, phase, last command and metrics come back
  from SQLite; the plan and command are re-announced with their version and ``seq``
  unchanged, so agents flying on them are not disturbed.

Mission phases: idle, planned, flying, holding, landing (commanded before completion),
completed, failed, aborted.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from pydantic import ValidationError

from columba.gcs.daemon.config import GcsConfig
from columba.gcs.daemon.monitor import MavlinkListener, SafetyMonitor
from columba.gcs.protocol import (
    AgentState,
    CommandRequest,
    Keys,
    SwarmCommand,
    SwarmPlan,
    UploadReply,
    VehiclePlan,
)
from columba.gcs.daemon.store import FINAL, IN_FLIGHT, MissionRecord, Store
from columba.gcs.daemon.tlog import TlogRecorder
from columba.gcs.zenoh_session import open_session
from columba.planner.mission.schema import Mission, MissionError, loads_mission
from columba.planner.tube import Tube

log = logging.getLogger(__name__)

MAX_SYSID = 255  # MAVLink system ids are one byte; 0 is broadcast
_FIELD_PREFIX = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z0-9_\[\]]+)*):? (.*)$")


@dataclass
class _Active:
    """The current mission as the daemon tracks it."""

    record: MissionRecord
    plan: SwarmPlan
    tube: Tube
    monitor: SafetyMonitor
    sysids: list[int]
    time_limit_s: float
    lost: set[int] = field(default_factory=set)
    failures: list[dict[str, Any]] = field(default_factory=list)
    held_s: float = 0.0  # time spent holding (not counted against the time limit)
    hold_since: float | None = None

    @property
    def id(self) -> str:
        return self.record.id

    @property
    def phase(self) -> str:
        return self.record.phase


def _as_mission_error(err: Exception, source: str) -> MissionError:
    """A planner ValueError ("swarm.formation: ...") as a MissionError naming the field."""
    if isinstance(err, MissionError):
        return err
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    match = _FIELD_PREFIX.match(text)
    if match and "." in match.group(1):
        return MissionError(match.group(2), source=source, field=match.group(1))
    return MissionError(text, source=source)


class GcsDaemon:
    """The ground-station service; see the module docstring."""

    def __init__(self, config: GcsConfig, *, clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.keys = Keys(config.prefix)
        self._clock = clock
        self._lock = threading.RLock()
        self._store: Store | None = None
        self._session: Any = None
        self._decls: list[Any] = []
        self._executor: ThreadPoolExecutor | None = None
        self._listener: MavlinkListener | None = None
        self._recorder: TlogRecorder | None = None
        self._ticker: threading.Thread | None = None
        self._stopping = threading.Event()
        self._active: _Active | None = None
        self._last_command: SwarmCommand | None = None
        self._alive: dict[int, bool] = {}
        self._states: dict[int, tuple[AgentState, float]] = {}
        self._heartbeat: dict[int, tuple[int, int]] = {}  # sysid -> (base_mode, custom_mode)
        self._last_persist = 0.0
        self.bad_states = 0

    @property
    def _telemetry(self) -> dict[int, float]:
        """Last frame time per sysid, straight from the listener thread's counters."""
        return self._listener.last_seen if self._listener is not None else {}

    # ================================================================ lifecycle
    @property
    def store(self) -> Store:
        if self._store is None:
            raise RuntimeError("daemon not started")
        return self._store

    @property
    def mavlink_port(self) -> int:
        if self._listener is None:
            raise RuntimeError("daemon not started")
        return self._listener.port

    def start(self) -> None:
        import zenoh

        cfg = self.config
        cfg.data_dir.mkdir(parents=True, exist_ok=True)
        self._stopping.clear()
        self._store = Store(cfg.database_path)
        self._recover()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gcs-plan")
        self._recorder = TlogRecorder(cfg.resolved_tlog_dir)
        self._listener = MavlinkListener(
            cfg.mavlink.bind, cfg.mavlink.port, on_message=self._on_mavlink, recorder=self._recorder,
            clock=self._clock,
        )
        self._sample_kind_put = zenoh.SampleKind.PUT  # before the history callbacks fire
        try:
            self._listener.start()
            self._session = open_session(cfg.zenoh.settings())
        except Exception:  # a taken port or no router: leave nothing half-open
            self.stop()
            raise
        s = self._session
        k = self.keys
        self._decls = [
            s.declare_queryable(k.upload, self._on_upload),
            s.declare_queryable(k.status, self._on_status),
            s.declare_queryable(k.command, self._on_command),
            s.declare_queryable(k.plan_current, self._on_plan_query),
            s.declare_queryable(k.swarm_command, self._on_swarm_command_query),
            s.declare_subscriber(k.state_any, self._on_state),
            s.liveliness().declare_subscriber(k.agent_alive_any, self._on_alive, history=True),
            s.liveliness().declare_token(k.gcs_alive),
        ]
        # Re-announce what was recovered: same version and seq, so agents ignore it
        # unless they missed it.
        with self._lock:
            if self._active is not None:
                self._publish_plan(self._active.plan)
            if self._last_command is not None:
                self._publish_command(self._last_command)
        self._ticker = threading.Thread(target=self._tick_loop, name="gcs-monitor", daemon=True)
        self._ticker.start()
        log.info(
            "GCS daemon up: zenoh %s, MAVLink monitor udp://%s:%d, data %s",
            cfg.zenoh.resolved_mode, cfg.mavlink.bind, self.mavlink_port, cfg.data_dir,
        )

    def stop(self) -> None:
        self._stopping.set()
        if self._ticker is not None:
            self._ticker.join(timeout=5.0)
            self._ticker = None
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        for decl in reversed(self._decls):
            try:
                decl.undeclare()
            except Exception:  # already gone with a closing session
                pass
        self._decls = []
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._listener is not None:
            self._listener.stop()
            self._listener = None
        if self._recorder is not None:
            self._recorder.close()
            self._recorder = None
        with self._lock:
            if self._active is not None and self._store is not None and self._active.phase in IN_FLIGHT:
                self._store.save_metrics(self._active.id, self._metrics_snapshot(self._active), now=self._clock())
        if self._store is not None:
            self._store.close()
            self._store = None

    def run(self, stop: threading.Event) -> None:
        """Start, serve until ``stop`` is set, stop."""
        self.start()
        try:
            while not stop.wait(0.5):
                pass
        finally:
            self.stop()

    def __enter__(self) -> "GcsDaemon":
        self.start()
        return self

    def __exit__(self, *_: Any) -> None:
        self.stop()

    # ================================================================ recovery
    def _recover(self) -> None:
        record = self.store.current()
        last = self.store.last_command()
        if last is not None:
            self._last_command = SwarmCommand(
                seq=last.seq, mission_id=last.mission_id, command=last.command,  # type: ignore[arg-type]
                issued_at=last.issued_at,
            )
        if record is None:
            return
        plan_rec = self.store.plan(record.id, record.version)
        if plan_rec is None:
            log.error("mission %s has no stored plan v%d; not recovered", record.id, record.version)
            return
        plan = SwarmPlan.model_validate(plan_rec.plan)
        self._active = self._make_active(record, plan)
        if record.metrics:
            self._active.monitor.restore(record.metrics)
            self._active.failures = list(record.metrics.get("failures", []))
            self._active.lost = set(record.metrics.get("lost_sysids", []))
        if record.phase in IN_FLIGHT:
            self._active.monitor.activate()
        log.info("recovered mission %s v%d in phase %s", record.id, record.version, record.phase)

    def _make_active(self, record: MissionRecord, plan: SwarmPlan) -> _Active:
        tube = Tube.from_dict(plan.tube)
        sysids = [v.sysid for v in plan.vehicles]
        r_p = float(plan.controller.get("r_p", 0.25))
        time_limit = float(plan.controller.get("time_limit_s", 120.0))
        if self.config.mission_timeout_s is not None:
            limit = self.config.mission_timeout_s
        else:
            limit = time_limit + self.config.takeoff_allowance_s
        return _Active(
            record=record, plan=plan, tube=tube,
            monitor=SafetyMonitor(tube, r_p=r_p, sysids=sysids), sysids=sysids, time_limit_s=limit,
        )

    # ================================================================ upload
    def _on_upload(self, query: Any) -> None:
        # Planning takes seconds: never on the Zenoh callback thread.
        payload = query.payload.to_bytes() if query.payload is not None else b""
        attachment = query.attachment.to_bytes() if query.attachment is not None else b""
        executor = self._executor
        if executor is None:
            query.drop()
            return
        executor.submit(self._upload_job, query, payload, attachment)

    def _upload_job(self, query: Any, payload: bytes, attachment: bytes) -> None:
        try:
            try:
                opts = json.loads(attachment) if attachment else {}
                if not isinstance(opts, dict):
                    raise ValueError("attachment must be a JSON object")
            except ValueError as err:
                reply = UploadReply(ok=False, error=f"upload options: {err}", field="attachment")
            else:
                try:
                    text = payload.decode("utf-8")
                except UnicodeDecodeError:
                    reply = UploadReply(ok=False, error="mission is not UTF-8 text", field="")
                else:
                    reply = self.upload(text, start=bool(opts.get("start", False)),
                                        source=str(opts.get("source") or "<upload>"))
        except Exception as err:  # a bug must still answer the client, not hang it
            log.exception("upload failed")
            reply = UploadReply(ok=False, error=f"internal error: {err}")
        try:
            query.reply(self.keys.upload, reply.model_dump_json())
        finally:
            query.drop()

    def upload(self, text: str, *, start: bool = False, source: str = "<upload>") -> UploadReply:
        """Validate, plan, store and publish a mission (also callable in-process)."""
        t0 = time.perf_counter()
        try:
            mission = loads_mission(text, source)
            self._check_geometry(mission, source)
        except MissionError as err:
            return UploadReply(ok=False, error=str(err), field=err.field or None)
        sha = hashlib.sha256(text.encode("utf-8")).hexdigest()

        with self._lock:
            refusal = self._refuse_upload(mission, sha, source)
            if refusal is not None:
                return refusal
            existing = self.store.mission(mission.id)
            if existing is not None and existing.sha256 == sha:
                return self._reupload(existing, start=start)

        try:
            plan, summary = self._plan(mission, source)
        except MissionError as err:
            return UploadReply(ok=False, error=str(err), field=err.field or None)
        summary["plan_time_s"] = round(time.perf_counter() - t0, 3)

        with self._lock:
            # Re-check: a command may have changed things while we planned.
            refusal = self._refuse_upload(mission, sha, source)
            if refusal is not None:
                return refusal
            now = self._clock()
            version = self.store.save_plan(
                mission_id=mission.id, name=mission.name, toml=text, sha256=sha,
                plan=plan.model_dump(mode="json"), summary=summary, now=now,
            )
            plan = plan.model_copy(update={"version": version})
            record = self.store.mission(mission.id)
            assert record is not None
            self._active = self._make_active(record, plan)
            self._publish_plan(plan)
            self._issue("idle", record.id)
            log.info("mission %s planned: v%d, %d vehicles", mission.id, version, len(plan.vehicles))
            reply = UploadReply(ok=True, mission_id=mission.id, version=version,
                                summary={**summary, "phase": self._active.phase, "unchanged": False})
            if start:
                ack = self.command("start", mission.id)
                reply.summary["start"] = ack
                reply.summary["phase"] = self._active.phase
            return reply

    def _check_geometry(self, mission: Mission, source: str) -> None:
        from columba.planner.mission.feasibility import check_mission

        try:
            check_mission(mission, source=source)
        except MissionError:
            raise
        except ValueError as err:
            raise _as_mission_error(err, source) from None

    def _refuse_upload(self, mission: Mission, sha: str, source: str) -> UploadReply | None:
        active = self._active
        if active is None or active.phase not in IN_FLIGHT:
            return None
        if active.id != mission.id:
            err = MissionError(
                f"mission {active.id!r} is {active.phase}; land or abort it before uploading {mission.id!r}",
                source=source, field="id",
            )
            return UploadReply(ok=False, mission_id=mission.id, error=str(err), field="id")
        if active.record.sha256 != sha:
            err = MissionError(
                f"mission {mission.id!r} is {active.phase} with other content (v{active.record.version}); "
                "land or abort it before changing it",
                source=source, field="id",
            )
            return UploadReply(ok=False, mission_id=mission.id, error=str(err), field="id")
        return None

    def _reupload(self, existing: MissionRecord, *, start: bool) -> UploadReply:
        """Same id, same text: no re-planning, same version."""
        plan_rec = self.store.plan(existing.id, existing.version)
        assert plan_rec is not None
        if existing.phase in FINAL or self._active is None or self._active.id != existing.id:
            # Fly it again (or make it current again): same plan version, fresh phase.
            now = self._clock()
            self.store.reset_flight(existing.id, now=now)
            record = self.store.mission(existing.id)
            assert record is not None
            plan = SwarmPlan.model_validate(plan_rec.plan)
            self._active = self._make_active(record, plan)
            self._publish_plan(plan)
            self._issue("idle", existing.id)
        reply = UploadReply(ok=True, mission_id=existing.id, version=existing.version,
                            summary={**plan_rec.summary, "phase": self._active.phase, "unchanged": True})
        if start and self._active.phase == "planned":
            reply.summary["start"] = self.command("start", existing.id)
            reply.summary["phase"] = self._active.phase
        return reply

    def _plan(self, mission: Mission, source: str) -> tuple[SwarmPlan, dict[str, Any]]:
        """The CPU-heavy part: tube, hierarchy, formation, controller parameters."""
        from columba.planner.swarm.control import ControlParams
        from columba.planner.swarm.formation import start_positions
        from columba.planner.swarm.hierarchy import Hierarchy
        from columba.planner.path.planning import PlanningError, plan_mission

        count = mission.swarm.count
        if count > MAX_SYSID - 1:
            raise MissionError(f"at most {MAX_SYSID - 1} vehicles (MAVLink system ids), got {count}",
                               source=source, field="swarm.count")
        try:
            result = plan_mission(mission)
            tube = result.tube
            ids = list(range(1, count + 1))
            hierarchy = Hierarchy.from_spec(mission.swarm, ids=ids)
            starts = start_positions(tube, count, mission.swarm.formation)
            params = ControlParams.from_spec(mission.controller)
        except MissionError:
            raise
        except PlanningError as err:  # a valid mission no collision-free path was found for
            raise MissionError(f"no collision-free path found: {err}", source=source, field="planner") from None
        except ValueError as err:
            raise _as_mission_error(err, source) from None
        controller = params.to_dict()
        vehicles = [
            VehiclePlan(
                sysid=i,
                level=int(hierarchy.level.get(i, 0)),
                leaders=[int(x) for x in hierarchy.leaders.get(i, ())],
                start_xy=(float(starts[k][0]), float(starts[k][1])),
            )
            for k, i in enumerate(ids)
        ]
        plan = SwarmPlan(
            mission_id=mission.id, version=1, issued_at=self._clock(), altitude_m=mission.swarm.altitude_m,
            tube=tube.to_dict(), controller=controller, vehicles=vehicles,
        )

        def num(name: str) -> float | None:
            value = getattr(result, name, None)
            return round(float(value), 4) if value is not None and math.isfinite(float(value)) else None

        summary = {
            "name": mission.name,
            "vehicles": count,
            "altitude_m": mission.swarm.altitude_m,
            "tube_length_m": round(tube.length, 4),
            "min_radius_m": round(tube.min_radius, 4),
            "path_length_m": num("path_length_m"),
            "exact_length_m": num("exact_length_m"),
            "ratio_to_exact": num("ratio_to_exact"),
            "clearance_m": num("clearance_m"),
            "planner": getattr(result, "planner", None),
            "seed": getattr(result, "seed", None),
            "levels": max(hierarchy.level.values(), default=0) + 1,
            "r_p": params.r_p,
        }
        return plan, summary

    # ================================================================ commands
    def _on_command(self, query: Any) -> None:
        with query:
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                req = CommandRequest.model_validate_json(raw)
            except ValidationError as err:
                first = err.errors()[0]
                where = ".".join(str(p) for p in first.get("loc", ())) or "payload"
                ack = {"ok": False, "error": f"command request: {where}: {first.get('msg')}"}
            else:
                try:
                    ack = self.command(req.command, req.mission_id)
                except Exception as err:  # answer, don't hang the client
                    log.exception("command %s failed", req.command)
                    ack = {"ok": False, "error": f"internal error: {err}"}
            query.reply(self.keys.command, json.dumps(ack))

    def command(self, name: str, mission_id: str | None = None) -> dict[str, Any]:
        """Apply a user command; returns the acknowledgement (also callable in-process)."""
        with self._lock:
            active = self._active
            if active is None:
                return {"ok": False, "command": name, "error": "no mission uploaded"}
            if mission_id is not None and mission_id != active.id:
                return {"ok": False, "command": name,
                        "error": f"mission {mission_id!r} is not the current mission ({active.id!r})"}
            phase = active.phase
            new_phase = phase
            now = self._clock()
            if name == "start":
                if phase not in ("planned", "holding"):
                    return {"ok": False, "command": name, "mission_id": active.id, "phase": phase,
                            "error": f"cannot start: mission {active.id!r} is {phase}"
                            + ("; upload it again to fly it again" if phase in FINAL else "")}
                new_phase = "flying"
            elif name == "hold":
                if phase in ("flying", "holding"):
                    new_phase = "holding"
            elif name == "land":
                if phase in ("planned", "flying", "holding"):
                    new_phase = "landing"
            elif name == "abort":
                if phase not in FINAL:
                    new_phase = "aborted"
            else:
                return {"ok": False, "command": name, "error": f"unknown command {name!r}"}

            started_at = None
            if name == "start" and active.record.started_at is None:
                started_at = now
            result = None
            if new_phase in ("landing", "aborted") and phase not in ("landing", "aborted"):
                result = self._result(active, now, completed=False)
            self._set_phase(active, new_phase, now=now, started_at=started_at, result=result)
            if name == "start":
                active.monitor.activate()
                if active.hold_since is not None:
                    active.held_s += now - active.hold_since
                    active.hold_since = None
            elif new_phase == "holding" and active.hold_since is None:
                active.hold_since = now
            elif new_phase == "aborted" or (new_phase == "landing" and phase == "planned"):
                active.monitor.deactivate()
            seq = self._issue(name, active.id)
            log.info("command %s (seq %d): mission %s %s -> %s", name, seq, active.id, phase, new_phase)
            return {"ok": True, "command": name, "seq": seq, "mission_id": active.id, "phase": new_phase}

    def _set_phase(self, active: _Active, phase: str, *, now: float, started_at: float | None = None,
                   result: dict[str, Any] | None = None) -> None:
        metrics = self._metrics_snapshot(active)
        self.store.set_phase(active.id, phase, now=now, started_at=started_at, result=result, metrics=metrics)
        record = self.store.mission(active.id)
        assert record is not None
        active.record = record

    def _issue(self, command: str, mission_id: str) -> int:
        """Log, then publish, a swarm command; returns its sequence number."""
        now = self._clock()
        seq = self.store.append_command(mission_id, command, now=now)
        cmd = SwarmCommand(seq=seq, mission_id=mission_id, command=command, issued_at=now)  # type: ignore[arg-type]
        self._last_command = cmd
        self._publish_command(cmd)
        return seq

    # ================================================================ publishing
    def _put(self, key: str, payload: str) -> None:
        import zenoh

        if self._session is None:
            return  # recovered before the session opened; start() re-announces
        self._session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def _publish_plan(self, plan: SwarmPlan) -> None:
        self._put(self.keys.plan_version(plan.mission_id, plan.version), plan.model_dump_json())

    def _publish_command(self, cmd: SwarmCommand) -> None:
        self._put(self.keys.swarm_command, cmd.model_dump_json())

    def _on_plan_query(self, query: Any) -> None:
        with query:
            with self._lock:
                plan = self._active.plan if self._active is not None else None
            if plan is None:
                query.reply_err("no mission planned")
            else:
                query.reply(self.keys.plan_current, plan.model_dump_json())

    def _on_swarm_command_query(self, query: Any) -> None:
        with query:
            cmd = self._last_command
            if cmd is None:
                query.reply_err("no swarm command issued")
            else:
                query.reply(self.keys.swarm_command, cmd.model_dump_json())

    # ================================================================ presence and state
    def _on_alive(self, sample: Any) -> None:
        try:
            sysid = Keys.sysid_of(str(sample.key_expr))
        except ValueError:
            return
        up = sample.kind == self._sample_kind_put
        with self._lock:
            self._alive[sysid] = up
        log.info("agent %d %s", sysid, "up" if up else "gone")

    def _on_state(self, sample: Any) -> None:
        try:
            state = AgentState.decode(sample.payload.to_bytes())
        except ValueError:
            self.bad_states += 1
            return
        self._states[state.sysid] = (state, self._clock())

    def _on_mavlink(self, sysid: int, stamp_s: float, msg: Any) -> None:
        """The newest HEARTBEAT / LOCAL_POSITION_NED of a vehicle (from ``drain``)."""
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            active = self._active
            if active is not None:
                active.monitor.observe(sysid, stamp_s, msg.x, msg.y, msg.z, msg.vx, msg.vy)
        elif kind == "HEARTBEAT":
            self._heartbeat[sysid] = (int(msg.base_mode), int(msg.custom_mode))

    def _vehicle_lost(self, sysid: int, now: float) -> bool:
        """Lost: token gone, or nothing (state or telemetry) for ``lost_timeout_s``."""
        if self._alive.get(sysid) is False:
            return True
        state = self._states.get(sysid)
        heard = max(state[1] if state else -math.inf, self._telemetry.get(sysid, -math.inf))
        if not math.isfinite(heard):
            return False  # never seen: absent, not lost
        return now - heard > self.config.lost_timeout_s

    # ================================================================ monitoring loop
    def _tick_loop(self) -> None:
        period = 1.0 / self.config.monitor_rate_hz
        next_t = time.monotonic()
        while not self._stopping.is_set():
            try:
                self._tick(self._clock())
            except Exception:  # keep monitoring whatever one tick hit
                log.exception("monitor tick failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0.0
            self._stopping.wait(delay)

    def _tick(self, now: float) -> None:
        if self._listener is not None:
            self._listener.drain()  # decode each vehicle's newest frames, feed the monitor
        with self._lock:
            active = self._active
            if active is None:
                return
            active.monitor.evaluate(now)
            if active.phase not in IN_FLIGHT:
                return
            policy = self.config.failure
            for sysid in active.sysids:
                lost = self._vehicle_lost(sysid, now)
                if lost and sysid not in active.lost:
                    active.lost.add(sysid)
                    log.warning("vehicle %d lost during mission %s", sysid, active.id)
                    self._failure(active, "lost_vehicle", now, sysid=sysid, counts=policy.lost_vehicle)
                elif not lost and sysid in active.lost and self._alive.get(sysid):
                    active.lost.discard(sysid)  # back (agent restarted); the event stays logged
            m = active.monitor
            if m.conflicts > sum(1 for f in active.failures if f["kind"] == "conflict"):
                self._failure(active, "conflict", now, count=m.conflicts, counts=policy.conflict)
            if m.tube_exits > sum(1 for f in active.failures if f["kind"] == "tube_exit"):
                self._failure(active, "tube_exit", now, count=m.tube_exits, counts=policy.tube_exit)

            if active.phase == "flying":
                flying = [i for i in active.sysids if i not in active.lost]
                started = active.record.started_at or now
                if flying and m.finished(flying):
                    self._finish(active, now, passed_at=m.finish_time(flying) or now)
                elif not flying:  # every vehicle lost: nothing left that could finish
                    self._failure(active, "all_vehicles_lost", now, counts=True)
                    self._finish(active, now)
                elif now - started - active.held_s > active.time_limit_s:
                    self._failure(active, "time_limit", now, limit_s=active.time_limit_s, counts=True)
                    self._finish(active, now)
            if now - self._last_persist >= 1.0 / self.config.persist_rate_hz and active.phase in IN_FLIGHT:
                self._last_persist = now
                self.store.save_metrics(active.id, self._metrics_snapshot(active), now=now)

    def _failure(self, active: _Active, kind: str, now: float, *, counts: bool, **data: Any) -> None:
        active.failures.append({"kind": kind, "t": round(now, 3), "counts": counts, **data})
        if counts and self.config.failure.abort_on_failure and active.phase in ("flying", "holding"):
            log.warning("mission %s: %s; aborting (failure.abort_on_failure)", active.id, kind)
            self.command("abort", active.id)

    def _finish(self, active: _Active, now: float, *, passed_at: float | None = None) -> None:
        """The verdict; ``passed_at``: when the last vehicle crossed the finishing line."""
        failed = any(f["counts"] for f in active.failures)
        result = self._result(active, now, completed=not failed, passed_at=passed_at)
        self._set_phase(active, "failed" if failed else "completed", now=now, result=result)
        active.monitor.deactivate()
        log.info("mission %s %s: %s", active.id, active.phase, json.dumps(result))
        if self.config.land_on_completion:
            self._issue("land", active.id)

    def _result(self, active: _Active, now: float, *, completed: bool,
                passed_at: float | None = None) -> dict[str, Any]:
        """The mission's numbers; ``pass_through_time_s`` (start command to the last
        vehicle past the finishing line) whenever they all passed, failed or not."""
        m = active.monitor.metrics()
        started = active.record.started_at
        through = round(passed_at - started, 3) if (passed_at is not None and started is not None) else None
        return {
            "completed": completed,
            "pass_through_time_s": through,
            "elapsed_s": round(now - started, 3) if started is not None else None,
            "min_separation_m": m["min_separation_m"],
            "conflicts": m["conflicts"],
            "conflict_distance_m": m["conflict_distance_m"],
            "min_boundary_clearance_m": m["min_boundary_clearance_m"],
            "tube_exits": m["tube_exits"],
            "finished": m["finished"],
            "count": m["count"],
            "lost_vehicles": sorted(active.lost),
            "failures": [f for f in active.failures if f["counts"]],
        }

    def _metrics_snapshot(self, active: _Active) -> dict[str, Any]:
        return {**active.monitor.metrics(), "failures": active.failures, "lost_sysids": sorted(active.lost)}

    # ================================================================ status
    def _on_status(self, query: Any) -> None:
        with query:
            query.reply(self.keys.status, json.dumps(self.status()))

    def status(self) -> dict[str, Any]:
        """The status reply (JSON-ready).

        Keys: ``mission_id``, ``name``, ``version``, ``phase``, ``started_at`` [Unix s],
        ``elapsed_s``, ``tube_length_m``, ``command`` (the latest SwarmCommand),
        ``mavlink_port``; ``vehicles``: one entry per planned vehicle with ``sysid``, ``up``
        (liveliness token present), ``lost``, ``state_age_s``, ``telemetry_age_s``,
        ``armed`` / ``custom_mode`` (latest HEARTBEAT), from the monitor ``xy`` [m],
        ``altitude_m``, ``along_m``, ``progress`` (0..1), ``boundary_distance_m``,
        ``finished``, and ``agent`` (what the agent reports, or None); ``vehicles_up``,
        ``vehicles_lost``; ``monitor`` (the metrics so far); ``events`` (the last 20
        conflicts/exits); ``failures``; ``result`` (once the mission ended).
        """
        now = self._clock()
        with self._lock:
            cmd = self._last_command
            base: dict[str, Any] = {
                "gcs_time": now,
                "command": cmd.model_dump(mode="json") if cmd is not None else None,
                "mavlink_port": self._listener.port if self._listener is not None else None,
            }
            active = self._active
            if active is None:
                return {**base, "mission_id": None, "phase": "idle", "vehicles": [], "monitor": None,
                        "result": None}
            rec = active.record
            vehicles = []
            for sysid in active.sysids:
                state = self._states.get(sysid)
                tele = self._telemetry.get(sysid)
                hb = self._heartbeat.get(sysid)
                entry: dict[str, Any] = {
                    "sysid": sysid,
                    "up": bool(self._alive.get(sysid, False)),
                    "lost": self._vehicle_lost(sysid, now),
                    "state_age_s": round(now - state[1], 3) if state else None,
                    "telemetry_age_s": round(now - tele, 3) if tele is not None else None,
                    "armed": bool(hb[0] & 128) if hb else None,
                    "custom_mode": hb[1] if hb else None,
                    **active.monitor.progress(sysid),
                }
                entry["agent"] = None  # what the agent itself reports (not used for safety)
                if state:
                    st = state[0]
                    entry["agent"] = {"along_m": round(st.along, 3), "flags": st.flags, "finished": st.finished}
                vehicles.append(entry)
            started = rec.started_at
            return {
                **base,
                "mission_id": rec.id,
                "name": rec.name,
                "version": rec.version,
                "phase": rec.phase,
                "started_at": started,
                "elapsed_s": round(now - started, 3) if started is not None and rec.phase in IN_FLIGHT else None,
                "tube_length_m": round(active.tube.length, 4),
                "vehicles": vehicles,
                "vehicles_up": sum(v["up"] for v in vehicles),
                "vehicles_lost": [v["sysid"] for v in vehicles if v["lost"]],
                "monitor": {k: v for k, v in active.monitor.metrics().items() if k != "events"},
                "events": active.monitor.metrics()["events"][-20:],
                "failures": active.failures,
                "result": rec.result,
            }


def main(config: GcsConfig) -> int:
    """Run the daemon until SIGINT or SIGTERM; returns the exit status."""
    stop = threading.Event()

    def _signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, _signal)
    signal.signal(signal.SIGTERM, _signal)
    daemon = GcsDaemon(config)
    daemon.run(stop)
    return 0
