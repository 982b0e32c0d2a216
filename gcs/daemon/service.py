"""The GCS daemon's Zenoh edge: wires the pure parts to Zenoh, the MAVLink port and SQLite.

``GcsDaemon(config).start()`` / ``.stop()`` (tests run it in-process); ``main(config)``
runs it until SIGINT/SIGTERM (``columba gcs serve``).  ``GcsDaemon(config, clock=...)``
takes a :class:`~columba.gcs.clock.Clock`: monotonic time for timeouts and ages, wall
time for stamps on the wire and in the store.

What it does (the key expressions are in :mod:`columba.gcs.protocol`):

* **Upload** (queryable ``mission/upload``; payload = mission TOML text; optional
  attachment = JSON ``{"start": bool, "source": "file name for errors"}``).  On a worker
  thread, off the Zenoh callback: compile the mission (:mod:`columba.gcs.daemon.compile`),
  store the plan durably, publish it under ``plan/{id}/v{version}`` and reply an
  :class:`~columba.gcs.protocol.UploadReply`.  An invalid upload only gets its error reply.
  The same id with the same text is idempotent (same version, no re-planning); other
  uploads wait while a mission is in flight (:func:`columba.gcs.daemon.phases.upload_refusal`).
* **Distribution**: ``plan/current`` and ``swarm/command`` answer queries with the
  latest plan and swarm command, so late or restarted agents catch up at once.
* **Commands** (queryable ``mission/command``): start, hold, land, abort; each is
  logged (global sequence number), moves the mission phase
  (:mod:`columba.gcs.daemon.phases`), is published as a
  :class:`~columba.gcs.protocol.SwarmCommand` and acknowledged.
* **Presence**: agents' liveliness tokens (with history), their AgentState publications
  and the vehicles' telemetry feed :mod:`columba.gcs.daemon.presence`.
* **Monitor**: :mod:`columba.gcs.daemon.monitor` on the MAVLink GCS port, recording ``.tlog`` files.
* **Verdict**: at the monitor rate, :mod:`columba.gcs.daemon.verdict` logs failures and
  ends a flying mission ``completed`` or ``failed``; then ``land`` is commanded.
* **Status** (queryable ``mission/status``): :mod:`columba.gcs.daemon.status`.
* **Restart**: the current mission, plan, phase, last command and metrics come back
  from SQLite; the plan and command are re-announced with their version and ``seq``
  unchanged, so agents flying on them are not disturbed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, NamedTuple

from pydantic import ValidationError

from columba.gcs.clock import SYSTEM_CLOCK, Clock
from columba.gcs.daemon import phases
from columba.gcs.daemon.compile import compile_mission, mission_obstacles, read_mission
from columba.gcs.daemon.config import GcsConfig
from columba.gcs.daemon.geofence import FenceBook, start_gate
from columba.gcs.daemon.monitor import NOISY_SMOOTHING_S, MavlinkNetworks, SafetyMonitor, VehicleBook
from columba.gcs.daemon.phases import FINAL, IN_FLIGHT, CommandRefused
from columba.gcs.daemon.presence import Presence
from columba.gcs.daemon.stall import StallWatch, explain
from columba.gcs.daemon.status import ARMED, idle_report, mission_report
from columba.gcs.daemon.store import MissionRecord, Store
from columba.gcs.daemon.tlog import TlogRecorder
from columba.planner.mission.ids import NETWORK_SIZE
from columba.gcs.daemon.verdict import FlightTimer, Verdict, time_limit_s
from columba.gcs.mavlink.boot_clock import BootClock
from columba.gcs.mavlink.modes import FlightMode
from columba.gcs.protocol import (
    LANDED_ALTITUDE_M,
    AgentState,
    CommandRequest,
    FleetReport,
    Keys,
    SeenVehicle,
    SwarmCommand,
    SwarmPlan,
    UploadReply,
)
from columba.gcs.admission import AdmissionLimits, StateGate
from columba.gcs.security import (
    GCS_USER,
    INSECURE_WARNING,
    SecurityFiles,
    Signer,
    ensure_security_files,
    secured_router,
)
from columba.gcs.zenoh_session import ZenohSettings, open_session
from columba.planner.mission.schema import Mission, MissionError, decode_mission_bytes
from columba.planner.swarm.control import ControlParams
from columba.planner.tube import Tube

log = logging.getLogger(__name__)


FLEET_RATE_HZ = 5.0  # FleetReport publications while vehicles are lost
STALL_CHECK_PERIOD_S = 0.5  # how often the progress of the swarm is looked at
LINK_CHECK_PERIOD_S = 0.05  # how often a client daemon asks its session for a router (every tick)
REPUBLISH_PERIOD_S = 1.0  # the latest swarm command is published again this often
TAKEOFF_ALTITUDE_TOLERANCE_M = 0.3  # "at the mission altitude" (the agents' altitude_tolerance_m)


@dataclass
class _Active:
    """The current mission as the daemon tracks it."""

    record: MissionRecord
    plan: SwarmPlan
    tube: Tube
    monitor: SafetyMonitor
    verdict: Verdict
    timer: FlightTimer
    stall: StallWatch
    params: ControlParams

    @property
    def id(self) -> str:
        return self.record.id

    @property
    def phase(self) -> str:
        return self.record.phase

    @property
    def sysids(self) -> list[int]:
        return self.verdict.sysids


class LiveView(NamedTuple):
    """What the web view (:mod:`columba.gcs.web.feed`) reads of the current mission at its
    frame rate: the active plan and its monitor (the vehicles' telemetry), read-only."""

    mission_id: str
    name: str
    phase: str
    plan: SwarmPlan
    tube: Tube
    monitor: SafetyMonitor
    toml: str  # the mission's text (its bounds)
    lost: frozenset[int]
    heartbeats: dict[int, tuple[int, int]]  # sysid -> (base_mode, custom_mode)
    geofence_breaches: int
    elapsed_s: float | None
    wall: float  # [Unix s]
    network_size: int = NETWORK_SIZE  # vehicles per MAVLink network (the labels "network:sysid")


class GcsDaemon:
    """The ground-station service; see the module docstring."""

    def __init__(self, config: GcsConfig, *, clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config
        self.keys = Keys(config.prefix)
        self._clock = clock
        self._lock = threading.RLock()
        self._store: Store | None = None
        self._session: Any = None
        self._decls: list[Any] = []
        self._executor: ThreadPoolExecutor | None = None
        self._listener: MavlinkNetworks | None = None  # one MAVLink listener per network
        self._boot_clock = BootClock()  # each vehicle's time_boot_ms on our wall clock
        self._recorder: TlogRecorder | None = None
        self._ticker: threading.Thread | None = None
        self._stopping = threading.Event()
        self._active: _Active | None = None
        self._last_command: SwarmCommand | None = None
        self._presence = Presence(config.lost_timeout_s)
        self._heartbeat: dict[int, tuple[int, int]] = {}  # sysid -> (base_mode, custom_mode)
        # the MAVLink monitor's admission (the active plan's sysids, pinned addresses) and origins
        self.vehicles = VehicleBook(network_size=config.mavlink.network_size)
        self.fence = FenceBook(config.mavlink.network_size)  # the tube as every vehicle's geofence (geofence.py)
        self.fence.name = self.vehicles.name
        self._last_persist = -float("inf")  # [monotonic s]
        self._last_fleet = -float("inf")  # [monotonic s]
        self._last_stall_check = -float("inf")  # [monotonic s]
        self._last_link_check = -float("inf")  # [monotonic s]
        self._last_republish = -float("inf")  # [monotonic s]
        # A client of a separate router hears nobody while that router is away: presence
        # is judged only once its session has had a router for lost_timeout_s
        self._needs_router = config.zenoh.resolved_mode == "client"
        self._router_since: float | None = None if self._needs_router else -float("inf")
        self.bad_states = 0
        self.security: SecurityFiles | None = None
        self._gate = StateGate()  # what the daemon believes of the agents' states (admission.py)
        self._signer: Signer | None = None
        # replanning in flight: the plan version each agent says it flies (its state's
        # version code), and the latest replan's switch (see _note_plan_flown)
        self._flown: dict[int, int] = {}
        self._switch: dict[str, Any] | None = None
        self.link_meter: Any = None  # the web view's LinkMeter ([web] enabled)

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
        recorder: Any = self._recorder
        if cfg.web.enabled:  # the web view's link quality observes every admitted frame, then the tlogs get it
            from columba.gcs.web.feed import LinkMeter

            recorder = self.link_meter = LinkMeter(self._recorder)
        # wall stamps: the tlogs and the monitor's events are read against Unix time
        m = cfg.mavlink
        self._listener = MavlinkNetworks(
            m.bind, m.port, on_message=self._on_mavlink, recorder=recorder, clock=self._clock.wall,
            book=self.vehicles, network_size=m.network_size, stride=m.network_stride, count=m.networks,
        )
        self._sample_kind_put = zenoh.SampleKind.PUT  # before the history callbacks fire
        try:
            self._listener.start()
            self._session = open_session(self._zenoh_settings())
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

    def _zenoh_settings(self) -> ZenohSettings:
        """The configured Zenoh settings, with authentication and access control (or the
        logged lab-bench shortcut without)."""
        cfg = self.config
        settings = cfg.zenoh.settings()
        # the GCS signs what it says even on a lab bench: agents with its key still check
        files = self.security = ensure_security_files(cfg.resolved_security_dir, cfg.prefix, cfg.security.agents)
        self._signer = files.signer()
        if not cfg.security.enabled:
            log.warning("GCS daemon: %s ([security] enabled = false / --insecure); GCS messages still signed (%s)",
                        INSECURE_WARNING, files.credentials_path)
            return settings
        log.info("security: Zenoh auth + access control on, GCS messages signed; credentials %s "
                 "(hand it to agents and the CLI: --credentials; one vehicle's: columba gcs credentials --agent N)",
                 files.credentials_path)
        if settings.mode == "router":
            return secured_router(settings, files, cfg.prefix)
        return settings.with_auth(GCS_USER, files.credentials.password(GCS_USER))

    def _attachment(self, key: str, payload: str | bytes) -> bytes | None:
        return None if self._signer is None else self._signer.sign(key, payload)

    def _reply(self, query: Any, key: str, payload: str) -> None:
        """Answer a query, signed (agents and the CLI check it)."""
        query.reply(key, payload, attachment=self._attachment(key, payload))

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
            active = self._active
            if active is not None and self._store is not None and active.phase in IN_FLIGHT:
                self._store.save_metrics(active.id, self._snapshot(active), now=self._clock.wall())
        if self._store is not None:
            self._store.close()
            self._store = None

    def run(self, stop: threading.Event, *, on_web: Any = None) -> None:
        """Start, serve (with the web view when ``[web] enabled``) until ``stop`` is set, stop.

        ``on_web(server)`` is called once the web view listens (``columba gcs serve``
        prints its address and token); a web port that cannot be had is logged and the
        daemon serves on without the view (the swarm's safety does not depend on a page)."""
        self.start()
        web = None
        try:
            if self.config.web.enabled:
                web = self.start_web()
                if web is not None and on_web is not None:
                    on_web(web)
            while not stop.wait(0.5):
                pass
        finally:
            if web is not None:
                web.stop()
            self.stop()

    def start_web(self) -> Any:
        """Start the web view (:mod:`columba.gcs.web.server`) on ``[web]`` host and port, its
        operator token fresh and written to ``<data_dir>/web.json`` (owner-only, with the
        address); None if it cannot listen (logged)."""
        from columba.gcs.security import OPERATOR_USER, write_private
        from columba.gcs.web.auth import OperatorAuth, new_token
        from columba.gcs.web.server import WebServer

        cfg = self.config.web
        password = None
        if self.security is not None:
            try:
                password = self.security.credentials.password(OPERATOR_USER)
            except Exception:  # credentials without an operator identity: the token alone
                password = None
        server = WebServer(self, host=cfg.host, port=cfg.port, rate_hz=cfg.rate_hz, link=self.link_meter,
                           auth=OperatorAuth(new_token(), password))
        try:
            server.start()
        except OSError as err:
            log.error("web view: cannot listen on http://%s:%d: %s; serving without it (--web-port, --no-web)",
                      cfg.host, cfg.port, err.strerror or err)
            return None
        write_private(self.config.data_dir / "web.json", json.dumps({"url": server.url, "token": server.auth.token}))
        return server

    def live(self) -> LiveView | None:
        """The current mission as the web view shows it (None without one): see :class:`LiveView`."""
        now, wall = self._clock.monotonic(), self._clock.wall()
        breaches = int(self.fence.report()["breaches"])  # as status() has it (outside the daemon's lock, as there)
        with self._lock:
            active = self._active
            if active is None:
                return None
            record = active.record
            lost = frozenset(i for i in active.sysids if self._presence.lost(i, now))
            started = record.started_at
            return LiveView(
                mission_id=record.id, name=record.name, phase=record.phase, plan=active.plan, tube=active.tube,
                monitor=active.monitor, toml=record.toml, lost=lost, heartbeats=dict(self._heartbeat),
                geofence_breaches=breaches,
                elapsed_s=round(wall - started, 3) if started is not None and record.phase in IN_FLIGHT else None,
                wall=wall, network_size=self.config.mavlink.network_size,
            )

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
        active = self._active = self._make_active(record, plan, metrics=record.metrics)
        if record.phase in IN_FLIGHT:
            active.monitor.activate()
        if record.started_at is not None:
            # only the wall stamp survives a restart: the flight time is taken up from it
            active.timer.recover(self._clock.monotonic(), started_ago_s=self._clock.wall() - record.started_at,
                                 holding=record.phase == "holding")
        log.info("recovered mission %s v%d in phase %s", record.id, record.version, record.phase)

    def _make_active(self, record: MissionRecord, plan: SwarmPlan,
                     metrics: dict[str, Any] | None = None) -> _Active:
        """The tracking state of a plan; ``metrics``: a stored snapshot to continue from."""
        tube = plan.tube.to_tube()
        sysids = [v.sysid for v in plan.vehicles]
        monitor = SafetyMonitor(tube, r_p=plan.controller.r_p, sysids=sysids,
                                obstacles=mission_obstacles(record.toml, record.id), anchor=plan.anchor,
                                book=self.vehicles,
                                # declared sensor noise: judge the vehicles, not the noise (monitor.py)
                                smoothing_s=NOISY_SMOOTHING_S if plan.controller.position_margin_m > 0 else 0.0)
        metrics = metrics or {}
        if metrics:
            monitor.restore(metrics)
        self._gate.set_limits(AdmissionLimits.for_plan(plan))
        monitor.plan_version = plan.version
        verdict = Verdict(self.config.failure, sysids, time_limit_s(self.config, plan.controller),
                          failures=metrics.get("failures", []), lost=metrics.get("lost_sysids", []),
                          takeoff_at=metrics.get("takeoff_at"))
        return _Active(record=record, plan=plan, tube=tube, monitor=monitor, verdict=verdict, timer=FlightTimer(),
                       stall=StallWatch(self.config.stall_timeout_s), params=plan.controller.to_params())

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
                source = str(opts.get("source") or "<upload>")[:256]
                if opts.get("replan") is not None:  # a change of the mission in flight
                    reply = self._replan_request(opts, payload, source)
                else:
                    try:  # size and encoding before anything reads the text (config [upload])
                        text = decode_mission_bytes(payload, source, self.config.upload)
                    except MissionError as err:
                        reply = UploadReply(ok=False, error=str(err), field=err.field or None)
                    else:
                        reply = self.upload(text, start=bool(opts.get("start", False)), source=source)
        except Exception as err:  # a bug must still answer the client, not hang it
            log.exception("upload failed")
            reply = UploadReply(ok=False, error=f"internal error: {err}")
        try:
            self._reply(query, self.keys.upload, reply.model_dump_json())
        finally:
            query.drop()

    def upload(self, text: str, *, start: bool = False, source: str = "<upload>") -> UploadReply:
        """Validate, plan, store and publish a mission (also callable in-process)."""
        t0 = self._clock.monotonic()
        try:
            mission = read_mission(text, source, self.config.upload)
        except MissionError as err:
            return UploadReply(ok=False, error=str(err), field=err.field or None)
        agents = self.config.security.agents
        if self.config.security.enabled and mission.swarm.count > agents:
            # agents past the identities could never authenticate (the router's access control is fixed at start)
            return UploadReply(ok=False, field="swarm.count", error=(
                f"{source}: swarm.count: {mission.swarm.count} vehicles, but the credentials hold agent identities "
                f"agent-1..agent-{agents} only ([security] agents = {agents}, --agents; restart the daemon with more)"))
        sha = hashlib.sha256(text.encode("utf-8")).hexdigest()

        with self._lock:
            refusal = self._refuse_upload(mission, sha, source)
            if refusal is not None:
                return refusal
            existing = self.store.mission(mission.id)
            if existing is not None and existing.sha256 == sha:
                return self._reupload(existing, start=start)

        try:
            compiled = compile_mission(mission, source, issued_at=self._clock.wall())
        except MissionError as err:
            return UploadReply(ok=False, error=str(err), field=err.field or None)
        summary = {**compiled.summary, "plan_time_s": round(self._clock.monotonic() - t0, 3)}

        with self._lock:
            # Re-check: a command may have changed things while we planned.
            refusal = self._refuse_upload(mission, sha, source)
            if refusal is not None:
                return refusal
            version = self.store.save_plan(
                mission_id=mission.id, name=mission.name, toml=text, sha256=sha,
                plan=compiled.plan.model_dump(mode="json"), summary=summary, now=self._clock.wall(),
            )
            plan = compiled.plan.model_copy(update={"version": version})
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

    def _refuse_upload(self, mission: Mission, sha: str, source: str) -> UploadReply | None:
        active = self._active
        if active is None:
            return None
        why = phases.upload_refusal(
            current_id=active.id, phase=active.phase, current_sha=active.record.sha256,
            current_version=active.record.version, mission_id=mission.id, sha=sha,
        )
        if why is None:
            return None
        err = MissionError(why, source=source, field="id")
        return UploadReply(ok=False, mission_id=mission.id, error=str(err), field="id")

    def _reupload(self, existing: MissionRecord, *, start: bool) -> UploadReply:
        """Same id, same text: no re-planning, same version."""
        plan_rec = self.store.plan(existing.id, existing.version)
        assert plan_rec is not None
        if existing.phase in FINAL or self._active is None or self._active.id != existing.id:
            # Fly it again (or make it current again): same plan version, fresh phase.
            self.store.reset_flight(existing.id, now=self._clock.wall())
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

    # ================================================================ replanning in flight
    def _replan_request(self, opts: dict[str, Any], payload: bytes, source: str) -> UploadReply:
        """An upload query whose attachment asks for a replan (:mod:`columba.gcs.protocol`)."""
        kind = str(opts.get("replan"))
        mission_id = opts.get("mission_id")
        mission_id = None if mission_id is None else str(mission_id)[:256]

        def numbers(name: str, count: int) -> tuple[float, ...]:
            value = opts.get(name)
            if not isinstance(value, list) or len(value) != count or \
                    not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                raise MissionError(f"must be a list of {count} numbers, got {value!r}"[:300], source=source, field=name)
            return tuple(float(v) for v in value)

        try:
            if kind == "obstacle":
                return self.replan("obstacle", mission_id=mission_id, obstacle=numbers("obstacle", 3), source=source)
            if kind == "goal":
                return self.replan("goal", mission_id=mission_id, goal=numbers("goal", 2), source=source)
            if kind == "mission":
                text = decode_mission_bytes(payload, source, self.config.upload)
                return self.replan("mission", mission_id=mission_id, text=text, source=source)
            raise MissionError(f"unknown kind {kind[:40]!r}; one of obstacle, goal, mission", source=source,
                               field="replan")
        except MissionError as err:
            return UploadReply(ok=False, mission_id=mission_id, error=str(err), field=err.field or None)

    def replan(self, kind: str, *, mission_id: str | None = None, obstacle: tuple[float, ...] | None = None,
               goal: tuple[float, ...] | None = None, text: str | None = None,
               source: str = "<replan>") -> UploadReply:
        """Change the current mission: add a disc ``obstacle`` (x, y, r), move the ``goal``
        (x, y), or take a new mission ``text`` with the same id (also callable in-process).

        In flight (flying or holding) the new tube starts around the vehicles where the
        monitor has them (:mod:`columba.gcs.daemon.replan`), is stored as plan version v+1
        and published; the agents switch as they fly.  Not in flight, the changed mission
        is uploaded (planned from its start).  Invalid input: an error reply naming the
        field, nothing changes.  No route from where the swarm is: the swarm holds, the
        mission ends ``failed`` with the reason, the previous plan stays stored."""
        from columba.gcs.daemon import replan as rp
        from columba.gcs.daemon.compile import compile_replan
        from columba.planner.mission.schema import loads_mission

        arrived = self._clock.monotonic()
        with self._lock:
            active = self._active
            if active is None:
                err = MissionError("no mission uploaded", source=source, field="mission_id")
                return UploadReply(ok=False, mission_id=mission_id, error=str(err), field="mission_id")
            if mission_id is not None and mission_id != active.id:
                err = MissionError(f"unknown mission {mission_id!r} (the current mission is {active.id!r})",
                                   source=source, field="mission_id")
                return UploadReply(ok=False, mission_id=mission_id, error=str(err), field="mission_id")
            base, phase, old_plan, from_version = active.record.toml, active.phase, active.plan, active.record.version
            old_tube = active.tube
        try:
            limits = self.config.upload
            if kind == "obstacle" and obstacle is not None:
                update = rp.add_obstacle(base, source, *obstacle, limits=limits)
            elif kind == "goal" and goal is not None:
                update = rp.move_goal(base, source, *goal, limits=limits)
            elif kind == "mission" and text is not None:
                update = rp.new_file(text, source, loads_mission(base, active.id), limits=limits)
            else:
                raise MissionError(f"unknown kind {kind!r} or its argument missing; one of obstacle X Y R, goal X Y, "
                                   "mission TEXT", source=source, field="replan")
        except MissionError as err:
            return UploadReply(ok=False, mission_id=active.id, error=str(err), field=err.field or None)
        if phase == "landing":
            err = MissionError("the mission is landing: nothing to replan", source=source, field="mission_id")
            return UploadReply(ok=False, mission_id=active.id, error=str(err), field="mission_id")
        if phase not in IN_FLIGHT:  # not flying: the changed mission, planned from its start
            return self.upload(update.text, source=source)

        positions, along, stops = self._swarm_now(active)
        t0 = self._clock.monotonic()
        try:
            compiled = compile_replan(update, old_plan, positions, along, issued_at=self._clock.wall(), source=source,
                                      old_tube=old_tube, stops=stops)
        except MissionError as err:
            return UploadReply(ok=False, mission_id=active.id, error=str(err), field=err.field or None)
        except rp.NoRoute as err:
            return self._no_route(active, update, err.reason, from_version, source)
        plan_time_s = self._clock.monotonic() - t0
        sha = hashlib.sha256(update.text.encode("utf-8")).hexdigest()
        with self._lock:
            if self._active is not active or active.record.version != from_version or active.phase not in IN_FLIGHT:
                err = MissionError(f"the mission changed while replanning (phase {active.phase}, plan "
                                   f"v{active.record.version}); send the update again", source=source, field="mission_id")
                return UploadReply(ok=False, mission_id=active.id, error=str(err), field="mission_id")
            summary = {**compiled.summary, "plan_time_s": round(plan_time_s, 4)}
            version = self.store.save_replan(
                mission_id=active.id, kind=update.kind, name=update.mission.name, toml=update.text, sha256=sha,
                plan=compiled.plan.model_dump(mode="json"), summary=summary, from_version=from_version,
                now=self._clock.wall(),
            )
            plan = compiled.plan.model_copy(update={"version": version})
            self._switch = {"version": version, "plan_time_s": round(plan_time_s, 4), "requested": arrived,
                            "switched_after_s": None, "switched": []}
            self._publish_plan(plan)  # first: the agents switch while the daemon adopts it
            self._adopt_replan(active, plan, update)
            log.info("mission %s replanned (%s %s): v%d -> v%d in %.1f ms, tube %.1f m; hold first: %s", active.id,
                     update.kind, update.detail, from_version, version, 1000 * plan_time_s, plan.tube.length_m,
                     summary["hold"] or "none")
            reply = UploadReply(ok=True, mission_id=active.id, version=version,
                                summary={**summary, "phase": active.phase, "replanned": True})
        self.fence.replan(self)  # in the background, not under the daemon's lock
        return reply

    def _swarm_now(self, active: _Active) -> tuple[dict[int, tuple[float, float]], dict[int, float],
                                                   dict[int, tuple[float, float]]]:
        """Where the monitor has every vehicle [m; plane]; the arc length on the current
        tube of each one flying (not lost, in the air, not past the finish), and where
        each of those comes to rest if it holds now (p + v / l, the vehicle model)."""
        positions: dict[int, tuple[float, float]] = {}
        along: dict[int, float] = {}
        stops: dict[int, tuple[float, float]] = {}
        gain_l = active.plan.controller.gain_l
        for sysid in active.sysids:
            track = active.monitor.progress(sysid)
            if track["xy"] is None:
                continue
            positions[sysid] = (float(track["xy"][0]), float(track["xy"][1]))
            up = (track["altitude_m"] or 0.0) >= LANDED_ALTITUDE_M
            if up and not track["finished"] and track["along_m"] is not None and sysid not in active.verdict.lost:
                along[sysid] = float(track["along_m"])
                vx, vy = active.monitor.tracks[sysid].v_xy
                stops[sysid] = (positions[sysid][0] + vx / gain_l, positions[sysid][1] + vy / gain_l)
        return positions, along, stops

    def _adopt_replan(self, active: _Active, plan: SwarmPlan, update: Any) -> None:
        """Track the new plan version: the monitor judges against it from now on."""
        from columba.planner.mission.geometry import Obstacles

        record = self.store.mission(active.id)
        assert record is not None
        active.record, active.plan = record, plan
        active.tube, active.params = plan.tube.to_tube(), plan.controller.to_params()
        outside = active.monitor.switch_plan(active.tube, Obstacles.from_environment(update.mission.environment),
                                             version=plan.version, now_s=self._clock.wall())
        if outside:
            log.warning("mission %s v%d: vehicles %s start outside the new tube (their agents hold first)",
                        active.id, plan.version, outside)
        self._gate.set_limits(AdmissionLimits.for_plan(plan))
        active.stall = StallWatch(self.config.stall_timeout_s)  # progress is along the new tube now
        now = self._clock.monotonic()  # the time limit: what is flown so far plus the new plan's
        active.verdict.time_limit_s = max(active.verdict.time_limit_s,
                                          active.timer.flown_s(now) + time_limit_s(self.config, plan.controller))

    def _no_route(self, active: _Active, update: Any, reason: str, from_version: int, source: str) -> UploadReply:
        """An update that leaves no route: the swarm holds, the mission ends failed with the
        reason, the previous plan stays stored and current."""
        with self._lock:
            wall = self._clock.wall()
            self.store.note_replan_failure(mission_id=active.id, kind=update.kind, from_version=from_version,
                                           reason=reason, detail=update.detail, toml=update.text, now=wall)
            active.verdict.record(active.verdict.failure("no_route", wall, counts=True, reason=reason,
                                                         update=update.kind, **update.detail))
            log.error("mission %s: the %s update leaves no route: %s; the swarm holds, the mission fails (plan v%d "
                      "stays)", active.id, update.kind, reason, from_version)
            if active.phase == "flying":
                self.command("hold", active.id)
            else:
                self._issue("hold", active.id)
            result = self._result(active, wall, completed=False)
            result["reason"] = f"no route: {reason}"
            self._set_phase(active, "failed", wall, result=result)
            active.monitor.deactivate()
        err = MissionError(f"no route: {reason}; the swarm holds and mission {active.id!r} ended failed "
                           f"(plan v{from_version} stays stored)", source=source, field="route")
        return UploadReply(ok=False, mission_id=active.id, version=from_version, error=str(err), field="route",
                           summary={"phase": "failed", "no_route": True, "reason": reason})

    def _note_plan_flown(self, state: AgentState) -> None:
        """Zenoh thread: the plan version an agent's state says it flies; the moment every
        vehicle still flying says it flies the latest replan's version is its switch time."""
        from columba.gcs.protocol import version_code

        self._flown[state.sysid] = state.plan_code
        switch, active = self._switch, self._active
        if switch is None or switch["switched_after_s"] is not None or active is None:
            return
        code = version_code(switch["version"])
        if state.plan_code == code and state.sysid not in switch["switched"]:
            switch["switched"].append(state.sysid)
        if all(i in switch["switched"] for i in active.verdict.flying()):
            switch["switched_after_s"] = round(self._clock.monotonic() - switch["requested"], 4)
            log.info("every agent flies plan v%d, %.0f ms after the update", switch["version"],
                     1000 * switch["switched_after_s"])

    def _replan_report(self) -> dict[str, Any]:
        """The status's ``replan``: the plan version judged against, what each agent flies
        (version codes, 1..255), the latest switch and the replan log."""
        active = self._active
        if active is None:
            return {}
        switch = self._switch
        return {
            "plan_version": active.plan.version,
            "judged_version": active.monitor.plan_version,
            "agents_version_code": {str(k): v for k, v in sorted(self._flown.items())},
            "switch": None if switch is None else {k: v for k, v in switch.items() if k != "requested"},
            "history": self.store.replans(active.id)[-10:],
        }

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
            self._reply(query, self.keys.command, json.dumps(ack))

    def command(self, name: str, mission_id: str | None = None) -> dict[str, Any]:
        """Apply a user command (:mod:`columba.gcs.daemon.phases`); returns the
        acknowledgement (also callable in-process)."""
        if name == "start" and (refused := start_gate(self, mission_id)) is not None:
            return refused  # the first start uploads the geofence; a vehicle without it refuses it
        with self._lock:
            active = self._active
            if active is None:
                return {"ok": False, "command": name, "error": "no mission uploaded"}
            if mission_id is not None and mission_id != active.id:
                return {"ok": False, "command": name,
                        "error": f"mission {mission_id!r} is not the current mission ({active.id!r})"}
            try:
                move = phases.command(active.phase, name, mission_id=active.id)
            except CommandRefused as err:
                return {"ok": False, "command": name, "mission_id": active.id, "phase": active.phase,
                        "error": str(err)}
            except ValueError as err:
                return {"ok": False, "command": name, "error": str(err)}
            wall, now = self._clock.wall(), self._clock.monotonic()
            started_at = wall if name == "start" and active.record.started_at is None else None
            result = self._result(active, wall, completed=False) if move.ends_flight_early else None
            self._set_phase(active, move.after, wall, started_at=started_at, result=result)
            if move.monitor_on:
                active.monitor.activate()
                active.timer.start(now)
            if move.starts_hold:
                active.timer.hold(now)
            if move.monitor_off:
                active.monitor.deactivate()
            seq = self._issue(name, active.id)
            log.info("command %s (seq %d): mission %s %s -> %s", name, seq, active.id, move.before, move.after)
            return {"ok": True, "command": name, "seq": seq, "mission_id": active.id, "phase": move.after}

    def _set_phase(self, active: _Active, phase: str, wall: float, *, started_at: float | None = None,
                   result: dict[str, Any] | None = None) -> None:
        self.store.set_phase(active.id, phase, now=wall, started_at=started_at, result=result,
                             metrics=self._snapshot(active))
        record = self.store.mission(active.id)
        assert record is not None
        active.record = record

    def _issue(self, command: str, mission_id: str) -> int:
        """Log, then publish, a swarm command; returns its sequence number."""
        wall = self._clock.wall()
        seq = self.store.append_command(mission_id, command, now=wall)
        cmd = SwarmCommand(seq=seq, mission_id=mission_id, command=command, issued_at=wall)  # type: ignore[arg-type]
        self._last_command = cmd
        self._publish_command(cmd)
        return seq

    # ================================================================ publishing
    def _put(self, key: str, payload: str, *, block: bool = True) -> None:
        """Publish; ``block=False`` for what is said again soon (never stalls the tick)."""
        import zenoh

        if self._session is None:
            return  # recovered before the session opened; start() re-announces
        attachment = self._attachment(key, payload)
        if block:
            self._session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK, attachment=attachment)
            return
        try:
            self._session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP, attachment=attachment)
        except Exception:
            log.debug("publication on %s dropped", key, exc_info=True)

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
                self._reply(query, self.keys.plan_current, plan.model_dump_json())

    def _on_swarm_command_query(self, query: Any) -> None:
        with query:
            cmd = self._last_command
            if cmd is None:
                query.reply_err("no swarm command issued")
            else:
                self._reply(query, self.keys.swarm_command, cmd.model_dump_json())

    # ================================================================ presence and telemetry
    def _on_alive(self, sample: Any) -> None:
        try:
            sysid = Keys.sysid_of(str(sample.key_expr))
        except ValueError:
            return
        up = sample.kind == self._sample_kind_put
        self._presence.token(sysid, up, at=self._clock.monotonic())
        log.info("agent %d %s", sysid, "up" if up else "gone")

    def _on_state(self, sample: Any) -> None:
        try:
            sender = Keys.sysid_of(str(sample.key_expr))
        except ValueError:
            sender = 0
        try:
            state = AgentState.decode(sample.payload.to_bytes())
        except ValueError:
            self.bad_states += 1
            self._gate.drop(sender, "malformed")
            return
        if self._gate.admit(sender, state, self._clock.wall()) is None:
            self._presence.state(state, self._clock.monotonic())
            self._note_plan_flown(state)

    def _on_mavlink(self, sysid: int, stamp_s: float, msg: Any) -> None:
        """The newest HEARTBEAT / LOCAL_POSITION_NED of a vehicle (from ``drain``)."""
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            taken = self._boot_clock.stamp(sysid, msg.time_boot_ms, stamp_s)  # the link's jitter out
            active = self._active
            if active is not None:
                active.monitor.observe(sysid, taken, msg.x, msg.y, msg.z, msg.vx, msg.vy)
        elif kind == "HEARTBEAT":
            self._heartbeat[sysid] = (int(msg.base_mode), int(msg.custom_mode))
        elif kind == "SYS_STATUS":
            self.fence.observe_sys_status(sysid, msg, self)  # breaches; a heard vehicle gets its fence

    # ================================================================ monitoring loop
    def _tick_loop(self) -> None:
        # Paced in real time (how often to look); what a tick decides reads the clock.
        period = 1.0 / self.config.monitor_rate_hz
        next_t = time.monotonic()
        while not self._stopping.is_set():
            try:
                self._tick()
            except Exception:  # keep monitoring whatever one tick hit
                log.exception("monitor tick failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0.0
            self._stopping.wait(delay)

    def _tick(self) -> None:
        """Feed the monitor, judge presence and events, give the verdict, persist."""
        now = self._clock.monotonic()
        if self._listener is not None:
            self._listener.drain()  # decode each vehicle's newest frames, feed the monitor
            self._presence.telemetry_seen(dict(self._listener.last_seen), now)
        wall = self._clock.wall()
        with self._lock:
            if self._last_command is not None and now - self._last_republish >= REPUBLISH_PERIOD_S:
                # a command published while a router was away is lost for good: say it again
                # (agents obey each sequence number once)
                self._last_republish = now
                self._put(self.keys.swarm_command, self._last_command.model_dump_json(), block=False)
            active = self._active
            self.vehicles.admit(() if active is None else active.sysids)  # the monitor hears only these
            if active is not None and self._listener is not None:
                self._listener.cover(active.sysids)  # every network of the plan has its port
            if active is None:
                return
            active.monitor.evaluate(wall)
            if active.phase not in IN_FLIGHT:
                return
            verdict, m = active.verdict, active.monitor
            if self._presence_trusted(now):
                lost_now = {i for i in active.sysids if self._presence.lost(i, now)}
            else:  # our own link is down: silence says nothing about the agents
                lost_now = set(verdict.lost)
            up = {i for i in active.sysids if self._presence.up(i)}
            for failure in verdict.presence(lost_now, up, wall):
                failure["reason"] = self._presence.lost_reason(failure["sysid"], now)
                log.warning("vehicle %s lost during mission %s: %s", self.vehicles.name(failure["sysid"]), active.id,
                            failure["reason"])
                self._fail(active, failure)
            if lost_now and now - self._last_fleet >= 1.0 / FLEET_RATE_HZ:
                self._last_fleet = now
                self._publish_fleet(active, lost_now, wall)
            for failure in verdict.monitor_failure(conflicts=m.conflicts, tube_exits=m.tube_exits, t=wall,
                                                   obstacle_contacts=m.obstacle_contacts, disc_exits=m.disc_exits):
                self._fail(active, failure)
            if active.phase == "flying" and now - self._last_stall_check >= STALL_CHECK_PERIOD_S:
                self._last_stall_check = now
                stalled = self._stalled(active, lost_now, now)
                if stalled is not None:
                    log.warning("mission %s: %s; ending it (the swarm lands)", active.id, stalled["reason"])
                    self._fail(active, stalled)
                    self._finish(active, wall)
                    if not self.config.land_on_completion:
                        self._issue("hold", active.id)  # a stated safe state either way
            if active.phase == "flying" and verdict.takeoff_at is None:
                verdict.airborne(self._airborne(active, verdict.flying()), wall)  # take-off / transit split
            if active.phase == "flying":
                flying = verdict.flying()
                passed = bool(flying) and m.finished(flying)
                ending = verdict.ending(passed=passed, passed_at=m.finish_time(flying) if passed else None,
                                        flown_s=active.timer.flown_s(now), t=wall)
                if ending is not None:
                    if ending.failure is not None:
                        self._fail(active, ending.failure)
                    self._finish(active, wall, passed_at=ending.passed_at)
            if now - self._last_persist >= 1.0 / self.config.persist_rate_hz and active.phase in IN_FLIGHT:
                self._last_persist = now
                self.store.save_metrics(active.id, self._snapshot(active), now=wall)

    def _airborne(self, active: _Active, flying: list[int]) -> bool:
        """Every vehicle in ``flying`` in offboard at the mission altitude (within the
        agents' 0.3 m), by its own telemetry: the take-off is over."""
        offboard = FlightMode.OFFBOARD.custom_mode
        for sysid in flying:
            heartbeat = self._heartbeat.get(sysid)
            altitude = active.monitor.progress(sysid)["altitude_m"]
            if (heartbeat is None or heartbeat[1] != offboard or altitude is None
                    or abs(altitude - active.plan.altitude_m) > TAKEOFF_ALTITUDE_TOLERANCE_M):
                return False
        return bool(flying)

    def _presence_trusted(self, now: float) -> bool:
        """Whether the agents' silence means anything: always for a router or a peer; for
        a client, once its session has had a router for ``lost_timeout_s``."""
        if not self._needs_router:
            return True
        if now - self._last_link_check >= LINK_CHECK_PERIOD_S and self._session is not None:
            self._last_link_check = now
            try:
                up = bool(self._session.info.routers_zid())
            except Exception:
                up = False
            if not up and self._router_since is not None:
                log.warning("no Zenoh router: vehicle presence is not judged until one is back")
                self._router_since = None
            elif up and self._router_since is None:
                log.info("Zenoh router reached")
                self._router_since = now
        return self._router_since is not None and now - self._router_since > self.config.lost_timeout_s

    def _stalled(self, active: _Active, lost: set[int], now: float) -> dict[str, Any] | None:
        """A ``stalled`` failure if the swarm made no progress for ``stall_timeout_s``
        (:mod:`columba.gcs.daemon.stall`), with the reason; None while it moves."""
        m = active.monitor
        progress = {i: m.progress(i) for i in active.sysids}
        moving = [i for i in active.verdict.flying() if not progress[i]["finished"]]
        hold = FlightMode.HOLD.custom_mode
        holding = {i for i in active.sysids if (self._heartbeat.get(i) or (0, -1))[1] == hold}
        active.stall.observe(now, {i: progress[i]["along_m"] for i in active.sysids}, moving,
                             holding=holding.intersection(moving))
        if not moving or not active.stall.stalled(now):
            return None
        standing = {}
        for i in active.sysids:
            track = progress[i]
            if track["xy"] is None or track["finished"] or (track["altitude_m"] or 0.0) < LANDED_ALTITUDE_M:
                continue
            if i in lost or i in holding:
                standing[i] = tuple(track["xy"])
        stalled_s = active.stall.stalled_for_s(now)
        reason = explain(active.tube, active.params, standing, moving, stalled_s, active.stall.held_for_s(now))
        return active.verdict.failure("stalled", self._clock.wall(), counts=True, reason=reason,
                                      standing=sorted(standing), waiting=moving)

    def _publish_fleet(self, active: _Active, lost: set[int], wall: float) -> None:
        """The lost vehicles as their telemetry has them, for the agents (:class:`FleetReport`):
        a landed one is then no obstacle to them, one in the air is where it really is."""
        seen = []
        for sysid in sorted(lost):
            track = active.monitor.progress(sysid)
            if track["xy"] is None or wall - active.monitor.telemetry_stamp(sysid) > 1.0:
                continue  # no recent telemetry: the agents keep their conservative guess
            heartbeat = self._heartbeat.get(sysid)
            disarmed = heartbeat is not None and not heartbeat[0] & ARMED
            landed = disarmed or track["altitude_m"] < LANDED_ALTITUDE_M
            v_xy = active.monitor.tracks[sysid].v_xy
            seen.append(SeenVehicle(sysid=sysid, xy=tuple(track["xy"]), v_xy=(round(v_xy[0], 3), round(v_xy[1], 3)),
                                    altitude_m=track["altitude_m"], landed=landed))
        if seen:  # periodic and superseded by the next: never block the monitor tick on it
            report = FleetReport(mission_id=active.id, stamp=wall, vehicles=seen)
            self._put(self.keys.fleet, report.model_dump_json(), block=False)

    def _fail(self, active: _Active, failure: dict[str, Any]) -> None:
        if active.verdict.record(failure) and active.phase in ("flying", "holding"):
            log.warning("mission %s: %s; aborting (failure.abort_on_failure)", active.id, failure["kind"])
            self.command("abort", active.id)

    def _finish(self, active: _Active, wall: float, *, passed_at: float | None = None) -> None:
        """The verdict; ``passed_at``: when the last vehicle crossed the finishing line."""
        outcome = active.verdict.outcome
        result = self._result(active, wall, completed=outcome == "completed", passed_at=passed_at)
        self._set_phase(active, phases.verdict(active.phase, outcome), wall, result=result)
        active.monitor.deactivate()
        log.info("mission %s %s: %s", active.id, active.phase, json.dumps(result))
        if self.config.land_on_completion:
            self._issue("land", active.id)

    def _result(self, active: _Active, wall: float, *, completed: bool,
                passed_at: float | None = None) -> dict[str, Any]:
        result = active.verdict.result(active.monitor.metrics(), completed=completed,
                                       started_at=active.record.started_at, now=wall, passed_at=passed_at)
        result["geofence_breaches"] = self.fence.report()["breaches"]  # from SYS_STATUS (geofence.py)
        return result

    def _snapshot(self, active: _Active) -> dict[str, Any]:
        return active.verdict.snapshot(active.monitor.snapshot())  # the passage's state too: a restart goes on

    # ================================================================ status
    def _on_status(self, query: Any) -> None:
        with query:
            self._reply(query, self.keys.status, json.dumps(self.status()))

    def status(self) -> dict[str, Any]:
        """The status reply (JSON-ready; its keys: :mod:`columba.gcs.daemon.status`)."""
        wall, now = self._clock.wall(), self._clock.monotonic()
        with self._lock:
            port = self._listener.port if self._listener is not None else None
            active = self._active
            if active is None:
                return self._with_security(idle_report(wall=wall, command=self._last_command, mavlink_port=port))
            report = mission_report(
                wall=wall, now=now, command=self._last_command, mavlink_port=port, record=active.record,
                sysids=active.sysids, tube_length_m=active.tube.length, monitor=active.monitor,
                failures=active.verdict.failures, presence=self._presence, heartbeats=self._heartbeat,
                network_size=self.config.mavlink.network_size,
            )
        report["geofence"] = self.fence.report()
        report["replan"] = self._replan_report()
        return self._with_security(report)

    def _with_security(self, report: dict[str, Any]) -> dict[str, Any]:
        listener = self._listener
        report["mavlink"] = listener.report() if listener is not None else None  # every network's port
        report["dropped_states"] = self._gate.snapshot()  # per sender (its key's sysid) and reason
        report["security"] = {"enabled": self.config.security.enabled,
                              "credentials": str(self.security.credentials_path) if self.security else None}
        return report


def main(config: GcsConfig, *, on_web: Any = None) -> int:
    """Run the daemon until SIGINT or SIGTERM; returns the exit status.  ``on_web(server)``:
    called once the web view listens (see :meth:`GcsDaemon.run`)."""
    stop = threading.Event()

    def _signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, _signal)
    signal.signal(signal.SIGTERM, _signal)
    daemon = GcsDaemon(config)
    daemon.run(stop, on_web=on_web)
    return 0
